"""SAXO reference-slope offsets: F&F phase map -> Shack-Hartmann slopes -> SAXO RTC.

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

:class:`SaxoActuator` sends float32 offsets to the instrument RTC gateway (ZeroMQ REQ with a
reply, or PUSH; see ``docs/saxo-gateway.md``) or writes reference-slope FITS files. Its
``Applied.command_rad`` is the reconstruction of the float32 slopes actually sent, i.e. what
SAXO can reproduce.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Self

import msgpack
import numpy as np
import scipy.sparse as sp
import zmq
from pydantic import Field, model_validator

from ffloop.drivers._limits import limited_product
from ffloop.drivers._validate import as_bool, as_int, as_real, positive
from ffloop.drivers.actuator import Actuator, Conversion, LimitPolicy
from ffloop.drivers.errors import ActuatorError, CommandRejected
from ffloop.drivers.options import INF, ActuatorOptions, DriverOptions

__all__ = [
    "ARCSEC_PER_RAD",
    "SAXO_TOPIC",
    "WIRE_VERSION",
    "SaxoActuator",
    "ShackHartmannModel",
    "mask_digest",
]

ARCSEC_PER_RAD = 648000.0 / math.pi
SAXO_TOPIC = b"saxo.refslopes"
WIRE_VERSION = 1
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


class SaxoOptions(ShackHartmannOptions, ActuatorOptions):
    """``saxo``: reference-slope offsets to the SAXO RTC gateway or FITS files."""

    stroke_rad: float = Field(2.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.5, ge=0)
    sink: Literal["req", "push", "file"] = "req"
    endpoint: str | None = Field(None, pattern=r"^[a-z]+://.+")
    request_timeout_s: float = Field(2.0, gt=0)
    sink_dir: str | None = None
    basename: str = Field("saxo_refslopes", pattern=r"^[^/]+$")
    history: bool = False
    wavelength_nm: float = Field(1536.0, gt=0)
    pixel_scale_arcsec_per_px: float = Field(gt=0)
    rcond: float = Field(1e-9, gt=0)

    @model_validator(mode="after")
    def _sink_needs_a_target(self) -> Self:
        if self.sink in ("req", "push") and self.endpoint is None:
            raise ValueError(f"sink = {self.sink!r} needs endpoint (e.g. 'tcp://saxo-gw:5571')")
        if self.sink == "file" and self.sink_dir is None:
            raise ValueError("sink = 'file' needs sink_dir")
        return self


class SaxoActuator(Actuator):
    """Reference-slope offsets for SAXO, through the RTC gateway or FITS files.

    Parameters
    ----------
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        See :class:`~ffloop.drivers.actuator.Actuator`; ``limit_policy`` also governs ``max_slope_px``.
    sink : {"req", "push", "file"}
        ``"req"``: ZeroMQ REQ to the gateway, which replies to every command (recommended:
        ``apply`` returns only once SAXO accepted the offsets). ``"push"``: ZeroMQ PUSH, no
        reply. ``"file"``: reference-slope FITS files in ``sink_dir``.
    endpoint : str
        Gateway endpoint for ``"req"``/``"push"``, e.g. ``"tcp://saxo-gw:5571"``.
    request_timeout_s : float
        How long ``"req"`` waits for the reply (the socket is recreated after a timeout).
    sink_dir, basename, history
        File sink: ``<basename>.fits`` holds the current offsets, ``history`` also keeps
        ``<basename>_<seq:08d>.fits``.
    valid_mask_path : path, optional
        The RTC's valid-subaperture mask (``.npy``/``.fits``/text, 40x40, non-zero = valid).
    n_subap, wavelength_nm, pixel_scale_arcsec_per_px, telescope_diameter_m, obscuration,
    illumination_threshold, rotation_deg, flip_x, flip_y, max_slope_px, rcond
        See :class:`ShackHartmannModel`.
    context : zmq.Context, optional
        Context for the gateway socket (``inproc://`` needs the gateway's).
    """

    Options = SaxoOptions

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        stroke_rad: float = 2.0 * math.pi,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.5,
        sink: Literal["req", "push", "file"] = "req",
        endpoint: str | None = None,
        request_timeout_s: float = 2.0,
        sink_dir: str | os.PathLike[str] | None = None,
        basename: str = "saxo_refslopes",
        history: bool = False,
        valid_mask_path: str | os.PathLike[str] | None = None,
        n_subap: int = 40,
        wavelength_nm: float = 1536.0,
        pixel_scale_arcsec_per_px: float,
        telescope_diameter_m: float = 8.0,
        obscuration: float = 0.14,
        illumination_threshold: float = 0.5,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        max_slope_px: float = float("inf"),
        rcond: float = 1e-9,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        super().__init__(
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
        )
        valid_mask = None
        if valid_mask_path is not None:
            from ffloop.drivers._files import load_array  # astropy only when a file is read

            valid_mask = load_array(valid_mask_path) != 0
        self.model = ShackHartmannModel(
            n_pupil=n_pupil,
            n_subap=n_subap,
            wavelength_nm=wavelength_nm,
            pixel_scale_arcsec_per_px=pixel_scale_arcsec_per_px,
            telescope_diameter_m=telescope_diameter_m,
            obscuration=obscuration,
            illumination_threshold=illumination_threshold,
            valid_mask=valid_mask,
            rotation_deg=rotation_deg,
            flip_x=flip_x,
            flip_y=flip_y,
            max_slope_px=max_slope_px,
            rcond=rcond,
        )
        if sink not in ("req", "push", "file"):
            raise ValueError(f"sink must be 'req', 'push' or 'file', got {sink!r}")
        self._sink = sink
        if sink in ("req", "push") and (not isinstance(endpoint, str) or "://" not in endpoint):
            raise ValueError(f"the {sink!r} sink needs a ZeroMQ endpoint, got {endpoint!r}")
        if sink == "file" and sink_dir is None:
            raise ValueError("the file sink needs sink_dir")
        if not isinstance(basename, str) or not basename or "/" in basename:
            raise ValueError(f"basename must be a plain file name, got {basename!r}")
        self._endpoint = endpoint
        self._request_timeout_ms = math.ceil(positive("request_timeout_s", request_timeout_s) * 1e3)
        self._sink_dir = None if sink_dir is None else Path(sink_dir)
        self._basename = basename
        self._history = as_bool("history", history)
        self._context = context
        self._socket: zmq.Socket[Any] | None = None
        self._slopes32 = np.empty((2, self.model.n_valid), dtype=np.float32)
        self._sequence = 0
        self._mask_u8 = self.model.valid_mask.astype(np.uint8)

    @property
    def sink(self) -> str:
        return self._sink

    @property
    def current_path(self) -> Path | None:
        """File holding the current offsets (file sink only)."""
        if self._sink != "file" or self._sink_dir is None:
            return None
        return self._sink_dir / f"{self._basename}.fits"

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        if self._sink == "file":
            assert self._sink_dir is not None
            try:
                self._sink_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ActuatorError(f"cannot create SAXO sink directory: {exc}") from exc
            return
        self._connect()

    def _connect(self) -> None:
        context = self._context if self._context is not None else zmq.Context.instance()
        socket = context.socket(zmq.REQ if self._sink == "req" else zmq.PUSH)
        socket.setsockopt(zmq.LINGER, 0)
        if self._sink == "push":
            # fail instead of queueing when no gateway is connected
            socket.setsockopt(zmq.IMMEDIATE, 1)
            socket.setsockopt(zmq.SNDTIMEO, self._request_timeout_ms)
        try:
            socket.connect(self._endpoint)
        except zmq.ZMQError as exc:
            socket.close(linger=0)
            raise ActuatorError(f"cannot connect to SAXO gateway {self._endpoint}: {exc}") from exc
        self._socket = socket

    def _close_hw(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
        self._socket = None

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        clipped = self.model.offsets_into(command_rad, self._limit_policy, self._slopes32)
        # what SAXO makes of the offsets is worked out once they are sent (_reproduce)
        return Conversion(device=self._slopes32, applied_rad=None, clipped=clipped)

    def _reproduce(self, device_command: Any) -> tuple[np.ndarray, bool]:
        return self.model.reconstruct(device_command), False

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        slopes: np.ndarray = device_command
        if self._sink == "file":
            self._write_file(slopes, command_id)
        else:
            self._send_to_gateway(slopes, command_id)
        self._sequence += 1

    # ------------------------------------------------------------------ sinks
    def _header(self, command_id: int) -> bytes:
        header: bytes = msgpack.packb(
            {
                "v": WIRE_VERSION,
                "command_id": command_id,
                "timestamp_ns": time.time_ns(),
                "n_subap": self.model.n_subap,
                "n_valid": self.model.n_valid,
                "dtype": "<f4",
                "shape": [2, self.model.n_valid],
                "units": "px",
                "mask_sha256": self.model.mask_sha256,
            }
        )
        return header

    def _send_to_gateway(self, slopes: np.ndarray, command_id: int) -> None:
        if self._socket is None:
            self._connect()
        socket = self._socket
        assert socket is not None
        # copied into the message (copy=True): the slope buffer is reused by the next command
        parts: list[Any] = [SAXO_TOPIC, self._header(command_id), slopes.astype("<f4", copy=False)]
        if self._sink == "push":
            try:
                socket.send_multipart(parts)
            except zmq.Again:
                raise ActuatorError(
                    f"SAXO gateway {self._endpoint} is not connected or not reading"
                ) from None
            return
        try:
            socket.send_multipart(parts)
            if not socket.poll(self._request_timeout_ms):
                raise TimeoutError
            reply_parts = socket.recv_multipart()
        except (TimeoutError, zmq.ZMQError) as exc:
            # A REQ socket without its reply is stuck: recreate it for the next command.
            self._close_hw()
            raise ActuatorError(
                f"no reply from SAXO gateway {self._endpoint} within "
                f"{self._request_timeout_ms} ms" + (f" ({exc})" if str(exc) else "")
            ) from None
        self._check_reply(reply_parts, command_id)

    def _check_reply(self, parts: list[bytes], command_id: int) -> None:
        try:
            reply = msgpack.unpackb(parts[-1], raw=False, strict_map_key=True)
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise ActuatorError(f"SAXO gateway reply is not msgpack: {exc}") from None
        if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
            raise ActuatorError(f"SAXO gateway reply has no 'ok' flag: {reply!r}")
        if not reply["ok"]:
            raise CommandRejected(
                f"SAXO gateway refused command {command_id}: {reply.get('error')}"
            )
        result = reply.get("result")
        if not isinstance(result, dict) or result.get("command_id") != command_id:
            raise ActuatorError(
                f"SAXO gateway acknowledged {result!r}, expected command_id {command_id}"
            )

    def _write_file(self, slopes: np.ndarray, command_id: int) -> None:
        assert self._sink_dir is not None
        meta: dict[str, int | float | str] = {
            "CMD_ID": command_id,
            "SEQ": self._sequence,
            "NSUBAP": self.model.n_subap,
            "NVALID": self.model.n_valid,
            "WAVELEN": self.model.wavelength_nm,
            "PIXSCALE": self.model.pixel_scale_arcsec_per_px,
            "BUNIT": "pix",
            "MASKSHA": self.model.mask_sha256[:64],
        }
        from ffloop.drivers._files import (
            write_array,  # astropy (slow to import) only for the file sink
        )

        data = slopes.astype(">f4")
        extra = {"VALIDMSK": self._mask_u8}
        path = self._sink_dir / f"{self._basename}.fits"
        # durable: the RTC side may pick the file up after a crash of this host
        write_array(path, data, "fits", meta, extra_hdus=extra, durable=True)
        if self._history:
            name = f"{self._basename}_{self._sequence:08d}.fits"
            write_array(self._sink_dir / name, data, "fits", meta, extra_hdus=extra)
