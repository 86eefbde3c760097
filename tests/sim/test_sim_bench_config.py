"""The bench's imperfection knobs from the configuration (``--set bench.X=...``) to the bench."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from ffloop.config import ConfigError, config_from_data, load_config
from ffloop.config_sections import BenchConfig
from ffloop.drivers.sim.actuators import SimSlmActuator
from ffloop.drivers.sim.coolsnap import SimCoolsnapCamera
from ffloop.drivers.sim.shared import SimulatedBench

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SPHERE, MITHIC = CONFIGS / "sphere-dtts-sim.toml", CONFIGS / "mithic-sim.toml"
DOCS = Path(__file__).resolve().parents[2] / "docs" / "bench.md"

# key, value on the command line, what BenchSpec holds, configuration
KNOBS = [
    ("bandwidth_frac", "0.03", 0.03, SPHERE),
    ("tip_tilt_jitter_lod", "0.05", 0.05, SPHERE),
    ("actuator_shift_px", "[0.5, -0.25]", (0.5, -0.25), SPHERE),
    ("actuator_rotation_deg", "1.5", 1.5, SPHERE),
    ("actuator_magnification", "1.02", 1.02, SPHERE),
    ("actuator_gain_error_rms", "0.05", 0.05, SPHERE),
    ("pupil_rotation_rate_deg_s", "0.1", 0.1, SPHERE),
    ("xao_halo_rms_nm", "50", 50.0, SPHERE),
    ("ncpe_rms_nm", "20", 20.0, SPHERE),
    ("slm_lut_gain", "0.95", 0.95, MITHIC),
]


@pytest.mark.parametrize(("key", "text", "value", "path"), KNOBS, ids=[k[0] for k in KNOBS])
def test_each_knob_is_set_from_the_command_line_and_reaches_the_bench(key, text, value, path):
    spec = load_config(path, [f"bench.{key}={text}"]).simulated_bench_setup().ff_spec
    assert getattr(spec, key) == pytest.approx(value)
    spec.validate()


def test_the_tip_tilt_loop_settings_need_the_loop():
    cfg = load_config(
        SPHERE,
        [
            "bench.tip_tilt_loop=true",
            "bench.tip_tilt_loop_gain=0.3",
            "bench.tip_tilt_zero_point_px=[0.2, -0.1]",
        ],
    )
    spec = cfg.simulated_bench_setup().ff_spec
    assert (spec.tip_tilt_loop, spec.tip_tilt_loop_gain) == (True, 0.3)
    assert spec.tip_tilt_zero_point_px == (0.2, -0.1)
    with pytest.raises(ConfigError, match="tip_tilt_loop = true"):
        load_config(SPHERE, ["bench.tip_tilt_zero_point_px=[0.2, 0]"])
    # a dumped configuration (a recording's) loads back
    assert config_from_data(cfg.model_dump(mode="json")) == cfg


@pytest.mark.parametrize(
    "item",
    [
        "bench.actuator_magnification=0",
        "bench.slm_lut_gain=-1",
        "bench.tip_tilt_jitter_lod=-0.1",
        "bench.actuator_shift_px=[1]",
        "bench.actuator_rotation_deg=nan",
    ],
)
def test_bad_knob_values_are_refused_with_the_key(item):
    with pytest.raises(ConfigError, match=item.split("=")[0]):
        load_config(SPHERE, [item])


def test_the_camera_bandwidth_key_moved_to_the_bench():
    data = {
        "camera": {"kind": "sim-hawaii", "bandwidth_frac": 0.03},
        "actuator": {"kind": "sim-saxo"},
    }
    with pytest.warns(DeprecationWarning, match="bench.bandwidth_frac"):
        cfg = config_from_data(data)
    assert cfg.bench.bandwidth_frac == 0.03
    assert cfg.simulated_bench_setup().ff_spec.bandwidth_frac == 0.03
    both = {**data, "bench": {"bandwidth_frac": 0.01}}
    with warnings.catch_warnings(), pytest.raises(ConfigError, match=r"only bench\.bandwidth_frac"):
        warnings.simplefilter("ignore", DeprecationWarning)
        config_from_data(both)


def test_the_zero_point_is_the_same_place_on_native_frames():
    cfg = load_config(
        MITHIC,
        [
            "camera.numerical_binning=worker",
            "bench.tip_tilt_loop=true",
            "bench.tip_tilt_zero_point_px=[0.33, -0.66]",
        ],
    )
    native = cfg.simulated_bench_setup().camera_spec
    scale = native.sampling_px_per_lod / cfg.camera.sampling_px_per_lod
    np.testing.assert_allclose(native.tip_tilt_zero_point_px, (0.33 * scale, -0.66 * scale))


def test_the_drivers_bench_keeps_the_slm_knobs_and_turns_its_pupil():
    cfg = load_config(
        MITHIC,
        [
            "bench.slm_lut_gain=0.9",
            "bench.actuator_shift_px=[1, 0]",
            "bench.pupil=vlt",
            "actuator.panel_shape=[300, 320]",
        ],
    )
    sim = SimulatedBench.for_setup(cfg.simulated_bench_setup())
    slm = sim.bench.corrector
    assert slm.levels == cfg.actuator.grey_2pi  # rebuilt for the driver's calibration ...
    assert slm.lut_gain == 0.9  # ... with the bench's knobs
    assert slm.registration.shift_px == (1.0, 0.0)
    camera = SimCoolsnapCamera(bench=sim, exposure_s=1e-3)
    actuator = SimSlmActuator(bench=sim, n_pupil=cfg.ff.pupil_px, panel_shape=(300, 320))
    before = sim.bench.pupil.copy()
    camera.pupil_rotation_deg = 10.0
    assert actuator.pupil_rotation_deg == sim.pupil_rotation_deg == 10.0
    assert np.abs(sim.bench.pupil - before).max() > 0.5


def test_every_bench_key_is_in_the_docs():
    text = DOCS.read_text()
    missing = [name for name in BenchConfig.model_fields if f"`{name}`" not in text]
    assert not missing, f"docs/bench.md does not list {missing}"
