"""Replay a recording through the F&F engine offline, to try other parameters on real data.

Each recorded step's image goes through a fresh engine (:mod:`ffloop.ff.engines`)
with the recorded applied command as its diversity, exactly as the loop did, so the outputs
can be compared with what the loop produced:

* the *baseline* engine has the recorded configuration: it reproduces the recorded
  corrections (a check that the recording is complete and the engine unchanged);
* the *trial* engine has the configuration to try (``--config``, ``--set``).

Both engines start afresh where the loop's did (after a ``reset``, ``started`` or
``resumed`` event); the baseline also follows the loop's ``set`` events, the trial keeps the
settings it was given. Each step integrates from the loop's recorded previous correction (its
own command), as the loop did, so a trial's correction is its increment on the loop's state. A step after a hole in the recording (missing frames or diversity, a
recording that begins mid-run) starts the engines cold where the loop's was not; since F&F
only remembers the previous step, the step after is exact again. Such a step is flagged
``warmup`` and left out of the summary.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ffloop.config import Config
from ffloop.ff.configure import engine_factory, ff_geometry, ff_settings
from ffloop.ff.engine import FFGeometry
from ffloop.ff.engines import Engine
from ffloop.metrics import residual_rms
from ffloop.record.recording import Recording
from ffloop.record.steps import LoopStep, StepData

__all__ = [
    "LOOP_ONLY_NOTE",
    "LOOP_ONLY_PARAMETERS",
    "ReplayResult",
    "ReplayStep",
    "loop_only_changes",
    "recorded_geometry",
    "replay",
]

# Parameters that act only through the loop: how much of each estimate the next command takes.
# In closed loop they change the next frames; a replay feeds the recorded frames, so they
# change the corrections it prints but never the estimates or the Strehl ratio.
LOOP_ONLY_PARAMETERS = ("ff.gain", "ff.leak")


def _value(cfg: Config, dotted: str) -> Any:
    section, name = dotted.split(".")
    return getattr(getattr(cfg, section), name)


def loop_only_changes(trial: Config, recorded: Config | None) -> list[str]:
    """The :data:`LOOP_ONLY_PARAMETERS` in which ``trial`` differs from ``recorded``."""
    if recorded is None:
        return []
    return [p for p in LOOP_ONLY_PARAMETERS if _value(trial, p) != _value(recorded, p)]


LOOP_ONLY_NOTE = (
    "an open-loop replay feeds the recorded frames: a parameter that acts only through the "
    f"loop ({', '.join(LOOP_ONLY_PARAMETERS)}) scales the corrections but cannot change the "
    "frames, so its effect on the Strehl ratio does not show here; try it on the bench or "
    "with 'ffloop simulate --set'"
)


@dataclass
class ReplayStep:
    """One replayed step.

    Attributes
    ----------
    iteration : int
        Recorded loop iteration.
    n_frames : int
        Frames stacked into its image.
    diversity : str
        Where its diversity came from (see ``ffloop.record.steps.DIVERSITY_SOURCES``).
    warmup : bool
        The engines started cold here where the loop's had history (first step after a hole,
        or of a recording that began mid-run); its estimates are not comparable.
    rejected : bool
        The engine refused the image (too little flux), as the loop would have.
    trial_vs_recorded_rad : float
        Pupil-weighted RMS (piston removed) of trial minus recorded correction, rad.
    baseline_vs_recorded_rad : float
        The same for the baseline engine (about 0 when the recording reproduces).
    trial_vs_baseline_rad : float
        Trial minus baseline correction, rad RMS.
    recorded_strehl, baseline_strehl, trial_strehl : float
        Strehl estimates: recorded metric, baseline and trial engines.
    coefficient_rms : float
        RMS over modes of trial minus baseline modal coefficients (NaN without a basis or
        with different bases).
    """

    iteration: int
    n_frames: int
    diversity: str
    warmup: bool
    rejected: bool = False
    trial_vs_recorded_rad: float = float("nan")
    baseline_vs_recorded_rad: float = float("nan")
    trial_vs_baseline_rad: float = float("nan")
    recorded_strehl: float = float("nan")
    baseline_strehl: float = float("nan")
    trial_strehl: float = float("nan")
    coefficient_rms: float = float("nan")

    @property
    def strehl_difference(self) -> float:
        """Trial minus recorded Strehl estimate."""
        return self.trial_strehl - self.recorded_strehl


@dataclass
class ReplayResult:
    """The replayed steps and what stayed out.

    Attributes
    ----------
    steps : list of ReplayStep
        In recording order.
    skipped : int
        Recorded steps that could not be replayed (frames or diversity missing).
    baseline_coefficients, trial_coefficients : numpy.ndarray
        ``(len(steps), n_modes)`` modal coefficients of each engine's estimates, NaN for a
        rejected step (``n_modes`` is 0 without a modal basis).
    same_config : bool
        Trial and baseline are the same configuration (one engine ran).
    """

    steps: list[ReplayStep] = field(default_factory=list)
    skipped: int = 0
    baseline_coefficients: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    trial_coefficients: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    same_config: bool = True

    def compared(self) -> list[ReplayStep]:
        """Steps that count in the summary (not warm-up, not rejected)."""
        return [s for s in self.steps if not s.warmup and not s.rejected]

    def summary(self) -> dict[str, float | int | None]:
        """Medians and maxima of the differences over the compared steps."""
        steps = self.compared()

        def stat(values: list[float], fn: Callable[[np.ndarray], float]) -> float | None:
            finite = np.array([v for v in values if np.isfinite(v)])
            return float(fn(finite)) if len(finite) else None

        tr = [s.trial_vs_recorded_rad for s in steps]
        br = [s.baseline_vs_recorded_rad for s in steps]
        ds = [s.strehl_difference for s in steps]
        cr = [s.coefficient_rms for s in steps]
        return {
            "steps": len(self.steps),
            "compared": len(steps),
            "skipped": self.skipped,
            "warmup": sum(s.warmup for s in self.steps),
            "rejected": sum(s.rejected for s in self.steps),
            "trial_vs_recorded_rad_median": stat(tr, np.median),
            "trial_vs_recorded_rad_max": stat(tr, np.max),
            "baseline_vs_recorded_rad_max": stat(br, np.max),
            "strehl_difference_mean": stat(ds, np.mean),
            "strehl_difference_final": ds[-1] if ds and np.isfinite(ds[-1]) else None,
            "coefficient_rms_median": stat(cr, np.median),
        }


def recorded_geometry(cfg: Config, fov_px: int) -> FFGeometry:
    """The F&F geometry of ``cfg`` for recorded frames of ``fov_px`` pixels (the F&F frame),
    with the camera section's sampling."""
    return ff_geometry(cfg, fov_px, getattr(cfg.camera, "sampling_px_per_lod", None))


def _engine(cfg: Config, fov_px: int) -> Engine:
    return engine_factory(cfg)(cfg.ff.algorithm, recorded_geometry(cfg, fov_px), ff_settings(cfg))


def _engine_inputs(cfg: Config) -> tuple[Any, ...]:
    # What the engine is built from: the bench's frame rate, say, does not matter.
    return (
        cfg.ff,
        getattr(cfg.camera, "sampling_px_per_lod", None),
        cfg.bench.pupil,
        cfg.bench.pupil_rotation_deg,
    )


def _compare(
    out: ReplayStep,
    recorded: np.ndarray | None,
    trial_cmd: np.ndarray,
    base_cmd: np.ndarray,
    pupil: np.ndarray,
) -> None:
    if recorded is not None and recorded.shape == pupil.shape:
        out.trial_vs_recorded_rad = residual_rms(trial_cmd - recorded, pupil)
        out.baseline_vs_recorded_rad = residual_rms(base_cmd - recorded, pupil)
    out.trial_vs_baseline_rad = residual_rms(trial_cmd - base_cmd, pupil)


def replay(
    recording: Recording,
    trial: Config,
    baseline: Config | None = None,
    *,
    on_step: Callable[[ReplayStep], None] | None = None,
) -> ReplayResult:
    """Feed a recording's steps through F&F with ``trial`` (and ``baseline``) parameters.

    Parameters
    ----------
    recording : Recording
        Must hold frames; corrections and metrics are compared when present.
    trial : Config
        Configuration to try.
    baseline : Config, optional
        The recorded configuration; default ``trial``. When both build the same engine, one
        engine runs (and follows the loop's ``set`` events).
    on_step : callable, optional
        Called with each replayed step (progress display).

    Returns
    -------
    ReplayResult
    """
    data = StepData(recording)
    baseline = trial if baseline is None else baseline
    same = _engine_inputs(trial) == _engine_inputs(baseline)
    fov_px = int(data.frames.arrays[0].shape[-1])
    trial_engine = _engine(trial, fov_px)
    base_engine = trial_engine if same else _engine(baseline, fov_px)
    pupil = trial_engine.pupil
    shape = pupil.shape
    result = ReplayResult(same_config=same)
    base_coeffs: list[np.ndarray] = []
    trial_coeffs: list[np.ndarray] = []
    previous: LoopStep | None = None
    cold = True
    for step in data.steps:
        applied = data.diversity(step, shape)
        if not step.complete or applied is None or applied.shape != shape:
            result.skipped += 1
            cold = True
            previous = None
            continue
        if previous is None or step.iteration != previous.iteration + 1 or step.fresh:
            cold = True
        if cold:
            trial_engine.reset()
            base_engine.reset()
        elif previous is not None:
            # The loop integrated its own last command (ffloop.ff.engine's control law), or,
            # when the limits had clipped it, what the actuator applied.
            seed = None if data.metric(previous, "clipped") == 1 else data.correction(previous)
            for engine in {id(trial_engine): trial_engine, id(base_engine): base_engine}.values():
                engine.resync(seed)
        if step.settings:
            # The loop changed its settings here: the baseline follows, the trial keeps its own.
            base_engine.update(**step.settings)
        image = data.image(step)
        out = ReplayStep(
            step.iteration,
            len(step.frame_rows),
            step.diversity,
            warmup=cold and not step.fresh,
            recorded_strehl=data.metric(step, "strehl_estimate"),
        )
        try:
            trial_cmd = trial_engine.step(image, applied).copy()
            base_cmd = trial_cmd if same else base_engine.step(image, applied).copy()
        except ValueError:
            out.rejected = True  # as the loop did: it held its command
        else:
            cold = False
            _compare(out, data.correction(step), trial_cmd, base_cmd, pupil)
            out.trial_strehl = trial_engine.last_strehl
            out.baseline_strehl = base_engine.last_strehl
        tc, bc = (
            np.full(e.coefficients.size, np.nan) if out.rejected else e.coefficients.astype(float)
            for e in (trial_engine, base_engine)
        )
        trial_coeffs.append(tc)
        base_coeffs.append(bc)
        if tc.size and tc.shape == bc.shape and not out.rejected:
            out.coefficient_rms = float(np.sqrt(np.mean((tc - bc) ** 2)))
        result.steps.append(out)
        if on_step is not None:
            on_step(out)
        previous = step
    if trial_coeffs:
        result.trial_coefficients = np.stack(trial_coeffs)
        result.baseline_coefficients = np.stack(base_coeffs)
    return result
