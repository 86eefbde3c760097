"""Drivers built from configurations, and the loop closed through the simulated drivers."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path

import numpy as np
import pytest

from ffloop.config import Config, load_config
from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera
from ffloop.drivers.factory import build_actuator, build_camera
from ffloop.drivers.registry import ACTUATORS, CAMERAS
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.shared import SimulatedBench
from ffloop.ff.configure import ff_geometry, ff_settings
from ffloop.ff.engine import FastAndFurious

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
MITHIC = CONFIGS / "mithic-sim.toml"
DTTS = CONFIGS / "sphere-dtts-sim.toml"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_builds_its_drivers(path: Path) -> None:
    cfg = load_config(path)
    camera, actuator = build_camera(cfg), build_actuator(cfg)
    assert isinstance(camera, CAMERAS.get(cfg.camera.kind)) and not camera.is_open
    assert isinstance(actuator, ACTUATORS.get(cfg.actuator.kind)) and not actuator.is_open
    assert actuator.shape == (cfg.ff.pupil_px, cfg.ff.pupil_px)
    assert actuator.settle_time_s == cfg.actuator.settle_time_s
    if cfg.simulated:
        assert camera.simulated_bench is actuator.simulated_bench  # type: ignore[attr-defined]


def test_drivers_built_separately_from_one_config_share_one_bench() -> None:
    cfg = load_config(MITHIC, ["actuator.settle_time_s=0"])
    camera = build_camera(cfg)
    actuator = build_actuator(load_config(MITHIC, ["actuator.settle_time_s=0"]))
    sim = camera.simulated_bench  # type: ignore[attr-defined]
    assert actuator.simulated_bench is sim  # type: ignore[attr-defined]
    # a later pair from the same configuration (a restart, another test) gets a fresh bench
    again = build_camera(cfg)
    assert again.simulated_bench is not sim  # type: ignore[attr-defined]
    assert build_actuator(cfg).simulated_bench is again.simulated_bench  # type: ignore[attr-defined]
    other = build_camera(load_config(MITHIC, ["bench.seed=2", "actuator.settle_time_s=0"]))
    assert other.simulated_bench is not sim  # type: ignore[attr-defined]
    out = np.empty(camera.shape)
    with camera, actuator:
        camera.start(100.0)
        before = sim.true_strehl()
        tilt = 2.0 * np.linspace(-1, 1, cfg.ff.pupil_px)[None, :] * np.ones((cfg.ff.pupil_px, 1))
        actuator.apply(tilt, 11)
        while camera.read_into(out, 1.0).command_id != 11:
            continue  # skip until the awaited message
        assert sim.true_strehl() < before - 0.1  # the camera's bench is the actuator's


def test_the_bench_lives_as_long_as_a_driver_holds_it() -> None:
    cfg = load_config(MITHIC, ["bench.seed=5"])
    camera = build_camera(cfg)
    actuator = build_actuator(cfg)
    held = weakref.ref(camera.simulated_bench)  # type: ignore[attr-defined]
    del camera
    gc.collect()
    assert held() is actuator.simulated_bench  # type: ignore[attr-defined]
    del actuator
    assert held() is None  # no cycle through the command schedule, nothing in the registry
    shared = SimulatedBench.for_setup(cfg.simulated_bench_setup())  # free for both, handed to both
    camera, actuator = build_camera(cfg, shared), build_actuator(cfg, shared)
    assert camera.simulated_bench is shared is actuator.simulated_bench  # type: ignore[attr-defined]


def test_a_bench_can_be_handed_to_the_drivers() -> None:
    bench = OpticalBench.from_spec(BenchSpec.mithic(ff_pupil_px=48))
    # a hand-built SLM shows 2 pi over 256 levels: calibrate the driver for them
    cfg = load_config(MITHIC, ["ff.pupil_px=48", "actuator.grey_2pi=256"])
    camera, actuator = build_camera(cfg, bench), build_actuator(cfg, bench)
    assert camera.bench is bench and actuator.bench is bench  # type: ignore[attr-defined]
    assert camera.simulated_bench is actuator.simulated_bench  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="real hardware"):
        build_camera(load_config(CONFIGS / "pvcam.toml"), bench)


def test_a_real_config_cannot_use_the_shared_bench() -> None:
    with pytest.raises(ValueError, match="simulated"):
        load_config(CONFIGS / "dtts.toml").simulated_bench_setup()


# ---------------------------------------------------------------------- closed loop
def close_loop(cfg: Config, iterations: int, rate_hz: float) -> list[float]:
    """The F&F loop through the drivers, as the worker runs it: each step uses the frame
    exposed with the last applied command (matched by id) and that command as diversity.
    Returns the true Strehl seen by each of those frames."""
    camera: Camera = build_camera(cfg)
    actuator: Actuator = build_actuator(cfg)
    sim = camera.simulated_bench  # type: ignore[attr-defined]
    engine = FastAndFurious(ff_geometry(cfg), ff_settings(cfg))
    out = np.empty(camera.shape, camera.dtype)
    strehl = []
    with camera, actuator:
        camera.start(rate_hz)
        applied = actuator.current
        assert applied is not None
        for command_id in range(iterations + 1):
            while (meta := camera.read_into(out, 2.0)).command_id != applied.command_id:
                continue  # skip until the awaited message
            assert not meta.saturated
            strehl.append(sim.bench.true_strehl())  # the state this frame was exposed with
            if command_id < iterations:
                applied = actuator.apply(engine.step(out, applied.command_rad), command_id)
    return strehl


def test_mithic_loop_closes_through_sim_coolsnap_and_sim_slm() -> None:
    cfg = load_config(MITHIC)
    assert cfg.actuator.settle_time_s == 0.1  # the shipped LCOS response
    strehl = close_loop(cfg, iterations=10, rate_hz=100.0)
    assert strehl[0] < 0.85
    assert max(strehl[1:]) > 0.9
    assert strehl[-1] > 0.9


def test_dtts_loop_improves_through_sim_hawaii_and_sim_saxo() -> None:
    strehl = close_loop(load_config(DTTS), iterations=12, rate_hz=100.0)
    assert strehl[-1] > strehl[0] + 0.06
    assert max(strehl) > 0.88
