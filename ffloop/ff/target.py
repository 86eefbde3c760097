"""A non-flat target for any engine: the loop converges to a chosen even wavefront.

The paper's open problem 2 (Sect. 4; docs/control.md, "A non-flat target"). One image reads an
even mode from its quadratic term, biased low and swamped at S/N 50, so a setpoint cannot be
held by subtracting it from the estimate (the paper's Table 1 row 15). The target's even part
is one direction ``t`` of the modes, taken out of what the engine integrates (the engine keeps
every other mode flat), and held by a lock-in: a known dither ``+d t``, ``-d t`` on alternate
frames, and the image difference between a ``+d`` and a ``-d`` frame projected on the model's
signature of ``t``. For ``p(c) = p0 + c^2 q`` (``c`` the residual's coefficient along ``t``),
``p(c+d) - p(c-d) = 4 c d q``: the reading is linear in ``c``, odd, zero at a flat ``t``
whatever the halo, and its gain comes from the model at the target. Any other even mode ``m``
adds a cross term ``4 d a_m q_tm``; the weight is orthogonal to those of the engine's modes,
so the loop's even residual does not move the reading's zero. The coefficient ``u`` the
wrapper puts on ``t`` integrates slowly toward the target.

The wrapper goes around any :class:`ffloop.ff.engines.Engine` with a modal basis, through the
protocol only: each step it takes the engine's command, adds back what the engine estimated
along ``t`` and resyncs the engine to that; the command it returns adds ``u t`` and the
dither. The engine is told the applied command, dither included, so its diversity stays
right. Odd targets are refused: F&F's odd reading levels off below the target, and
subtracting the target from the estimate ramps (measured in docs/control.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ffloop.ff.engines import Engine
from ffloop.ff.frame import orientation_index
from ffloop.ff.smoothing import smooth_maps
from ffloop.ff.wrapper import EngineWrapper
from ffloop.optics.fourier import mft_matrix, point_reflect_index
from ffloop.optics.modes import zernike

__all__ = [
    "TargetSettings",
    "TargetedEngine",
    "even_odd",
    "load_target_file",
    "target_map_rad",
    "target_on_pupil",
    "target_phase_rad",
    "with_target",
]


@dataclass(frozen=True)
class TargetSettings:
    """The lock-in's parameters; ``ff.target_dither_nm`` and ``ff.target_gain`` give the
    first two (:func:`ffloop.ff.configure.ff_target_settings`)."""

    dither_rad: float = 0.04  # probe amplitude along t, pupil RMS (10 nm at 1536 nm)
    # The integrator of u averages the readings: its gain falls as 1 / (frames read) from
    # 1 / start_frames down to ``gain``, where it stays to follow a slow drift.
    gain: float = 0.002
    start_frames: int = 10
    # Frames after a reset before u moves: the reading is linear near the target only,
    # not while the engine is still taking out the first aberration.
    settle_frames: int = 30

    def validate(self) -> None:
        if not self.dither_rad > 0.0:
            raise ValueError(f"target dither must be > 0 rad, got {self.dither_rad}")
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"target gain must be in (0, 1], got {self.gain}")
        if self.start_frames < 1:
            raise ValueError(f"target start_frames must be >= 1, got {self.start_frames}")
        if self.settle_frames < 0:
            raise ValueError(f"target settle_frames must be >= 0, got {self.settle_frames}")


CROSS_STEP_RAD = 0.02  # rad RMS of another even mode, to take its cross term with t


def even_odd(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Even and odd parts of a pupil map under point reflection through its centre."""
    mirror = phase[::-1, ::-1]
    return 0.5 * (phase + mirror), 0.5 * (phase - mirror)


MIN_EVEN_RAD = 1e-9  # rad RMS
MAX_ODD_RAD = 1e-3  # rad RMS: 0.25 nm at 1536 nm, what rounding of a map leaves


class TargetedEngine(EngineWrapper):
    """An engine that converges to ``target_rad`` instead of a flat wavefront.

    Parameters
    ----------
    engine : Engine
        Any engine with a modal basis (the target is held in its modes).
    target_rad : (n, n) array
        The wavefront to converge to, rad at the engine's wavelength, on its command grid;
        even (an odd part is refused). What its modes cannot make is left out.
    settings : TargetSettings, optional
    """

    def __init__(
        self, engine: Engine, target_rad: np.ndarray, settings: TargetSettings | None = None
    ):
        if engine.basis is None:
            raise ValueError("a target needs a modal basis (ff.basis is 'none')")
        self.engine = engine
        self.target_settings = settings or TargetSettings()
        self.target_settings.validate()
        n = engine.n_pupil_px
        target = np.asarray(target_rad, dtype=float)
        if target.shape != (n, n):
            raise ValueError(f"target must have shape {(n, n)}, got {target.shape}")
        if not np.isfinite(target).all():
            raise ValueError("target contains non-finite values")
        pupil = engine.pupil
        basis = engine.basis.reshape(len(engine.basis), -1)
        even, odd = even_odd(target)
        # The basis is pupil-orthonormal (sum A b_i b_j = delta_ij): coefficients are
        # projections, and a unit coefficient is 1 / sqrt(sum A) rad RMS.
        self._rms_per_coefficient = 1.0 / np.sqrt(float(pupil.sum()))
        odd_c = basis @ (pupil * odd).ravel()
        odd_rms = float(np.linalg.norm(odd_c)) * self._rms_per_coefficient
        if odd_rms > MAX_ODD_RAD:
            # Measured (docs/control.md): F&F reads 15 nm of coma as 0.65 of it, and its
            # reading levels off below the target, so subtracting the target ramps.
            raise ValueError(
                f"the target has an odd part of {odd_rms:.3g} rad RMS (coma, trefoil, tilt...): "
                "only even targets (focus, astigmatism, spherical...) are held in this version"
            )
        even_c = basis @ (pupil * even).ravel()
        norm = float(np.linalg.norm(even_c))
        # t: the even part's direction in the modes; c_target its size, rad RMS.
        # Below a picometre-sized even part (rounding of an odd target) there is no t.
        self.has_even = norm * self._rms_per_coefficient > MIN_EVEN_RAD
        self.t = even_c / norm if self.has_even else even_c
        self.c_target = norm * self._rms_per_coefficient
        g = engine.geometry
        t_map = (self.t @ basis).reshape(n, n) / self._rms_per_coefficient  # RMS 1
        self._t_synth = smooth_maps(t_map[None], g.synthesis_fwhm_px)[0]  # as the engine
        self._mft = mft_matrix(n, engine.fov_px, g.sampling_px_per_lod)
        if self.has_even:
            self._calibrate(t_map)
            # A wrapper inside that holds modes of its own (the slow path) leaves t to this
            # one: the engine's estimate along t is then added back once, here.
            hold_out = getattr(engine, "hold_out", None)
            if hold_out is not None:
                hold_out(self.t)
        self.u = 0.0  # the coefficient put on t (rad RMS)
        self.c_estimate = float("nan")  # the last demodulated reading of c
        self._sign = 1.0  # dither sign of the command last returned
        self._prev_projection = float("nan")
        self._engine_command = np.zeros((n, n))
        self._command = np.zeros((n, n))
        self._first = True
        self._frames = 0

    def _model_image(self, phase: np.ndarray) -> np.ndarray:
        """The engine's model image of ``phase``, normalised as the engine normalises."""
        m, e = self._mft, self.engine
        p: np.ndarray = np.abs(m @ (e.pupil * np.exp(1j * phase)) @ m.T) ** 2
        p *= float(e.a2.sum()) / float(p.sum())
        return p

    def _other_even_maps(self) -> list[np.ndarray]:
        """Maps (RMS 1) of the even directions of the modes orthogonal to ``t``."""
        e = self.engine
        assert e.basis is not None
        n = e.n_pupil_px
        basis = e.basis.reshape(len(e.basis), -1)
        mirrored = e.basis[:, ::-1, ::-1].reshape(len(e.basis), -1)
        # Point reflection in the modes (pupil-orthonormal): eigenvalue +1 is even.
        reflection = (basis * e.pupil.ravel()) @ mirrored.T
        values, vectors = np.linalg.eigh(0.5 * (reflection + reflection.T))
        even = vectors[:, values > 0.5]
        even -= np.outer(self.t, self.t @ even)
        directions, sizes, _ = np.linalg.svd(even, full_matrices=False)
        return [
            (direction @ basis).reshape(n, n) / self._rms_per_coefficient
            for direction in directions[:, sizes > 0.5].T
        ]

    def _calibrate(self, t_map: np.ndarray) -> None:
        """The lock-in's weight and gain from the engine's model of the optics."""
        d, ct = self.target_settings.dither_rad, self.c_target

        def difference(c: float, other: np.ndarray | float = 0.0) -> np.ndarray:
            change: np.ndarray = self._model_image((c + d) * t_map + other)
            change -= self._model_image((c - d) * t_map + other)
            return change

        # Exactly even, and nothing on the pixels without a mirror (an even grid's first row
        # and column): the odd part of the image, first order in every odd mode and in
        # the tip-tilt jitter, then falls out of the reading.
        fov = self.engine.fov_px
        reflect = point_reflect_index((fov, fov))
        edge = np.zeros(fov * fov, dtype=bool)
        if fov % 2 == 0:
            edge.reshape(fov, fov)[0, :] = edge.reshape(fov, fov)[:, 0] = True

        def even_part(signature: np.ndarray) -> np.ndarray:
            even: np.ndarray = 0.5 * (signature + signature[reflect])
            even[edge] = 0.0
            return even

        signature = even_part(difference(ct).ravel())
        # Blind to the other even modes: the dither's reading of t also has a cross term
        # with any other even mode m, 4 d a_m q_tm, so the loop's even residual (tens of nm
        # at S/N 50) would move the zero of the reading off the target (by 7 nm of focus
        # on the SPHERE bench, docs/control.md). The weight is made orthogonal to those
        # cross terms at the target.
        cross = [
            even_part((difference(ct, CROSS_STEP_RAD * m) - difference(ct)).ravel())
            for m in self._other_even_maps()
        ]
        if cross:
            q, _ = np.linalg.qr(np.array(cross).T)
            signature -= q @ (q.T @ signature)
        self._weight = signature / np.linalg.norm(signature)
        # The same weight on the camera's pixel order, so a frame is read without reordering.
        self._camera_weight = np.empty_like(self._weight)
        self._camera_weight[orientation_index((fov, fov), self.engine.geometry.orientation)] = (
            self._weight
        )
        self._a2_sum = float(self.engine.a2.sum())
        self.reading_at_target = float(self._weight @ difference(ct).ravel())
        h = max(0.05 * max(ct, d), 1e-4)
        up, down = difference(ct + h).ravel(), difference(ct - h).ravel()
        self.reading_slope = float(self._weight @ (up - down)) / (2 * h)

    def reset(self) -> None:
        self.engine.reset()
        self._first = True
        self._prev_projection = float("nan")
        self._frames = 0

    def resync(self, command_rad: np.ndarray | None = None) -> None:
        held = self.u + self._sign * self.target_settings.dither_rad
        self._resync_adding(command_rad, held * self._t_synth)

    # -- the step ----------------------------------------------------------------

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        e = self.engine
        applied_sign = self._sign  # the last command returned was applied for this image
        command = e.step(image, applied_rad)  # raises for an unusable image: state unchanged
        s = e.settings
        d = self.target_settings.dither_rad
        if self._first:
            # The engine integrated from the applied command, which holds u t and the dither.
            command = command - (self.u + applied_sign * d) * self._t_synth
            self._first = False
        # The engine integrates minus its estimate: add back its gain times what it
        # estimated along t (u holds t).
        along_t = float(self.t @ e.coefficients) * self._rms_per_coefficient
        np.copyto(self._engine_command, command)
        self._engine_command += (s.gain * along_t) * self._t_synth
        e.resync(self._engine_command)
        np.copyto(self._command, self._engine_command)
        if self.has_even:
            self._demodulate(image, applied_sign)
            self._sign = -applied_sign
            self._command += (self.u + self._sign * d) * self._t_synth
        return self._command

    def _demodulate(self, image: np.ndarray, sign: float) -> None:
        frame = np.asarray(image, dtype=float).ravel()
        projection = float(self._camera_weight @ frame) * (self._a2_sum / float(frame.sum()))
        prev, self._prev_projection = self._prev_projection, projection
        if not np.isfinite(prev):
            return
        reading = sign * (projection - prev)
        self.c_estimate = self.c_target + (reading - self.reading_at_target) / self.reading_slope
        self._frames += 1
        if self._frames <= self.target_settings.settle_frames:
            return
        ts = self.target_settings
        read = self._frames - ts.settle_frames
        gain = max(1.0 / (ts.start_frames + read - 1), ts.gain)
        # One frame moves u by at most the dither: a reading far off the linear range
        # (a frame the engine has not yet corrected) cannot throw it.
        step = gain * (self.c_estimate - self.c_target)
        self.u -= min(max(step, -ts.dither_rad), ts.dither_rad)


def with_target(
    engine: Engine, target_rad: np.ndarray | None, settings: TargetSettings | None = None
) -> Engine:
    """``engine`` converging to ``target_rad``, or ``engine`` itself for a flat target."""
    return engine if target_rad is None else TargetedEngine(engine, target_rad, settings)


# -- the target from the configuration -------------------------------------------------

TARGET_UNITS = ("rad", "nm")
# The lock-in and F&F's small-phase model both hold near a flat wavefront only.
MAX_TARGET_RMS_RAD = 0.5


def target_map_rad(
    modes_nm: Mapping[int, float],
    path: str | Path | None,
    wavelength_nm: float,
    pupil: np.ndarray,
) -> np.ndarray | None:
    """The configured target on the F&F command grid, rad at ``wavelength_nm``, or None.

    ``modes_nm`` maps Noll indices (2 and up) to nm RMS of Noll-normalised Zernike modes (RMS
    1 on the full disc); ``path`` is a map on the F&F grid (:func:`load_target_file`). Both
    add up; piston and what lies outside the pupil are dropped. ``ValueError`` names what
    is wrong.
    """
    phase = target_phase_rad(modes_nm, path, wavelength_nm, pupil.shape[0])
    return None if phase is None else target_on_pupil(phase, pupil, wavelength_nm)


def target_phase_rad(
    modes_nm: Mapping[int, float], path: str | Path | None, wavelength_nm: float, n_px: int
) -> np.ndarray | None:
    """The configured modes and file added up on the (n_px, n_px) F&F grid, rad at
    ``wavelength_nm``, before any pupil (:func:`target_on_pupil`); None when flat. Reads the
    file: a loop that rebuilds its engine (a turning pupil) reads it once."""
    target = np.zeros((n_px, n_px))
    nm_to_rad = 2 * np.pi / wavelength_nm
    for j, nm in modes_nm.items():
        if j < 2:
            raise ValueError(f"target mode Noll {j}: piston (1) has no effect on the image")
        if not np.isfinite(nm):
            raise ValueError(f"target mode Noll {j}: {nm} nm is not finite")
        target += nm * nm_to_rad * zernike(j, n_px)
    if path is not None:
        target += load_target_file(path, wavelength_nm, n_px)
    return target if np.any(target) else None


def target_on_pupil(phase_rad: np.ndarray, pupil: np.ndarray, wavelength_nm: float) -> np.ndarray:
    """``phase_rad`` inside ``pupil`` with its pupil-weighted piston removed (a new array);
    ``ValueError`` for more than F&F holds."""
    target = np.array(phase_rad, dtype=float)
    if target.shape != pupil.shape:
        raise ValueError(f"target is on a {target.shape} grid, the pupil on {pupil.shape}")
    nm_to_rad = 2 * np.pi / wavelength_nm
    inside = pupil > 0
    target[~inside] = 0.0
    weight = pupil[inside]
    target[inside] -= float(target[inside] @ weight) / float(weight.sum())
    rms = float(np.sqrt((target[inside] ** 2) @ weight / weight.sum()))
    if rms > MAX_TARGET_RMS_RAD:
        raise ValueError(
            f"target is {rms:.2f} rad RMS ({rms / nm_to_rad:.0f} nm at {wavelength_nm:g} nm): "
            f"F&F holds targets up to {MAX_TARGET_RMS_RAD} rad RMS"
        )
    return target


def load_target_file(path: str | Path, wavelength_nm: float, n_px: int) -> np.ndarray:
    """A target map in rad at ``wavelength_nm`` from a FITS or .npz file.

    FITS: the first HDU with data, its unit in the header's ``BUNIT`` (``rad`` or ``nm``).
    .npz: the array ``phase`` and the string ``unit``, or one array named ``phase_rad`` or
    ``phase_nm``. The map is on the F&F command grid, ``(n_px, n_px)``.
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise ValueError(f"target file {str(p)!r} does not exist")
    name = p.name.lower()
    if name.endswith(".npz"):
        phase, unit = _read_npz(p)
    elif name.endswith((".fits", ".fit", ".fts", ".fits.gz")):
        phase, unit = _read_fits(p)
    else:
        raise ValueError(f"target file {p.name!r}: expected a .fits or .npz file")
    if unit not in TARGET_UNITS:
        raise ValueError(f"target file {p.name!r}: unit {unit!r}, expected one of {TARGET_UNITS}")
    phase = np.asarray(phase, dtype=float)
    if phase.shape != (n_px, n_px):
        raise ValueError(
            f"target file {p.name!r}: map of shape {phase.shape}, expected the F&F grid "
            f"{(n_px, n_px)} (ff.pupil_px)"
        )
    if not np.isfinite(phase).all():
        raise ValueError(f"target file {p.name!r}: the map has non-finite values")
    return phase * (2 * np.pi / wavelength_nm) if unit == "nm" else phase


def _read_npz(path: Path) -> tuple[np.ndarray, str]:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError) as exc:
        raise ValueError(f"target file {path.name!r} is not a readable .npz: {exc}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"target file {path.name!r} is not a .npz archive")
    with data:
        keys = set(data.files)
        if "phase" in keys:
            if "unit" not in keys:
                raise ValueError(f"target file {path.name!r}: 'phase' without 'unit'")
            return data["phase"], str(data["unit"]).strip().lower()
        named = [k for k in ("phase_rad", "phase_nm") if k in keys]
        if len(named) != 1:
            raise ValueError(
                f"target file {path.name!r}: expected arrays 'phase' and 'unit', or one of "
                f"'phase_rad', 'phase_nm'; found {sorted(keys)}"
            )
        return data[named[0]], named[0].removeprefix("phase_")


def _read_fits(path: Path) -> tuple[np.ndarray, str]:
    from astropy.io import fits  # a FITS target only: the loop does not need astropy

    try:
        with fits.open(path) as hdus:
            for hdu in hdus:
                if hdu.data is not None:
                    unit = str(hdu.header.get("BUNIT", "")).strip().lower()
                    if not unit:
                        raise ValueError(
                            f"target file {path.name!r}: no BUNIT in the header (rad or nm)"
                        )
                    return np.array(hdu.data), unit
    except OSError as exc:
        raise ValueError(f"target file {path.name!r} is not a readable FITS file: {exc}") from None
    raise ValueError(f"target file {path.name!r}: no HDU holds data")
