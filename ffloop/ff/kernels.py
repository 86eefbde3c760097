"""Compiled parts of the F&F step (numba). :func:`step_modal` runs the whole step in one
call; each stage is also a kernel of its own (the benchmark times them one by one, and
the engine's no-basis path calls :func:`focal_stages`). Kernels write into the buffers
they are handed and allocate nothing.

Array conventions: focal-plane arrays are flat (fov*fov,), ``reflect`` is the flat index
of each pixel's point reflection through the optical axis. Pupil arrays are flat (n*n,).
"""

from __future__ import annotations

from math import exp, log

import numpy as np
from numba import njit

# Status codes returned by the step kernels (the engine turns them into ValueErrors).
OK = 0
NO_FLUX = 1
LOW_FLUX = 2


@njit(cache=True, nogil=True)
def gather_normalise(image, orient, a2_sum, corner, p):
    """p = oriented image / flux scale; returns (scale, corner noise std in image units).

    The noise estimate uses differences of horizontally adjacent corner pixels, which
    cancels the smooth PSF halo that the plain std of the corners would count as noise.
    """
    total = 0.0
    for k in range(p.size):
        x = image[orient[k]]
        p[k] = x
        total += x
    if not total > 0.0:
        return -1.0, 0.0
    scale = total / a2_sum
    inv = 1.0 / scale
    for k in range(p.size):
        p[k] *= inv
    s2 = 0.0
    n = corner.shape[0]
    for i in range(n):
        d = image[orient[corner[i, 0]]] - image[orient[corner[i, 1]]]
        s2 += d * d
    sigma = np.sqrt(s2 / (2.0 * max(n, 1)))
    return scale, sigma


@njit(cache=True, nogil=True)
def cutoff_radius(log_level, peak_radii, log_heights, max_rc):
    """Radius where the ring-peak envelope crosses ``log_level`` (log interpolation)."""
    for m in range(log_heights.size):
        if log_heights[m] < log_level:
            if m == 0:
                return 0.0
            r0, r1 = peak_radii[m - 1], peak_radii[m]
            h0, h1 = log_heights[m - 1], log_heights[m]
            return r0 + (r1 - r0) * (h0 - log_level) / (h0 - h1)
    return max_rc


@njit(cache=True, nogil=True)
def window_table(rc, width, step, max_rc, radii, table, key):
    """Sigmoid weight w(r) = 1 / (1 + exp((r - r_c) / width)) for each distinct radius.

    r_c is rounded to ``step``; the table is recomputed only when (r_c index, width),
    kept in ``key``, changes. Far outside r_c the weight is 0 to machine precision: the
    exponent is clipped to +-60 to avoid overflow.
    """
    i = float(round(min(max(rc, 0.0), max_rc) / step))
    if i == key[0] and width == key[1]:
        return
    r_c = i * step
    inv = 1.0 / width
    for j in range(radii.size):
        x = min(max((radii[j] - r_c) * inv, -60.0), 60.0)
        table[j] = 1.0 / (1.0 + exp(x))
    key[0] = i
    key[1] = width


def diversity_work_size(n: int, na: int, nh: int) -> int:
    """Floats of work space :func:`diversity_transform` needs."""
    return n * n + 4 * nh * (nh + na)


@njit(cache=True, nogil=True)
def diversity_transform(applied, applied_prev, pupil, fwd, work, quad):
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
    blocks = work[n * n: n * n + 4 * nh * nh].reshape((2, 2 * nh, nh))
    for j in range(nh):
        j2 = n - 1 - j
        cy = 0.0 if j2 == j else 1.0  # the centre row of an odd grid is its own mirror
        row, mirror = d[j * n: j * n + n], d[j2 * n: j2 * n + n]
        for l in range(nh):
            l2 = n - 1 - l
            cx = 0.0 if l2 == l else 1.0
            ep, om = row[l] + cy * mirror[l], row[l] - mirror[l]  # even/odd along y
            ep2, om2 = row[l2] + cy * mirror[l2], row[l2] - mirror[l2]  # mirror column
            blocks[0, j, l] = ep + cx * ep2  # Dee
            blocks[0, nh + j, l] = om + cx * om2  # Doe
            blocks[1, j, l] = ep - ep2  # Deo
            blocks[1, nh + j, l] = om - om2  # Doo
    half = work[n * n + 4 * nh * nh: n * n + 4 * nh * (nh + na)].reshape((2, 2 * nh, na))
    re, im = fwd[0], fwd[1]
    np.dot(blocks[0], re.T, half[0])  # along x: cosine part of the x-even blocks
    np.dot(blocks[1], im.T, half[1])  # sine part of the x-odd blocks
    np.dot(re, half[0, :nh], quad[0])  # EE
    np.dot(re, half[1, :nh], quad[1])  # EO
    np.dot(im, half[0, nh:], quad[2])  # OE
    np.dot(im, half[1, nh:], quad[3])  # OO


@njit(cache=True, nogil=True)
def fields(p, w_table, w_class, reflect, const, core, core_ref, core_norm, quad, have_div,
           pe_prev, v_prev, fold_pos, n_pairs, unpaired, v_out, y_out, folded):
    """Eqs. 4-8 in one pass: filter the image, then the odd field y and signed even field v.

    ``w_table[w_class[k]]`` is pixel k's sigmoid weight (Eq. 9; a table of ones for no
    filter); ``p`` is filtered in place. ``const`` is (3, fov*fov): a, a^2 and the gain
    a / (2 a^2 + eps). ``quad`` is the diversity's transform from
    :func:`diversity_transform`: FT[A dphi] = v_d - i y_d.
    v is even and y odd, so ``folded`` = [v on self-symmetric pixels, v on one pixel of
    each pair, y on the same pixels]: ``fold_pos[k]`` is k's slot for v (-1 for the other
    pixel of a pair) and ``fold_pos[k] + n_pairs`` its slot for y.
    Each pixel pair is computed once, on its first pixel, as its fields are even (v) and
    odd (y) under ``reflect``. Updates ``pe_prev`` and ``v_prev`` for the next call;
    returns the Strehl term S.
    """
    a, a2, y_gain = const[0], const[1], const[2]
    n = p.size
    fov = int(np.sqrt(n))
    c = fov // 2
    for k in range(n):
        p[k] = a2[k] + w_table[w_class[k]] * (p[k] - a2[k])
    s = 0.0
    for j in range(core.size):
        s += p[core[j]] * core_ref[j]
    s /= core_norm
    s = min(max(s, 0.05), 1.0)
    ee, eo, oe, oo = quad[0], quad[1], quad[2], quad[3]
    # Pixel k is computed with its mirror r: p_e is even and p_o odd, a, a^2 and the y
    # gain are even, v_d even and y_d odd, so r's v is k's and r's y is -k's.
    for iy in range(fov):
        ay = abs(iy - c)
        sy = 1.0 if iy >= c else -1.0
        for ix in range(fov):
            k = iy * fov + ix
            r = reflect[k]
            if r < k:
                continue  # done with its mirror
            pe = 0.5 * (p[k] + p[r])
            po = 0.5 * (p[k] - p[r])
            y = po * y_gain[k]
            vabs = np.sqrt(abs(pe - (s * a2[k] + y * y)))
            if have_div:
                ax = abs(ix - c)
                sx = 1.0 if ix >= c else -1.0
                vd = ee[ay, ax] - sy * sx * oo[ay, ax]
                yd = -(sx * eo[ay, ax] + sy * oe[ay, ax])
                if abs(vd) > 1e-9:
                    num = (pe - pe_prev[k] + vd * vd + yd * yd - 2.0 * y * yd) * vd
                else:
                    # No even diversity here: predict the sign from the last even field.
                    num = v_prev[k] + vd
            else:
                num = a[k]  # first iteration: sign(v0) = sign(a)
            v = vabs if num > 0 else (-vabs if num < 0 else 0.0)
            if unpaired and (iy == 0 or ix == 0):
                # On an even grid the first row and column have no mirror pixel: their
                # even/odd split is meaningless, so they carry no wavefront information.
                v = 0.0
                y = 0.0
            v_out[k] = v
            y_out[k] = y
            pe_prev[k] = pe
            v_prev[k] = v
            fp = fold_pos[k]
            if fp >= 0:
                folded[fp] = v
                if r != k:
                    folded[fp + n_pairs] = y
            if r != k:
                v_out[r] = v
                y_out[r] = -y
                pe_prev[r] = pe
                v_prev[r] = v
                fp = fold_pos[r]
                if fp >= 0:
                    folded[fp] = v
                    folded[fp + n_pairs] = -y
    return s


@njit(cache=True, nogil=True)
def focal_stages(image, pix, a2_sum, corner, min_flux_snr, adaptive, noise_sigma,
                 snr_threshold, width, filt, w_table, w_key, have_div, applied, applied_prev,
                 pupil, fwd, dwork, quad, reflect, const, core, core_ref, core_norm, fstate,
                 n_pairs, folded):
    """Normalise, filter, transform the diversity and compute the fields (Eqs. 1-9).

    ``pix`` is (3, fov*fov) int: [orientation gather, fold position, radius class].
    ``filt`` is (4, m) float: ring-peak radii, their log heights, the distinct pixel
    radii (rows 0-2, padded), and [max r_c, r_c step, n peaks, n radii] (row 3).
    ``w_table`` holds the sigmoid weight of each distinct radius, then as many ones (the
    weights of no filter). ``fstate`` is (5, fov*fov): [p, pe_prev, v_prev, v, y].
    ``noise_sigma`` < 0 means: estimate it from the corners.
    Returns (status, flux scale, corner noise sigma, r_c, Strehl term); on a rejected
    frame (status != OK) nothing but ``p`` has been written.
    """
    p = fstate[0]
    scale, sigma = gather_normalise(image, pix[0], a2_sum, corner, p)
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
            rc = cutoff_radius(log(snr_threshold * rel_sigma), filt[0, :n_peaks],
                               filt[1, :n_peaks], max_rc)
        window_table(rc, width, filt[3, 1], max_rc, filt[2, :n_radii], w_table, w_key)
        w = w_table
    else:
        w = w_table[n_radii:]  # a row of ones kept after the sigmoid table
    if have_div:
        diversity_transform(applied, applied_prev, pupil, fwd, dwork, quad)
    unpaired = int(np.sqrt(p.size)) % 2 == 0
    strehl = fields(p, w, pix[2], reflect, const, core, core_ref, core_norm, quad, have_div,
                    fstate[1], fstate[2], pix[1], n_pairs, unpaired, fstate[3], fstate[4],
                    folded)
    return OK, scale, sigma, rc, strehl


@njit(cache=True, nogil=True, fastmath=True)
def _rows_dot(m, x, out):
    """out = m @ x (float32 rows and sums). Pass slices, not offsets: an offset index
    (x[x0 + j]) stops the loop from being vectorised."""
    for i in range(m.shape[0]):
        row = m[i]
        s = np.float32(0.0)
        for j in range(row.size):
            s += row[j] * x[j]
        out[i] = s


@njit(cache=True, nogil=True, fastmath=True)
def _rows_combine(t, m, out):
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
def modal_correction(folded, n_v, proj_v, proj_y, lift, synth_e, synth_o, cols, fwork,
                     coefficients, correction):
    """Modal projection and smoothed synthesis of the folded fields, by parity.

    [c; t_e; t_o] = lift @ [P_v @ v, P_y @ y] (the folded vector split at ``n_v``; c the
    mode coefficients), then the even and odd parts of the map over the pupil pixel pairs
    ``cols`` (k and n*n-1-k): map_e = t_e @ W_e, map_o = t_o @ W_o. The large
    matrices, P and W, are float32 as is their arithmetic (memory traffic and SIMD
    width); the small lift is float64. ``fwork`` is float32 work space.
    Writes ``coefficients`` and ``correction`` (n*n, zero off the support).
    """
    n_f = folded.size
    r_v, r_y = proj_v.shape[0], proj_y.shape[0]
    r_e, r_o = synth_e.shape[0], synth_o.shape[0]
    r_p = r_v + r_y
    n_cols = cols.size
    if fwork.size < n_f + r_p + r_e + r_o + 2 * n_cols:
        raise ValueError("modal_correction: work array too small")
    x = fwork[:n_f]
    z = fwork[n_f: n_f + r_p]
    t = fwork[n_f + r_p: n_f + r_p + r_e + r_o]
    me = fwork[n_f + r_p + r_e + r_o: n_f + r_p + r_e + r_o + n_cols]
    mo = fwork[n_f + r_p + r_e + r_o + n_cols: n_f + r_p + r_e + r_o + 2 * n_cols]
    for j in range(n_f):
        x[j] = folded[j]
    _rows_dot(proj_v, x[:n_v], z[:r_v])
    _rows_dot(proj_y, x[n_v:], z[r_v:])
    for m in range(lift.shape[0]):  # [coefficients; t] = lift @ z
        row = lift[m]
        s = 0.0
        for i in range(r_p):
            s += row[i] * z[i]
        if m < coefficients.size:
            coefficients[m] = s
        else:
            t[m - coefficients.size] = s
    _rows_combine(t[:r_e], synth_e, me)
    _rows_combine(t[r_e:], synth_o, mo)
    correction[:] = 0.0
    last = correction.size - 1
    for j in range(n_cols):
        k = cols[j]
        correction[last - k] = me[j] - mo[j]
        correction[k] = me[j] + mo[j]  # after the mirror: an odd grid's centre is even


@njit(cache=True, nogil=True)
def integrate(applied, correction, gain, leak, out, applied_prev):
    """out = (1 - leak) applied - gain correction; remember ``applied`` for the diversity."""
    keep = 1.0 - leak
    for k in range(out.size):
        out[k] = keep * applied[k] - gain * correction[k]
        applied_prev[k] = applied[k]


# The modal step's arrays are carved from three buffers, one per dtype, so that the
# compiled call takes a handful of arguments (numba's dispatch costs ~0.15 us per array
# argument). ``layout[slot]`` = (offset, d0, d1, d2) in that slot's buffer, unused
# dimensions 1; the engine packs the buffers in this order (F64_SLOTS, then I64_SLOTS,
# then F32_SLOTS, one layout row each).
F64_SLOTS = ("filt", "w_table", "w_key", "applied_prev", "pupil", "const", "core_ref",
             "fstate", "folded", "lift", "correction", "command", "scalars")
I64_SLOTS = ("pix", "corner", "reflect", "core", "cols", "counts")
F32_SLOTS = ("fwd", "dwork", "quad", "proj_v", "proj_y", "synth_e", "synth_o", "fwork",
             "coefficients")
(FILT, W_TABLE, W_KEY, APPLIED_PREV, PUPIL, CONST, CORE_REF, FSTATE, FOLDED, LIFT,
 CORRECTION, COMMAND, SCALARS) = range(len(F64_SLOTS))
PIX, CORNER, REFLECT, CORE, COLS, COUNTS = range(len(F64_SLOTS), len(F64_SLOTS) + len(I64_SLOTS))
FWD, DWORK, QUAD, PROJ_V, PROJ_Y, SYNTH_E, SYNTH_O, FWORK, COEFFICIENTS = range(
    len(F64_SLOTS) + len(I64_SLOTS), len(F64_SLOTS) + len(I64_SLOTS) + len(F32_SLOTS))
# SCALARS holds [a^2 sum, core norm, min flux S/N]; COUNTS [n pixel pairs].


@njit(cache=True, nogil=True, inline="always")
def _flat(buf, layout, slot):
    o = layout[slot, 0]
    return buf[o: o + layout[slot, 1] * layout[slot, 2] * layout[slot, 3]]


@njit(cache=True, nogil=True, inline="always")
def _mat(buf, layout, slot):
    return _flat(buf, layout, slot).reshape((layout[slot, 1], layout[slot, 2]))


@njit(cache=True, nogil=True, inline="always")
def _cube(buf, layout, slot):
    return _flat(buf, layout, slot).reshape((layout[slot, 1], layout[slot, 2], layout[slot, 3]))


@njit(cache=True, nogil=True)
def step_modal(image, applied, f64, i64, f32, layout, adaptive, noise_sigma, snr_threshold,
               width, have_div, gain, leak):
    """The whole F&F step with a modal basis: :func:`focal_stages`, then
    :func:`modal_correction` and :func:`integrate`, on the packed buffers (see F64_SLOTS).
    Returns (status, corner noise sigma, r_c, Strehl term); a rejected frame leaves the
    command and the loop state as they were."""
    scalars = _flat(f64, layout, SCALARS)
    folded = _flat(f64, layout, FOLDED)
    n_pairs = i64[layout[COUNTS, 0]]
    status, _, sigma, rc, strehl = focal_stages(
        image, _mat(i64, layout, PIX), scalars[0], _mat(i64, layout, CORNER), scalars[2],
        adaptive, noise_sigma, snr_threshold, width, _mat(f64, layout, FILT),
        _flat(f64, layout, W_TABLE), _flat(f64, layout, W_KEY), have_div, applied,
        _flat(f64, layout, APPLIED_PREV), _flat(f64, layout, PUPIL), _cube(f32, layout, FWD),
        _flat(f32, layout, DWORK), _cube(f32, layout, QUAD), _flat(i64, layout, REFLECT),
        _mat(f64, layout, CONST), _flat(i64, layout, CORE), _flat(f64, layout, CORE_REF),
        scalars[1], _mat(f64, layout, FSTATE), n_pairs, folded)
    if status != OK:
        return status, sigma, rc, strehl
    correction = _flat(f64, layout, CORRECTION)
    modal_correction(folded, folded.size - n_pairs, _mat(f32, layout, PROJ_V),
                     _mat(f32, layout, PROJ_Y), _mat(f64, layout, LIFT),
                     _mat(f32, layout, SYNTH_E), _mat(f32, layout, SYNTH_O),
                     _flat(i64, layout, COLS), _flat(f32, layout, FWORK),
                     _flat(f32, layout, COEFFICIENTS), correction)
    integrate(applied, correction, gain, leak, _flat(f64, layout, COMMAND),
              _flat(f64, layout, APPLIED_PREV))
    return status, sigma, rc, strehl
