"""Phase screens of the simulated bench, in nm of optical path on the bench pupil grid.

Static screens are functions (``lwe``, ``low_order``, ``ncpe``); time-varying terms are
small classes stepped by the bench (``DriftingLwe``, ``XaoHalo``); an LWE the bench turns
with its pupil is a ``LweScreen``. Every random draw comes
from a ``numpy.random.Generator`` passed in. Grids follow ``ffloop.optics.pupils``:
``n_px`` pixels across one pupil diameter D, arrays ``[y, x]``.

Screens are defined over the whole square grid; the bench's pupil amplitude selects the
part that matters. RMS values are pupil-weighted with piston removed (as
``ffloop.metrics.residual_rms``); LWE PV and RMS are taken over the VLT segments.
"""

from __future__ import annotations

import numpy as np

from ffloop.drivers.sim.rotation import turned_pupil
from ffloop.metrics import residual_rms
from ffloop.optics.modes import segment_ptt_modes, zernike_modes
from ffloop.optics.pupils import clear_pupil

LWE_PATTERNS = ("random", "paper", "extreme")

# Piston, x-tilt, y-tilt (per unit D) of quadrants 0..3 in the unrotated pupil frame.
# Found by a small offline search (random draws, then a root find on one coefficient) for
# RMS/PV = 59/319 over the VLT segments, i.e. the 319 nm PV / 59 nm RMS LWE of Wilby et
# al. 2018: a mix of differential piston and differential tip-tilt. With 319 nm PV at
# 677 nm it gives a true Strehl of ~0.75 on the clear MITHIC pupil.
PAPER_LWE_PTT = np.array(
    [
        [0.02367, -0.81993, -0.47544],
        [0.26089, 0.33694, -0.44623],
        [-0.05540, 0.20700, -0.43514],
        [-0.12541, 1.40144, 0.11584],
    ]
)
PAPER_LWE_PV_NM = 319.0
PAPER_LWE_RMS_NM = 59.0
EXTREME_LWE_PV_NM = 600.0
# Random LWE: piston ~ N(0, 1), tilt ~ N(0, 2) per D, so that a tilt across a quadrant
# (about D/2) is comparable to a piston.
RANDOM_LWE_TILT_SCALE = 2.0


def _scale_to_rms(screen: np.ndarray, rms_nm: float, weight: np.ndarray) -> np.ndarray:
    """Remove the weighted piston and scale ``screen`` in place to ``rms_nm``."""
    screen -= float((weight * screen).sum()) / float(weight.sum())
    rms = residual_rms(screen, weight)
    if rms > 0.0:
        screen *= rms_nm / rms
    return screen


def lwe_support(n_px: int, rotation_deg: float = 0.0) -> np.ndarray:
    """Boolean map of the VLT segments (disc minus central obscuration and spiders).

    The LWE is defined on these pixels; elsewhere (obscuration, spider vanes) its phase is
    zero, as on MITHIC where the LWE was applied on a clear pupil.
    """
    return turned_pupil("vlt", n_px, rotation_deg) > 0.5


def _rotate_tilts(ptt: np.ndarray, rotation_deg: float) -> np.ndarray:
    """Rotate per-quadrant tilt vectors with the pupil, so the pattern turns rigidly."""
    t = np.deg2rad(rotation_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    out = np.array(ptt, dtype=float).reshape(4, 3).copy()
    out[:, 1:] = out[:, 1:] @ rot.T
    return out


def lwe_coefficients(
    pattern: str, rng: np.random.Generator | None = None, rotation_deg: float = 0.0
) -> np.ndarray:
    """Unscaled (4, 3) piston / x-tilt / y-tilt coefficients of an LWE pattern.

    ``random`` draws from ``rng``; ``paper`` and ``extreme`` are fixed. Tilts are in the
    frame of the (rotated) pupil: the pattern rotates with ``rotation_deg``.
    """
    if pattern not in LWE_PATTERNS:
        raise ValueError(f"unknown LWE pattern {pattern!r}; allowed: {', '.join(LWE_PATTERNS)}")
    if pattern == "random":
        if rng is None:
            raise ValueError("the random LWE pattern needs a numpy Generator")
        scale = np.array([1.0, RANDOM_LWE_TILT_SCALE, RANDOM_LWE_TILT_SCALE])
        ptt = rng.standard_normal((4, 3)) * scale
    elif pattern == "paper":
        ptt = PAPER_LWE_PTT
    else:
        # 600 nm piston on two opposite quadrants (0 and 2), the others at zero.
        ptt = np.array([[1.0, 0, 0], [0, 0, 0], [1.0, 0, 0], [0, 0, 0]])
    return _rotate_tilts(ptt, rotation_deg)


def _lwe_basis(n_px: int, rotation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The 12 segment PTT maps restricted to the segments, each zero-mean over them."""
    support = lwe_support(n_px, rotation_deg)
    modes = segment_ptt_modes(n_px, rotation_deg) * support
    modes -= (modes.reshape(12, -1).sum(axis=1) / support.sum())[:, None, None] * support
    return modes, support


def _scaled_lwe(
    n_px: int,
    pv_nm: float | None,
    rng: np.random.Generator | None,
    rotation_deg: float,
    pattern: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(screen, coefficients (12,) in nm, zero-mean modes (12, n, n), support) of an LWE."""
    if pv_nm is None:
        if pattern == "random":
            raise ValueError("the random LWE pattern needs pv_nm")
        pv_nm = PAPER_LWE_PV_NM if pattern == "paper" else EXTREME_LWE_PV_NM
    if pv_nm < 0:
        raise ValueError(f"pv_nm must be >= 0, got {pv_nm}")
    modes, support = _lwe_basis(n_px, rotation_deg)
    coeffs = lwe_coefficients(pattern, rng, rotation_deg).ravel()
    screen = np.tensordot(coeffs, modes, axes=1)
    pv = float(np.ptp(screen[support]))
    scale = pv_nm / pv if pv > 0 else 0.0
    screen *= scale
    return screen, coeffs * scale, modes, support


def lwe(
    n_px: int,
    pv_nm: float | None = None,
    rng: np.random.Generator | None = None,
    rotation_deg: float = 0.0,
    pattern: str = "random",
) -> np.ndarray:
    """Low-wind-effect screen: independent piston-tip-tilt on the four VLT quadrants.

    Parameters
    ----------
    n_px : bench pupil grid size
    pv_nm : peak-to-valley over the segments. None: the pattern's own amplitude
        (``paper`` 319 nm, ``extreme`` 600 nm); required for ``random``.
    rng : Generator for ``random`` (unused by the fixed patterns)
    rotation_deg : pupil rotation; segments and pattern turn with it
    pattern : ``random`` (normal coefficients), ``paper`` (fixed, RMS/PV = 59/319) or
        ``extreme`` (piston on two opposite quadrants)

    Returns
    -------
    (n_px, n_px) screen in nm: zero-mean over the segments, exactly ``pv_nm`` PV over
    them, zero on the central obscuration and the spider vanes.
    """
    return _scaled_lwe(n_px, pv_nm, rng, rotation_deg, pattern)[0]


def lwe_screen(
    n_px: int,
    pv_nm: float | None = None,
    rng: np.random.Generator | None = None,
    rotation_deg: float = 0.0,
    pattern: str = "random",
) -> LweScreen:
    """The static LWE of :func:`lwe` (same arguments, same draw), as a :class:`LweScreen`."""
    return LweScreen(n_px, _scaled_lwe(n_px, pv_nm, rng, rotation_deg, pattern)[1], rotation_deg)


def low_order(
    n_px: int,
    rms_nm: float,
    rng: np.random.Generator,
    n_modes: int = 19,
    pupil: np.ndarray | None = None,
) -> np.ndarray:
    """Random static low-order aberration: Noll modes 4 .. 3 + n_modes (no piston/tip/tilt).

    Coefficients are standard normal, then the screen is scaled to ``rms_nm`` over
    ``pupil`` (default the clear disc), piston removed. The paper's 19 modes are Noll 4..22.
    """
    weight = clear_pupil(n_px) if pupil is None else pupil
    coeffs = rng.standard_normal(n_modes)
    screen = np.tensordot(coeffs, zernike_modes(n_modes, n_px, first=4), axes=1)
    return _scale_to_rms(screen, rms_nm, weight)


def _radial_frequency(n: int, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fy, fx, |f|) of an ``rfft2`` grid of size n with sample spacing d."""
    fy = np.fft.fftfreq(n, d)[:, None]
    fx = np.fft.rfftfreq(n, d)[None, :]
    return fy, fx, np.hypot(fy, fx)


def ncpe(
    n_px: int,
    rms_nm: float,
    rng: np.random.Generator,
    pupil: np.ndarray | None = None,
    exponent: float = 2.0,
    padding: int = 2,
) -> np.ndarray:
    """Quasi-static NCPE screen with a 1/f^exponent power spectrum (default 1/f^2).

    White noise is filtered in the Fourier domain on a grid ``padding`` times the pupil
    (so the screen is not periodic over the pupil), cropped to the central ``n_px``, then
    scaled to ``rms_nm`` over ``pupil`` (default the clear disc), piston removed.
    """
    n = n_px * padding
    white = rng.standard_normal((n, n))
    _, _, f = _radial_frequency(n, 1.0 / n_px)  # cycles per pupil diameter
    amp = np.zeros_like(f)
    nonzero = f > 0
    amp[nonzero] = f[nonzero] ** (-exponent / 2)
    big = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(n, n))
    lo = (n - n_px) // 2
    screen = big[lo : lo + n_px, lo : lo + n_px].copy()
    weight = clear_pupil(n_px) if pupil is None else pupil
    return _scale_to_rms(screen, rms_nm, weight)


class LweScreen:
    """An LWE held as its segment piston-tip-tilt coefficients, so that it turns with the pupil.

    Parameters
    ----------
    n_px : bench pupil grid size
    coefficients_nm : (12,) piston, x-tilt, y-tilt of the four quadrants (as
        :func:`lwe_coefficients`, scaled), tilts in the frame of the pupil at ``rotation_deg``
    rotation_deg : pupil rotation the coefficients are given at
    """

    def __init__(self, n_px: int, coefficients_nm: np.ndarray, rotation_deg: float = 0.0):
        self.n_px = n_px
        self.coefficients_nm = np.array(coefficients_nm, dtype=float).reshape(12)
        self.rotation_deg = float(rotation_deg)
        modes, self.support = _lwe_basis(n_px, self.rotation_deg)
        self._modes = np.ascontiguousarray(modes.reshape(12, -1))
        self._screen = np.empty(n_px * n_px)

    def rotate_to(self, rotation_deg: float) -> None:
        """Turn the pattern rigidly with the pupil (segments and spiders) to ``rotation_deg``."""
        turn = float(rotation_deg) - self.rotation_deg
        self.coefficients_nm[...] = _rotate_tilts(self.coefficients_nm, turn).ravel()
        modes, self.support = _lwe_basis(self.n_px, rotation_deg)
        self._modes = np.ascontiguousarray(modes.reshape(12, -1))
        self.rotation_deg = float(rotation_deg)

    def screen_nm(self) -> np.ndarray:
        """Current (n_px, n_px) screen in nm. An internal buffer, valid until the next call."""
        np.matmul(self.coefficients_nm, self._modes, out=self._screen)
        return self._screen.reshape(self.n_px, self.n_px)


class DriftingLwe(LweScreen):
    """An LWE whose segment piston-tip-tilt coefficients drift as an Ornstein-Uhlenbeck process.

    The screen starts as the requested pattern (scaled to ``pv_nm``) and decorrelates with
    coherence time ``tau_s`` towards random PTT patterns of the same expected RMS:
    ``c(t + dt) = c(t) a + sigma sqrt(1 - a^2) xi`` with ``a = exp(-dt / tau_s)`` (exact
    OU step, mean zero) and per-coefficient stationary ``sigma`` chosen so that the
    stationary mean-square RMS over the segments equals the initial RMS.

    Parameters
    ----------
    n_px : bench pupil grid size
    pv_nm : initial PV over the segments (None: the pattern's own, see :func:`lwe`)
    tau_s : coherence time in seconds
    rng : Generator for the initial ``random`` pattern and every drift step
    rotation_deg : pupil rotation
    pattern : initial pattern, as in :func:`lwe`
    """

    def __init__(
        self,
        n_px: int,
        pv_nm: float | None,
        tau_s: float,
        rng: np.random.Generator,
        rotation_deg: float = 0.0,
        pattern: str = "random",
    ):
        if not tau_s > 0:
            raise ValueError(f"tau_s must be > 0, got {tau_s}")
        self.tau_s = float(tau_s)
        self.rng = rng
        initial, coeffs, _, _ = _scaled_lwe(n_px, pv_nm, rng, rotation_deg, pattern)
        super().__init__(n_px, coeffs, rotation_deg)
        m = self._modes[:, self.support.ravel()]
        self.initial_rms_nm = float(initial[self.support].std())
        # E[spatial variance] = sum_i sigma_i^2 <m_i^2>: scale piston/tilt sigmas to match.
        base = np.tile([1.0, RANDOM_LWE_TILT_SCALE, RANDOM_LWE_TILT_SCALE], 4)
        mode_var = (m**2).mean(axis=1)
        k = self.initial_rms_nm / np.sqrt(float((base**2 * mode_var).sum()))
        self.sigma_nm = k * base
        self.t_s = 0.0

    def step(self, dt_s: float) -> None:
        """Advance the drift by ``dt_s`` seconds (one exact OU step)."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        if dt_s == 0:
            return
        a = np.exp(-dt_s / self.tau_s)
        xi = self.rng.standard_normal(12)
        self.coefficients_nm *= a
        self.coefficients_nm += self.sigma_nm * np.sqrt(1.0 - a * a) * xi
        self.t_s += dt_s


class XaoHalo:
    """Fresh XAO residual screen every frame: high spatial frequencies only.

    The power spectrum is zero inside the square DM control region (``|fx|, |fy| <
    cutoff_cycles`` cycles per pupil, 20 for the 41x41 SPHERE DM in Fried geometry) and
    ``(f / cutoff)^-exponent`` beyond it (flat by default) up to the grid Nyquist
    frequency. Each screen is scaled to exactly ``rms_nm`` over ``pupil``, piston removed.

    Parameters
    ----------
    n_px : bench pupil grid size
    rms_nm : RMS of each screen over the pupil
    rng : Generator for every draw
    cutoff_cycles : DM cut-off in cycles per pupil diameter
    pupil : weight for the RMS (default the clear disc)
    exponent : PSD power-law exponent beyond the cut-off (0: flat)
    """

    def __init__(
        self,
        n_px: int,
        rms_nm: float,
        rng: np.random.Generator,
        cutoff_cycles: float = 20.0,
        pupil: np.ndarray | None = None,
        exponent: float = 0.0,
    ):
        if rms_nm < 0:
            raise ValueError(f"rms_nm must be >= 0, got {rms_nm}")
        self.n_px = n_px
        self.rms_nm = float(rms_nm)
        self.rng = rng
        self.cutoff_cycles = float(cutoff_cycles)
        fy, fx, f = _radial_frequency(n_px, 1.0 / n_px)
        outside = (np.abs(fy) >= cutoff_cycles) | (np.abs(fx) >= cutoff_cycles)
        self._filter = np.where(
            outside, (np.maximum(f, cutoff_cycles) / cutoff_cycles) ** (-exponent / 2), 0.0
        )
        if not self._filter.any():
            raise ValueError(f"cut-off {cutoff_cycles} is beyond the grid Nyquist frequency")
        weight = clear_pupil(n_px) if pupil is None else pupil
        self._weight = weight
        self._white = np.empty((n_px, n_px))

    def draw(self) -> np.ndarray:
        """A new (n_px, n_px) residual screen in nm (freshly allocated)."""
        self.rng.standard_normal(out=self._white)
        screen = np.fft.irfft2(np.fft.rfft2(self._white) * self._filter, s=self._white.shape)
        return _scale_to_rms(screen, self.rms_nm, self._weight)
