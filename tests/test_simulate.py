"""The closed loop on the simulated bench, and the ``simulate`` / ``check-config`` commands."""

import json
from pathlib import Path

import numpy as np
import pytest

from ffloop.cli import main
from ffloop.config import ConfigError, load_config
from ffloop.simulate import simulate

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
MITHIC = CONFIGS / "mithic-sim.toml"
DTTS = CONFIGS / "sphere-dtts-sim.toml"


@pytest.mark.parametrize(
    "overrides, min_final, max_iterations_to_90",
    [
        ([], 0.93, 5),  # Table 1 row 1: LWE + low order, weak apodiser, S/N 445
        (
            [
                "bench.low_order_rms_nm=0",
                'bench.apodiser="none"',
                "bench.snr=6000",
                'ff.basis="ptt"',
            ],
            0.97,
            5,
        ),  # row 9
        (
            [
                'bench.apodiser="off-axis"',
                'ff.basis="zernike"',
                "bench.lwe_pv_nm=100",
                "bench.low_order_rms_nm=60",
            ],
            0.9,
            6,
        ),
        # A stronger random LWE (SR 50%) on a 64 px field converges more slowly.
        (['bench.lwe_pattern="random"', "bench.seed=7", "camera.fov_px=64"], 0.86, None),
    ],
    ids=["row1", "row9", "zernike-offaxis", "random-lwe-64px"],
)
def test_mithic_bench_converges(overrides, min_final, max_iterations_to_90):
    _records, summary = simulate(load_config(MITHIC, overrides), iterations=8, seed=11)
    assert summary["initial_strehl"] < 0.85
    assert summary["final_strehl"] > min_final
    if max_iterations_to_90 is not None:
        assert summary["iterations_to_90"] is not None
        assert summary["iterations_to_90"] <= max_iterations_to_90


def test_dtts_case_converges_through_the_dm():
    records, summary = simulate(load_config(DTTS), iterations=12, seed=2)
    assert summary["final_strehl"] > summary["initial_strehl"] + 0.08
    assert max(r.strehl for r in records) > 0.9


def test_vlt_pupil_rotation_is_followed_by_the_segment_basis():
    cfg = load_config(DTTS, ["bench.pupil_rotation_deg=20", "bench.snr=500"])
    _, summary = simulate(cfg, iterations=10, seed=3)
    assert summary["final_strehl"] > 0.88


@pytest.mark.parametrize("seed", [21, 22])
def test_low_snr_loop_is_stable_over_50_iterations(seed):
    """S/N 5 with the adaptive filter: the loop never ends worse than where it started."""
    cfg = load_config(
        MITHIC,
        # the paper's plain integrator: at S/N 5 a leak costs the start (docs/control.md)
        [
            "bench.snr=5",
            "bench.low_order_rms_nm=0",
            'ff.basis="ptt"',
            'bench.apodiser="none"',
            "ff.leak=0",
        ],
    )
    records, _summary = simulate(cfg, iterations=50, seed=seed)
    strehl = np.array([r.strehl for r in records])
    assert strehl[-10:].mean() >= strehl[0]
    assert strehl.min() > strehl[0] - 0.1


def test_low_snr_without_filter_is_what_the_filter_fixes():
    """The paper's red curve: without the filter the same case diverges."""
    cfg = load_config(
        MITHIC,
        [
            "bench.snr=5",
            "bench.low_order_rms_nm=0",
            'ff.basis="ptt"',
            'bench.apodiser="none"',
            'ff.filter="none"',
            "ff.leak=0",
        ],
    )
    _, summary = simulate(cfg, iterations=25, seed=21)
    assert summary["final_strehl"] < summary["initial_strehl"] - 0.2


def test_simulate_json_output(capsys):
    rc = main(
        [
            "simulate",
            str(MITHIC),
            "--iterations",
            "3",
            "--seed",
            "4",
            "--json",
            "--set",
            "bench.snr=1000",
        ]
    )
    assert rc == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [d["iteration"] for d in lines[:-1]] == [0, 1, 2, 3]
    for d in lines[:-1]:
        assert {"iteration", "strehl", "rms_nm", "ee_strehl"} <= d.keys()
    summary = lines[-1]
    assert summary["summary"] is True
    assert summary["initial_strehl"] == lines[0]["strehl"]
    assert summary["final_strehl"] == lines[-2]["strehl"]
    assert "iterations_to_90" in summary


def test_simulate_table_output(capsys):
    assert main(["simulate", str(MITHIC), "--iterations", "2"]) == 0
    out = capsys.readouterr().out
    assert "Strehl" in out and "->" in out


def test_same_seed_same_run():
    cfg = load_config(MITHIC)
    a, _ = simulate(cfg, iterations=3, seed=5)
    b, _ = simulate(cfg, iterations=3, seed=5)
    c, _ = simulate(cfg, iterations=3, seed=6)
    assert [r.strehl for r in a] == [r.strehl for r in b]
    assert [r.strehl for r in a] != [r.strehl for r in c]


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_is_valid(path, capsys):
    assert main(["check-config", str(path)]) == 0


def test_required_keys_exist_for_the_command_line():
    keys = [
        "bench.wavelength_nm=1600",
        'bench.pupil="vlt"',
        "bench.lwe_pv_nm=100",
        "bench.low_order_rms_nm=10",
        "bench.snr=20",
        "bench.seed=3",
        "camera.fov_px=48",
        "camera.sampling_px_per_lod=3.5",
        "ff.gain=0.4",
        "ff.epsilon=0.01",
        "ff.basis=zernike",
        "ff.n_zernike=30",
        "ff.filter=none",
    ]
    cfg = load_config(MITHIC, keys)
    assert cfg.bench.pupil == "vlt" and cfg.ff.basis == "zernike" and cfg.camera.fov_px == 48


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("ff.gian=0.3", "ff.gian: unknown key"),
        ("ff.basis=pt", "ff.basis"),
        ("ff.gain=2", "ff.gain"),
        ("bench.pupil=hex", "bench.pupil"),
        ('camera.kind="webcam"', "camera"),
        ("nonsense", "KEY=VALUE"),
    ],
)
def test_config_errors_name_the_key(override, fragment, capsys):
    with pytest.raises(ConfigError, match=fragment.split(":")[0].replace(".", r"\.")):
        load_config(MITHIC, [override])
    assert main(["check-config", str(MITHIC), "--set", override]) == 2
    assert fragment.split(":")[0] in capsys.readouterr().err


def test_missing_config_file_is_a_clear_error(tmp_path, capsys):
    assert main(["check-config", str(tmp_path / "nope.toml")]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize("sampling, fov", [(3.3, 100), (3.5, 32), (3.5, 100)])
def test_any_sampling_and_field_of_view(sampling, fov):
    cfg = load_config(
        MITHIC, [f"camera.sampling_px_per_lod={sampling}", f"camera.fov_px={fov}", "bench.snr=2000"]
    )
    _, summary = simulate(cfg, iterations=6, seed=1)
    assert summary["final_strehl"] > 0.93


def test_stacking_frames_raises_the_snr_of_each_step():
    # Four noise draws: at S/N 4 one run's last Strehls spread by +-0.05 around the mean.
    base = ["bench.snr=4", "bench.low_order_rms_nm=0", 'ff.basis="ptt"', 'bench.apodiser="none"']
    finals = {}
    for n_stack in (1, 8):
        runs = [
            simulate(load_config(MITHIC, [*base, f"ff.n_stack={n_stack}"]), 15, seed=s)[0]
            for s in (40, 41, 42, 43)
        ]
        finals[n_stack] = np.mean([np.mean([r.strehl for r in rec[-5:]]) for rec in runs])
    assert finals[8] > finals[1] + 0.03


def test_require_simulated_names_the_command_that_needs_the_bench():
    from types import SimpleNamespace

    from ffloop.simulate import require_simulated

    real = load_config(MITHIC)
    cfg = SimpleNamespace(camera=SimpleNamespace(kind="dtts"), actuator=real.actuator)
    with pytest.raises(ConfigError, match="ffloop demo runs on the simulated bench"):
        require_simulated(cfg, "ffloop demo")
    with pytest.raises(ConfigError, match="ffloop simulate runs on the simulated bench"):
        require_simulated(cfg)


def test_summary_reads_the_result_against_what_the_corrector_can_reach():
    records, summary = simulate(load_config(MITHIC), iterations=10, seed=3)
    limit = summary["fitting_limit_strehl"]
    assert summary["final_strehl"] <= limit + 0.005  # noise margin: the limit is exact
    assert summary["initial_strehl"] < limit
    # F&F's modes are a part of what the SLM can make
    assert summary["fitting_limit_strehl_ff_basis"] <= limit + 1e-9
    assert summary["final_strehl_fraction_of_limit"] == pytest.approx(
        summary["final_strehl"] / limit
    )
    assert 0.0 < summary["final_raw_contrast"] < 0.5 * summary["initial_raw_contrast"]
    assert all(r.rms_to_target_nm == r.rms_nm for r in records)  # no target: flat


def test_the_residual_follows_a_target_fed_to_the_loop():
    from ffloop.simulate import ClosedLoop

    loop = ClosedLoop(load_config(MITHIC), seed=3)
    flat = loop.record()
    n = load_config(MITHIC).ff.pupil_px
    y = np.linspace(-1, 1, n)[:, None] * np.ones(n)
    loop.target_rad = 0.3 * y  # a tilt in F&F's grid
    tilted = loop.record()
    assert tilted.rms_nm == flat.rms_nm
    assert tilted.rms_to_target_nm != pytest.approx(flat.rms_to_target_nm, rel=0.05)


# F&F's basis is PTT only: its segment edges must follow the turning pupil, at 1 deg/s over
# 10 deg (the bench at 10 Hz).
TURNING = [
    'ff.basis="ptt"',
    "bench.low_order_rms_nm=0",
    'bench.apodiser="none"',
    "bench.snr=2000",
    "bench.pupil_rotation_rate_deg_s=1",
]


def test_the_loop_follows_a_turning_pupil_and_a_frozen_one_does_worse():
    from ffloop.simulate import ClosedLoop

    last = {}
    for label, extra in (("follows", []), ("frozen", ["ff.pupil_rotation_deg=0"])):
        loop = ClosedLoop(load_config(MITHIC, [*TURNING, *extra]), seed=1)
        strehl = []
        for _ in range(100):
            loop.step()
            strehl.append(loop.bench.true_strehl())
        assert loop.bench.pupil_rotation_deg == pytest.approx(10.0, abs=0.1)
        assert (loop.engine_rebuilds > 5) == (label == "follows")
        last[label] = np.mean(strehl[-10:])
    assert last["follows"] > 0.97
    assert last["frozen"] < last["follows"] - 0.02
