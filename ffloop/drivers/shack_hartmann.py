"""The SAXO Shack-Hartmann model: F&F phase map -> Shack-Hartmann slopes, and back.

:class:`ShackHartmannModel` is pure (numpy/scipy, no device). It models a 40x40 lenslet array
over the pupil:

* valid subapertures are those whose illuminated fraction (annulus of the telescope pupil with
  its central obscuration, supersampled 16x16 per subaperture) reaches
  ``illumination_threshold``, or an explicit ``valid_mask`` (the RTC's own list);
* the slope of a subaperture is its mean phase gradient, computed exactly as
  ``(1/p^2) * integral over the edges`` of the bilinear interpolant of the F&F map (linear
  extrapolation by half a pixel at the pupil edge, Gauss-Legendre along each edge), so the
  model is one sparse matrix built once;
* gradients (rad per F&F pixel) become angles of arrival with the wavelength of the phase map
  (``wavelength_nm``, the F&F wavelength: the SH is achromatic), the telescope diameter
  (8 m across the N F&F pixels) and the SH detector pixel scale, then detector pixels:
  ``slope_px = grad * lambda * N / (2 pi D) / (pixel_scale_arcsec_per_px * pi/648000)``;
* a truncated least-squares reconstructor (eigenmodes of ``G^T G`` above ``rcond``) maps
  slopes back to the phase they represent, piston and unseen modes removed:
  ``project(phase) = reconstruct(slopes(phase))`` is an orthogonal projection. The operators
  depend on geometry only and are cached, so several models of one geometry share them; the
  reconstructor (one eigendecomposition, about a second) is built on first use, which for
  :class:`SaxoActuator` is the flat applied by ``open()``.

Slopes are ordered ``(2, n_valid)``: row 0 holds x slopes (towards increasing column), row 1
y slopes (increasing row); valid subapertures in row-major order of the 40x40 grid.
``rotation_deg``/``flip_x``/``flip_y`` register the lenslet grid on the F&F pupil (flip first,
then rotate; positive turns +x towards +y).
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from pydantic import Field

from ffloop.drivers._limits import limited_product
from ffloop.drivers._validate import as_bool, as_int, as_real, positive
from ffloop.drivers.errors import CommandRejected
from ffloop.drivers.options import INF, DriverOptions, LimitPolicy

__all__ = ["ARCSEC_PER_RAD", "ShackHartmannModel", "ShackHartmannOptions", "mask_digest"]

ARCSEC_PER_RAD = 648000.0 / math.pi
_SUPERSAMPLE = 16


def mask_digest(valid_mask: np.ndarray) -> str:
    """SHA-256 (hex) of ``np.packbits`` of the row-major boolean valid-subaperture mask."""
    return hashlib.sha256(
        np.packbits(np.asarray(valid_mask, dtype=bool).ravel()).tobytes()
    ).hexdigest()


class ShackHartmannModel:
    """Phase map <-> Shack-Hartmann slopes (see the module docstring).

    Parameters
    ----------
    n_pupil : int
        F&F pupil resolution N (the map spans the telescope diameter).
    n_subap : int
        Subapertures across the pupil (40 for SAXO).
    wavelength_nm : float
        Wavelength at which the phase maps are expressed (the F&F wavelength).
    pixel_scale_arcsec_per_px : float
        SH detector pixel scale.
    telescope_diameter_m : float
        Pupil diameter (8 m).
    obscuration : float
        Central obscuration as a fraction of the diameter (0.14 for the VLT).
    illumination_threshold : float
        Minimum illuminated fraction of a valid subaperture.
    valid_mask : array of bool (n_subap, n_subap), optional
        Valid subapertures as the RTC defines them; overrides the illumination rule.
    rotation_deg, flip_x, flip_y
        Registration of the lenslet grid on the F&F pupil.
    max_slope_px : float
        Largest ``|slope|`` the RTC accepts, in SH pixels (``inf`` for none).
    rcond : float
        Phase modes whose eigenvalue in ``G^T G`` is below ``rcond`` times the mean eigenvalue
        are not reproduced (truncated least squares, so ``project`` is idempotent).
    n_quad : int
        Gauss-Legendre points per subaperture edge.
    """

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        n_subap: int = 40,
        wavelength_nm: float = 1536.0,
        pixel_scale_arcsec_per_px: float,
        telescope_diameter_m: float = 8.0,
        obscuration: float = 0.14,
        illumination_threshold: float = 0.5,
        valid_mask: np.ndarray | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        max_slope_px: float = float("inf"),
        rcond: float = 1e-9,
        n_quad: int = 6,
    ) -> None:
        self.n_pupil = as_int("n_pupil", n_pupil, minimum=2)
        self.n_subap = as_int("n_subap", n_subap, minimum=1)
        self.wavelength_nm = positive("wavelength_nm", wavelength_nm)
        self.pixel_scale_arcsec_per_px = positive(
            "pixel_scale_arcsec_per_px", pixel_scale_arcsec_per_px
        )
        self.telescope_diameter_m = positive("telescope_diameter_m", telescope_diameter_m)
        self.obscuration = as_real("obscuration", obscuration)
        if not 0.0 <= self.obscuration < 1.0:
            raise ValueError(f"obscuration must be in [0, 1), got {obscuration}")
        self.illumination_threshold = as_real("illumination_threshold", illumination_threshold)
        if not 0.0 < self.illumination_threshold <= 1.0:
            raise ValueError(
                f"illumination_threshold must be in (0, 1], got {illumination_threshold}"
            )
        self.rotation_deg = as_real("rotation_deg", rotation_deg)
        self.flip_x = as_bool("flip_x", flip_x)
        self.flip_y = as_bool("flip_y", flip_y)
        self.max_slope_px = positive("max_slope_px", max_slope_px, allow_inf=True)
        self.rcond = positive("rcond", rcond)
        self._n_quad = as_int("n_quad", n_quad, minimum=1)
        self.illumination = self._illumination()
        if valid_mask is None:
            mask = self.illumination >= self.illumination_threshold
        else:
            mask = np.asarray(valid_mask)
            if mask.shape != (self.n_subap, self.n_subap):
                raise ValueError(
                    f"valid_mask must be ({self.n_subap}, {self.n_subap}), got {mask.shape}"
                )
            mask = mask.astype(bool)
        if not mask.any():
            raise ValueError("no valid subaperture")
        self.valid_mask = mask
        self.valid_mask.setflags(write=False)
        self.n_valid = int(mask.sum())
        # rad per F&F pixel -> SH detector pixels
        self.px_per_rad_per_pixel = (
            self.wavelength_nm
            * 1e-9
            * self.n_pupil
            / (2.0 * math.pi * self.telescope_diameter_m)
            * ARCSEC_PER_RAD
            / self.pixel_scale_arcsec_per_px
        )
        self._key: _GeometryKey = (
            self.n_pupil,
            self.n_subap,
            np.packbits(mask.ravel()).tobytes(),
            self.rotation_deg,
            self.flip_x,
            self.flip_y,
            self._n_quad,
        )
        self._gradient = _gradient_for(self._key)
        self._reconstructor: _Reconstructor | None = None

    def _recon(self) -> _Reconstructor:
        """The reconstructor, built on first use (one eigendecomposition per geometry)."""
        if self._reconstructor is None:
            self._reconstructor = _reconstructor_for(self._key, self.rcond)
        return self._reconstructor

    @property
    def pitch_px(self) -> float:
        """Subaperture pitch in F&F pixels."""
        return self.n_pupil / self.n_subap

    @property
    def n_modes(self) -> int:
        """Number of phase modes the reconstructor reproduces."""
        return int(self._recon().inverse_eigenvalues.size)

    def _illumination(self) -> np.ndarray:
        n, pitch = self.n_subap, self.n_pupil / self.n_subap
        offsets = (np.arange(_SUPERSAMPLE) + 0.5) / _SUPERSAMPLE
        edges = -self.n_pupil / 2.0 + np.arange(n) * pitch
        coords = (edges[:, None] + offsets[None, :] * pitch).ravel()  # (n * S,)
        yy, xx = np.meshgrid(coords, coords, indexing="ij")
        radius = np.hypot(xx, yy)
        outer = self.n_pupil / 2.0
        lit = (radius <= outer) & (radius >= self.obscuration * outer)
        illumination: np.ndarray = lit.reshape(n, _SUPERSAMPLE, n, _SUPERSAMPLE).mean(axis=(1, 3))
        return illumination

    # ------------------------------------------------------------------ public
    @property
    def gradient_matrix(self) -> sp.csr_matrix:
        """``(2 n_valid, N*N)`` sparse operator: phase (rad) -> gradient (rad per F&F pixel)."""
        return self._gradient

    @property
    def mask_sha256(self) -> str:
        return mask_digest(self.valid_mask)

    def slopes(self, phase_rad: np.ndarray) -> np.ndarray:
        """``(2, n_valid)`` slopes in SH detector pixels for an ``(N, N)`` phase map."""
        phase = self._checked(phase_rad)
        gradient = self._gradient @ phase.ravel()
        slopes: np.ndarray = (gradient * self.px_per_rad_per_pixel).reshape(2, self.n_valid)
        return slopes

    def reconstruct(self, slopes_px: np.ndarray) -> np.ndarray:
        """Least-squares ``(N, N)`` phase (rad) for ``(2, n_valid)`` slopes in pixels."""
        slopes = np.asarray(slopes_px, dtype=np.float64)
        if slopes.shape != (2, self.n_valid):
            raise ValueError(f"slopes must have shape (2, {self.n_valid}), got {slopes.shape}")
        ops = self._recon()
        gradient = slopes.ravel() / self.px_per_rad_per_pixel
        phase = np.zeros(self.n_pupil * self.n_pupil)
        phase[ops.used] = ops.pseudo_inverse @ (ops.reduced_t @ gradient)
        return phase.reshape(self.n_pupil, self.n_pupil)

    def project(self, phase_rad: np.ndarray) -> np.ndarray:
        """The part of ``phase_rad`` the SH (and hence SAXO) can reproduce."""
        return self.reconstruct(self.slopes(phase_rad))

    def offsets_into(self, phase_rad: np.ndarray, policy: LimitPolicy, out: np.ndarray) -> bool:
        """The slope offsets SAXO receives for an ``(N, N)`` phase map, into
        ``out`` ((2, n_valid), float32): :meth:`slopes`, then ``max_slope_px`` clipped
        (returns ``True``) or refused (``CommandRejected``, ``out`` unchanged), in one
        compiled pass (the per-command path: see :mod:`ffloop.drivers._limits`)."""
        phase = self._checked(phase_rad)
        g = self._gradient
        peak = limited_product(
            g.indptr,
            g.indices,
            g.data,
            self.px_per_rad_per_pixel,
            phase.reshape(-1),
            self.max_slope_px,
            policy != "refuse",
            out.reshape(-1),
        )
        if peak <= self.max_slope_px:
            return False
        if policy == "refuse":
            raise CommandRejected(
                f"max |slope| = {peak:.4g} px exceeds max_slope_px {self.max_slope_px}"
            )
        return True

    def _checked(self, phase_rad: np.ndarray) -> np.ndarray:
        phase = np.asarray(phase_rad, dtype=np.float64)
        if phase.shape != (self.n_pupil, self.n_pupil):
            raise ValueError(f"phase has shape {phase.shape}, expected {(self.n_pupil,) * 2}")
        return phase


_GeometryKey = tuple[int, int, bytes, float, bool, bool, int]


@functools.lru_cache(maxsize=16)
def _gradient_for(key: _GeometryKey) -> sp.csr_matrix:
    n_pupil, n_subap, packed_mask, rotation_deg, flip_x, flip_y, n_quad = key
    bits = np.unpackbits(np.frombuffer(packed_mask, dtype=np.uint8), count=n_subap * n_subap)
    mask = bits.reshape(n_subap, n_subap).astype(bool)
    return _gradient_matrix(n_pupil, n_subap, mask, rotation_deg, flip_x, flip_y, n_quad)


@dataclass(frozen=True, slots=True, eq=False)
class _Reconstructor:
    used: np.ndarray  # pixels the gradient touches
    reduced_t: sp.csr_matrix  # transpose of the gradient restricted to the used pixels
    modes: np.ndarray  # (n_used, k) eigenvectors of G^T G that are kept
    inverse_eigenvalues: np.ndarray  # (k,)
    # modes diag(inverse_eigenvalues) modes^T: one product per command instead of two. Not
    # float32: the small kept eigenvalues amplify its rounding to 1e-3 of the slopes.
    pseudo_inverse: np.ndarray  # (n_used, n_used)


@functools.lru_cache(maxsize=8)
def _reconstructor_for(key: _GeometryKey, rcond: float) -> _Reconstructor:
    # One dense eigendecomposition (slow: docs/performance.md): cached per geometry
    gradient = _gradient_for(key)
    used = np.flatnonzero(np.asarray(abs(gradient).sum(axis=0)).ravel() > 0)
    reduced = gradient[:, used]
    eigenvalues, eigenvectors = np.linalg.eigh((reduced.T @ reduced).toarray())
    keep = eigenvalues > rcond * eigenvalues.mean()
    modes = np.ascontiguousarray(eigenvectors[:, keep])
    inverse = 1.0 / eigenvalues[keep]
    pseudo_inverse = (modes * inverse) @ modes.T
    for array in (used, modes, inverse, pseudo_inverse):
        array.setflags(write=False)
    return _Reconstructor(used, reduced.T.tocsr(), modes, inverse, pseudo_inverse)


def _gradient_matrix(
    n: int,
    n_subap: int,
    mask: np.ndarray,
    rotation_deg: float,
    flip_x: bool,
    flip_y: bool,
    n_quad: int,
) -> sp.csr_matrix:
    """Sparse ``(2 n_valid, N*N)`` matrix: phase (rad) -> mean gradient (rad per F&F px).

    The mean x gradient over a subaperture is the integral of the phase along its right edge
    minus its left edge, over its area (and likewise in y); the phase between samples is the
    bilinear interpolant of the F&F map.
    """
    pitch = n / n_subap
    rows_valid, cols_valid = np.nonzero(mask)
    nv = rows_valid.size
    x0 = -n / 2.0 + cols_valid * pitch
    y0 = -n / 2.0 + rows_valid * pitch
    nodes, weights = np.polynomial.legendre.leggauss(n_quad)
    t = (nodes + 1.0) / 2.0  # on [0, 1]
    w = weights / 2.0  # sums to 1
    along = y0[:, None] + t[None, :] * pitch  # (nv, q): points along a vertical edge
    across = x0[:, None] + t[None, :] * pitch  # points along a horizontal edge
    geometry = (n, rotation_deg, flip_x, flip_y)
    right = _bilinear(np.broadcast_to(x0[:, None] + pitch, along.shape), along, *geometry)
    left = _bilinear(np.broadcast_to(x0[:, None], along.shape), along, *geometry)
    bottom = _bilinear(across, np.broadcast_to(y0[:, None] + pitch, across.shape), *geometry)
    top = _bilinear(across, np.broadcast_to(y0[:, None], across.shape), *geometry)
    rows, cols, vals = [], [], []
    for slope_offset, plus, minus in ((0, right, left), (nv, bottom, top)):
        for (index, value), sign in ((plus, 1.0), (minus, -1.0)):
            row = np.broadcast_to((slope_offset + np.arange(nv))[:, None, None], index.shape)
            rows.append(row.ravel())
            cols.append(index.ravel())
            vals.append((value * (sign * w[None, :, None] / pitch)).ravel())
    matrix = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(2 * nv, n * n),
    ).tocsr()
    matrix.sum_duplicates()
    matrix.eliminate_zeros()
    return matrix


def _bilinear(
    x: np.ndarray, y: np.ndarray, n: int, rotation_deg: float, flip_x: bool, flip_y: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices and weights ``(..., 4)`` of the bilinear interpolant at SH-frame points.

    SH-frame coordinates are centred F&F pixels; flips then the rotation register them on the
    F&F map. Cells are clamped to the grid, so points half a pixel beyond the outer samples
    are extrapolated linearly.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if flip_x:
        x = -x
    if flip_y:
        y = -y
    theta = math.radians(rotation_deg)
    cos, sin = math.cos(theta), math.sin(theta)
    centre = (n - 1) / 2.0
    col = x * cos - y * sin + centre
    row = x * sin + y * cos + centre
    i0 = np.clip(np.floor(row), 0, n - 2).astype(np.intp)
    j0 = np.clip(np.floor(col), 0, n - 2).astype(np.intp)
    ty = row - i0
    tx = col - j0
    index = np.stack(
        [i0 * n + j0, i0 * n + j0 + 1, (i0 + 1) * n + j0, (i0 + 1) * n + j0 + 1], axis=-1
    )
    value = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], axis=-1)
    return index, value


class ShackHartmannOptions(DriverOptions):
    """The SAXO Shack-Hartmann geometry (:class:`ShackHartmannModel`)."""

    n_subap: int = Field(40, ge=1)
    telescope_diameter_m: float = Field(8.0, gt=0)
    obscuration: float = Field(0.14, ge=0, lt=1)
    illumination_threshold: float = Field(0.5, gt=0, le=1)
    valid_mask_path: str | None = None
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    max_slope_px: float = Field(INF, gt=0)
