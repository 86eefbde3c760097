"""Build the configured camera and actuator through the driver registry.

::

    from ffloop.drivers.factory import build_actuator, build_camera

    camera = build_camera(cfg)        # not opened
    actuator = build_actuator(cfg)    # not opened

Each driver gets its section's options (``cfg.camera.driver_options()``) and, for actuators,
``n_pupil = cfg.ff.pupil_px``. Simulated drivers also get the simulated bench: the one passed
in, or the bench of this configuration that has no driver of that role yet
(:meth:`ffloop.drivers.sim.shared.SimulatedBench.for_setup`), so a camera and an actuator built one
after the other see the same bench, and a later pair gets a fresh one. A section whose options
are ``SIMULATED`` takes the bench. Vendor SDKs load when the driver is opened.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera
from ffloop.drivers.options import DriverOptions
from ffloop.drivers.registry import ACTUATORS, CAMERAS

if TYPE_CHECKING:
    from ffloop.config import Config
    from ffloop.drivers.sim.bench import OpticalBench
    from ffloop.drivers.sim.shared import SimulatedBench

__all__ = ["build_actuator", "build_camera", "simulated_bench"]


def simulated_bench(
    cfg: Config,
    bench: OpticalBench | SimulatedBench | None = None,
    role: Literal["camera", "actuator"] | None = None,
) -> SimulatedBench:
    """The simulated bench of ``cfg`` for a driver of ``role`` (``None``: a bench free for
    both, to hand to both builders), or the holder of ``bench`` when given."""
    from ffloop.drivers.sim.shared import SimulatedBench

    if bench is not None:
        return SimulatedBench.of(bench)
    return SimulatedBench.for_setup(cfg.simulated_bench_setup(), role)


def _options(
    role: Literal["camera", "actuator"], cfg: Config, bench: Any
) -> tuple[str, dict[str, Any]]:
    """The section's kind and the keyword arguments of its driver."""
    section: DriverOptions = getattr(cfg, role)
    kind: str = getattr(cfg, role).kind
    options = section.driver_options()
    if section.SIMULATED:
        options["bench"] = simulated_bench(cfg, bench, role)
    elif bench is not None:
        raise ValueError(f"{kind!r} drives real hardware: it takes no simulated bench")
    return kind, options


def build_camera(cfg: Config, bench: OpticalBench | SimulatedBench | None = None) -> Camera:
    """The camera of ``cfg.camera`` (not opened).

    Raises
    ------
    ffloop.drivers.errors.DriverError
        The driver module cannot be loaded.
    ValueError, TypeError
        The driver refused an option (the configuration had already checked its type).
    """
    kind, options = _options("camera", cfg, bench)
    return CAMERAS.create(kind, **options)


def build_actuator(cfg: Config, bench: OpticalBench | SimulatedBench | None = None) -> Actuator:
    """The actuator of ``cfg.actuator`` (not opened), commanding ``cfg.ff.pupil_px`` maps."""
    kind, options = _options("actuator", cfg, bench)
    options["n_pupil"] = cfg.ff.pupil_px
    return ACTUATORS.create(kind, **options)
