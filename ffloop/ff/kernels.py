"""Compiled focal-plane parts of the F&F step (numba): normalisation, the adaptive filter,
the diversity transform and the fields. :func:`focal_stages` runs them in one call; the
modal projection, the control law and the whole step are in
:mod:`ffloop.ff.modal_kernels`. Each stage is also a kernel of its own (the benchmark
times them one by one). Kernels write into the buffers they are handed and allocate
nothing.

Array conventions: focal-plane arrays are flat (fov*fov,); the fields are computed on
slots, one per pixel pair under point reflection through the optical axis (see
:func:`fields`). Pupil arrays are flat (n*n,).
"""

from __future__ import annotations

from math import exp, log

import numpy as np
from numba import njit

# Status codes returned by the step kernels (the engine turns them into ValueErrors).
OK = 0
NO_FLUX = 1
LOW_FLUX = 2
# What the step kernels return: (status, flux scale, corner noise sigma, r_c, Strehl term).
StepResult = tuple[int, float, float, float, float]


@njit(cache=True, nogil=True)
def _sum(x: np.ndarray) -> float:
    """sum(x) in a fixed order, eight running sums: one sum is a chain of dependent adds
    (about four cycles each); eight go in parallel (and vectorise). Not fastmath, so the
    result is the same wherever ``x`` is allocated."""
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    m = x.size - x.size % 8
    for k in range(0, m, 8):
        s0 += x[k]
        s1 += x[k + 1]
        s2 += x[k + 2]
        s3 += x[k + 3]
        s4 += x[k + 4]
        s5 += x[k + 5]
        s6 += x[k + 6]
        s7 += x[k + 7]
    for k in range(m, x.size):
        s0 += x[k]
    return ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))


@njit(cache=True, nogil=True)
def flux_noise(image: np.ndarray, a2_sum: float, corner: np.ndarray) -> tuple[float, float]:
    """(flux scale, corner noise std in image units) of an image; scale -1 if it has no
    positive flux. The scale normalises the image to ``a2_sum``.

    The noise estimate uses differences of horizontally adjacent corner pixels, which
    cancels the smooth PSF halo that the plain std of the corners would count as noise.
    ``corner`` holds those pairs as runs of ``image`` (orientation applied,
    frame.corner_runs).
    """
    total = _sum(image)  # the orientation only permutes the pixels
    if not total > 0.0:
        return -1.0, 0.0
    return total / a2_sum, _corner_sigma(image, corner)


@njit(cache=True, nogil=True, fastmath={"reassoc"})
def _corner_sigma(image: np.ndarray, runs: np.ndarray) -> float:
    """sqrt(sum d^2 / 2n) over the pairs of ``runs`` (n_runs, 3) [start, length, offset],
    d = image[start + t] - image[start + t + offset]. Each run's sum is reassociated
    (it vectorises): its order is the compiled code's, whatever the alignment."""
    total, n = 0.0, 0
    for i in range(runs.shape[0]):
        start, length, offset = runs[i, 0], runs[i, 1], runs[i, 2]
        near, far = image[start : start + length], image[start + offset : start + offset + length]
        s = 0.0
        for t in range(length):
            d = near[t] - far[t]
            s += d * d
        total += s
        n += length
    return float(np.sqrt(total / (2.0 * max(n, 1))))


@njit(cache=True, nogil=True)
def gather_normalise(
    image: np.ndarray, orient: np.ndarray, a2_sum: float, corner: np.ndarray, p: np.ndarray
) -> tuple[float, float]:
    """p = oriented image / flux scale (the raw oriented image if it has no positive
    flux); returns :func:`flux_noise`'s (scale, sigma). The step does not form p:
    :func:`fields` reads the image at its slots."""
    scale, sigma = flux_noise(image, a2_sum, corner)
    inv = 1.0 / scale if scale > 0.0 else 1.0
    for k in range(p.size):
        p[k] = image[orient[k]] * inv
    return scale, sigma


@njit(cache=True, nogil=True)
def filtered_image(
    camera: np.ndarray,
    orient: np.ndarray,
    scale: float,
    w_table: np.ndarray,
    radius_class: np.ndarray,
    a2: np.ndarray,
    filtered: bool,
    image_out: np.ndarray,
    window_out: np.ndarray,
) -> None:
    """The step's image in the F&F frame, p = camera[orient] / scale, as the fields saw it:
    ``a^2 + w (p - a^2)`` and its window ``w = w_table[radius_class]`` when ``filtered``,
    else p and ones."""
    for k in range(image_out.size):
        p = camera[orient[k]] / scale
        if filtered:
            w = w_table[radius_class[k]]
            image_out[k] = a2[k] + w * (p - a2[k])
            window_out[k] = w
        else:
            image_out[k] = p
            window_out[k] = 1.0


@njit(cache=True, nogil=True)
def cutoff_radius(
    log_level: float, peak_radii: np.ndarray, log_heights: np.ndarray, max_rc: float
) -> float:
    """Radius where the ring-peak envelope crosses ``log_level`` (log interpolation)."""
    for m in range(log_heights.size):
        if log_heights[m] < log_level:
            if m == 0:
                return 0.0
            r0, r1 = peak_radii[m - 1], peak_radii[m]
            h0, h1 = log_heights[m - 1], log_heights[m]
            return float(r0 + (r1 - r0) * (h0 - log_level) / (h0 - h1))
    return max_rc


@njit(cache=True, nogil=True)
def window_table(
    rc: float,
    width: float,
    step: float,
    max_rc: float,
    radii: np.ndarray,
    table: np.ndarray,
    key: np.ndarray,
) -> None:
    """Sigmoid weight w(r) = 1 / (1 + exp((r - r_c) / width)) for each distinct radius.

    r_c is rounded to ``step``. Far outside r_c the weight is 0 to machine precision: the
    exponent is clipped to +-60 to avoid overflow. ``table`` is ((3 + n_cache) * n
    radii,): [w, ones (untouched), exp(r / width), then the last n_cache tables made];
    ``key`` (4 + 2 n_cache,) holds [(r_c index, width) of w, the width of the factors,
    the next cache slot, then (r_c index, width) of each cached table] (AdaptiveFilter
    lays them out). r_c moves with the flux and the noise from frame to frame, over a few
    steps: a table made before is copied from the cache, else it is computed, with
    exp((r - r_c) / width) as exp(r / width) exp(-r_c / width), one exponential per call
    instead of one per radius, unless the factors could overflow.
    """
    i = float(round(min(max(rc, 0.0), max_rc) / step))
    if i == key[0] and width == key[1]:
        return
    n = radii.size
    n_cache = table.size // n - 3
    cached = table[3 * n : (3 + n_cache) * n].reshape((n_cache, n))
    for slot in range(n_cache):
        if key[4 + 2 * slot] == i and key[5 + 2 * slot] == width:
            table[:n] = cached[slot]
            key[0] = i
            key[1] = width
            return
    r_c = i * step
    inv = 1.0 / width
    if max(radii.max(), max_rc) * inv < 600.0:
        factors = table[2 * n : 3 * n]
        if width != key[2]:
            for j in range(n):
                factors[j] = exp(radii[j] * inv)
            key[2] = width
        shift = exp(-r_c * inv)
        lo, hi = exp(-60.0), exp(60.0)
        for j in range(n):
            table[j] = 1.0 / (1.0 + min(max(factors[j] * shift, lo), hi))
    else:
        for j in range(n):
            x = min(max((radii[j] - r_c) * inv, -60.0), 60.0)
            table[j] = 1.0 / (1.0 + exp(x))
    if n_cache > 0:
        slot = int(key[3])
        cached[slot] = table[:n]
        key[4 + 2 * slot] = i
        key[5 + 2 * slot] = width
        key[3] = (slot + 1) % n_cache
    key[0] = i
    key[1] = width


def diversity_work_size(n: int, na: int, nh: int) -> int:
    """Floats of work space :func:`diversity_transform` needs."""
    return n * n + 4 * nh * (nh + na)


@njit(cache=True, nogil=True)
def diversity_transform(
    applied: np.ndarray,
    applied_prev: np.ndarray,
    pupil: np.ndarray,
    fwd: np.ndarray,
    work: np.ndarray,
    quad: np.ndarray,
) -> None:
    """Forward MFT of the diversity A (applied - applied_prev), by parity blocks.

    ``fwd`` is (2, na, nh): the real (even) and imaginary (odd) parts of one MFT axis for
    |u| = 0..na-1 and the pupil half j < nh (pixel n-1-j is j's mirror). The diversity
    is folded into its four parity blocks (even/odd along y, even/odd along x), so the
    transform costs (na, nh) products instead of full (fov, n) ones. Writes ``quad``
    (4, na, na) = [EE, EO, OE, OO]; the field at (sy |u_y|, sx |u_x|) is
    Re = EE - sy sx OO, Im = sx EO + sy OE. ``work`` holds >= :func:`diversity_work_size`
    floats. ``fwd``, ``work`` and ``quad`` are all float64 or all float32 (the modal step).
    """
    re, im = fwd[0], fwd[1]
    _diversity_mft(applied, applied_prev, pupil, re, im, re.T, im.T, work, quad)


@njit(cache=True, nogil=True)
def diversity_transform_t(
    applied: np.ndarray,
    applied_prev: np.ndarray,
    pupil: np.ndarray,
    fwd_t: np.ndarray,
    work: np.ndarray,
    quad: np.ndarray,
) -> None:
    """:func:`diversity_transform` with the MFT axis stored transposed, ``fwd_t``
    (2, nh, na) (the engine's): OpenBLAS is slower when the right operand is a
    transposed view (the along-x products) than when the left one is (the along-y
    products), so each product gets its operands the fast way. The same numbers."""
    re_t, im_t = fwd_t[0], fwd_t[1]
    _diversity_mft(applied, applied_prev, pupil, re_t.T, im_t.T, re_t, im_t, work, quad)


@njit(cache=True, nogil=True)
def _diversity_mft(
    applied: np.ndarray,
    applied_prev: np.ndarray,
    pupil: np.ndarray,
    re: np.ndarray,
    im: np.ndarray,
    re_t: np.ndarray,
    im_t: np.ndarray,
    work: np.ndarray,
    quad: np.ndarray,
) -> None:
    """The diversity's folds and products, ``re``/``im`` (na, nh) and their transposes
    (either may be the view of the other)."""
    na, nh = re.shape[0], re.shape[1]
    n = int(np.sqrt(applied.size))
    if work.size < n * n + 4 * nh * (nh + na):
        raise ValueError("diversity_transform: work array too small")
    # The diversity in one contiguous pass first (it vectorises), then its folds read
    # rows of it: four strided gathers per pixel cost twice as much.
    d = work[: n * n]
    for k in range(n * n):
        d[k] = pupil[k] * (applied[k] - applied_prev[k])
    # [Dee; Doe] (even along x) and [Deo; Doo] (odd along x), each (2 nh, nh).
    blocks = work[n * n : n * n + 4 * nh * nh].reshape((2, 2 * nh, nh))
    for j in range(nh):
        j2 = n - 1 - j
        cy = 0.0 if j2 == j else 1.0  # the centre row of an odd grid is its own mirror
        row, mirror = d[j * n : j * n + n], d[j2 * n : j2 * n + n]
        for i in range(nh):
            i2 = n - 1 - i
            cx = 0.0 if i2 == i else 1.0
            ep, om = row[i] + cy * mirror[i], row[i] - mirror[i]  # even/odd along y
            ep2, om2 = row[i2] + cy * mirror[i2], row[i2] - mirror[i2]  # mirror column
            blocks[0, j, i] = ep + cx * ep2  # Dee
            blocks[0, nh + j, i] = om + cx * om2  # Doe
            blocks[1, j, i] = ep - ep2  # Deo
            blocks[1, nh + j, i] = om - om2  # Doo
    half = work[n * n + 4 * nh * nh : n * n + 4 * nh * (nh + na)].reshape((2, 2 * nh, na))
    np.dot(blocks[0], re_t, half[0])  # along x: cosine part of the x-even blocks
    np.dot(blocks[1], im_t, half[1])  # sine part of the x-odd blocks
    np.dot(re, half[0, :nh], quad[0])  # EE
    np.dot(re, half[1, :nh], quad[1])  # EO
    np.dot(im, half[0, nh:], quad[2])  # OE
    np.dot(im, half[1, nh:], quad[3])  # OO


@njit(cache=True, nogil=True, error_model="numpy")
def fields(
    image: np.ndarray,
    inv_scale: float,
    w_table: np.ndarray,
    slot_idx: np.ndarray,
    slot_const: np.ndarray,
    core: np.ndarray,
    core_ref: np.ndarray,
    core_norm: float,
    quad: np.ndarray,
    have_div: bool,
    pstate: np.ndarray,
    work: np.ndarray,
    folded: np.ndarray,
) -> float:
    """Eqs. 4-8 on the pixel pairs: normalise and filter the image, then the odd field y
    and signed even field v, written to ``folded`` = [v on each slot, y on each pair slot].

    ``image`` is the camera's (flat), p = image[orientation] * ``inv_scale``. The slots
    are the pixels that carry information, one per pair under point reflection:
    ``slot_idx`` is (6, n_v) int [pixel k, its mirror r (k itself for a self-symmetric
    pixel), radius class, flat index of (|u_y|, |u_x|) in a ``quad`` block, k and r in
    ``image`` (the orientation applied)], the pairs first, then the self-symmetric
    pixels. ``slot_const`` is (6, n_v): [a^2, the gain
    a / (2 a^2 + eps), a, sy sx, sx, sy] with sy, sx the signs of k's offsets from the
    axis. ``w_table[class]`` is the sigmoid weight (Eq. 9; a table of ones for no filter).
    ``quad`` is the diversity's transform (:func:`diversity_transform`).
    ``core`` (2, n_core) int [pixel in ``image``, radius class] and ``core_ref`` (its
    a^2) give the Strehl term. ``pstate`` (2, n_v) holds [p_e, v] of the last call and
    is updated; ``work`` is (4, n_v). Returns the Strehl term S.
    """
    cls, qs, src_k, src_r = slot_idx[2], slot_idx[3], slot_idx[4], slot_idx[5]
    a2 = slot_const[0]
    n_v = cls.size
    n_pairs = folded.size - n_v
    pe_w, y_w, vd_w, yd_w = work[0], work[1], work[2], work[3]
    _filtered_parts(image, inv_scale, w_table, cls, src_k, src_r, a2, slot_const[1], pe_w, y_w)
    s = _strehl(image, inv_scale, w_table, core, core_ref, core_norm)
    pe_prev, v_prev = pstate[0], pstate[1]
    v_out = folded[:n_v]
    if have_div:
        qf = quad.ravel()
        nb = quad.shape[1] * quad.shape[2]
        sysx, sx, sy = slot_const[3], slot_const[4], slot_const[5]
        for j in range(n_v):  # FT[A dphi] = v_d - i y_d at k: [EE, EO, OE, OO] by parity
            q = qs[j]
            vd_w[j] = qf[q] - sysx[j] * qf[q + 3 * nb]
            yd_w[j] = -(sx[j] * qf[q + nb] + sy[j] * qf[q + 2 * nb])
        _signed_even_field(pe_w, y_w, vd_w, yd_w, a2, pe_prev, v_prev, s, v_out)
    else:
        _signed_even_field_first(pe_w, y_w, slot_const[2], a2, s, v_out)
    for j in range(n_v):
        pe_prev[j] = pe_w[j]
        v_prev[j] = v_out[j]
    for j in range(n_pairs):
        folded[n_v + j] = y_w[j]
    return s


@njit(cache=True, nogil=True, error_model="numpy", inline="never")
def _filtered_parts(
    image: np.ndarray,
    inv_scale: float,
    w_table: np.ndarray,
    cls: np.ndarray,
    src_k: np.ndarray,
    src_r: np.ndarray,
    a2: np.ndarray,
    y_gain: np.ndarray,
    pe: np.ndarray,
    y: np.ndarray,
) -> None:
    """The filtered even part p_e and the odd field y = gain p_o at each slot.

    The gathers in a loop of their own: the arithmetic after it then runs on contiguous
    arrays and vectorises. w, a^2 and the gain are even, so the filter
    w p + (1 - w) a^2 acts on p_e and p_o separately."""
    for j in range(cls.size):
        pk, pr = image[src_k[j]] * inv_scale, image[src_r[j]] * inv_scale
        w = w_table[cls[j]]
        pe[j] = a2[j] + w * (0.5 * (pk + pr) - a2[j])
        y[j] = w * (0.5 * (pk - pr)) * y_gain[j]


@njit(cache=True, nogil=True, error_model="numpy", inline="never")
def _cell_parts(
    image: np.ndarray,
    inv_scale: float,
    w_table: np.ndarray,
    cls: np.ndarray,
    na: int,
    base: int,
    step_y: int,
    step_x: int,
    a2: np.ndarray,
    y_gain: np.ndarray,
    pe: np.ndarray,
    y: np.ndarray,
    w_cells: np.ndarray,
) -> None:
    """:func:`_filtered_parts` on the cell layout (:func:`fields_cells`), the pixels read
    along each row of cells: one weight per cell for its two places (they share the
    radius; gathered first into ``w_cells``, (na^2,)), and without a transpose, the
    rows' runs of the image as contiguous slices (the loop vectorises)."""
    nb = na * na
    for q in range(nb):
        w_cells[q] = w_table[cls[q]]
    a2_0, a2_1, g0, g1 = a2[:nb], a2[nb:], y_gain[:nb], y_gain[nb:]
    pe0, pe1, y0, y1 = pe[:nb], pe[nb:], y[:nb], y[nb:]
    if step_x == -1:  # flipped along x: the first pair runs backwards, the second forwards
        a2_0, a2_1, g0, g1, pe0, pe1, y0, y1 = a2_1, a2_0, g1, g0, pe1, pe0, y1, y0
    two_base = 2 * base
    for uy in range(na):
        row = base + uy * step_y
        mirror = two_base - row
        h = slice(uy * na, uy * na + na)
        if step_x == 1 or step_x == -1:
            _cell_row(
                image[row : row + na],
                image[mirror - na + 1 : mirror + 1],
                image[row - na + 1 : row + 1],
                image[mirror : mirror + na],
                inv_scale,
                w_cells[h],
                a2_0[h],
                g0[h],
                pe0[h],
                y0[h],
                a2_1[h],
                g1[h],
                pe1[h],
                y1[h],
            )
            continue
        for ux in range(na):  # transposed: the runs go along the image's columns
            j = uy * na + ux
            w = w_cells[j]
            k = row + ux * step_x
            pk, pr = image[k] * inv_scale, image[two_base - k] * inv_scale
            pe0[j] = a2_0[j] + w * (0.5 * (pk + pr) - a2_0[j])
            y0[j] = w * (0.5 * (pk - pr)) * g0[j]
            k = row - ux * step_x
            pk, pr = image[k] * inv_scale, image[two_base - k] * inv_scale
            pe1[j] = a2_1[j] + w * (0.5 * (pk + pr) - a2_1[j])
            y1[j] = w * (0.5 * (pk - pr)) * g1[j]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cell_row(
    k_fwd: np.ndarray,
    r_bwd: np.ndarray,
    k_bwd: np.ndarray,
    r_fwd: np.ndarray,
    inv_scale: float,
    w: np.ndarray,
    a2_0: np.ndarray,
    g0: np.ndarray,
    pe0: np.ndarray,
    y0: np.ndarray,
    a2_1: np.ndarray,
    g1: np.ndarray,
    pe1: np.ndarray,
    y1: np.ndarray,
) -> None:
    """One row of cells: the first pairs' pixels k read forwards and their mirrors
    backwards, the second pairs' the other way round."""
    last = w.size - 1
    for ux in range(w.size):
        wq = w[ux]
        pk, pr = k_fwd[ux] * inv_scale, r_bwd[last - ux] * inv_scale
        pe0[ux] = a2_0[ux] + wq * (0.5 * (pk + pr) - a2_0[ux])
        y0[ux] = wq * (0.5 * (pk - pr)) * g0[ux]
        pk, pr = k_bwd[last - ux] * inv_scale, r_fwd[ux] * inv_scale
        pe1[ux] = a2_1[ux] + wq * (0.5 * (pk + pr) - a2_1[ux])
        y1[ux] = wq * (0.5 * (pk - pr)) * g1[ux]


@njit(cache=True, nogil=True, error_model="numpy")
def _strehl(
    image: np.ndarray,
    inv_scale: float,
    w_table: np.ndarray,
    core: np.ndarray,
    core_ref: np.ndarray,
    core_norm: float,
) -> float:
    """The Strehl term S: the filtered core's projection on the reference core."""
    s = 0.0
    for i in range(core.shape[1]):
        c, ref = core[0, i], core_ref[i]
        s += (ref + w_table[core[1, i]] * (image[c] * inv_scale - ref)) * ref
    s /= core_norm
    return min(max(s, 0.05), 1.0)


@njit(cache=True, nogil=True, error_model="numpy")
def fields_cells(
    image: np.ndarray,
    inv_scale: float,
    w_table: np.ndarray,
    cell_src: np.ndarray,
    cell_const: np.ndarray,
    core: np.ndarray,
    core_ref: np.ndarray,
    core_norm: float,
    quad: np.ndarray,
    have_div: bool,
    pstate: np.ndarray,
    work: np.ndarray,
    blocks: np.ndarray,
) -> float:
    """:func:`fields` on the slots laid out by distance cell, written straight into the
    cells' parity blocks for the pupil-plane projection: ``blocks`` (4 na^2,) float32 =
    [Vee, Yoe, Voo, Yeo] (modal_kernels.quadrant_transforms' input), each pixel pair
    counted twice, the axis pixel once, y signed by side.

    Each cell q = |u_y| na + |u_x| has two places, q and na^2 + q: its first pair, k at
    (+|u_y|, +|u_x|) from the axis (the axis pixel itself at cell 0), and its second,
    k at (+|u_y|, -|u_x|); a cell on an axis has no second pair, its place holds its first
    pixel pair with a^2 = gain = 0 (a finite value the blocks leave out). So each place's
    diversity is at its own cell and its signs are its half's (sy = +1; sx = +1, then
    -1): no index table, no sign rows, no folded vector. Nor a table of pixels: the
    camera's orientation is affine, so a row of cells reads the image along runs.
    ``cell_src`` (1, na^2 + 3) int: [the radius class of each cell, then (base, step_y,
    step_x)], the camera index of cell (|u_y|, |u_x|)'s pixel k being base + |u_y|
    step_y +- |u_x| step_x (first pair, second) and its mirror's 2 base - k;
    ``cell_const`` (3, 2 na^2): [a^2, the gain, a]; ``pstate`` (2, 2 na^2), ``work``
    (>= 3, 2 na^2). The same numbers as :func:`fields` then
    modal_kernels.pupil_quadrants: the weights (+-1, +-2) are exact."""
    a2, a = cell_const[0], cell_const[2]
    na = quad.shape[1]
    nb = na * na
    if (
        cell_src.shape[1] != nb + 3
        or a2.size != 2 * nb
        or work.shape[0] < 3
        or blocks.size < 4 * nb
    ):
        raise ValueError("fields_cells: cell tables or blocks misshapen")
    pe, y = work[0, : 2 * nb], work[1, : 2 * nb]
    src = cell_src[0]
    base, step_y, step_x = src[nb], src[nb + 1], src[nb + 2]
    _cell_parts(
        image,
        inv_scale,
        w_table,
        src[:nb],
        na,
        base,
        step_y,
        step_x,
        a2,
        cell_const[1],
        pe,
        y,
        work[2, :nb],
    )
    s = _strehl(image, inv_scale, w_table, core, core_ref, core_norm)
    pe_prev, v_prev = pstate[0], pstate[1]
    v0, v1 = v_prev[:nb], v_prev[nb:]
    if have_div:
        qf = quad.ravel()
        _signed_even_field_pairs(
            pe,
            y,
            qf[:nb],
            qf[nb : 2 * nb],
            qf[2 * nb : 3 * nb],
            qf[3 * nb :],
            a2,
            pstate,
            s,
            blocks,
        )
    else:
        for h in (slice(0, nb), slice(nb, 2 * nb)):
            _signed_even_field_first(pe[h], y[h], a[h], a2[h], s, v_prev[h])
            pe_prev[h] = pe[h]
        _sum_diff(v0, v1, blocks[:nb], blocks[2 * nb : 3 * nb])  # Vee, Voo
    y0 = y[:nb]
    _sum_diff(y0, y[nb:], blocks[nb : 2 * nb], blocks[3 * nb : 4 * nb])  # Yoe, Yeo
    # The cells on an axis have one pair (their second place is a filler), the axis
    # pixel counts once and has no odd part.
    for q in range(na):
        for c in (q, q * na):
            blocks[c] = blocks[2 * nb + c] = 2.0 * v0[c]
            blocks[nb + c] = blocks[3 * nb + c] = 2.0 * y0[c]
    blocks[0] = blocks[2 * nb] = v0[0]
    blocks[nb] = blocks[3 * nb] = 0.0
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def _signed_even_field_pairs(
    pe: np.ndarray,
    y: np.ndarray,
    ee: np.ndarray,
    eo: np.ndarray,
    oe: np.ndarray,
    oo: np.ndarray,
    a2: np.ndarray,
    pstate: np.ndarray,
    s: float,
    blocks: np.ndarray,
) -> None:
    """:func:`_signed_even_field` on both places of each cell, the diversity read once
    at the cell (sy = +1, sx = +1 then -1); v and p_e replace the last step's in
    ``pstate``, and the cells' blocks [Vee, Voo] = 2 v0 +- 2 v1 go to ``blocks``."""
    nb = ee.size
    _signed_even_field_halves(
        pe[:nb],
        pe[nb:],
        y[:nb],
        y[nb:],
        ee,
        eo,
        oe,
        oo,
        a2[:nb],
        a2[nb:],
        pstate[0, :nb],
        pstate[0, nb:],
        pstate[1, :nb],
        pstate[1, nb:],
        s,
        blocks[:nb],
        blocks[2 * nb : 3 * nb],
    )


@njit(cache=True, nogil=True, error_model="numpy", inline="never")
def _signed_even_field_halves(
    pe0: np.ndarray,
    pe1: np.ndarray,
    y0: np.ndarray,
    y1: np.ndarray,
    ee: np.ndarray,
    eo: np.ndarray,
    oe: np.ndarray,
    oo: np.ndarray,
    a2_0: np.ndarray,
    a2_1: np.ndarray,
    pe_prev0: np.ndarray,
    pe_prev1: np.ndarray,
    v_prev0: np.ndarray,
    v_prev1: np.ndarray,
    s: float,
    vee: np.ndarray,
    voo: np.ndarray,
) -> None:
    """:func:`_signed_even_field_pairs`' loop, on contiguous arrays (it vectorises). The
    diversity's parts are taken to float64 before they are combined, as one sign at a
    time did (d = EE -+ OO, y_d = -(+-EO + OE): the same values)."""
    for j in range(pe0.size):
        e_, o_ = np.float64(ee[j]), np.float64(oo[j])
        eo_, oe_ = np.float64(eo[j]), np.float64(oe[j])
        v0 = _signed_v(pe0[j], y0[j], e_ - o_, -(eo_ + oe_), a2_0[j], pe_prev0[j], v_prev0[j], s)
        v1 = _signed_v(pe1[j], y1[j], e_ + o_, -(oe_ - eo_), a2_1[j], pe_prev1[j], v_prev1[j], s)
        pe_prev0[j], pe_prev1[j] = pe0[j], pe1[j]
        v_prev0[j], v_prev1[j] = v0, v1
        a, b = 2.0 * v0, 2.0 * v1
        vee[j] = a + b
        voo[j] = a - b


@njit(cache=True, nogil=True, inline="never")
def _sum_diff(x0: np.ndarray, x1: np.ndarray, total: np.ndarray, diff: np.ndarray) -> None:
    """total = 2 x0 + 2 x1, diff = 2 x0 - 2 x1 (float32 out): a cell's two pairs."""
    for q in range(x0.size):
        a, b = 2.0 * x0[q], 2.0 * x1[q]
        total[q] = a + b
        diff[q] = a - b


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _signed_v(
    pe: float,
    y: float,
    d: float,
    yd: float,
    a2: float,
    pe_prev: float,
    v_prev: float,
    s: float,
) -> float:
    """|v| from Eq. 5, its sign from the diversity's even part ``d`` (Eq. 6), or where the
    diversity has none, from the last even field."""
    vabs = np.sqrt(abs(pe - (s * a2 + y * y)))
    num = (pe - pe_prev + d * d + yd * yd - 2.0 * y * yd) * d
    num = num if abs(d) > 1e-9 else v_prev + d
    return vabs if num > 0.0 else (-vabs if num < 0.0 else 0.0)


@njit(cache=True, nogil=True, error_model="numpy", inline="never")
def _signed_even_field(
    pe: np.ndarray,
    y: np.ndarray,
    vd: np.ndarray,
    yd: np.ndarray,
    a2: np.ndarray,
    pe_prev: np.ndarray,
    v_prev: np.ndarray,
    s: float,
    v: np.ndarray,
) -> None:
    """|v| from Eq. 5, its sign from the diversity (Eq. 6), or where the diversity has no
    even part, from the last even field. Contiguous arrays only (vectorises); a call of
    its own, so that the compiler sees few arrays to check for overlap."""
    for j in range(v.size):
        v[j] = _signed_v(pe[j], y[j], vd[j], yd[j], a2[j], pe_prev[j], v_prev[j], s)


@njit(cache=True, nogil=True, error_model="numpy", inline="never")
def _signed_even_field_first(
    pe: np.ndarray, y: np.ndarray, a: np.ndarray, a2: np.ndarray, s: float, v: np.ndarray
) -> None:
    """The first iteration, no diversity yet: sign(v0) = sign(a)."""
    for j in range(v.size):
        vabs = np.sqrt(abs(pe[j] - (s * a2[j] + y[j] * y[j])))
        v[j] = vabs if a[j] > 0.0 else (-vabs if a[j] < 0.0 else 0.0)


@njit(cache=True, nogil=True)
def unfold_fields(folded: np.ndarray, slot_idx: np.ndarray, vy: np.ndarray) -> None:
    """The folded fields back on the focal grid: ``vy`` (2, fov*fov) = [v, y]. Pixels
    without a slot (an even grid's unpaired first row and column) are left as they are."""
    ks, rs = slot_idx[0], slot_idx[1]
    n_v = ks.size
    n_pairs = folded.size - n_v
    v, y = vy[0], vy[1]
    for j in range(n_v):
        k, r = ks[j], rs[j]
        v[k] = folded[j]
        v[r] = folded[j]
        yj = folded[n_v + j] if j < n_pairs else 0.0
        y[k] = yj
        y[r] = -yj


@njit(cache=True, nogil=True)
def focal_stages(
    image: np.ndarray,
    a2_sum: float,
    corner: np.ndarray,
    min_flux_snr: float,
    adaptive: bool,
    noise_sigma: float,
    snr_threshold: float,
    width: float,
    filt: np.ndarray,
    w_table: np.ndarray,
    w_key: np.ndarray,
    have_div: bool,
    applied: np.ndarray,
    applied_prev: np.ndarray,
    pupil: np.ndarray,
    fwd_t: np.ndarray,
    dwork: np.ndarray,
    quad: np.ndarray,
    slot_idx: np.ndarray,
    slot_const: np.ndarray,
    core: np.ndarray,
    core_ref: np.ndarray,
    core_norm: float,
    fstate: np.ndarray,
    pstate: np.ndarray,
    swork: np.ndarray,
    folded: np.ndarray,
    blocks: np.ndarray,
    unfold: bool,
) -> StepResult:
    """Normalise, filter, transform the diversity and compute the fields (Eqs. 1-9).

    ``image`` is the camera's (flat); ``corner`` and the slots have the orientation
    applied. ``filt`` is (4, m) float: ring-peak radii, their log heights, the distinct
    pixel radii (rows 0-2, padded), and [max r_c, r_c step, n peaks, n radii] (row 3).
    ``w_table`` holds the sigmoid weight of each distinct radius, then as many ones (the
    weights of no filter), then :func:`window_table`'s factors. ``fstate`` is
    (3, fov*fov): [the engine's normalised image, v, y], v and y written only if
    ``unfold`` (the modal step reads ``folded``), row 0 never (the engine keeps the
    camera image the step read, for FastAndFurious.image). With ``blocks`` not empty the
    fields go to the cells' parity blocks instead (:func:`fields_cells`, ``slot_idx`` and
    ``slot_const`` then its ``cell_src`` and ``cell_const``).
    The slot arrays, ``pstate`` and ``swork`` are :func:`fields`'; ``fwd_t`` is
    :func:`diversity_transform_t`'s.
    ``noise_sigma`` < 0 means: estimate it from the corners.
    Returns (status, flux scale, corner noise sigma, r_c, Strehl term); on a rejected
    frame (status != OK) nothing has been written.
    """
    scale, sigma = flux_noise(image, a2_sum, corner)
    if scale <= 0.0:
        return NO_FLUX, scale, sigma, np.nan, np.nan
    # A frame whose total flux is within a few noise sigmas of zero would set the
    # normalisation, and so the loop gain, at random: reject it (the loop holds).
    noise = sigma if noise_sigma < 0.0 else noise_sigma
    if scale * a2_sum < min_flux_snr * noise * np.sqrt(image.size):
        return LOW_FLUX, scale, sigma, np.nan, np.nan
    n_peaks, n_radii = int(filt[3, 2]), int(filt[3, 3])
    max_rc = filt[3, 0]
    rc = np.nan
    if adaptive:
        rel_sigma = noise / scale
        rc = max_rc
        if rel_sigma > 0.0:
            rc = cutoff_radius(
                log(snr_threshold * rel_sigma), filt[0, :n_peaks], filt[1, :n_peaks], max_rc
            )
        window_table(rc, width, filt[3, 1], max_rc, filt[2, :n_radii], w_table, w_key)
        w = w_table
    else:
        w = w_table[n_radii:]  # a row of ones kept after the sigmoid table
    if have_div:
        diversity_transform_t(applied, applied_prev, pupil, fwd_t, dwork, quad)
    args = (image, 1.0 / scale, w, slot_idx, slot_const, core, core_ref, core_norm, quad)
    if blocks.size > 0:
        strehl = fields_cells(*args, have_div, pstate, swork, blocks)
    else:
        strehl = fields(*args, have_div, pstate, swork, folded)
    if unfold:
        unfold_fields(folded, slot_idx, fstate[1:])
    return OK, scale, sigma, rc, strehl
