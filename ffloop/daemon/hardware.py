"""The drivers a daemon process needs, built and opened from the configuration.

The simulated camera and actuator act on one simulated bench, a Python object that cannot be
shared between processes (``ffloop.drivers.sim.shared``). A process that runs the camera node or the
actuator node of a simulated configuration therefore runs both (``check_layout`` says so
before anything starts); the rest of the loop (worker, control) can still be anywhere.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from ffloop.config import Config
from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera

__all__ = ["Hardware", "camera_rate_hz", "check_layout", "is_simulated", "open_hardware"]


def is_simulated(cfg: Config) -> bool:
    """Whether ``cfg`` runs on the simulated bench (the configuration makes its camera and
    actuator both simulated or both real)."""
    return cfg.simulated


def check_layout(cfg: Config, nodes: frozenset[str]) -> None:
    """Refuse a process layout that would split the simulated bench.

    Raises
    ------
    ValueError
        If ``nodes`` holds the camera node or the actuator node but not both, on a simulated
        configuration.
    """
    hardware = nodes & {"camera", "actuator"}
    if is_simulated(cfg) and len(hardware) == 1:
        raise ValueError(
            f"camera {cfg.camera.kind!r} and actuator {cfg.actuator.kind!r} share one simulated "
            "bench, which lives in one process: run them together "
            "(--node camera --node actuator)"
        )


def camera_rate_hz(cfg: Config, camera: Camera) -> float:
    """The rate to start the camera at: the configured ``frame_rate_hz``, else its maximum."""
    rate = getattr(cfg.camera, "frame_rate_hz", None)
    return float(rate) if rate is not None else float(camera.max_rate_hz)


@dataclass
class Hardware:
    """Opened drivers (``None`` where this process does not run the node) and the bench."""

    camera: Camera | None
    actuator: Actuator | None
    bench: Any = None  # ffloop.drivers.sim.shared.SimulatedBench on a simulated configuration

    def close(self) -> None:
        """Close the drivers (the actuator keeps its last shape)."""
        try:
            if self.camera is not None:
                self.camera.close()
        finally:
            if self.actuator is not None:
                self.actuator.close()


@contextlib.contextmanager
def open_hardware(cfg: Config, *, camera: bool, actuator: bool) -> Iterator[Hardware]:
    """Build and open the drivers this process needs; close them on exit."""
    from ffloop.drivers.factory import build_actuator, build_camera, simulated_bench

    # Held here for the true Strehl ratio, and so both drivers get this very bench.
    bench = simulated_bench(cfg) if is_simulated(cfg) and (camera or actuator) else None
    hw = Hardware(camera=None, actuator=None, bench=bench)
    with contextlib.ExitStack() as stack:
        stack.callback(hw.close)
        if actuator:
            hw.actuator = build_actuator(cfg, bench=bench)
            hw.actuator.open()
        if camera:
            hw.camera = build_camera(cfg, bench=bench)
            hw.camera.open()
        yield hw
