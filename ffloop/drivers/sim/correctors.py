"""Simulated wavefront correctors: a phase-wrapping 8-bit SLM and a 41x41 Gaussian DM.

Both take a command at the F&F resolution (a square (m, m) map in rad at the bench
wavelength, on the ``ffloop.optics.pupils`` grid convention: m pixels across one pupil
diameter, centres at ``(j - (m - 1) / 2) / m``), put a surface on the bench grid (n px
across the same diameter), and return what was actually applied, seen at F&F resolution:
the command after quantisation, wrapping, fitting error, gain errors or stroke clipping.
That is the ``applied_rad`` the F&F step needs. Matrices are built once in ``__init__``.

Both can be misregistered against the pupil (:class:`~ffloop.drivers.sim.registration.Registration`):
the surface the pupil sees is then the corrector's own surface seen through that transform,
and what was applied is what the pupil sees. For the fitting limit each also gives the linear
map from its free parameters to the surface (:meth:`reachable`, with its adjoint) and the
surface a command makes (:meth:`command_surface`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ffloop.drivers.sim.opcache import load_or_build
from ffloop.drivers.sim.registration import Registration, nearest_pixel_index, registered_influence
from ffloop.drivers.slm import MID_RANGE_RAD
from ffloop.optics.fourier import rebin_matrix
from ffloop.optics.pupils import clear_pupil, pupil_coordinates

TWO_PI = 2.0 * np.pi
DM_ACTUATORS = 41  # SPHERE HODM: 41x41 actuators, 40 pitches across the pupil
DM_COUPLING = 0.15  # influence at the neighbouring actuator


def grid_coordinates(n_px: int) -> np.ndarray:
    """Pixel-centre coordinates of an n-pixel pupil grid, in pupil diameters (1-D)."""
    centres: np.ndarray = pupil_coordinates(n_px)[1][0].copy()
    return centres


def interpolation_matrix(m_in: int, n_out: int, order: int = 1) -> np.ndarray:
    """(n_out, m_in) matrix resampling an m-pixel pupil grid onto an n-pixel one.

    Built by running ``scipy.ndimage.map_coordinates`` (spline ``order``, ``nearest`` edge
    mode) on unit vectors, so ``R_y @ X @ R_x.T`` equals 2-D ``map_coordinates`` of X at the
    output pixel centres: both grids share the centre and span one pupil diameter.
    """
    # Here, not at import: only the SLM benches resample (not SAXO's), and importing
    # scipy.ndimage costs the daemon's start-up a tenth of a second.
    from scipy.ndimage import map_coordinates

    coords = grid_coordinates(n_out) * m_in + (m_in - 1) / 2  # input pixel index units
    eye = np.eye(m_in)
    cols = [
        map_coordinates(eye[k], coords[None, :], order=order, mode="nearest") for k in range(m_in)
    ]
    return np.stack(cols, axis=1)


def _check_command(cmd_rad: np.ndarray, m: int) -> np.ndarray:
    cmd = np.asarray(cmd_rad, dtype=float)
    if cmd.shape != (m, m):
        raise ValueError(f"command must have shape {(m, m)}, got {cmd.shape}")
    if not np.isfinite(cmd).all():
        raise ValueError("command contains non-finite values")
    return cmd


class SlmCorrector:
    """Phase-wrapping liquid-crystal SLM (the MITHIC Hamamatsu LCOS) on the bench grid.

    ``apply``: the F&F command is resampled to the bench grid (spline of ``order``, 1 =
    bilinear, 3 = cubic), the optional ``flat_rad`` map and ``phase_offset_rad`` are added
    (the driver's mid-range offset, :class:`ffloop.drivers.slm.SlmMapping`), the phase is wrapped
    modulo 2 pi and quantised to ``levels`` grey levels per 2 pi; the panel's phase is
    ``lut_gain * grey * 2 pi / levels`` (``lut_gain`` != 1: a grey-to-phase calibration
    error, so a request within one wave is made ``lut_gain`` times and a wrap steps by
    ``lut_gain * 2 pi``). The pupil sees the panel through ``registration``: each pupil pixel
    sees the panel pixel it falls on (panel edge pixels beyond the panel).

    Parameters
    ----------
    n_px : bench grid size (SLM pixels across the pupil, 273 on MITHIC)
    ff_px : F&F command grid size m
    levels : grey levels per 2 pi (256 for an 8-bit SLM)
    flat_rad : optional (n_px, n_px) flat map added to every command (bench calibration)
    order : spline order of the command resampling
    registration : where the panel sits on the pupil (default: exactly as assumed)
    lut_gain : phase made per phase asked of a grey level (1: a calibrated LUT)
    phase_offset_rad : piston added to every command before wrapping (mid-range by default)
    """

    def __init__(
        self,
        n_px: int,
        ff_px: int = 48,
        levels: int = 256,
        flat_rad: np.ndarray | None = None,
        order: int = 1,
        registration: Registration | None = None,
        lut_gain: float = 1.0,
        phase_offset_rad: float = MID_RANGE_RAD,
    ):
        if not 2 <= levels <= 65536:
            raise ValueError(f"levels must be in [2, 65536], got {levels}")
        if not (np.isfinite(lut_gain) and lut_gain > 0):
            raise ValueError(f"lut_gain must be > 0, got {lut_gain}")
        self.registration = Registration() if registration is None else registration
        self.lut_gain = float(lut_gain)
        self.n_px = n_px
        self.ff_px = ff_px
        self.levels = int(levels)
        self.grey_dtype = np.uint8 if levels <= 256 else np.uint16
        self.flat_rad = (
            np.zeros((n_px, n_px)) if flat_rad is None else np.array(flat_rad, dtype=float)
        )
        if self.flat_rad.shape != (n_px, n_px):
            raise ValueError(f"flat_rad must have shape {(n_px, n_px)}")
        if not np.isfinite(phase_offset_rad):
            raise ValueError(f"phase_offset_rad must be finite, got {phase_offset_rad}")
        self.phase_offset_rad = float(phase_offset_rad)
        self._flat_and_offset = self.flat_rad + self.phase_offset_rad
        self._up = interpolation_matrix(ff_px, n_px, order)  # (n, m)
        self._up_t = self._up.T.copy()
        # Bench -> F&F: flux-conserving area binning (each F&F pixel = mean of its area).
        factor = n_px / ff_px
        b = rebin_matrix(n_px, factor, ff_px, (n_px - 1) / 2, (ff_px - 1) / 2) / factor
        self._down = b
        self._down_t = b.T.copy()
        self._requested = np.empty((n_px, n_px))  # resampled command + flat, unwrapped
        self._tmp_nm = np.empty((n_px, ff_px))
        self._tmp_mn = np.empty((ff_px, n_px))
        self._err = np.empty((n_px, n_px))
        self.grey = np.zeros((n_px, n_px), dtype=self.grey_dtype)
        # The panel's phase (wrapped, and on the branch nearest the request); what the pupil
        # sees is the same arrays when registered as assumed, else gathered from them.
        self._panel = np.zeros((n_px, n_px))
        self._panel_unwrapped = np.zeros((n_px, n_px))
        self._seen_index: np.ndarray | None = None
        self._flat_seen_error = np.zeros((n_px, n_px))  # flat minus the flat the pupil sees
        if self.registration.is_identity:
            self._surface, self._unwrapped = self._panel, self._panel_unwrapped
        else:
            coords = self.registration.source_coordinates(n_px, ff_px)
            self._seen_index = nearest_pixel_index(*coords, n_px)
            self._surface = np.zeros((n_px, n_px))
            self._unwrapped = np.zeros((n_px, n_px))
            self._flat_seen_error = self.flat_rad - self._seen(self.flat_rad)
        # bumped on every change of the surface: the bench's unchanged-wavefront check
        self.surface_version = 0
        self.reset()

    @property
    def grey_step_rad(self) -> float:
        """Phase of one grey level."""
        return TWO_PI / self.levels

    @property
    def surface_rad(self) -> np.ndarray:
        """Physical (wrapped) SLM phase the pupil sees on the bench grid, in
        [0, 2 pi ``lut_gain``)."""
        return self._surface

    @property
    def surface_unwrapped_rad(self) -> np.ndarray:
        """The surface before wrapping: resampled command + flat + quantisation error (+ the
        LUT's error), as the pupil sees it.

        Equal to :attr:`surface_rad` modulo 2 pi. After :meth:`set_grey` without its
        ``unwrapped_rad`` the unwrapped phase is unknown and this is the wrapped surface.
        """
        return self._unwrapped

    def _seen(self, panel: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """What the pupil sees of a panel map (the map itself when registered as assumed)."""
        if self._seen_index is None:
            return panel
        flat = panel.ravel()
        if out is None:
            seen: np.ndarray = flat[self._seen_index].reshape(panel.shape)
            return seen
        np.take(flat, self._seen_index, out=out.reshape(-1))
        return out

    def _panel_changed(self) -> None:
        """Apply the LUT's gain to the panel's grey phase, then show the pupil the panel."""
        if self.lut_gain != 1.0:
            # the unwrapped branch keeps its wraps: made = gain * grey phase + 2 pi k
            self._panel_unwrapped += (self.lut_gain - 1.0) * self._panel
            self._panel *= self.lut_gain
        if self._seen_index is not None:
            self._seen(self._panel, self._surface)
            self._seen(self._panel_unwrapped, self._unwrapped)
        self.surface_version += 1

    def _set_from_requested(self) -> None:
        """Wrap and quantise ``self._requested`` into grey, surface and unwrapped surface."""
        q = self._panel
        np.multiply(self._requested, self.levels / TWO_PI, out=q)
        np.rint(q, out=q)  # unwrapped grey level (any integer)
        # Quantised but unwrapped phase: within half a grey level of the request.
        np.multiply(q, self.grey_step_rad, out=self._panel_unwrapped)
        np.mod(q, self.levels, out=q)
        self.grey[...] = q
        q *= self.grey_step_rad
        self._panel_changed()

    def apply(self, cmd_rad: np.ndarray) -> np.ndarray:
        """Put an F&F command on the SLM; return what was applied, at F&F resolution.

        Parameters
        ----------
        cmd_rad : (m, m) phase command in rad at the bench wavelength

        Returns
        -------
        (m, m) array (new): the command plus the mean error over each F&F pixel of what
        the pupil sees, not wrapped: quantisation (within half a grey level of ``cmd_rad``),
        and the LUT's and the registration's errors when there are.
        """
        cmd = _check_command(cmd_rad, self.ff_px)
        np.matmul(self._up, cmd, out=self._tmp_nm)
        np.matmul(self._tmp_nm, self._up_t, out=self._requested)
        self._requested += self._flat_and_offset
        self._set_from_requested()
        # seen - (resampled command + the flat the pupil sees)
        np.subtract(self._unwrapped, self._requested, out=self._err)
        if self._seen_index is not None:
            self._err += self._flat_seen_error
        np.matmul(self._down, self._err, out=self._tmp_mn)
        full: np.ndarray = cmd + self._tmp_mn @ self._down_t
        return full

    def set_grey(self, grey: np.ndarray, unwrapped_rad: np.ndarray | None = None) -> None:
        """Display an SLM grey image directly (bench resolution, values < ``levels``).

        ``unwrapped_rad`` is the branch of ``grey * 2 pi / levels`` the grey image was made
        for (the phase before wrapping), when the caller knows it; it must equal that modulo
        2 pi.
        """
        g = np.asarray(grey)
        if g.shape != (self.n_px, self.n_px):
            raise ValueError(f"grey image must have shape {(self.n_px, self.n_px)}, got {g.shape}")
        if not np.issubdtype(g.dtype, np.integer):
            raise ValueError(f"grey image must be integer, got {g.dtype}")
        if g.min() < 0 or g.max() >= self.levels:
            raise ValueError(f"grey levels must be in [0, {self.levels})")
        if unwrapped_rad is not None and np.shape(unwrapped_rad) != g.shape:
            raise ValueError(f"unwrapped_rad must have shape {g.shape}")
        self.grey[...] = g
        np.multiply(self.grey, self.grey_step_rad, out=self._panel)
        self._panel_unwrapped[...] = self._panel if unwrapped_rad is None else unwrapped_rad
        self._panel_changed()

    # -- the reachable space (fitting limit) ---------------------------------------

    @property
    def reachable_shape(self) -> tuple[int, int]:
        """Shape of the free parameters of :meth:`reachable`: an F&F command."""
        return (self.ff_px, self.ff_px)

    def command_surface(self, cmd_rad: np.ndarray) -> np.ndarray:
        """The surface (n, n) the pupil sees for an F&F command, before the flat,
        quantisation and wrapping: linear in the command (a new array)."""
        surface = self._seen(self._up @ np.asarray(cmd_rad, float) @ self._up_t)
        phase: np.ndarray = self.lut_gain * surface
        return phase

    def reachable(self, params: np.ndarray) -> np.ndarray:
        """Every surface F&F can make: :meth:`command_surface` of any command."""
        return self.command_surface(params)

    def reachable_adjoint(self, surface: np.ndarray) -> np.ndarray:
        """Adjoint of :meth:`reachable`: (n, n) -> (m, m)."""
        phase: np.ndarray = self.lut_gain * (self._up_t @ self._to_panel(surface) @ self._up)
        return phase

    def reachable_gram(self, weight: np.ndarray) -> np.ndarray:
        """``R^T W R`` of :meth:`reachable` for a pupil weight: (m^2, m^2)."""
        # each pupil pixel sees one panel pixel: the weight simply moves onto the panel
        gram: np.ndarray = self.lut_gain**2 * separable_gram(self._up, self._to_panel(weight))
        return gram

    def _to_panel(self, pupil_map: np.ndarray) -> np.ndarray:
        """Adjoint of :meth:`_seen`: sums what the pupil pixels see onto the panel."""
        x = np.asarray(pupil_map, float)
        if self._seen_index is None:
            return x
        return np.bincount(self._seen_index, weights=x.ravel(), minlength=x.size).reshape(x.shape)

    def reset(self) -> None:
        """Zero command: only the flat map and the offset (quantised) on the SLM."""
        np.copyto(self._requested, self._flat_and_offset)
        self._set_from_requested()


def dm_geometry(n_actuators: int, coupling: float) -> tuple[np.ndarray, float]:
    """Actuator positions (1-D, in D; pitch D / (n - 1), spanning the pupil) and the
    Gaussian influence sigma (in D) that gives ``coupling`` at one pitch."""
    pitch = 1.0 / (n_actuators - 1)
    positions = (np.arange(n_actuators) - (n_actuators - 1) / 2) * pitch
    return positions, pitch / np.sqrt(-2.0 * np.log(coupling))


def _gaussian_influence(n_px: int, positions_d: np.ndarray, sigma_d: float) -> np.ndarray:
    """(n_px, n_actuators) 1-D Gaussian influences at the pupil-grid pixel centres."""
    x = grid_coordinates(n_px)
    return flush_subnormals(np.exp(-0.5 * ((x[:, None] - positions_d[None, :]) / sigma_d) ** 2))


def flush_subnormals(a: np.ndarray) -> np.ndarray:
    """Set the subnormal entries of ``a`` to zero, in place; return ``a``.

    The far tails of the Gaussian influences are subnormal: they change no sum they enter,
    yet make every product with them several times slower (docs/performance.md).
    """
    a[np.abs(a) < np.finfo(a.dtype).tiny] = 0.0
    return a


def separable_gram(g: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``H^T W H`` of the separable map ``V -> G V G^T`` ((n, k) ``g``, (n, n) ``weight``):
    (k^2, k^2), built without forming H."""
    k = g.shape[1]
    t = np.einsum("yx,xb,xd->ybd", weight, g, g, optimize=True)
    gram: np.ndarray = np.einsum("ya,yc,ybd->abcd", g, g, t, optimize=True).reshape(k * k, k * k)
    return gram


def spd_inverse(normal: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix (a new array).

    Cholesky then LAPACK ``potri``: a third of the work of solving against the identity,
    which the simulated DM's start-up feels (docs/performance.md).
    """
    from scipy.linalg import lapack  # only when an inverse is built (not cached on disk)

    c, info = lapack.dpotrf(normal, lower=False, clean=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (potrf info {info})")
    inverse, info = lapack.dpotri(c, lower=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"potri failed (info {info})")
    upper = np.triu(inverse)
    symmetric: np.ndarray = upper + np.triu(inverse, 1).T
    return symmetric


@lru_cache(maxsize=4)
def _fit_inverse(
    ff_px: int, weight: bytes, k: int, coupling: float, smoothness: float, regularisation: float
) -> np.ndarray:
    """Inverse of the regularised normal matrix of the weighted DM fit (cached, read-only).

    Normal matrix N = H^T W H with H the (m*m, k*k) influence matrix at the F&F pixel
    centres, built from the separable 1-D influences without forming H. Actuators the
    pupil does not constrain (corners, just outside the edge) are held smooth by a
    Laplacian penalty on the actuator grid and small by a weak Tikhonov term, both
    relative to the mean diagonal of N. Cached because benches are rebuilt often (tests,
    repeated simulations) and the inverse is the only expensive part; kept on disk too
    (:mod:`ffloop.drivers.sim.opcache`).
    """
    args = (ff_px, weight, k, coupling, smoothness, regularisation)
    key = repr((ff_px, k, coupling, smoothness, regularisation)).encode() + weight
    return load_or_build("dm-fit-inverse", key, lambda: {"inverse": _build_fit_inverse(*args)})[
        "inverse"
    ]


def _build_fit_inverse(
    ff_px: int, weight: bytes, k: int, coupling: float, smoothness: float, regularisation: float
) -> np.ndarray:
    w = np.frombuffer(weight, dtype=float).reshape(ff_px, ff_px)
    g = _gaussian_influence(ff_px, *dm_geometry(k, coupling))
    normal = separable_gram(g, w)
    scale = float(np.trace(normal)) / (k * k)
    # Laplacian L = L1 x I + I x L1 (L1 symmetric): L^T L = L1^2 x I + 2 L1 x L1 + I x L1^2.
    d1 = np.diff(np.eye(k), axis=0)
    l1 = d1.T @ d1
    l1sq, eye = l1 @ l1, np.eye(k)
    normal += scale * smoothness * (np.kron(l1sq, eye) + 2 * np.kron(l1, l1) + np.kron(eye, l1sq))
    normal[np.diag_indices_from(normal)] += scale * regularisation
    return spd_inverse(normal)


class DmCorrector:
    """Continuous-facesheet DM: 41x41 actuators, Gaussian influence functions.

    Actuators sit on a square grid of pitch D/40 spanning the pupil exactly (Fried
    geometry: actuators at the corners of 40x40 sub-apertures). The influence function is
    a Gaussian with ``coupling`` at the neighbouring actuator. A command is fitted by
    pupil-weighted, regularised least squares of the influence functions sampled at F&F
    resolution (the reconstructor is computed once), the actuator values are
    multiplied by the per-actuator gains and clipped to the stroke, and the surface is
    synthesised on the bench grid.

    Parameters
    ----------
    n_px : bench grid size
    ff_px : F&F command grid size m
    fit_weight : (m, m) weight of the fit (default 1 on the F&F pixels whose centre is
        inside the clear disc). Use a binary mask: partial edge pixels of an anti-aliased
        pupil carry commands that drop to zero and would drag the edge down.
    n_actuators : actuators across (41)
    coupling : influence at one pitch (0.15)
    gain_error_rms : RMS fractional actuator gain error (0: perfect gains)
    rng : Generator for the gain errors (needed when ``gain_error_rms > 0``)
    stroke_rad : optional clip of each actuator value to +-stroke_rad
    smoothness : weight of the actuator-grid Laplacian penalty (relative to the mean
        diagonal of the normal matrix): extrapolates smoothly beyond the fitted pupil
    regularisation : Tikhonov weight (same scale)
    registration : where the actuator grid really sits on the pupil (default: where the fit
        assumes it); the fit keeps the assumed registration, the surface follows the true one
    """

    def __init__(
        self,
        n_px: int,
        ff_px: int = 48,
        fit_weight: np.ndarray | None = None,
        n_actuators: int = DM_ACTUATORS,
        coupling: float = DM_COUPLING,
        gain_error_rms: float = 0.0,
        rng: np.random.Generator | None = None,
        stroke_rad: float | None = None,
        smoothness: float = 1e-2,
        regularisation: float = 1e-6,
        registration: Registration | None = None,
    ):
        if not 0.0 < coupling < 1.0:
            raise ValueError(f"coupling must be in (0, 1), got {coupling}")
        if gain_error_rms < 0:
            raise ValueError(f"gain_error_rms must be >= 0, got {gain_error_rms}")
        if stroke_rad is not None and not stroke_rad > 0:
            raise ValueError(f"stroke_rad must be > 0, got {stroke_rad}")
        self.n_px = n_px
        self.ff_px = ff_px
        self.n_actuators = k = n_actuators
        self.pitch_d = 1.0 / (n_actuators - 1)
        self.coupling = coupling
        self.stroke_rad = stroke_rad
        self.actuator_positions_d, self.sigma_d = dm_geometry(k, coupling)
        # Separable influence functions: surface = G @ V @ G.T.
        self._g_bench = self._influence_1d(n_px)  # (n, k)
        self._g_bench_t = self._g_bench.T.copy()
        self._g_ff = self._influence_1d(ff_px)  # (m, k)
        self._g_ff_t = self._g_ff.T.copy()
        # Misregistered: the influences where the pupil really sees them, (pixels, k^2)
        # sparse matrices on the bench and the F&F grids (not separable once rotated).
        self.registration = Registration() if registration is None else registration
        self._h_bench: sp.csr_matrix | None = None
        self._h_ff: sp.csr_matrix | None = None
        if not self.registration.is_identity:
            reg, pos, sigma = self.registration, self.actuator_positions_d, self.sigma_d
            self._h_bench = registered_influence(*reg.source_coordinates(n_px, ff_px), pos, sigma)
            self._h_ff = registered_influence(*reg.source_coordinates(ff_px, ff_px), pos, sigma)

        w = (
            (clear_pupil(ff_px) >= 0.5) * 1.0
            if fit_weight is None
            else np.asarray(fit_weight, float)
        )
        if w.shape != (ff_px, ff_px):
            raise ValueError(f"fit_weight must have shape {(ff_px, ff_px)}")
        self.fit_weight = w
        w_bytes = np.ascontiguousarray(w, dtype=float).tobytes()
        # The fit inverse (k^2 x k^2, 22 MB for 41x41, from the disk cache or slow to build)
        # is read at the first fit: SAXO sets the actuators directly and never fits.
        self._fit_key = (ff_px, w_bytes, k, coupling, smoothness, regularisation)
        self._inverse: np.ndarray | None = None
        self._weighted = np.empty((ff_px, ff_px))
        self._rhs_mk = np.empty((ff_px, k))
        self._rhs = np.empty((k, k))
        self._fitted = np.empty(k * k)

        if gain_error_rms > 0:
            if rng is None:
                raise ValueError("gain errors need a numpy Generator")
            self.gains = 1.0 + gain_error_rms * rng.standard_normal((k, k))
        else:
            self.gains = np.ones((k, k))
        self.requested_actuators_rad = np.zeros((k, k))  # fitted, before gains and clipping
        self.actuators_rad = np.zeros((k, k))  # what the DM really does
        self._surface = np.zeros((n_px, n_px))
        self.surface_version = 0  # bumped on every change of the surface (see SlmCorrector)
        self._tmp_nk = np.empty((n_px, k))
        self._tmp_mk = np.empty((ff_px, k))
        self.n_clipped = 0

    def _influence_1d(self, n: int) -> np.ndarray:
        return _gaussian_influence(n, self.actuator_positions_d, self.sigma_d)

    @property
    def _reconstructor(self) -> np.ndarray:
        """The inverse of the fit's normal matrix (k^2, k^2), read or built on first use."""
        if self._inverse is None:
            self._inverse = _fit_inverse(*self._fit_key)
        return self._inverse

    @property
    def surface_rad(self) -> np.ndarray:
        """DM phase on the bench grid (rad at the bench wavelength)."""
        return self._surface

    @property
    def surface_unwrapped_rad(self) -> np.ndarray:
        """Same as :attr:`surface_rad`: a DM does not wrap."""
        return self._surface

    def fit(self, cmd_rad: np.ndarray) -> np.ndarray:
        """Least-squares actuator values (k, k) for an (m, m) command (no gains, no clip).

        Returns an internal buffer, valid until the next call.
        """
        cmd = _check_command(cmd_rad, self.ff_px)
        # H^T W c, separably: G^T (w * C) G.
        np.multiply(self.fit_weight, cmd, out=self._weighted)
        np.matmul(self._weighted, self._g_ff, out=self._rhs_mk)
        np.matmul(self._g_ff_t, self._rhs_mk, out=self._rhs)
        np.matmul(self._reconstructor, self._rhs.ravel(), out=self._fitted)
        return self._fitted.reshape(self.n_actuators, self.n_actuators)

    def set_actuators(self, actuators_rad: np.ndarray) -> np.ndarray:
        """Drive the actuators directly (before gains and clip); return the F&F-res surface."""
        v = np.asarray(actuators_rad, dtype=float)
        if v.shape != (self.n_actuators, self.n_actuators):
            raise ValueError(f"actuators must have shape {(self.n_actuators,) * 2}")
        self.requested_actuators_rad[...] = v
        np.multiply(v, self.gains, out=self.actuators_rad)
        if self.stroke_rad is not None:
            self.n_clipped = int((np.abs(self.actuators_rad) > self.stroke_rad).sum())
            np.clip(self.actuators_rad, -self.stroke_rad, self.stroke_rad, out=self.actuators_rad)
        self._synthesise(self.actuators_rad, self._surface)
        self.surface_version += 1
        return self.ff_surface(self.actuators_rad)

    def _synthesise(self, actuators_rad: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The bench-grid surface the pupil sees for actuator values (after gains)."""
        if self._h_bench is None:
            np.matmul(self._g_bench, actuators_rad, out=self._tmp_nk)
            return np.matmul(self._tmp_nk, self._g_bench_t, out=out)
        out.reshape(-1)[...] = self._h_bench @ actuators_rad.ravel()
        return out

    def ff_surface(self, actuators_rad: np.ndarray) -> np.ndarray:
        """The surface the pupil sees at the F&F pixel centres for actuator values (after
        gains and clipping): (m, m), a new array."""
        v = np.asarray(actuators_rad, dtype=float)
        if self._h_ff is None:
            np.matmul(self._g_ff, v, out=self._tmp_mk)
            field: np.ndarray = self._tmp_mk @ self._g_ff_t
            return field
        field = (self._h_ff @ v.ravel()).reshape(self.ff_px, self.ff_px)
        return field

    # -- the reachable space (fitting limit) ---------------------------------------

    @property
    def reachable_shape(self) -> tuple[int, int]:
        """Shape of the free parameters of :meth:`reachable`: the actuator values."""
        return (self.n_actuators, self.n_actuators)

    def reachable(self, params: np.ndarray) -> np.ndarray:
        """Every surface the DM can make: that of any actuator values (a new array)."""
        return self._synthesise(np.asarray(params, float), np.empty((self.n_px, self.n_px)))

    def reachable_adjoint(self, surface: np.ndarray) -> np.ndarray:
        """Adjoint of :meth:`reachable`: (n, n) -> (k, k)."""
        x = np.asarray(surface, float)
        if self._h_bench is None:
            bench: np.ndarray = self._g_bench_t @ x @ self._g_bench
            return bench
        bench = (self._h_bench.T @ x.ravel()).reshape(self.reachable_shape)
        return bench

    def reachable_gram(self, weight: np.ndarray) -> np.ndarray:
        """``R^T W R`` of :meth:`reachable` for a pupil weight: (k^2, k^2)."""
        w = np.asarray(weight, float)
        if self._h_bench is None:
            return separable_gram(self._g_bench, w)
        h = self._h_bench
        gram: np.ndarray = (h.T @ h.multiply(w.reshape(-1, 1)).tocsr()).toarray()
        return gram

    def command_surface(self, cmd_rad: np.ndarray) -> np.ndarray:
        """The surface (n, n) the pupil sees for an F&F command: fit, gains, no stroke clip
        (a new array)."""
        return self.reachable(self.fit(cmd_rad) * self.gains)

    def apply(self, cmd_rad: np.ndarray) -> np.ndarray:
        """Fit and apply an F&F command; return the DM surface sampled at F&F resolution.

        Parameters
        ----------
        cmd_rad : (m, m) phase command in rad at the bench wavelength

        Returns
        -------
        (m, m) array (new): the DM surface at the F&F pixel centres, fitting error, gain
        errors and stroke clipping included.
        """
        return self.set_actuators(self.fit(cmd_rad))

    def reset(self) -> None:
        """All actuators to zero (flat DM)."""
        self.set_actuators(np.zeros((self.n_actuators, self.n_actuators)))
