"""The modal step's matrices and memory: parity low-rank factors of the projection and
synthesis, and the aligned buffers the compiled step reads them from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CACHE_LINE",
    "ModalFactors",
    "aligned_zeros",
    "fold_quadrants",
    "low_rank",
    "pack",
    "parity_factors",
]

CACHE_LINE = 64  # bytes


@dataclass(frozen=True)
class ModalFactors:
    """What :func:`ffloop.ff.modal_kernels.modal_correction` takes besides the fields."""

    proj_v: np.ndarray
    proj_y: np.ndarray
    lift: np.ndarray
    synth_e: np.ndarray
    synth_o: np.ndarray
    synth_cols: np.ndarray

    def work_size(self, n_folded: int) -> int:
        """float32 work space of modal_correction for a folded vector of ``n_folded``."""
        rows = len(self.proj_v) + len(self.proj_y) + len(self.synth_e) + len(self.synth_o)
        return n_folded + rows + 2 * len(self.synth_cols)


def low_rank(m: np.ndarray, rtol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """``m ~= left @ right`` (truncated SVD; ``left`` orthonormal columns), dropping the
    singular values below ``rtol`` times the largest: below float32 resolution."""
    u, s, vt = np.linalg.svd(m, full_matrices=False)
    rank = max(int(np.count_nonzero(s > rtol * s[0])), 1) if s.size and s[0] > 0 else 1
    return np.ascontiguousarray(u[:, :rank]), np.ascontiguousarray(s[:rank, None] * vt[:rank])


def aligned_zeros(size: int, dtype: type) -> np.ndarray:
    """Zeros whose first element starts a cache line."""
    itemsize = np.dtype(dtype).itemsize
    raw = np.zeros(size * itemsize + CACHE_LINE, dtype=np.uint8)
    start = -raw.ctypes.data % CACHE_LINE
    return raw[start : start + size * itemsize].view(dtype)


def fold_quadrants(maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pupil maps (m, n, n) folded onto a quarter by parity, flat (m, nh * nh) each:
    (ee, eo, oe, oo), e.g. eo[j, i] = sum of the four mirror pixels of (j, i), signed by
    their side along x (even along y, odd along x). An odd grid's centre row and column
    are their own mirrors and count once. Against the quarter maps
    modal_kernels.pupil_quadrants writes, the sum over the pupil is then one dot product
    per block."""
    n = maps.shape[-1]
    nh = (n + 1) // 2
    lo = np.arange(nh)
    own = (n - 1 - lo == lo)[:, None]  # 1 on an odd grid's centre
    rows, mirror = maps[:, lo], maps[:, n - 1 - lo]
    even_y, odd_y = rows + np.where(own, 0.0, mirror), rows - mirror
    folds = []
    for part in (even_y, odd_y):
        cols, mirror_cols = part[..., lo], part[..., n - 1 - lo]
        folds.append((cols + np.where(own.T, 0.0, mirror_cols), cols - mirror_cols))
    (ee, eo), (oe, oo) = folds
    m = maps.shape[0]
    return tuple(np.ascontiguousarray(b.reshape(m, -1)) for b in (ee, eo, oe, oo))  # type: ignore[return-value]


def parity_factors(proj_v: np.ndarray, proj_y: np.ndarray, synth: np.ndarray) -> ModalFactors:
    """Factor the projection and synthesis matrices by parity, for modal_kernels.modal_correction (a
    :class:`ModalFactors`).

    Each mode is (nearly) even or odd, so the v and y halves of the projection, and
    the even and odd halves of the synthesis over pupil pixel pairs, have about half
    the modes' rank each: stored as low-rank factors, the float32 matrices streamed
    per step are half the size (the whole step's working set then fits in L2).
    """
    n_px = synth.shape[1]
    lv, rv = low_rank(proj_v)
    ly, ry = low_rank(proj_y)
    # Pupil pixel k and its point reflection n*n - 1 - k (an odd grid's centre: itself).
    reps = np.arange((n_px + 1) // 2)
    even = 0.5 * (synth[:, reps] + synth[:, n_px - 1 - reps])
    odd = 0.5 * (synth[:, reps] - synth[:, n_px - 1 - reps])
    support = np.any(even != 0.0, axis=0) | np.any(odd != 0.0, axis=0)
    support_cols = np.ascontiguousarray(reps[support])
    le, re = low_rank(even[:, support])
    lo, ro = low_rank(odd[:, support])
    # c = [lv ly] [rv v; ry y]; the map's even part is (le^T c) re, its odd part
    # (lo^T c) ro: one small matrix gives c and the synthesis weights t = [le lo]^T c.
    to_modes = np.hstack([lv, ly])
    weights = np.hstack([le, lo]).T @ to_modes
    r_v, r_e = len(rv), len(re)
    w_ev, w_oy = weights[:r_e, :r_v], weights[r_e:, r_v:]
    cross = max(
        np.abs(weights[:r_e, r_v:]).max(initial=0.0),
        np.abs(weights[r_e:, :r_v]).max(initial=0.0),
    )
    if (
        cross <= 1e-12 * np.abs(weights).max()
        and w_ev.shape[0] == w_ev.shape[1]
        and w_oy.shape[0] == w_oy.shape[1]
        and max(np.linalg.cond(w_ev), np.linalg.cond(w_oy)) < 1e6
    ):
        # The mode space is closed under point reflection (every mode even or odd, or
        # paired with its mirror), so the even weights depend on v only and the odd
        # ones on y only: fold them into the projections, which then give t directly,
        # and the small matrix gives c from t alone.
        rv, ry = w_ev @ rv, w_oy @ ry
        blocks = np.zeros_like(weights)
        blocks[:r_e, :r_v], blocks[r_e:, r_v:] = np.linalg.inv(w_ev), np.linalg.inv(w_oy)
        lift = np.ascontiguousarray(to_modes @ blocks)
    else:
        lift = np.ascontiguousarray(np.vstack([to_modes, weights]))
    return ModalFactors(
        proj_v=np.ascontiguousarray(rv, dtype=np.float32),
        proj_y=np.ascontiguousarray(ry, dtype=np.float32),
        lift=lift,
        synth_e=np.ascontiguousarray(re, dtype=np.float32),
        synth_o=np.ascontiguousarray(ro, dtype=np.float32),
        synth_cols=support_cols,
    )


def pack(
    groups: Sequence[tuple[tuple[str, ...], type, dict[str, np.ndarray]]],
) -> tuple[list[np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """Copy arrays into one aligned buffer per dtype, each array starting a cache line:
    ``groups`` is [(slot names in order, dtype, {slot: array})]. Returns the buffers, the
    views that replace the arrays, and the layout (offset, d0, d1, d2) per slot, in order
    (unused dimensions 1)."""
    layout, buffers, views = [], [], {}
    for slots, dtype, arrays in groups:
        cast: list[np.ndarray] = [np.asarray(arrays[slot], dtype=dtype) for slot in slots]
        per_line = CACHE_LINE // np.dtype(dtype).itemsize
        offsets = np.cumsum([0] + [-(-a.size // per_line) * per_line for a in cast])
        buf = aligned_zeros(int(offsets[-1]), dtype)
        for slot, a, o in zip(slots, cast, offsets, strict=False):  # offsets[-1]: the end
            view = buf[o : o + a.size].reshape(a.shape)
            view[...] = a
            views[slot] = view
            layout.append((o, *a.shape, *(1,) * (3 - a.ndim)))
        buffers.append(buf)
    return buffers, views, np.array(layout, dtype=np.int64)
