"""Compiled Gerchberg-Saxton iterations of FF-GS (ffloop.ff.ffgs), on folded transforms.

The pupil field is complex and has no symmetry, but the transform matrices do: along each
axis, the row of focal coordinate ``+u`` and that of ``-u`` are complex conjugates, and so
are the columns of pupil pixels ``j`` and ``n - 1 - j``. Folding the input into its four
parity blocks (even/odd along y, even/odd along x) turns each transform into products
of real (distances x half-pixels) matrices with the blocks, about a quarter of the
arithmetic of the complex products (:func:`folded_transform`).

Every per-pixel array is therefore kept in *quadrant layout*: ``(4, h, h)``, quadrant
``q`` holding the pixel at signs ``(SY[q], SX[q])`` of the half index ``(j, i)``
(:func:`quadrant_index`). A pixel that is its own mirror (an odd grid's centre) has two
copies, one weighted 0. An even focal grid has no pixel on the optical axis's mirror
line, so it is folded about the point half a pixel off the axis, where its pixels pair
up; the transforms then use the coordinates shifted by half a pixel, and the pupil field
carries the matching tilt (``ffgs.FFGS``: a phase added to the start field, which
changes neither the moduli nor ``E conj(start)``). The element-wise stages (modulus
change, pupil constraint, diversity rotation) are fused with the folds and unfolds
around the transforms, one pass each. Kernels write into the buffers they are handed and
allocate nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ffloop.ff.modal_kernels import rows_combine, rows_dot
from ffloop.ff.sgemm import product

__all__ = [
    "AMPLITUDE",
    "AMPLITUDE_ESTIMATE",
    "APPLIED_PREV",
    "FIELD",
    "NATURAL_PLANES",
    "PHI",
    "PUPIL_PLANES",
    "ROT",
    "SAMPLE",
    "START",
    "SUPPORT",
    "SX",
    "SY",
    "TILT",
    "WEIGHT",
    "add_modal_change",
    "axis_map",
    "blend",
    "even_rms",
    "folded_transform",
    "folded_transform_x_first",
    "prepare",
    "quadrant_gather",
    "quadrant_index",
    "retrieve",
    "sincos",
    "take_ff",
    "unfold_result",
    "update_amplitude",
    "work_size",
]

# A kernel that another kernel calls runs as one of two compiled copies: its own, or the copy
# numba links into the caller. A process that compiled it runs its own; one that loaded the
# caller from numba's cache runs the caller's. LLVM optimises the two apart, so with
# reassociation, contraction, reciprocals or approximate functions allowed they round
# differently, and a replay in another process would differ from the loop
# (docs/recording.md). Such kernels take only the flags that change nothing on finite numbers.
CALLEE_FASTMATH = {"nnan", "ninf"}
TINY = 1e-12  # a modulus below this has no phase to keep: the pixel is left alone
SY = np.array([1.0, 1.0, -1.0, -1.0])
SX = np.array([1.0, -1.0, 1.0, -1.0])
SY_, SX_ = tuple(SY), tuple(SX)  # as tuples: constants inside the kernels
# retrieve's inputs packed into two arrays (numba's dispatch costs per argument): the
# pupil grid's, float64 (NATURAL_PLANES, n, n), and the quadrant layout's, float32
# (PUPIL_PLANES, 4, nh, nh), where the field, the start and the rotation are (real,
# imaginary) pairs of planes.
PHI, TILT, APPLIED_PREV, AMPLITUDE_ESTIMATE = range(4)
NATURAL_PLANES = 4
FIELD, START, ROT, AMPLITUDE, SAMPLE, SUPPORT, WEIGHT = 0, 2, 4, 6, 7, 8, 9
PUPIL_PLANES = 10


def axis_map(size: int, focal: bool) -> np.ndarray:
    """Where the half indices of one axis of a (size, size) grid fall: [[start, step]] for
    sign +1, then -1; half index ``a`` with sign ``s`` is pixel ``start_s + step_s a``.

    Along a pupil axis, pixel ``a`` for ``s = +1`` and its mirror ``size - 1 - a`` for
    ``s = -1``. Along a ``focal`` axis of odd size, pixel ``size // 2 + s a`` (distance
    ``a`` from the optical axis); of even size, ``size // 2 + a`` and its mirror about the
    point half a pixel below the axis, ``size // 2 - 1 - a`` (focal coordinate
    ``s (a + 1/2)`` pixels from that point).
    """
    c = size // 2
    if not focal:
        return np.array([[0, 1], [size - 1, -1]], dtype=np.int64)
    return np.array([[c, 1], [c if size % 2 else c - 1, -1]], dtype=np.int64)


def quadrant_index(size: int, focal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into a (size, size) grid of the quadrant layout (4, h, h),
    ``h = (size + 1) // 2`` (:func:`axis_map`), and the weight of each copy: 1, or 0 for
    the mirror copy of a self-symmetric pixel (its index the pixel's)."""
    half = (size + 1) // 2
    a = np.arange(half)
    m = axis_map(size, focal)
    axis = m[:, :1] + m[:, 1:] * a  # [+1, -1]
    dup = np.stack([np.zeros(half, bool), axis[1] == axis[0]])
    index = np.zeros((4, half, half), dtype=np.int64)
    weight = np.zeros((4, half, half))
    for q in range(4):
        ty, tx = int(SY[q] < 0), int(SX[q] < 0)
        index[q] = axis[ty][:, None] * size + axis[tx][None, :]
        weight[q] = ~dup[ty][:, None] & ~dup[tx][None, :]
    return index, weight


@njit(cache=True, nogil=True)
def quadrant_gather(
    src: np.ndarray, index: np.ndarray, weight: np.ndarray, out: np.ndarray
) -> None:
    """out = src.ravel()[index] * weight (natural -> quadrant layout); ``src`` and ``out``
    may hold several arrays along a leading axis, gathered alike."""
    ix, w = index.ravel(), weight.ravel()
    m = out.size // ix.size
    s, o = src.reshape((m, src.size // m)), out.reshape((m, ix.size))
    for a in range(m):
        for k in range(ix.size):
            o[a, k] = s[a, ix[k]] * w[k]


@njit(cache=True, nogil=True, fastmath=True)
def take_ff(
    command: np.ndarray,
    frame: np.ndarray,
    flux_scale: float,
    window_table: np.ndarray,
    windowed: bool,
    source: np.ndarray,
    radius_class: np.ndarray,
    ref: np.ndarray,
    weight: np.ndarray,
    phi: np.ndarray,
    estimate: np.ndarray,
    out: np.ndarray,
) -> tuple[float, float]:
    """What GS takes from the inner F&F step: its estimate ``phi = -command`` (its command
    from zero with unit gain), copied into ``estimate`` too (``command`` is then zeroed:
    what the next inner step integrates from), and its image as :func:`retrieve` reads
    it: ``out`` = [w I, w] in quadrant layout (2, 4, na, na), float32, of the filtered
    image ``a^2 + w (I - a^2)`` and its window ``w``. The image is read from the step's
    frame as F&F's fields read it (``kernels.filtered_image``: ``frame`` divided by
    ``flux_scale``, the window ``window_table[radius_class]`` to ``windowed``;
    ``FastAndFurious.step_image_source``), each quadrant pixel straight from the frame:
    ``source``, ``radius_class``, ``ref`` (a^2) and ``weight`` are the frame index, the
    radius class, the reference and the copy's weight of each quadrant pixel (flat, in
    quadrant order; ``ffgs.FFGS``). Returns the filtered image's flux and ``sum (w I)^2``
    (its part of :func:`retrieve`'s misfit scale). One call for both: numba's dispatch
    costs per call."""
    c, ph, es = command.ravel(), phi.ravel(), estimate.ravel()
    for k in range(c.size):
        ph[k] = -c[k]
        es[k] = -c[k]
        c[k] = 0.0
    o = out.reshape((2, source.size))
    flux = signal = 0.0
    for k in range(source.size):
        value = frame[source[k]] / flux_scale
        w = window_table[radius_class[k]] if windowed else 1.0
        image = ref[k] + w * (value - ref[k]) if windowed else value
        o[0, k] = (image - (1.0 - w) * ref[k]) * weight[k]
        o[1, k] = w * weight[k]
        flux += weight[k] * image
        signal += weight[k] * np.float64(o[0, k]) ** 2
    return flux, signal


@njit(cache=True, nogil=True, inline="always")
def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x) of a float32 ``x`` in float32 (to ~1e-7 for |x| < 1e3): reduction
    by pi/2 in two parts and Cephes' sinf/cosf polynomials, branch-free so that a loop of
    it vectorises (numba's own sin and cos are not vectorised here)."""
    k = np.floor(x * np.float32(0.63661975) + np.float32(0.5))  # 2 / pi
    r = (x - k * np.float32(1.5707964)) + k * np.float32(4.371139e-08)  # pi/2 in two parts
    z = r * r
    s = (np.float32(-1.9515296e-04) * z + np.float32(8.332161e-03)) * z - np.float32(0.16666655)
    s = s * z * r + r
    c = (np.float32(2.4433157e-05) * z - np.float32(1.3887316e-03)) * z + np.float32(0.041666646)
    c = c * z * z - np.float32(0.5) * z + np.float32(1.0)
    # k mod 4 as a quarter's fraction, in float32 (exact while |k| < 2^22): an int
    # conversion here kept the loop around it from vectorising fully
    quarter = k * np.float32(0.25)
    f = quarter - np.floor(quarter)  # 0, 1/4, 1/2, 3/4
    swap = (f == np.float32(0.25)) | (f == np.float32(0.75))
    one = np.float32(1.0)
    sign_s = -one if f >= np.float32(0.5) else one
    sign_c = -one if (f == np.float32(0.25)) | (f == np.float32(0.5)) else one
    return sign_s * (c if swap else s), sign_c * (s if swap else c)


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def prepare(
    phi: np.ndarray,
    tilt: np.ndarray,
    applied: np.ndarray,
    applied_prev: np.ndarray,
    amplitude_estimate: np.ndarray,
    axis: np.ndarray,
    weight: np.ndarray,
    trig: np.ndarray,
    start: np.ndarray,
    rot: np.ndarray,
    amplitude: np.ndarray,
) -> None:
    """The pupil inputs of :func:`retrieve` in quadrant layout: ``start`` = exp(i (phi +
    tilt)) (phi: F&F's estimate; tilt: the even focal grid's, see the module docstring),
    ``rot`` = exp(-i delta) (delta = applied - applied_prev, the diversity) and
    ``amplitude`` the estimate. Natural-layout inputs are (n, n) float64; ``axis`` is the
    pupil's :func:`axis_map`, ``weight`` its copies'; ``trig`` (4, 4 h h) float32 is work
    space (the two angles in quadrant, then in natural layout). In single precision, as
    GS computes."""
    ph, ti, ap, pp = phi.ravel(), tilt.ravel(), applied.ravel(), applied_prev.ravel()
    est = amplitude_estimate.ravel()
    size = phi.shape[1]
    h = weight.shape[1]
    # The angles in float32 first (flat, vectorised), so that the gather reads three
    # streams and writes three; the sines then run over the flat quadrant layout, two
    # output streams each, and vectorise (five streams in one gather stayed scalar).
    angle, delta, amp = trig[0], trig[1], amplitude.ravel()
    angle_n, delta_n = trig[2], trig[3]
    for p in range(ph.size):
        angle_n[p] = np.float32(ph[p] + ti[p])
        delta_n[p] = np.float32(ap[p] - pp[p])
    for q in range(4):  # row by row: reads along a row (or back along it)
        r0, r_step = axis[q >> 1, 0], axis[q >> 1, 1]
        c0, c_step = axis[q & 1, 0], axis[q & 1, 1]
        wt = weight[q]
        for j in range(h):
            base = (r0 + r_step * j) * size + c0
            k0 = (q * h + j) * h
            for i in range(h):
                p = base + c_step * i
                angle[k0 + i] = angle_n[p]
                delta[k0 + i] = delta_n[p]
                amp[k0 + i] = est[p] * wt[j, i]
    w = weight.ravel()
    s_re, s_im = start[0].ravel(), start[1].ravel()
    r_re, r_im = rot[0].ravel(), rot[1].ravel()
    for k in range(w.size):
        s, c = sincos(angle[k])
        s_re[k] = c * w[k]
        s_im[k] = s * w[k]
    for k in range(w.size):
        s, c = sincos(delta[k])
        r_re[k] = c * w[k]
        r_im[k] = -s * w[k]


@njit(cache=True, nogil=True)
def folded_transform(
    x: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    a_t: np.ndarray,
    b_t: np.ndarray,
    z: np.ndarray,
    out: np.ndarray,
) -> None:
    """The 2-D transform ``T X T^T`` of complex fields folded by parity, float32.

    ``T`` along one axis maps the folds of the input, even ``e`` and odd ``o``, to the
    output at sign ``s``: ``A e + i s B o`` (``a``, ``b``: (n_out, n_in)). The input ``x``
    is (4, f, n_in, n_in): [X_ee, X_eo, X_oe, X_oo] (parity along y, then along x), each
    ``f`` planes (the real and imaginary parts of f / 2 fields). Writes ``out`` (2, 2, f,
    n_out, n_out) = [[Q_ee, Q_oe], [Q_eo, Q_oo]], ``Q_pq = T_p X_pq T_q^T`` (T_e = A,
    T_o = B), each the same f planes. The output at signs (sy, sx) is ``Q_ee + i sx Q_eo +
    i sy Q_oe - sy sx Q_oo``. ``z``: 4 f n_out n_in floats.

    4 f products along y, one per block and plane, grouped by parity along x, so that
    their outputs are the inputs of the two products along x, flat. Every plane is flat,
    so the passes that fold and unfold them vectorise without a remainder loop (rows of
    n_in = 20 left a fifth of each row to scalar code).
    """
    n_out, n_in = a.shape
    f = x.shape[1]
    plane, zp = n_in * n_in, n_out * n_in  # floats of an input plane, of a z plane
    m = 2 * f * zp
    # z = [A X_ee, B X_oe], then [A X_eo, B X_oo], each f planes
    for c in range(f):
        product(a, 0, x, c * plane, z, c * zp, n_out, n_in, n_in)
        product(b, 0, x, (2 * f + c) * plane, z, (f + c) * zp, n_out, n_in, n_in)
        product(a, 0, x, (f + c) * plane, z, m + c * zp, n_out, n_in, n_in)
        product(b, 0, x, (3 * f + c) * plane, z, m + (f + c) * zp, n_out, n_in, n_in)
    rows = 2 * f * n_out
    product(z, 0, a_t, 0, out, 0, rows, n_in, n_out)
    product(z, m, b_t, 0, out, rows * n_out, rows, n_in, n_out)


@njit(cache=True, nogil=True)
def folded_transform_x_first(
    x: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    a_t: np.ndarray,
    b_t: np.ndarray,
    z: np.ndarray,
    out: np.ndarray,
) -> None:
    """:func:`folded_transform` along x first, from its input blocks in the order [X_ee,
    X_oe, X_eo, X_oo] (by parity along x, then along y): the blocks of each parity along
    x are then one product, with all their planes stacked, and the products along y, one
    per plane, are narrow. For a pupil-side input (n_in = 20 here) this is as fast as the
    transform along y first with the two parts side by side in each row, whose input rows
    (20 + 20 floats) its fold could not write without a scalar remainder."""
    n_out, n_in = a.shape
    f = x.shape[1]
    yp = n_in * n_out  # floats of a z plane
    rows = 2 * f * n_in
    # z = [X_ee, X_oe] A^T, then [X_eo, X_oo] B^T
    product(x, 0, a_t, 0, z, 0, rows, n_in, n_out)
    product(x, rows * n_in, b_t, 0, z, rows * n_out, rows, n_in, n_out)
    q = n_out * n_out
    for c in range(f):  # Q_ee = A z_ee, Q_oe = B z_oe, Q_eo = A z_eo, Q_oo = B z_oo
        product(a, 0, z, c * yp, out, c * q, n_out, n_in, n_out)
        product(b, 0, z, (f + c) * yp, out, (f + c) * q, n_out, n_in, n_out)
        product(a, 0, z, (2 * f + c) * yp, out, (2 * f + c) * q, n_out, n_in, n_out)
        product(b, 0, z, (3 * f + c) * yp, out, (3 * f + c) * q, n_out, n_in, n_out)


@njit(cache=True, nogil=True, inline="always")
def _unfold(
    eer: float, eei: float, oer: float, oei: float, eor: float, eoi: float, oor: float, ooi: float
) -> tuple[float, float, float, float, float, float, float, float]:
    """The four quadrants' (re, im), signs (+,+), (+,-), (-,+), (-,-), of a folded
    transform's output ``Q_ee + i sx Q_eo + i sy Q_oe - sy sx Q_oo`` at one half pixel.
    (Scalars in and out: an array handed to an inlined helper costs reference counting
    in the loop, which then does not vectorise.)"""
    p, pm, r, rm = eer - oor, eer + oor, eei - ooi, eei + ooi
    return (
        p - eoi - oei,
        r + eor + oer,
        pm + eoi - oei,
        rm - eor + oer,
        pm - eoi + oei,
        rm + eor - oer,
        p + eoi + oei,
        r - eor - oer,
    )


@njit(cache=True, nogil=True, inline="always")
def _fold(
    r0: float, i0: float, r1: float, i1: float, r2: float, i2: float, r3: float, i3: float
) -> tuple[float, float, float, float, float, float, float, float]:
    """The folds (re, im of ee, eo, oe, oo) of the four (weighted) quadrant values of
    one half pixel: ee = their sum, eo = sum sx, oe = sum sy, oo = sum sy sx."""
    pr, pi, mr, mi = r0 + r1, i0 + i1, r0 - r1, i0 - i1
    qr, qi, nr, ni = r2 + r3, i2 + i3, r2 - r3, i2 - i3
    return pr + qr, pi + qi, mr + nr, mi + ni, pr - qr, pi - qi, mr - nr, mi - ni


@njit(cache=True, nogil=True, inline="always")
def _modulus_change(
    re: float, im: float, wi: float, w: float, keep: float
) -> tuple[float, float, float]:
    """One focal pixel: ``keep d^2`` (``d = I_w - |F|^2 = w I - w |F|^2``, ``keep`` its
    copy's weight) and the error-reduction change ``keep F (sqrt(I_w) / |F| - 1)``;
    selects, not branches, so that the loop vectorises."""
    zero, one, tiny = np.float32(0.0), np.float32(1.0), np.float32(TINY)
    m2 = re * re + im * im
    d = wi - w * m2
    m = np.sqrt(m2)
    target = m2 + d  # I_w
    g = np.sqrt(target if target > zero else zero) / (m if m > tiny else tiny) - one
    g = keep * g if m > tiny else zero
    return keep * (d * d), re * g, im * g  # type: ignore[return-value]


@njit(cache=True, nogil=True, inline="always")
def _row_sum(lanes: np.ndarray, n: int) -> float:
    """The float32 sum of ``lanes[:n]``, in order."""
    part = np.float32(0.0)
    for v in range(n):
        part += lanes[v]
    return float(part)


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _focal_pass(
    w_e: np.ndarray,
    w_o: np.ndarray,
    scale: float,
    focal: np.ndarray,
    weight: np.ndarray,
    update: bool,
    x_out: np.ndarray,
    row: np.ndarray,
    lanes: np.ndarray,
) -> float:
    """The focal field F (``scale`` times the transform's output ``w_e``, ``w_o``), its
    misfit ``sum (w (I - |F|^2))^2`` of one image, returned, and with ``update`` the
    error-reduction change ``dF = F (sqrt(I_w) / |F| - 1)`` folded into ``x_out``, the
    inverse transform's input (:func:`folded_transform`).

    ``focal`` is (2, 4, na, na): [w I, w] of the image in quadrant layout
    (:func:`take_ff`; ``w`` F&F's window): the target ``I_w = w I + (1 - w) |F|^2``
    trusts each pixel as F&F's adaptive filter does, the model keeping its own modulus
    where the filter calls the image noise. ``weight`` 0 drops a copy. ``row``: 8 na
    floats of work space, ``lanes`` 2 na more (another array, or another slice of one).

    The misfit's terms go into ``lanes`` and are summed in order after each row's loop:
    a sum inside it would need reassociation to vectorise (CALLEE_FASTMATH), and the
    loop would run scalar.
    """
    if not update:
        return _focal_misfit(w_e, w_o, 0, scale, focal, weight, lanes)
    na = weight.shape[1]
    c = np.float32(scale)
    wi, win = focal[0], focal[1]
    misfit = 0.0
    for u in range(na):
        # One row, its eight folds interleaved in ``row``: stores into eight rows of
        # ``x_out`` would need more run-time alias checks than LLVM vectorises with.
        for v in range(na):
            r0, i0, r1, i1, r2, i2, r3, i3 = _unfold(
                w_e[0, 0, u, v] * c,
                w_e[0, 1, u, v] * c,
                w_e[1, 0, u, v] * c,
                w_e[1, 1, u, v] * c,
                w_o[0, 0, u, v] * c,
                w_o[0, 1, u, v] * c,
                w_o[1, 0, u, v] * c,
                w_o[1, 1, u, v] * c,
            )
            d0, r0, i0 = _modulus_change(r0, i0, wi[0, u, v], win[0, u, v], weight[0, u, v])
            d1, r1, i1 = _modulus_change(r1, i1, wi[1, u, v], win[1, u, v], weight[1, u, v])
            d2, r2, i2 = _modulus_change(r2, i2, wi[2, u, v], win[2, u, v], weight[2, u, v])
            d3, r3, i3 = _modulus_change(r3, i3, wi[3, u, v], win[3, u, v], weight[3, u, v])
            lanes[v] = (d0 + d1) + (d2 + d3)
            folds = _fold(r0, i0, r1, i1, r2, i2, r3, i3)
            at = 8 * v
            row[at], row[at + 1], row[at + 2], row[at + 3] = folds[0], folds[1], folds[2], folds[3]
            row[at + 4], row[at + 5], row[at + 6], row[at + 7] = (
                folds[4],
                folds[5],
                folds[6],
                folds[7],
            )
        misfit += _row_sum(lanes, na)
        for p in range(4):  # into the inverse transform's input (:func:`folded_transform`)
            for part_im in range(2):
                for v in range(na):
                    x_out[p, part_im, u, v] = row[8 * v + 2 * p + part_im]
    return misfit


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _focal_misfit(
    w_e: np.ndarray,
    w_o: np.ndarray,
    at: int,
    scale: float,
    focal: np.ndarray,
    weight: np.ndarray,
    lanes: np.ndarray,
) -> float:
    """:func:`_focal_pass`'s misfit alone (the measuring pass), of the field whose real
    part is at ``at`` along the transform output's third axis: the measuring pass's
    transform holds two fields, and a slice of it (not C-contiguous) made this loop index
    by strides, four times slower."""
    na = weight.shape[1]
    c = np.float32(scale)
    wi, win = focal[0], focal[1]
    misfit = 0.0
    for u in range(na):
        for v in range(na):
            r0, i0, r1, i1, r2, i2, r3, i3 = _unfold(
                w_e[0, at, u, v] * c,
                w_e[0, at + 1, u, v] * c,
                w_e[1, at, u, v] * c,
                w_e[1, at + 1, u, v] * c,
                w_o[0, at, u, v] * c,
                w_o[0, at + 1, u, v] * c,
                w_o[1, at, u, v] * c,
                w_o[1, at + 1, u, v] * c,
            )
            d0 = wi[0, u, v] - win[0, u, v] * (r0 * r0 + i0 * i0)
            d1 = wi[1, u, v] - win[1, u, v] * (r1 * r1 + i1 * i1)
            d2 = wi[2, u, v] - win[2, u, v] * (r2 * r2 + i2 * i2)
            d3 = wi[3, u, v] - win[3, u, v] * (r3 * r3 + i3 * i3)
            lanes[v] = (weight[0, u, v] * (d0 * d0) + weight[1, u, v] * (d1 * d1)) + (
                weight[2, u, v] * (d2 * d2) + weight[3, u, v] * (d3 * d3)
            )
        misfit += _row_sum(lanes, na)
    return misfit


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _pupil_pass(
    blocks: np.ndarray,
    constrain: bool,
    field: np.ndarray,
    support: np.ndarray,
    amplitude: np.ndarray,
    sample: np.ndarray,
    rot: np.ndarray,
    rot_sign: float,
) -> None:
    """The pupil field's update, in place (quadrant layout; ``field`` and ``rot`` are
    (2, 4, nh, nh): real and imaginary parts): ``E = (E + dE) on the support`` (``dE``
    the inverse transform's output as :func:`folded_transform` leaves it), then with ``constrain`` its
    modulus saved in ``sample`` and replaced by ``amplitude`` (the pupil constraint);
    then ``E *= rot`` (``rot_sign`` -1: by its conjugate).

    One quadrant at a time, flat: long loops over few streams, which LLVM vectorises
    (the folds, with eight output streams, are a pass of their own).
    """
    size = support.shape[1] * support.shape[2]
    d = blocks.reshape((8, size))
    f_re, f_im = field[0].reshape((4, size)), field[1].reshape((4, size))
    r_re, r_im = rot[0].reshape((4, size)), rot[1].reshape((4, size))
    sup, amp = support.reshape((4, size)), amplitude.reshape((4, size))
    smp = sample.reshape((4, size))
    rs = np.float32(rot_sign)
    tiny, zero = np.float32(TINY), np.float32(0.0)
    for q in range(4):
        sy, sx = np.float32(SY_[q]), np.float32(SX_[q])
        ss = sy * sx
        for k in range(size):
            # Q_ee + i sx Q_eo + i sy Q_oe - sy sx Q_oo
            dr = d[0, k] - sx * d[5, k] - sy * d[3, k] - ss * d[6, k]
            di = d[1, k] + sx * d[4, k] + sy * d[2, k] - ss * d[7, k]
            inside = sup[q, k]  # 0 or 1
            er = (f_re[q, k] + dr) * inside
            ei = (f_im[q, k] + di) * inside
            if constrain:
                m = np.sqrt(er * er + ei * ei)
                smp[q, k] = m
                a = amp[q, k] * inside
                g = a / max(m, tiny)
                big = m > tiny
                er = er * g if big else a
                ei = ei * g if big else zero
            cr, ci = r_re[q, k], rs * r_im[q, k]
            f_re[q, k] = er * cr - ei * ci
            f_im[q, k] = er * ci + ei * cr


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _fold_field(field: np.ndarray, x_out: np.ndarray, at: int) -> None:
    """Fold a quadrant-layout field (2, 4, h, h) into :func:`folded_transform`'s input
    ``x_out`` (4, f, h, h), its real and imaginary parts into planes ``at`` and ``at + 1``.

    Unweighted: a copy of weight 0 holds zero in every field folded here, since
    :func:`prepare` weights the start field (through the amplitude) and the rotation, and
    the pupil pass multiplies by the support, weighted too (``ffgs.FFGS``), and by the
    rotation. Flat planes and no arithmetic but the fold's: LLVM vectorises it (with the
    weights and the rotation it ran scalar, too many run-time alias checks)."""
    size = field.shape[2] * field.shape[3]
    fq = field.reshape((2, 4, size))
    xq = x_out.reshape((4, x_out.shape[1], size))
    for k in range(size):
        eer, eei, eor, eoi, oer, oei, oor, ooi = _fold(
            fq[0, 0, k], fq[1, 0, k], fq[0, 1, k], fq[1, 1, k],
            fq[0, 2, k], fq[1, 2, k], fq[0, 3, k], fq[1, 3, k],
        )  # fmt: skip
        # in folded_transform_x_first's block order: [ee, oe, eo, oo]
        xq[0, at, k], xq[0, at + 1, k] = eer, eei
        xq[1, at, k], xq[1, at + 1, k] = oer, oei
        xq[2, at, k], xq[2, at + 1, k] = eor, eoi
        xq[3, at, k], xq[3, at + 1, k] = oor, ooi


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _rotate(field: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    """out = field * rot, quadrant layout (2, 4, h, h) each (real and imaginary parts)."""
    size = field.size // 2
    f, c, o = field.reshape((2, size)), rot.reshape((2, size)), out.reshape((2, size))
    for k in range(size):
        a, b, cr, ci = f[0, k], f[1, k], c[0, k], c[1, k]
        o[0, k] = a * cr - b * ci
        o[1, k] = a * ci + b * cr


@njit(cache=True, nogil=True, fastmath=CALLEE_FASTMATH)
def _model_flux(w_e: np.ndarray, w_o: np.ndarray, weight: np.ndarray, lanes: np.ndarray) -> float:
    """sum |F|^2 over the focal pixels of a transform's output (``lanes``: 2 na floats of
    work space, as :func:`_focal_pass`'s)."""
    na = weight.shape[1]
    flux = 0.0
    for u in range(na):
        for v in range(na):
            r0, i0, r1, i1, r2, i2, r3, i3 = _unfold(
                w_e[0, 0, u, v],
                w_e[0, 1, u, v],
                w_e[1, 0, u, v],
                w_e[1, 1, u, v],
                w_o[0, 0, u, v],
                w_o[0, 1, u, v],
                w_o[1, 0, u, v],
                w_o[1, 1, u, v],
            )
            lanes[v] = weight[0, u, v] * (r0 * r0 + i0 * i0) + weight[1, u, v] * (r1 * r1 + i1 * i1)
            lanes[na + v] = weight[2, u, v] * (r2 * r2 + i2 * i2) + weight[3, u, v] * (
                r3 * r3 + i3 * i3
            )
        row = np.float32(0.0)
        for v in range(na):  # in the order the terms were summed before: the same bits
            row += lanes[v]
            row += lanes[na + v]
        flux += float(row)
    return flux


def work_size(n_half_pupil: int, n_half_focal: int) -> int:
    """Floats of work space :func:`retrieve` needs."""
    nh, na = n_half_pupil, n_half_focal
    return 48 * nh * nh + 24 * na * na + 16 * na * nh + 10 * na


@njit(cache=True, nogil=True)
def retrieve(
    n_iter: int,
    image_flux: float,
    signal: float,
    natural: np.ndarray,
    applied: np.ndarray,
    pupil_axis: np.ndarray,
    pupil: np.ndarray,
    focal: np.ndarray,
    focal_prev: np.ndarray,
    focal_weight: np.ndarray,
    mats: np.ndarray,
    work: np.ndarray,
) -> tuple[bool, float, float, float]:
    """The GS iterations from the pupil field ``A exp(i phi_ff)``; returns (ran, misfit of
    the start field, misfit of the retrieved one, the misfits' scale ``signal``,
    ``sum (w I)^2`` over both images as :func:`take_ff` gives it).

    Each iteration corrects the field against the current image, then, through
    ``exp(-i delta)`` (the known diversity), against the previous one, keeping it on
    the pupil's support and, after the previous image, its modulus at the amplitude
    estimate; a last pass only measures. ``ran`` is False when the model or the image
    (``image_flux``, the current filtered image's) has no flux.

    ``natural`` (NATURAL_PLANES, n, n) float64 holds the pupil-grid inputs (phi_ff, the
    tilt, the previous applied command, the amplitude estimate; see :func:`prepare`),
    ``applied`` (n, n) the applied command. ``pupil`` (PUPIL_PLANES, 4, nh, nh) float32
    holds the pupil side in quadrant layout: the field, the start field and the rotation
    (real and imaginary parts each), the amplitude, the sample, the support (0 or 1) and
    the copies' weights (``pupil_axis``: the pupil's :func:`axis_map`). On return the
    field is the retrieved one, the start ``A exp(i phi_ff)`` and the amplitude scaled to
    the image's flux, and the sample the field's modulus before the last constraint.
    ``focal`` and ``focal_prev`` are the current and the previous image as
    :func:`take_ff` leaves them; ``focal_weight`` (4, na, na). ``mats`` (8 na nh,)
    float32 = [A, B] of the forward transform, then of the inverse transposed, (4, na,
    nh), then their transposes (4, nh, na) (``ffgs.FFGS._folded_matrices``); ``work``:
    float32, :func:`work_size` floats. One call, not two, for the inputs and the
    iterations: numba's dispatch costs per call and per argument.
    """
    nh, na = pupil.shape[2], focal_weight.shape[1]
    m4 = 4 * na * nh
    m, m_t = mats[:m4].reshape((4, na, nh)), mats[m4:].reshape((4, nh, na))
    a_f, b_f, ai_t, bi_t = m[0], m[1], m[2], m[3]
    af_t, bf_t, a_i, b_i = m_t[0], m_t[1], m_t[2], m_t[3]
    field, start, rot = pupil[FIELD : FIELD + 2], pupil[START : START + 2], pupil[ROT : ROT + 2]
    amplitude, sample = pupil[AMPLITUDE], pupil[SAMPLE]
    support, pupil_weight = pupil[SUPPORT], pupil[WEIGHT]
    p8, f8 = 8 * nh * nh, 8 * na * na
    trig = work[: 2 * p8].reshape((4, 4 * nh * nh))  # prepare's angles
    rotated = work[:p8].reshape((2, 4, nh, nh))  # then E exp(-i delta) of the measuring pass
    off = 2 * p8
    x_p = work[off : off + p8].reshape((4, 2, nh, nh))  # a forward transform's input
    off += p8
    x_f = work[off : off + f8].reshape((4, 2, na, na))  # an inverse transform's input
    off += f8
    q = work[off : off + f8].reshape((2, 2, 2, na, na))  # a forward transform's output
    q_e, q_o = q[0], q[1]
    # the measuring pass's two forward transforms as one: input and output twice as wide
    q2 = work[off : off + 2 * f8].reshape((2, 2, 4, na, na))
    q2_e, q2_o = q2[0], q2[1]
    off += 2 * f8
    d_b = work[off : off + p8].reshape((2, 2, 2, nh, nh))  # an inverse transform's output
    off += p8
    x_2 = work[off : off + 2 * p8].reshape((4, 4, nh, nh))
    off += 2 * p8
    z = work[off : off + 16 * na * nh]
    off += 16 * na * nh
    row = work[off : off + 8 * na]
    lanes = work[off + 8 * na : off + 10 * na]
    prepare(
        natural[PHI],
        natural[TILT],
        applied,
        natural[APPLIED_PREV],
        natural[AMPLITUDE_ESTIMATE],
        pupil_axis,
        pupil_weight,
        trig,
        start,
        rot,
        amplitude,
    )
    p4 = 4 * nh * nh
    st, am, fl = start.reshape((2, p4)), amplitude.ravel(), field.reshape((2, p4))
    for k in range(p4):  # start = A exp(i phi_ff), A the amplitude estimate
        st[0, k] *= am[k]
        st[1, k] *= am[k]
    _fold_field(start, x_p, 0)
    folded_transform_x_first(x_p, a_f, b_f, af_t, bf_t, z, q)
    model_flux = _model_flux(q_e, q_o, focal_weight, lanes)
    if not (model_flux > 0.0 and image_flux > 0.0):
        return False, 0.0, 0.0, 0.0
    # The image is normalised to the assumed pupil's flux: scale the model to it.
    scale = math.sqrt(image_flux / model_flux)
    s32 = np.float32(scale)
    for k in range(p4):
        st[0, k] *= s32
        st[1, k] *= s32
        fl[0, k], fl[1, k] = st[0, k], st[1, k]
        am[k] *= s32
    misfit_start = misfit = 0.0
    for it in range(n_iter + 1):
        update = it < n_iter  # the last pass only measures the retrieved field
        if not update and it > 0:
            # E and E exp(-i delta) do not depend on each other here: one product
            _fold_field(field, x_2, 0)
            _rotate(field, rot, rotated)
            _fold_field(rotated, x_2, 2)
            folded_transform_x_first(x_2, a_f, b_f, af_t, bf_t, z, q2)
            misfit = _focal_misfit(q2_e, q2_o, 0, 1.0, focal, focal_weight, lanes)
            misfit += _focal_misfit(q2_e, q2_o, 2, 1.0, focal_prev, focal_weight, lanes)
            break
        if it > 0:
            folded_transform_x_first(x_p, a_f, b_f, af_t, bf_t, z, q)
        focal_scale = scale if it == 0 else 1.0  # the start's transform is unscaled
        misfit = _focal_pass(q_e, q_o, focal_scale, focal, focal_weight, update, x_f, row, lanes)
        if update:
            folded_transform(x_f, a_i, b_i, ai_t, bi_t, z, d_b)
        # Then the previous image, through the diversity: E exp(-i delta).
        if update:
            _pupil_pass(d_b, False, field, support, amplitude, sample, rot, 1.0)
            _fold_field(field, x_p, 0)
        else:  # the measuring pass: E stays the retrieved field
            _rotate(field, rot, rotated)
            _fold_field(rotated, x_p, 0)
        folded_transform_x_first(x_p, a_f, b_f, af_t, bf_t, z, q)
        misfit += _focal_pass(q_e, q_o, 1.0, focal_prev, focal_weight, update, x_f, row, lanes)
        if update:
            folded_transform(x_f, a_i, b_i, ai_t, bi_t, z, d_b)
            _pupil_pass(d_b, True, field, support, amplitude, sample, rot, -1.0)
            if it + 1 < n_iter:  # (the measuring pass folds its own)
                _fold_field(field, x_p, 0)
        if it == 0:
            misfit_start = misfit
    return True, misfit_start, misfit, signal


@njit(cache=True, nogil=True, fastmath=True)
def unfold_result(
    field: np.ndarray,
    start: np.ndarray,
    sample: np.ndarray,
    index: np.ndarray,
    weight: np.ndarray,
    product: np.ndarray,
    amplitude: np.ndarray,
) -> None:
    """:func:`retrieve`'s results in natural layout: ``E conj(start)`` into ``product``
    (2, n*n), real and imaginary parts (for the retrieved change of phase), and the
    amplitude ``sample`` into ``amplitude`` (n, n)."""
    ix, w = index.ravel(), weight.ravel()
    f, s = field.reshape((2, ix.size)), start.reshape((2, ix.size))
    smp, amp = sample.ravel(), amplitude.ravel()
    for k in range(ix.size):
        if w[k] != 0.0:
            fr, fi, sr, si = f[0, k], f[1, k], s[0, k], s[1, k]
            p = ix[k]
            product[0, p] = fr * sr + fi * si
            product[1, p] = fi * sr - fr * si
            amp[p] = smp[k]


@njit(cache=True, nogil=True)
def _select(x: np.ndarray, k: int) -> float:
    """The k-th smallest value of ``x`` (reordered in place; quickselect)."""
    lo, hi = 0, x.size - 1
    while lo < hi:
        a, b, c = x[lo], x[(lo + hi) // 2], x[hi]  # median of three: sorted runs stay fast
        pivot = max(min(a, b), min(max(a, b), c))
        i, j = lo, hi
        while i <= j:
            while x[i] < pivot:
                i += 1
            while x[j] > pivot:
                j -= 1
            if i <= j:
                x[i], x[j] = x[j], x[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return float(x[k])
    return float(x[k])


@njit(cache=True, nogil=True)
def update_amplitude(
    sample: np.ndarray,
    gauss: np.ndarray,
    gauss_t: np.ndarray,
    support: np.ndarray,
    support_idx: np.ndarray,
    ranked: np.ndarray,
    rank: int,
    weight: float,
    estimate: np.ndarray,
    work: np.ndarray,
) -> bool:
    """Average the retrieved amplitude ``sample`` (n, n), smoothed (``G sample G^T``) and
    scaled so that its ``rank``-th value over the support (flat indices ``support_idx``)
    is 1, into ``estimate`` with ``weight``, clipped to [0, 1]. ``sample`` is changed,
    ``ranked`` and ``work`` ((n, n)) are work space. Returns False, changing nothing
    else, when that value is not positive."""
    np.dot(gauss, sample, work)
    np.dot(work, gauss_t, sample)
    flat, sup = sample.ravel(), support.ravel()
    for k in range(flat.size):
        flat[k] *= sup[k]
    for m in range(support_idx.size):
        ranked[m] = flat[support_idx[m]]
    peak = _select(ranked, rank)
    if not peak > 0.0:
        return False
    est = estimate.ravel()
    keep, gain = 1.0 - weight, weight / peak
    for k in range(est.size):
        est[k] = min(max(est[k] * keep + flat[k] * gain, 0.0), 1.0)
    return True


@njit(cache=True, nogil=True, fastmath=True)
def add_modal_change(
    change: np.ndarray,
    project: np.ndarray,
    free_q: np.ndarray,
    synth: np.ndarray,
    coefficients: np.ndarray,
    estimate: np.ndarray,
    flat: np.ndarray,
    c: np.ndarray,
) -> None:
    """Project the phase ``change`` (n*n,) on the modes (``project``, float32), take the
    rows of ``free_q`` (orthonormal in coefficients; none: an empty array) out, add the
    coefficients to ``coefficients`` and their smoothed synthesis (``synth``) to
    ``estimate``. ``flat`` (n*n,) and ``c`` (modes,) are float32 work space."""
    for k in range(flat.size):
        flat[k] = change[k]
    rows_dot(project, flat, c)
    for j in range(free_q.shape[0]):
        alpha = np.float32(0.0)
        for i in range(c.size):
            alpha += free_q[j, i] * c[i]
        for i in range(c.size):
            c[i] -= alpha * free_q[j, i]
    for i in range(c.size):
        coefficients[i] += c[i]
    rows_combine(c, synth, flat)
    for k in range(flat.size):
        estimate[k] += flat[k]


@njit(cache=True, nogil=True)
def even_rms(a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> float:
    """The RMS, weighted by ``weight`` (summing to 1), of the even part of ``a - b``, its
    piston removed: ``e = ((a - b) + (a - b) point-reflected) / 2`` over the (n, n) grid.
    In one pass, without the difference, its mirror and their squares as arrays."""
    n, m = a.shape
    mean = square = 0.0
    for j in range(n):
        for i in range(m):
            d, mirror = a[j, i] - b[j, i], a[n - 1 - j, m - 1 - i] - b[n - 1 - j, m - 1 - i]
            e = 0.5 * (d + mirror)
            mean += weight[j, i] * e
            square += weight[j, i] * e * e
    return math.sqrt(max(square - mean * mean, 0.0))


@njit(cache=True, nogil=True)
def blend(x: np.ndarray, base: np.ndarray, weight: float) -> None:
    """x = base + weight (x - base), in place (1-D)."""
    for k in range(x.size):
        x[k] = (x[k] - base[k]) * weight + base[k]
