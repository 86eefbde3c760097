"""A slow second estimator on stacked frames, for the modes the fast loop cannot see.

At low S/N the adaptive filter trusts only the image's core, and the modes whose focal field
lies outside it (on SPHERE the finer Zernikes and the spider-step combinations) respond at a
few hundredths per step: the fast loop leaves them as they are (docs/robustness.md, "What
sets the floor"). The wrapper runs the engine every frame as before and, beside it, sums
``frames`` consecutive images and the commands applied for them. At the end of each block a
second F&F instance (same geometry, its own focal filter: an adaptive one set for the block's
noise still hides what the fast one hides, so none by default) steps on the block-mean image
with the block-mean applied command, paired with the previous block as its diversity. Its
estimate is taken in the slow modes only: those whose one-step response behind the fast
loop's filter (:func:`mode_response`, at the S/N of the first frame after a reset) is below
``response_below``. Their correction ``u`` is held by the
wrapper, integrated once per block with its own gain and leak; the fast engine is kept out of
them (its gain times its estimate there is added back each step, as the probe's lock-in does),
so no mode is corrected by both.

A wrapper outside that holds a direction of its own (the target's ``t``,
:mod:`ffloop.ff.target`) says so through :meth:`SlowStackedEngine.hold_out`: the slow path
then works in its modes' part orthogonal to that direction (the span of ``e_i - t_i t`` over
the slow modes ``i``), both in what it corrects and in what it keeps the fast engine out of.
Each direction of the modes is then held by one controller and its estimate added back once.
A wrapper outside that adds back a response of its own in every mode (the probe's) asks
:meth:`SlowStackedEngine.kept_out` where the slow path already adds back the whole estimate
(docs/control.md, "A slow second estimator on stacked frames": "With a target", "With a
probe").

The fast engine is told the applied command (which holds ``u``); what it integrates excludes
``u``. A frame the engine refuses raises before anything is stacked.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from ffloop.ff.engine import RECENTRE_CORE_LOD, FastAndFurious
from ffloop.ff.engines import Engine
from ffloop.ff.frame import SubPixelShift, WindowedCentroid
from ffloop.ff.settings import FILTER_NAMES, FFGeometry, FFSettings
from ffloop.ff.smoothing import smooth_maps
from ffloop.ff.wrapper import EngineWrapper
from ffloop.optics.fourier import mft_matrix

__all__ = ["SlowStackSettings", "SlowStackedEngine", "mode_response", "with_slow_stack"]


@dataclass(frozen=True)
class SlowStackSettings:
    """The slow path's parameters (``ff.slow_stack_frames``, ``ff.slow_gain``,
    ``ff.slow_response_below``, ``ff.slow_filter``;
    :func:`ffloop.ff.configure.ff_slow_stack_settings`)."""

    frames: int = 0  # frames per block; 0: off
    gain: float = 0.5  # of the slow estimate, per block
    response_below: float = 0.1  # a mode is slow below this fast one-step response
    # The slow engine's focal filter: the block's mean image trusted as far as its own noise
    # lets the adaptive filter ("adaptive"), or everywhere ("none").
    filter: str = "none"

    def validate(self) -> None:
        if self.frames < 0 or self.frames == 1:
            raise ValueError(
                f"slow stack frames must be 0 (off) or >= 2 (a block), got {self.frames}"
            )
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"slow gain must be in (0, 1], got {self.gain}")
        if not 0.0 < self.response_below <= 1.0:
            raise ValueError(
                f"slow response threshold must be in (0, 1], got {self.response_below}"
            )
        if self.filter not in FILTER_NAMES:
            raise ValueError(f"slow filter must be one of {FILTER_NAMES}, got {self.filter!r}")


def mode_response(
    geometry: FFGeometry, settings: FFSettings, snr: float | None
) -> tuple[np.ndarray, float]:
    """Each mode's one-step response (estimate over truth) of an F&F engine on ``geometry``
    with ``settings`` (its filter and threshold), on noiseless model images: 0.1 rad RMS of
    the mode, then 0.15 rad after a 0.05 rad diversity along it. ``snr`` (peak over noise)
    sets the adaptive filter's noise; None: no filter. Also the filter's cut-off (px; NaN
    without one)."""
    trial = replace(settings, global_tip_tilt="control", leak=0.0, gain=1.0)
    if snr is None:
        trial = replace(trial, filter="none")
    model = FastAndFurious(geometry, trial)
    pupil = model.pupil
    n = pupil.shape[0]
    fy = mft_matrix(n, model.fov_px, geometry.sampling_px_per_lod)

    def image(phase: np.ndarray) -> np.ndarray:
        intensity: np.ndarray = np.abs(fy @ (pupil * np.exp(1j * phase)) @ fy.T) ** 2
        return intensity

    if snr is not None:
        model.update(noise_sigma=float(image(np.zeros((n, n))).max()) / snr)
    if model.basis is None:
        raise ValueError("a mode response needs a modal basis (ff.basis is 'none')")
    per_rad = np.sqrt(pupil.sum())  # a unit coefficient is 1 / sqrt(sum A) rad RMS
    out = np.zeros(len(model.basis))
    for i, mode in enumerate(model.basis):
        start, diversity = 0.1 * per_rad * mode, 0.05 * per_rad * mode
        model.reset()
        model.step(image(start), np.zeros((n, n)))
        model.step(image(start + diversity), diversity)
        out[i] = float(model.coefficients[i]) / (0.15 * per_rad)
    return out, model.last_cutoff_px


class FrameRegistration:
    """Each frame moved onto the flat model's centre, by the centroid inside the core
    (:class:`~ffloop.ff.frame.WindowedCentroid`), whatever the S/N: the frames a slow path
    stacks are the noisy ones."""

    def __init__(self, model: FastAndFurious):
        fov = model.fov_px
        self._shift = SubPixelShift(fov)
        self._centroid = WindowedCentroid(model.reference_image, model.radius_px, self._shift)
        self._radius_px = RECENTRE_CORE_LOD * model.geometry.sampling_px_per_lod
        self._out = np.empty((fov, fov))
        self.last_shift_px = (0.0, 0.0)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """``image`` moved onto the model's centre (a buffer of this object, overwritten at
        the next call)."""
        dy, dx = self.last_shift_px = self._centroid.offset(image, self._radius_px)
        return self._shift.move(image, dy, dx, self._out)


# What the slow engine keeps of its own when the fast engine's settings change.
_SLOW_OWN = ("noise_sigma", "filter")
# What the slow F&F takes of a change: F&F's settings only (an FF-GS fast engine has more).
_SLOW_TAKES = frozenset(f.name for f in fields(FFSettings)) - set(_SLOW_OWN)


class SlowStackedEngine(EngineWrapper):
    """An engine with a slow second F&F on blocks of stacked frames, in the modes it sees
    poorly (module docstring).

    Parameters
    ----------
    engine : Engine
        The fast engine, with a modal basis.
    settings : SlowStackSettings
        ``frames >= 2``.
    """

    def __init__(self, engine: Engine, settings: SlowStackSettings):
        settings.validate()
        if settings.frames < 2:
            raise ValueError("a slow stack needs frames >= 2")
        if engine.basis is None:
            raise ValueError("a slow stack needs a modal basis (ff.basis is 'none')")
        self.engine = engine
        self.slow_settings = settings
        # Its noise is the block's, read from the block's corners.
        slow_settings = replace(engine.settings, noise_sigma=None, filter=settings.filter)
        self.slow = FastAndFurious(engine.geometry, slow_settings)
        n, n_modes = engine.n_pupil_px, len(engine.basis)
        self._synthesis = smooth_maps(engine.basis, engine.geometry.synthesis_fwhm_px).reshape(
            n_modes, n * n
        )
        fov = engine.fov_px
        # Frames of a loop that leaves global tip-tilt to another are registered before
        # they are summed: their tilts, which vary frame to frame, would blur the block's
        # mean, and the slow engine would read the blur as even aberration.
        self._registration = (
            FrameRegistration(self.slow) if engine.settings.global_tip_tilt == "ignore" else None
        )
        self._image_sum = np.zeros((fov, fov))
        self._applied_sum = np.zeros((n, n))
        self._mean_image = np.zeros((fov, fov))
        self._mean_applied = np.zeros((n, n))
        self.stacked = 0  # frames in the current block
        self.blocks = 0  # blocks the slow engine has stepped on since the last reset
        # The slow modes (1.0 per mode, else 0.0), chosen at the first frame after a reset
        # from the S/N it has.
        self.slow_modes: np.ndarray | None = None
        # Unit modal directions a wrapper outside holds by itself (hold_out).
        self.held = np.zeros((0, n_modes))
        # What the slow path holds, from the slow modes and ``held`` (_hold_slow_modes):
        # orthonormal modal directions (rows), their synthesis maps, their projector.
        self._directions = np.zeros((0, n_modes))
        self._direction_maps = np.zeros((0, n * n))
        self._projector = np.zeros((n_modes, n_modes))
        self.u = np.zeros(n_modes)  # the slow correction's coefficients, rad (basis units)
        self.offset = np.zeros((n, n))  # u's synthesis: what the returned command adds
        self._applied_offset = np.zeros((n, n))  # the offset of the last returned command
        self._engine_command = np.zeros((n, n))
        self._command = np.zeros((n, n))
        self._keep_out = np.zeros(n_modes)
        self._kept_out_map = np.zeros((n, n))
        self._first = True  # the engine's next step integrates from the applied command

    def reset(self) -> None:
        self.engine.reset()
        self.slow.reset()
        self._clear_stack()
        self.blocks = 0
        self.slow_modes = None
        # The fast engine integrates next from the applied command, offset included, and
        # hands the slow modes back at that step (_take_over_slow_modes): nothing is lost.
        self.u[:] = 0.0
        self.offset[:] = 0.0
        self._applied_offset[:] = 0.0
        self._first = False

    def hold_out(self, direction: np.ndarray) -> None:
        """A wrapper outside holds the modal ``direction`` by itself (and adds back the fast
        engine's estimate along it): the slow path neither corrects along it nor keeps the
        fast engine out of it."""
        d = np.asarray(direction, dtype=float)
        if d.shape != self.u.shape or not np.linalg.norm(d) > 0.0:
            raise ValueError(f"a held direction is a nonzero vector of {self.u.size} modes")
        self.held = np.vstack([self.held, d / np.linalg.norm(d)])
        if self.slow_modes is not None:
            self._hold_slow_modes()
        super().hold_out(direction)

    def kept_out(self) -> np.ndarray | None:
        # Once the slow modes are chosen (at the first step after a reset).
        return None if self.slow_modes is None else self._projector

    def _hold_slow_modes(self) -> None:
        """The slow path's directions: the slow modes, less their part along ``held``."""
        assert self.slow_modes is not None
        rows = np.eye(len(self.u))[self.slow_modes > 0]
        if len(self.held):
            rows -= (rows @ self.held.T) @ self.held
            _, sizes, directions = np.linalg.svd(rows, full_matrices=False)
            # A held direction inside the slow modes takes one of them: drop it.
            rows = directions[sizes > 1e-6]
        # Without a held direction these are the modes' own unit rows: the products with
        # them below are exact, as indexing the slow modes would be.
        self._directions = rows
        self._direction_maps = rows @ self._synthesis
        self._projector = rows.T @ rows

    def resync(self, command_rad: np.ndarray | None = None) -> None:
        # The stack keeps its frames: each was stacked with the command applied for it,
        # which a resync does not change (the probe and the target resync every step).
        self._resync_adding(command_rad, self.offset)

    def update(self, **changes: object) -> None:
        self.engine.update(**changes)
        slow = {k: v for k, v in changes.items() if k in _SLOW_TAKES}
        if slow:
            self.slow.update(**slow)

    def _clear_stack(self) -> None:
        self._image_sum[:] = 0.0
        self._applied_sum[:] = 0.0
        self.stacked = 0

    # -- the step ----------------------------------------------------------------

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        e = self.engine
        command = e.step(image, applied_rad)  # raises for an unusable image: nothing stacked
        s = e.settings
        np.copyto(self._engine_command, command)
        if self._first:
            # The engine integrated from the applied command, which holds the offset.
            self._engine_command -= (1.0 - s.leak) * self._applied_offset
            self._first = False
        if self.slow_modes is None:
            self.slow_modes = self._choose_modes(image, s)
            self._hold_slow_modes()
            self._take_over_slow_modes()
        # Keep the fast engine out of the slow modes: add back what it integrated there.
        np.matmul(self._projector, e.coefficients, out=self._keep_out)
        self._keep_out *= s.gain
        np.matmul(self._keep_out, self._synthesis, out=self._kept_out_map.ravel())
        self._engine_command += self._kept_out_map
        e.resync(self._engine_command)
        self._image_sum += image if self._registration is None else self._registration(image)
        self._applied_sum += applied_rad
        self.stacked += 1
        if self.stacked >= self.slow_settings.frames:
            self._block(s)
        np.add(self._engine_command, self.offset, out=self._command)
        np.copyto(self._applied_offset, self.offset)
        return self._command

    def _block(self, fast: FFSettings) -> None:
        """The slow step on the block just completed, and the slow correction it gives."""
        k = self.stacked
        np.divide(self._image_sum, k, out=self._mean_image)
        np.divide(self._applied_sum, k, out=self._mean_applied)
        self._clear_stack()
        try:
            self.slow.step(self._mean_image, self._mean_applied)
        except ValueError:
            return  # a block the slow engine cannot use: the slow correction holds
        self.blocks += 1
        assert self.slow_modes is not None  # chosen at the block's first frame
        ss = self.slow_settings
        c = self._projector @ self.slow.coefficients.astype(float)
        self.u *= 1.0 - fast.leak
        self.u -= ss.gain * c
        np.matmul(self.u, self._synthesis, out=self.offset.ravel())

    def _choose_modes(self, image: np.ndarray, fast: FFSettings) -> np.ndarray:
        """The modes whose response behind the fast loop's filter, at the S/N of ``image``
        (a frame the fast engine took), is below the threshold."""
        scale = self.slow.normalise(image)  # the slow engine's buffer: its next step refills it
        sigma = self.slow.last_noise_sigma if fast.noise_sigma is None else fast.noise_sigma
        no_filter = fast.filter != "adaptive"
        snr = None if no_filter else scale / max(sigma, 1e-300)
        response, _ = mode_response(self.engine.geometry, fast, snr)
        slow: np.ndarray = (response < self.slow_settings.response_below).astype(float)
        return slow

    def _take_over_slow_modes(self) -> None:
        """Move what the fast engine's command holds in the slow modes into ``u`` (after a
        reset or a new engine the corrector's whole command is the fast engine's): the
        command is the same, and the slow path alone holds those modes from now on."""
        if len(self._directions) == 0:
            return
        maps = self._direction_maps
        weighted = maps * self.engine.pupil.ravel()
        held = np.linalg.solve(weighted @ maps.T, weighted @ self._engine_command.ravel())
        self._engine_command -= (held @ maps).reshape(self._engine_command.shape)
        self.u += held @ self._directions
        np.matmul(self.u, self._synthesis, out=self.offset.ravel())


def with_slow_stack(engine: Engine, settings: SlowStackSettings) -> Engine:
    """``engine`` with the slow path of ``settings``, or ``engine`` itself (frames 0: off)."""
    settings.validate()
    return engine if settings.frames == 0 else SlowStackedEngine(engine, settings)
