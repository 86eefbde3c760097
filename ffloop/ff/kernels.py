"""Compiled parts of the F&F step (numba). :func:`step_modal` runs the whole step in one
call; each stage is also a kernel of its own (the benchmark times them one by one, and
the engine's no-basis path calls :func:`focal_stages`). Kernels write into the buffers
they are handed and allocate nothing.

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
    ``corner`` holds those pairs as indices of ``image`` (orientation applied).
    """
    total = _sum(image)  # the orientation only permutes the pixels
    if not total > 0.0:
        return -1.0, 0.0
    n = corner.shape[0]
    s0 = s1 = s2 = s3 = 0.0
    m = n - n % 4
    for i in range(0, m, 4):
        d0 = image[corner[i, 0]] - image[corner[i, 1]]
        d1 = image[corner[i + 1, 0]] - image[corner[i + 1, 1]]
        d2 = image[corner[i + 2, 0]] - image[corner[i + 2, 1]]
        d3 = image[corner[i + 3, 0]] - image[corner[i + 3, 1]]
        s0 += d0 * d0
        s1 += d1 * d1
        s2 += d2 * d2
        s3 += d3 * d3
    for i in range(m, n):
        d = image[corner[i, 0]] - image[corner[i, 1]]
        s0 += d * d
    return total / a2_sum, np.sqrt(((s0 + s1) + (s2 + s3)) / (2.0 * max(n, 1)))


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

    r_c is rounded to ``step``; the table is recomputed only when (r_c index, width),
    kept in ``key``, changes. Far outside r_c the weight is 0 to machine precision: the
    exponent is clipped to +-60 to avoid overflow. ``table`` is (3 * n radii,):
    [w, ones (untouched), exp(r / width)]: exp((r - r_c) / width) is computed as
    exp(r / width) exp(-r_c / width), one exponential per call instead of one per
    radius (r_c moves with the flux, frame to frame), unless the factors could overflow.
    """
    i = float(round(min(max(rc, 0.0), max_rc) / step))
    if i == key[0] and width == key[1]:
        return
    r_c = i * step
    n = radii.size
    inv = 1.0 / width
    if max(radii.max(), max_rc) * inv < 600.0:
        factors = table[2 * n : 3 * n]
        if width != key[1]:
            for j in range(n):
                factors[j] = exp(radii[j] * inv)
        shift = exp(-r_c * inv)
        lo, hi = exp(-60.0), exp(60.0)
        for j in range(n):
            table[j] = 1.0 / (1.0 + min(max(factors[j] * shift, lo), hi))
    else:
        for j in range(n):
            x = min(max((radii[j] - r_c) * inv, -60.0), 60.0)
            table[j] = 1.0 / (1.0 + exp(x))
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
    na, nh = fwd.shape[1], fwd.shape[2]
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
    re, im = fwd[0], fwd[1]
    np.dot(blocks[0], re.T, half[0])  # along x: cosine part of the x-even blocks
    np.dot(blocks[1], im.T, half[1])  # sine part of the x-odd blocks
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
    a2, y_gain = slot_const[0], slot_const[1]
    n_v = cls.size
    n_pairs = folded.size - n_v
    pe_w, y_w, vd_w, yd_w = work[0], work[1], work[2], work[3]
    # The gathers in a loop of their own: the arithmetic below then runs on contiguous
    # arrays and vectorises. w, a^2 and the gain are even, so the filter
    # w p + (1 - w) a^2 acts on p_e and p_o separately.
    for j in range(n_v):
        pk, pr = image[src_k[j]] * inv_scale, image[src_r[j]] * inv_scale
        w = w_table[cls[j]]
        pe_w[j] = a2[j] + w * (0.5 * (pk + pr) - a2[j])
        y_w[j] = w * (0.5 * (pk - pr)) * y_gain[j]
    s = 0.0
    for i in range(core.shape[1]):
        c, ref = core[0, i], core_ref[i]
        s += (ref + w_table[core[1, i]] * (image[c] * inv_scale - ref)) * ref
    s /= core_norm
    s = min(max(s, 0.05), 1.0)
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
        vabs = np.sqrt(abs(pe[j] - (s * a2[j] + y[j] * y[j])))
        d = vd[j]
        num = (pe[j] - pe_prev[j] + d * d + yd[j] * yd[j] - 2.0 * y[j] * yd[j]) * d
        num = num if abs(d) > 1e-9 else v_prev[j] + d
        v[j] = vabs if num > 0.0 else (-vabs if num < 0.0 else 0.0)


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
    fwd: np.ndarray,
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
    unfold: bool,
) -> StepResult:
    """Normalise, filter, transform the diversity and compute the fields (Eqs. 1-9).

    ``image`` is the camera's (flat); ``corner`` and the slots have the orientation
    applied. ``filt`` is (4, m) float: ring-peak radii, their log heights, the distinct
    pixel radii (rows 0-2, padded), and [max r_c, r_c step, n peaks, n radii] (row 3).
    ``w_table`` holds the sigmoid weight of each distinct radius, then as many ones (the
    weights of no filter), then :func:`window_table`'s factors. ``fstate`` is
    (3, fov*fov): [a copy of ``image``, v, y], v and y written only if ``unfold`` (the
    modal step reads ``folded``).
    The slot arrays, ``pstate`` and ``swork`` are :func:`fields`'.
    ``noise_sigma`` < 0 means: estimate it from the corners.
    Returns (status, flux scale, corner noise sigma, r_c, Strehl term); on a rejected
    frame (status != OK) nothing but the image copy has been written.
    """
    p = fstate[0]
    for k in range(p.size):
        p[k] = image[k]  # for FastAndFurious.image
    scale, sigma = flux_noise(image, a2_sum, corner)
    if scale <= 0.0:
        return NO_FLUX, scale, sigma, np.nan, np.nan
    # A frame whose total flux is within a few noise sigmas of zero would set the
    # normalisation, and so the loop gain, at random: reject it (the loop holds).
    noise = sigma if noise_sigma < 0.0 else noise_sigma
    if scale * a2_sum < min_flux_snr * noise * np.sqrt(p.size):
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
        diversity_transform(applied, applied_prev, pupil, fwd, dwork, quad)
    strehl = fields(
        image,
        1.0 / scale,
        w,
        slot_idx,
        slot_const,
        core,
        core_ref,
        core_norm,
        quad,
        have_div,
        pstate,
        swork,
        folded,
    )
    if unfold:
        unfold_fields(folded, slot_idx, fstate[1:])
    return OK, scale, sigma, rc, strehl


@njit(cache=True, nogil=True, fastmath=True)
def _rows_dot(m: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = m @ x (float32 rows and sums). Pass slices, not offsets: an offset index
    (x[x0 + j]) stops the loop from being vectorised."""
    for i in range(m.shape[0]):
        row = m[i]
        s = np.float32(0.0)
        for j in range(row.size):
            s += row[j] * x[j]
        out[i] = s


@njit(cache=True, nogil=True, fastmath=True)
def _rows_combine(t: np.ndarray, m: np.ndarray, out: np.ndarray) -> None:
    """out = t @ m, four rows of ``m`` per pass over ``out`` (float32)."""
    out[:] = 0.0
    r = m.shape[0]
    i = 0
    while i + 4 <= r:
        t0, t1, t2, t3 = t[i], t[i + 1], t[i + 2], t[i + 3]
        m0, m1, m2, m3 = m[i], m[i + 1], m[i + 2], m[i + 3]
        for j in range(out.size):
            out[j] += t0 * m0[j] + t1 * m1[j] + t2 * m2[j] + t3 * m3[j]
        i += 4
    while i < r:
        t0, m0 = t[i], m[i]
        for j in range(out.size):
            out[j] += t0 * m0[j]
        i += 1


@njit(cache=True, nogil=True, fastmath=True)
def modal_correction(
    folded: np.ndarray,
    n_v: int,
    proj_v: np.ndarray,
    proj_y: np.ndarray,
    lift: np.ndarray,
    synth_e: np.ndarray,
    synth_o: np.ndarray,
    cols: np.ndarray,
    fwork: np.ndarray,
    coefficients: np.ndarray,
    correction: np.ndarray,
) -> None:
    """Modal projection and smoothed synthesis of the folded fields, by parity.

    z = [P_v @ v, P_y @ y] (the folded vector split at ``n_v``), then the mode
    coefficients and the synthesis weights [c; t_e; t_o] = lift @ z, or, when ``lift``
    has only the rows of c, c = lift @ z and t = z (the engine folds the weights into P
    when the even weights depend on v only and the odd ones on y only). Then the even
    and odd parts of the map over the pupil pixel pairs ``cols`` (k and n*n-1-k):
    map_e = t_e @ W_e, map_o = t_o @ W_o. The large matrices, P and W, are float32 as
    is their arithmetic (memory traffic and SIMD width); the small lift is float64.
    ``fwork`` is float32 work space. Writes ``coefficients`` and ``correction`` on the
    pixel pairs of ``cols``: the rest of ``correction`` is left alone (zero off the
    support; the engine never writes it).
    """
    n_f = folded.size
    r_v, r_y = proj_v.shape[0], proj_y.shape[0]
    r_e, r_o = synth_e.shape[0], synth_o.shape[0]
    r_p = r_v + r_y
    n_c = coefficients.size
    n_cols = cols.size
    if fwork.size < n_f + r_p + r_e + r_o + 2 * n_cols:
        raise ValueError("modal_correction: work array too small")
    if lift.shape[0] == n_c and r_p != r_e + r_o:
        raise ValueError("modal_correction: projections must give the synthesis weights")
    x = fwork[:n_f]
    z = fwork[n_f : n_f + r_p]
    t = fwork[n_f + r_p : n_f + r_p + r_e + r_o]
    me = fwork[n_f + r_p + r_e + r_o : n_f + r_p + r_e + r_o + n_cols]
    mo = fwork[n_f + r_p + r_e + r_o + n_cols : n_f + r_p + r_e + r_o + 2 * n_cols]
    for j in range(n_f):
        x[j] = folded[j]
    _rows_dot(proj_v, x[:n_v], z[:r_v])
    _rows_dot(proj_y, x[n_v:], z[r_v:])
    for m in range(lift.shape[0]):  # [coefficients; t] = lift @ z
        row = lift[m]
        s = 0.0
        for i in range(r_p):
            s += row[i] * z[i]
        if m < n_c:
            coefficients[m] = s
        else:
            t[m - n_c] = s
    if lift.shape[0] == n_c:
        t = z
    _rows_combine(t[:r_e], synth_e, me)
    _rows_combine(t[r_e:], synth_o, mo)
    last = correction.size - 1
    for j in range(n_cols):
        k = cols[j]
        correction[last - k] = me[j] - mo[j]
        correction[k] = me[j] + mo[j]  # after the mirror: an odd grid's centre is even


@njit(cache=True, nogil=True)
def integrate(
    applied: np.ndarray,
    correction: np.ndarray,
    gain: float,
    leak: float,
    from_applied: bool,
    out: np.ndarray,
    applied_prev: np.ndarray,
) -> None:
    """The control law: out = (1 - leak) base - gain correction, where the
    base is the controller's own last command ``out``, or ``applied`` when
    ``from_applied`` (the first step after a reset, or after the device limited the last
    command). Remembers ``applied`` for the diversity.

    Integrating its own command keeps what the device did wrong (hidden gains, fitting,
    a SAXO loop's reading of the offsets) out of the integrator: fed back, the device's
    error was compounded every iteration and the loop drifted away. The diversity still
    uses what the device really applied.
    """
    keep = 1.0 - leak
    for k in range(out.size):
        base = applied[k] if from_applied else out[k]
        out[k] = keep * base - gain * correction[k]
        applied_prev[k] = applied[k]


@njit(cache=True, nogil=True)
def remove_modes(
    coefficients: np.ndarray, q: np.ndarray, maps: np.ndarray, correction: np.ndarray
) -> None:
    """correction -= sum_j (q_j . coefficients) maps_j: the components of the estimate
    that the loop leaves alone (e.g. global tip-tilt, owned by another loop)."""
    for j in range(q.shape[0]):
        alpha = 0.0
        for i in range(coefficients.size):
            alpha += q[j, i] * coefficients[i]
        m = maps[j]
        for k in range(correction.size):
            correction[k] -= alpha * m[k]


# The modal step's arrays are carved from three buffers, one per dtype, so that the
# compiled call takes a handful of arguments (numba's dispatch pays for each array argument,
# docs/performance.md). ``layout[slot]`` = (offset, d0, d1, d2) in that slot's buffer, unused
# dimensions 1; the engine packs the buffers in this order (F64_SLOTS, then I64_SLOTS,
# then F32_SLOTS, one layout row each).
F64_SLOTS = (
    "filt",
    "w_table",
    "w_key",
    "applied_prev",
    "pupil",
    "slot_const",
    "core_ref",
    "fstate",
    "pstate",
    "swork",
    "folded",
    "lift",
    "correction",
    "command",
    "scalars",
    "free_q",
    "free_maps",
)
I64_SLOTS = ("corner", "slot_idx", "core", "cols")
F32_SLOTS = (
    "fwd",
    "dwork",
    "quad",
    "proj_v",
    "proj_y",
    "synth_e",
    "synth_o",
    "fwork",
    "coefficients",
)
(
    FILT,
    W_TABLE,
    W_KEY,
    APPLIED_PREV,
    PUPIL,
    SLOT_CONST,
    CORE_REF,
    FSTATE,
    PSTATE,
    SWORK,
    FOLDED,
    LIFT,
    CORRECTION,
    COMMAND,
    SCALARS,
    FREE_Q,
    FREE_MAPS,
) = range(len(F64_SLOTS))
CORNER, SLOT_IDX, CORE, COLS = range(len(F64_SLOTS), len(F64_SLOTS) + len(I64_SLOTS))
FWD, DWORK, QUAD, PROJ_V, PROJ_Y, SYNTH_E, SYNTH_O, FWORK, COEFFICIENTS = range(
    len(F64_SLOTS) + len(I64_SLOTS), len(F64_SLOTS) + len(I64_SLOTS) + len(F32_SLOTS)
)
# SCALARS holds [a^2 sum, core norm, min flux S/N].


@njit(cache=True, nogil=True, inline="always")
def _flat(buf: np.ndarray, layout: np.ndarray, slot: int) -> np.ndarray:
    o = layout[slot, 0]
    return buf[o : o + layout[slot, 1] * layout[slot, 2] * layout[slot, 3]]


@njit(cache=True, nogil=True, inline="always")
def _mat(buf: np.ndarray, layout: np.ndarray, slot: int) -> np.ndarray:
    return _flat(buf, layout, slot).reshape((layout[slot, 1], layout[slot, 2]))


@njit(cache=True, nogil=True, inline="always")
def _cube(buf: np.ndarray, layout: np.ndarray, slot: int) -> np.ndarray:
    return _flat(buf, layout, slot).reshape((layout[slot, 1], layout[slot, 2], layout[slot, 3]))


@njit(cache=True, nogil=True)
def step_modal(
    image: np.ndarray,
    applied: np.ndarray,
    f64: np.ndarray,
    i64: np.ndarray,
    f32: np.ndarray,
    layout: np.ndarray,
    adaptive: bool,
    noise_sigma: float,
    snr_threshold: float,
    width: float,
    have_div: bool,
    gain: float,
    leak: float,
    from_applied: bool,
    free_modes: bool,
) -> StepResult:
    """The whole F&F step with a modal basis: :func:`focal_stages`, then
    :func:`modal_correction`, :func:`remove_modes` (when ``free_modes``) and
    :func:`integrate`, on the packed buffers (see F64_SLOTS).
    Returns (status, flux scale, corner noise sigma, r_c, Strehl term); a rejected frame
    leaves the command and the loop state as they were."""
    scalars = _flat(f64, layout, SCALARS)
    folded = _flat(f64, layout, FOLDED)
    status, scale, sigma, rc, strehl = focal_stages(
        image,
        scalars[0],
        _mat(i64, layout, CORNER),
        scalars[2],
        adaptive,
        noise_sigma,
        snr_threshold,
        width,
        _mat(f64, layout, FILT),
        _flat(f64, layout, W_TABLE),
        _flat(f64, layout, W_KEY),
        have_div,
        applied,
        _flat(f64, layout, APPLIED_PREV),
        _flat(f64, layout, PUPIL),
        _cube(f32, layout, FWD),
        _flat(f32, layout, DWORK),
        _cube(f32, layout, QUAD),
        _mat(i64, layout, SLOT_IDX),
        _mat(f64, layout, SLOT_CONST),
        _mat(i64, layout, CORE),
        _flat(f64, layout, CORE_REF),
        scalars[1],
        _mat(f64, layout, FSTATE),
        _mat(f64, layout, PSTATE),
        _mat(f64, layout, SWORK),
        folded,
        False,
    )
    if status != OK:
        return status, scale, sigma, rc, strehl
    correction = _flat(f64, layout, CORRECTION)
    coefficients = _flat(f32, layout, COEFFICIENTS)
    modal_correction(
        folded,
        layout[SLOT_IDX, 2],
        _mat(f32, layout, PROJ_V),
        _mat(f32, layout, PROJ_Y),
        _mat(f64, layout, LIFT),
        _mat(f32, layout, SYNTH_E),
        _mat(f32, layout, SYNTH_O),
        _flat(i64, layout, COLS),
        _flat(f32, layout, FWORK),
        coefficients,
        correction,
    )
    if free_modes:
        remove_modes(
            coefficients, _mat(f64, layout, FREE_Q), _mat(f64, layout, FREE_MAPS), correction
        )
    integrate(
        applied,
        correction,
        gain,
        leak,
        from_applied,
        _flat(f64, layout, COMMAND),
        _flat(f64, layout, APPLIED_PREV),
    )
    return status, scale, sigma, rc, strehl
