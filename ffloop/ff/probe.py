"""A deliberate even probe for any engine: a known even diversity on every image pair.

F&F reads the even field's size from one image and its sign from the diversity between the
last two (Eq. 6 of the paper). The loop's own diversity is its last correction, which at low
S/N is mostly noise and says nothing where its focal even field is small. The probe adds a
known even phase to each command, cycling through ``+P1, +P2, -P1, -P2`` (two patterns) or
``+P1, -P1`` (one), so that every pair of images has an even diversity of the probe's size
everywhere its focal field is not zero. One real even pattern has nodal lines in the focal
plane, where its field and so its diversity vanish; two patterns with different lines leave
only the points where both vanish.

The patterns are combinations of the engine's even modes (the even part of its basis) that
spread their focal even field over the pixels the basis sees: they maximise the mean, weighted
by the basis' own focal energy, of ``log(f1^2 + f2^2)``, which punishes a zero anywhere.

The probe is not the controller's: the wrapper takes it out of what the engine integrates. The
engine is told the applied command, probe included (the image was taken with it), so its
diversity and its estimate include the probe. How much of a probe F&F reads depends on the
S/N and on its focal filter (the adaptive filter trusts only the bright core at low S/N), so
the wrapper measures it: a lock-in per pattern, the running mean of the engine's modal
estimate times the sign of the probe it saw. The residual's part averages out (the probe
changes sign, the residual does not), the probe's part stays. After each step the wrapper
adds back the engine's gain times that response, resyncs the engine to the result, and
returns it plus the next probe. The controller's command then neither follows the probe nor
winds up on it.
"""

from __future__ import annotations

import numpy as np

from ffloop.ff.engines import Engine
from ffloop.ff.smoothing import smooth_maps
from ffloop.ff.wrapper import EngineWrapper
from ffloop.optics.fourier import mft_matrix

__all__ = ["PROBE_PATTERNS", "ProbedEngine", "probe_patterns", "with_probe"]

PROBE_PATTERNS = (1, 2)
_ASCENT_STEPS = 300
_FLOOR = 1e-3  # of the mean focal energy: keeps log finite at an exact zero
# The lock-in's memory, in steps of each pattern: long against the cycle, so the residual's
# reading averages out, short against a run, so the response is learnt while converging.
LOCK_IN_STEPS = 32


def _even_directions(basis: np.ndarray, pupil: np.ndarray) -> np.ndarray:
    """Orthonormal coefficient vectors (k, n_modes) spanning the basis' even combinations
    (point reflection through the pupil centre)."""
    flat = basis.reshape(len(basis), -1)
    mirrored = basis[:, ::-1, ::-1].reshape(len(basis), -1)
    # The basis is pupil-orthonormal: R's matrix in it is symmetric, eigenvalues +-1 on
    # the reflection-invariant part of the span.
    reflection = (flat * pupil.ravel()) @ mirrored.T
    values, vectors = np.linalg.eigh(0.5 * (reflection + reflection.T))
    even: np.ndarray = vectors[:, values > 0.5].T
    return even


def smoothed_modes(engine: Engine) -> np.ndarray:
    """The engine's modes smoothed as it synthesises its estimate: the estimate of
    coefficients ``c`` is ``c @ smoothed_modes`` (over the first axis)."""
    if engine.basis is None:
        raise ValueError("a probe needs a modal basis (ff.basis is 'none')")
    return smooth_maps(engine.basis, engine.geometry.synthesis_fwhm_px)


def probe_patterns(engine: Engine, n_patterns: int) -> np.ndarray:
    """The probe's patterns (n_patterns, n, n): even, RMS 1 rad over the pupil, smoothed as
    the engine synthesises its modes, with their focal even fields spread over what the
    basis sees (module docstring)."""
    if n_patterns not in PROBE_PATTERNS:
        raise ValueError(f"probe patterns must be one of {PROBE_PATTERNS}, got {n_patterns}")
    smoothed = smoothed_modes(engine)
    n, pupil, g = engine.n_pupil_px, engine.pupil, engine.geometry
    assert engine.basis is not None  # smoothed_modes refuses an engine without one
    even = _even_directions(engine.basis, pupil)
    maps = np.tensordot(even, smoothed, axes=1)
    # Each direction's focal even field, on the reference's scale (a(0) = 1).
    mft = mft_matrix(n, engine.fov_px, g.sampling_px_per_lod)
    a0 = float((mft @ pupil @ mft.T).real[engine.fov_px // 2, engine.fov_px // 2])
    fields = np.stack([(mft @ (pupil * m) @ mft.T).real / a0 for m in maps])
    fields = fields.reshape(len(maps), -1).T  # (pixels, directions)
    weight = (fields**2).sum(axis=1)
    weight /= weight.sum()
    floor = _FLOOR * float(weight @ (fields**2).sum(axis=1)) / len(maps)
    # Start from the directions with the most focal energy, then climb the sphere.
    _, vectors = np.linalg.eigh(fields.T @ (weight[:, None] * fields))
    c = vectors[:, ::-1][:, :n_patterns].T.copy()
    step = 0.1
    for _ in range(_ASCENT_STEPS):
        f = fields @ c.T  # (pixels, patterns)
        energy = (f**2).sum(axis=1) + floor
        grad = 2.0 * ((weight / energy)[:, None] * f).T @ fields
        grad -= (grad * c).sum(axis=1, keepdims=True) * c  # along the sphere
        c += step * grad / max(float(np.abs(grad).max()), 1e-30)
        c, _ = np.linalg.qr(c.T)  # orthonormal again
        c = c.T
    patterns = np.tensordot(c, maps, axes=1)
    inside = pupil > 0
    for p in patterns:
        p[~inside] = 0.0
        rms = float(np.sqrt(((p[inside] ** 2) @ pupil[inside]) / pupil[inside].sum()))
        p /= rms
    return patterns


class ProbedEngine(EngineWrapper):
    """An engine whose every command carries a known even probe, which it never integrates.

    Parameters
    ----------
    engine : Engine
        Any engine with a modal basis (the probe is made of its even modes).
    probe_rad : float
        The probe's RMS over the pupil, rad at the engine's wavelength (> 0).
    n_patterns : {1, 2}
        One pattern, alternating in sign, or two, cycled as ``+P1, +P2, -P1, -P2``.
    steps : int
        Probe the first ``steps`` steps after each reset only (the loop's first corrections,
        when its own diversity has the least even part), or every step (0).
    """

    def __init__(self, engine: Engine, probe_rad: float, n_patterns: int = 2, steps: int = 0):
        if not (np.isfinite(probe_rad) and probe_rad > 0.0):
            raise ValueError(f"probe RMS must be > 0 rad, got {probe_rad}")
        if steps < 0:
            raise ValueError(f"probe steps must be >= 0 (0: every step), got {steps}")
        self.steps = steps
        self._probed = 0  # steps since the last reset that returned a probe
        self.engine = engine
        self.probe_rad = float(probe_rad)
        patterns = probe_rad * probe_patterns(engine, n_patterns)
        self.cycle = np.concatenate([patterns, -patterns])  # +P1 [+P2] -P1 [-P2]
        self.n_patterns = n_patterns
        n = engine.n_pupil_px
        self._synthesis = smoothed_modes(engine).reshape(-1, n * n)
        # Per pattern, the engine's mean modal reading of it (the lock-in), rad.
        self.response = np.zeros((n_patterns, len(self._synthesis)))
        self._answer = np.zeros((n, n))
        self._kept_response = np.zeros(len(self._synthesis))
        # A wrapper inside that adds back the engine's whole estimate in some directions
        # (the slow path, EngineWrapper.kept_out): the probe's response is added back
        # outside them only.
        self._inner_kept_out = getattr(engine, "kept_out", None)
        # Index in cycle of the probe the last returned command carries; -1: none yet.
        self._phase = -1
        self._no_probe = np.zeros((n, n))
        self._first = True  # the engine's next step integrates from the applied command
        self._engine_command = np.zeros((n, n))
        self._command = np.zeros((n, n))

    @property
    def probe(self) -> np.ndarray:
        """The probe the last returned command carries (zero before the first step)."""
        return self._no_probe if self._phase < 0 else self.cycle[self._phase]

    def reset(self) -> None:
        self.engine.reset()
        self._first = True
        self._probed = 0

    def resync(self, command_rad: np.ndarray | None = None) -> None:
        self._resync_adding(command_rad, self.probe)

    # -- the step ----------------------------------------------------------------

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        e = self.engine
        applied_probe = self.probe  # the last command returned was applied for this image
        command = e.step(image, applied_rad)  # raises for an unusable image: state unchanged
        s = e.settings
        np.copyto(self._engine_command, command)
        if self._first:
            # The engine integrated from the applied command, which holds the probe.
            self._engine_command -= (1.0 - s.leak) * applied_probe
            self._first = False
        if self._phase >= 0:
            # The engine's estimate holds the probe it saw: take back its correction of it.
            pattern = self._phase % self.n_patterns
            sign = 1.0 if self._phase < self.n_patterns else -1.0
            response = self.response[pattern]
            response += (sign * e.coefficients - response) / LOCK_IN_STEPS
            kept_out = None if self._inner_kept_out is None else self._inner_kept_out()
            if kept_out is None:
                np.matmul(response, self._synthesis, out=self._answer.ravel())
            else:
                # The wrapper inside adds back the whole estimate there: none twice.
                np.matmul(kept_out, response, out=self._kept_response)
                np.subtract(response, self._kept_response, out=self._kept_response)
                np.matmul(self._kept_response, self._synthesis, out=self._answer.ravel())
            self._engine_command += (sign * s.gain) * self._answer
        e.resync(self._engine_command)
        if self.steps and self._probed >= self.steps:
            self._phase = -1  # probed long enough: the next command carries none
        else:
            self._phase = (self._phase + 1) % len(self.cycle)
            self._probed += 1
        np.add(self._engine_command, self.probe, out=self._command)
        return self._command


def with_probe(engine: Engine, probe_rad: float, n_patterns: int = 2, steps: int = 0) -> Engine:
    """``engine`` with a probe of ``probe_rad`` RMS, or ``engine`` itself for 0 (off)."""
    return engine if probe_rad == 0.0 else ProbedEngine(engine, probe_rad, n_patterns, steps)
