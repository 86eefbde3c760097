"""The closed loop on the simulated bench, in one process, without the daemon."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from ffloop.config import Config, ConfigError, simulated_kinds
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.ff.configure import engine_factory, ff_engine, ff_target_rad
from ffloop.optics.modes import in_basis

STREHL_TARGET = 0.9
# F&F's pupil follows the bench's turning one once its rim (the segment edges) would have
# moved this many F&F pupil pixels: a mismatched segment basis costs Strehl in proportion to
# the angle, and each new engine costs a step without phase diversity (docs/robustness.md).
FOLLOW_ROTATION_RIM_PX = 0.25


def require_simulated(cfg: Config, command: str = "ffloop simulate") -> None:
    """Raise :class:`ConfigError` unless the camera and the actuator are simulated.

    ``command`` names the command that needs the bench in the message (``ffloop demo``...).
    """
    for section in ("camera", "actuator"):
        kind = getattr(cfg, section).kind
        allowed = simulated_kinds(section)
        if kind not in allowed:
            raise ConfigError(
                f"{section}.kind: {command} runs on the simulated bench, not on "
                f"{kind!r}; allowed: {', '.join(repr(k) for k in allowed)}"
            )


@dataclass
class IterationRecord:
    iteration: int
    strehl: float
    rms_nm: float
    rms_to_target_nm: float
    ee_strehl: float
    strehl_estimate: float | None
    cutoff_px: float | None

    def as_dict(self) -> dict:
        return {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in self.__dict__.items()
        }


def summarise(records: list[IterationRecord], reach: dict[str, float] | None = None) -> dict:
    """Initial and final Strehl, the first iteration at >= 90% true Strehl and, given
    ``reach`` (:meth:`ClosedLoop.reach`), what the corrector could reach and the raw contrast."""
    reached = [r.iteration for r in records if r.strehl >= STREHL_TARGET]
    summary = {
        "summary": True,
        "iterations": records[-1].iteration,
        "initial_strehl": records[0].strehl,
        "final_strehl": records[-1].strehl,
        "initial_rms_nm": records[0].rms_nm,
        "final_rms_nm": records[-1].rms_nm,
        "iterations_to_90": reached[0] if reached else None,
    }
    if reach is not None:
        summary.update(reach)
        summary["final_strehl_fraction_of_limit"] = (
            records[-1].strehl / reach["fitting_limit_strehl"]
        )
    return summary


def rotation_follow_step_deg(ff_pupil_px: int) -> float:
    """The pupil angle that moves the rim of an F&F pupil of ``ff_pupil_px`` pixels across
    by :data:`FOLLOW_ROTATION_RIM_PX` pixels."""
    return math.degrees(FOLLOW_ROTATION_RIM_PX / (ff_pupil_px / 2))


class ClosedLoop:
    """The simulated bench and an F&F engine, stepped one correction at a time.

    Iteration 0 is the uncorrected state; iteration k follows k corrections.

    ``target_rad`` is the phase the residual is measured against (``rms_to_target_nm``): rad
    at the bench wavelength, on the bench or the F&F grid; None is a flat target. It is the
    configured one (``ff.target_modes_nm``, ``ff.target_file``), which the engine holds.

    When the bench's pupil turns (``bench.pupil_rotation_rate_deg_s``) and
    ``ff.pupil_rotation_deg`` is unset, F&F's pupil and basis follow it: the engine is rebuilt
    at the bench's angle each time it has moved by :func:`rotation_follow_step_deg`, and
    carries on from the old engine's command in the new modes (:func:`in_basis`).
    """

    def __init__(self, cfg: Config, seed: int | None = None):
        require_simulated(cfg)
        self.cfg = cfg
        spec = cfg.simulated_bench_setup().ff_spec
        if seed is not None:
            spec.noise_seed = seed  # same aberrations, new pixel noise
        self.bench = OpticalBench.from_spec(spec)
        self._build = engine_factory(cfg)  # every engine with [ff.gs] and the target
        self.engine = ff_engine(cfg)
        n = cfg.ff.pupil_px
        self.applied = self.bench.apply(np.zeros((n, n)))
        self.n_stack = cfg.ff.n_stack
        self._stack = np.zeros((spec.fov_px, spec.fov_px))
        self.iteration = 0
        self.frames_rejected = 0

        self.command = np.zeros((n, n))  # the engine's last command (a copy)
        self.follows_rotation = (
            cfg.ff.pupil_rotation_deg is None and self.bench.pupil_rotation_rate_deg_s != 0.0
        )
        self.rotation_step_deg = rotation_follow_step_deg(cfg.ff.pupil_px)
        self.engine_rebuilds = 0
        self.target_rad = ff_target_rad(cfg, self.engine.pupil)
        self._flat_target = np.zeros((self.bench.n_px, self.bench.n_px))
        self._initial_reach = self._reach_now()  # the corrector is flat: nothing corrected yet

    def _reach_now(self) -> dict[str, float]:
        b = self.bench
        return {
            "fitting_limit_strehl": float(b.fitting_limit_strehl()),
            "fitting_limit_strehl_ff_basis": float(b.fitting_limit_strehl(self.engine.basis)),
            "initial_raw_contrast": float(b.raw_contrast()),
        }

    def reach(self) -> dict[str, float]:
        """What the corrector could reach on the initial aberration (the fitting limit, with
        any command and with F&F's basis), and the raw contrast behind a perfect coronagraph
        at 2-4 lambda/D at the start and now."""
        return {**self._initial_reach, "final_raw_contrast": float(self.bench.raw_contrast())}

    def rms_to_target_nm(self) -> float:
        """The residual's RMS against ``target_rad`` (flat when None), piston removed, nm."""
        target = self._flat_target if self.target_rad is None else self.target_rad
        return float(self.bench.rms_to_target_nm(target))

    def record(self, frame: np.ndarray | None = None) -> IterationRecord:
        b = self.bench
        image = frame if frame is not None else b.noiseless_image()
        e = self.engine
        return IterationRecord(
            iteration=self.iteration,
            strehl=float(b.true_strehl()),
            rms_nm=float(b.rms_nm()),
            rms_to_target_nm=self.rms_to_target_nm(),
            ee_strehl=float(b.ee_strehl(image)),
            strehl_estimate=e.last_strehl if e.iteration else float("nan"),
            cutoff_px=e.last_cutoff_px
            if e.iteration and self.cfg.ff.filter == "adaptive"
            else float("nan"),
        )

    def step(self) -> None:
        """Expose (stacking n frames), run F&F, apply the correction."""
        self._stack[:] = 0.0
        for _ in range(self.n_stack):
            self._stack += self.bench.expose()
        try:
            command = self.engine.step(self._stack, self.applied)
        except ValueError:
            self.frames_rejected += 1  # e.g. no usable flux: hold the last command
        else:
            np.copyto(self.command, command)
            self.applied = self.bench.apply(command)
        self.iteration += 1
        if self.follows_rotation:
            self._follow_rotation()

    def _follow_rotation(self) -> None:
        """Rebuild the engine at the angle the next frame will be exposed at, if F&F's has
        fallen behind by more than a step; the new engine integrates from the old command."""
        angle = self.bench.pupil_rotation_deg
        old = self.engine
        if abs(angle - old.geometry.pupil_rotation_deg) < self.rotation_step_deg:
            return
        engine = self._build(
            self.cfg.ff.algorithm, old.geometry.rotated(angle), replace(old.settings)
        )
        engine.resync(in_basis(engine.basis, engine.pupil, self.command))
        self.engine = engine
        self.engine_rebuilds += 1

    def run(self, iterations: int) -> Iterator[IterationRecord]:
        yield self.record()
        for _ in range(iterations):
            self.step()
            yield self.record()


def simulate(
    cfg: Config,
    iterations: int | None = None,
    seed: int | None = None,
    on_record: Callable[[IterationRecord], None] | None = None,
) -> tuple[list[IterationRecord], dict]:
    """Run the closed loop; returns the per-iteration records and the summary."""
    loop = ClosedLoop(cfg, seed)
    records = []
    for rec in loop.run(iterations if iterations is not None else cfg.simulation.iterations):
        records.append(rec)
        if on_record is not None:
            on_record(rec)
    return records, summarise(records, loop.reach())
