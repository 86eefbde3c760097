"""sim-saxo works SAXO's equilibrium out after the offsets are sent, once per command."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from ffloop.drivers.sim.actuators import SimSaxoActuator
from ffloop.drivers.sim.ao_loop import SettledShape
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.shared import SimulatedBench

N = 48


@pytest.fixture(scope="module")
def sim() -> SimulatedBench:
    spec = BenchSpec.dtts(lwe_pv_nm=0.0, ff_pupil_px=N, frame_rate_hz=100.0, snr=200.0)
    return SimulatedBench.of(OpticalBench.from_spec(spec))


def test_the_offsets_are_accepted_before_the_equilibrium_is_solved(
    sim: SimulatedBench, monkeypatch: pytest.MonkeyPatch
) -> None:
    actuator = SimSaxoActuator(bench=sim, settle_time_s=0.0)
    solved_ns: list[int] = []
    solve = actuator.loop.command_equilibrium

    def timed(phase_rad: np.ndarray) -> np.ndarray:
        out = solve(phase_rad)
        solved_ns.append(time.monotonic_ns())
        return out

    monkeypatch.setattr(actuator.loop, "command_equilibrium", timed)
    with actuator:
        solved_at_open = len(solved_ns)  # the flat of open()
        y = np.linspace(-1, 1, N)[:, None] * np.ones(N)
        applied = actuator.apply(0.3 * y, 1)
    assert len(solved_ns) == solved_at_open + 1 and applied.timestamp_ns < solved_ns[-1]
    sim.settle()
    # what Applied reports is the shape the bench's DM holds
    dm = sim.bench.corrector
    np.testing.assert_array_equal(actuator.last_actuators_rad, dm.requested_actuators_rad)


def test_the_shape_is_solved_once_whoever_asks_first() -> None:
    calls: list[int] = []
    gate = threading.Event()

    def solve() -> tuple[np.ndarray, bool]:
        gate.wait(1.0)
        calls.append(1)
        return np.ones((3, 3)), False

    shape = SettledShape(solve)
    results: list[Any] = []
    threads = [threading.Thread(target=lambda: results.append(shape.get())) for _ in range(4)]
    for t in threads:
        t.start()
    gate.set()
    for t in threads:
        t.join(2.0)
    assert calls == [1]
    assert len(results) == 4 and all(r is results[0] for r in results)
