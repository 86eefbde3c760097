"""The camera image in F&F's frame: orientation, the pixel pairs the fields use, recentring.

Made once per engine from the geometry; the per-frame parts (:class:`SubPixelShift`,
:func:`centroid`) write into buffers they are handed.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SubPixelShift",
    "WindowedCentroid",
    "cell_slots",
    "corner_runs",
    "focal_slots",
    "orientation_index",
]


def orientation_index(shape: tuple[int, int], ops: tuple[str, ...]) -> np.ndarray:
    """Flat gather index applying flips/transposes in order: ``img.ravel()[idx]``."""
    idx = np.arange(shape[0] * shape[1]).reshape(shape)
    for op in ops:
        idx = {"flip_x": idx[:, ::-1], "flip_y": idx[::-1, :], "transpose": idx.T}[op]
    return np.ascontiguousarray(idx).ravel()


def focal_slots(reflect: np.ndarray, fov: int) -> tuple[np.ndarray, np.ndarray]:
    """The focal pixels F&F computes its fields on, one slot per point-reflection pair
    (k < r = reflect[k]) and then one per self-symmetric pixel: (k, r) per slot.

    On an even grid the first row and column have no mirror pixel: their even/odd split
    is meaningless, so they carry no wavefront information and get no slot.
    """
    k = np.arange(fov * fov)
    informative = np.ones(fov * fov, dtype=bool)
    if fov % 2 == 0:
        iy, ix = np.divmod(k, fov)
        informative = (iy > 0) & (ix > 0)
    keep = informative & informative[reflect]
    pairs, selves = keep & (k < reflect), keep & (k == reflect)
    ks = np.concatenate([k[pairs], k[selves]])
    return ks, reflect[ks]


def cell_slots(reflect: np.ndarray, fov: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`focal_slots`' pixels by distance cell (|u_y|, |u_x|), each pair's pixel k
    on the side kernels.fields_cells takes (the pupil-plane step lays its slots out by
    cell, each read with its half's signs instead of its own).

    With na distances per axis and the cell q = |u_y| na + |u_x|: first one pair per cell
    q = 1 .. na^2 - 1, its pixel k at (+|u_y|, +|u_x|) from the axis; then the second pair
    of each cell off both axes, k at (+|u_y|, -|u_x|), row by row (|u_y|, |u_x| >= 1);
    then the axis pixel. Every slot's k then has the signs (+, +) or (+, -).
    """
    c, na = fov // 2, (fov + 1) // 2
    u = np.arange(na)
    uy, ux = np.divmod(np.arange(1, na * na), na)
    first = (c + uy) * fov + (c + ux)
    second = ((c + u[1:, None]) * fov + (c - u[None, 1:])).ravel()
    ks = np.concatenate([first, second, [c * fov + c]])
    return ks, reflect[ks]


def corner_runs(pairs: np.ndarray) -> np.ndarray:
    """Neighbour pairs (n, 2) of camera indices, all the same distance apart, as runs
    (n_runs, 3) [start, length, offset]: the pairs (start + t, start + t + offset),
    t < length. The noise estimate then reads the image along contiguous runs (it
    vectorises) instead of through an index per pixel."""
    lo = np.sort(pairs.min(axis=1))
    offsets = np.unique(np.abs(pairs[:, 1] - pairs[:, 0]))
    if lo.size == 0:
        return np.zeros((0, 3), np.int32)
    if offsets.size != 1:
        raise ValueError("corner pairs must all be the same distance apart")
    starts = np.split(lo, np.flatnonzero(np.diff(lo) != 1) + 1)
    return np.array([[r[0], r.size, offsets[0]] for r in starts], dtype=np.int32)


class WindowedCentroid:
    """The shift that moves an image onto a reference, in pixels (y, x), by their centroids
    inside a disc about the axis.

    The disc is the part of the image the caller trusts: at low S/N the core, where the
    light is well above the noise (over the whole field the centroid would carry as much
    pixel noise as a frame's jitter); at high S/N the whole field, whose centroid is the
    pupil's mean tilt (a core's also moves with the segments' differential tilts). Every
    pixel inside counts, negative ones too: clipping the noise would pull the centroid to
    the disc's centre. A fixed disc reads a shift short; the shortfall is measured once per
    disc on the reference, by moving it, and divided out.
    """

    MAX_SHIFT_PX = 3.0  # beyond it the centroid is not of the image's core
    STEP_PX = 0.5  # discs are taken in steps of this radius (each measured once)

    def __init__(self, reference: np.ndarray, radius_px: np.ndarray, shift: SubPixelShift):
        n = reference.shape[0]
        self._reference = reference
        self._radius_px = radius_px
        self._shift = shift
        self._index = np.arange(n, dtype=float)
        self._work = np.empty((n, n))
        self._discs: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _disc(self, radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = round(radius_px / self.STEP_PX)
        disc = self._discs.get(key)
        if disc is None:
            n = self._reference.shape[0]
            window = (self._radius_px <= key * self.STEP_PX).astype(float)
            centre = self._centroid(self._reference, window)
            probe = 0.25
            moved = self._shift.move(self._reference, probe, probe, np.empty((n, n)))
            gain = (self._centroid(moved, window) - centre) / probe
            disc = self._discs[key] = (window, centre, gain)
        return disc

    def _centroid(self, image: np.ndarray, window: np.ndarray) -> np.ndarray:
        w = np.multiply(image, window, out=self._work)
        total = float(w.sum())
        if not total > 0.0:
            return np.full(2, np.nan)
        c: np.ndarray = np.array([self._index @ w.sum(axis=1), self._index @ w.sum(axis=0)])
        c /= total
        return c

    def offset(
        self, image: np.ndarray, radius_px: float, fallback_px: float | None = None
    ) -> tuple[float, float]:
        """The shift onto the reference by the centroids inside ``radius_px`` of the axis.
        An image whose core is not there (the shift would exceed ``MAX_SHIFT_PX``) is read
        again inside ``fallback_px`` when given, whatever the shift then; (0, 0) when that
        fails too, or for an image without light inside."""
        window, centre, gain = self._disc(radius_px)
        dy, dx = (centre - self._centroid(image, window)) / gain
        if abs(dy) <= self.MAX_SHIFT_PX and abs(dx) <= self.MAX_SHIFT_PX:
            return float(dy), float(dx)
        if fallback_px is not None:
            window, centre, gain = self._disc(fallback_px)
            dy, dx = (centre - self._centroid(image, window)) / gain
            if np.isfinite(dy) and np.isfinite(dx):
                return float(dy), float(dx)
        return 0.0, 0.0


class SubPixelShift:
    """:func:`ffloop.optics.fourier.shift_matrix` for a new shift each frame. S(s) =
    Re(F^-1 diag(exp(-2 pi i k s)) F) is circulant, S[m, j] = c[(m - j) mod n] with c the
    real part of the inverse transform of the phase ramp: one transform of n points a
    frame instead of a product of n x n complex matrices."""

    def __init__(self, n: int):
        self._k = np.fft.fftfreq(n)
        self._phase = np.empty(n, dtype=complex)
        self._inverse = np.fft.ifft(np.eye(n), axis=0)  # a product: n = 32 is below FFT's overhead
        self._kernel = np.empty(n, dtype=complex)
        i = np.arange(n)
        self._circulant = (i[:, None] - i[None, :]) % n
        self._sy, self._sx, self._work = (np.empty((n, n)) for _ in range(3))

    def into(self, shift_px: float, out: np.ndarray) -> np.ndarray:
        np.exp(-2j * np.pi * shift_px * self._k, out=self._phase)
        np.matmul(self._inverse, self._phase, out=self._kernel)
        np.take(self._kernel.real, self._circulant, out=out)
        return out

    def move(self, image: np.ndarray, dy: float, dx: float, out: np.ndarray) -> np.ndarray:
        """``image`` (n, n) shifted by (dy, dx) pixels into ``out``: S(dy) image S(dx)^T."""
        sy, sx = self.into(dy, self._sy), self.into(dx, self._sx)
        return np.matmul(np.matmul(sy, image, out=self._work), sx.T, out=out)
