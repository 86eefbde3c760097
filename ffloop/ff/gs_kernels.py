"""Compiled Gerchberg-Saxton iterations of FF-GS (ffloop.ff.ffgs), on folded transforms.

The pupil field is complex and has no symmetry, but the transform matrices do: along each
axis, the row of focal distance ``+a`` and that of ``-a`` are complex conjugates, and so
are the columns of pupil pixels ``j`` and ``n - 1 - j``. Folding the input into its four
parity blocks (even/odd along y, even/odd along x) turns each transform into products
of real (distances x half-pixels) matrices with the blocks, about a quarter of the
arithmetic of the complex products (:func:`folded_transform`).

Every per-pixel array is therefore kept in *quadrant layout*: ``(4, h, h)``, quadrant
``q`` holding the pixel at signs ``(SY[q], SX[q])`` of the half index ``(j, i)``: pupil
pixel ``j`` (sign +1) or ``n - 1 - j`` (sign -1), focal pixel ``c + a`` (+1) or ``c - a``
(-1), ``c = fov // 2``. A pixel that is its own mirror (an odd grid's centre) has two
copies, one weighted 0; a focal pixel that does not exist (an even grid's ``c + fov/2``)
has weight 0 everywhere. The element-wise stages (modulus change, pupil constraint,
diversity rotation) are fused with the folds and unfolds around the transforms, one pass
each. Kernels write into the buffers they are handed and allocate nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ffloop.ff.modal_kernels import rows_combine, rows_dot

__all__ = [
    "SX",
    "SY",
    "add_modal_change",
    "folded_transform",
    "misfit_scale",
    "prepare",
    "quadrant_gather",
    "quadrant_index",
    "retrieve",
    "unfold_result",
    "update_amplitude",
    "work_size",
]

TINY = 1e-12  # a modulus below this has no phase to keep: the pixel is left alone
SY = np.array([1.0, 1.0, -1.0, -1.0])
SX = np.array([1.0, -1.0, 1.0, -1.0])
SY_, SX_ = tuple(SY), tuple(SX)  # as tuples: constants inside the kernels


def quadrant_index(size: int, half: int, focal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into a (size, size) grid of the quadrant layout (4, half, half), and
    the weight of each copy: 1, or 0 for a mirror copy of a self-symmetric pixel and for a
    pixel off the grid (its index then 0).

    Along a ``focal`` axis, half index ``a`` with sign ``s`` is pixel ``size // 2 + s a``
    (distance ``a`` from the optical axis); along a pupil axis, pixel ``a`` for ``s = +1``
    and its mirror ``size - 1 - a`` for ``s = -1``.
    """
    a = np.arange(half)
    axis = np.empty((2, half), dtype=np.int64)  # [+1, -1]
    if focal:
        axis[0], axis[1] = size // 2 + a, size // 2 - a
        dup = np.stack([np.zeros(half, bool), a == 0])
    else:
        axis[0], axis[1] = a, size - 1 - a
        dup = np.stack([np.zeros(half, bool), axis[1] == axis[0]])
    valid = (axis >= 0) & (axis < size) & ~dup
    index = np.zeros((4, half, half), dtype=np.int64)
    weight = np.zeros((4, half, half))
    for q in range(4):
        ty, tx = int(SY[q] < 0), int(SX[q] < 0)
        ok = valid[ty][:, None] & valid[tx][None, :]
        flat = axis[ty][:, None] * size + axis[tx][None, :]
        index[q] = np.where(ok, flat, 0)
        weight[q] = ok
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


@njit(cache=True, nogil=True)
def folded_transform(
    x_ey: np.ndarray,
    x_oy: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    a_t: np.ndarray,
    b_t: np.ndarray,
    work: np.ndarray,
    w_e: np.ndarray,
    w_o: np.ndarray,
) -> None:
    """The 2-D transform ``T X T^T`` of a complex field folded by parity, float32.

    ``T`` along one axis maps the folds of the input, even ``e`` and odd ``o``, to the
    output at sign ``s``: ``A e + i s B o`` (``a``, ``b``: (n_out, n_in)). The input comes
    as ``x_ey`` = rows j of [X_ee, X_eo] and ``x_oy`` = rows j of [X_oe, X_oo] (each
    block real then imaginary part, (n_in, 4 n_in)); writes ``w_e`` = [Q_ee, Q_oe] and
    ``w_o`` = [Q_eo, Q_oo] ((4, n_out, n_out) each, real then imaginary part), with
    ``Q_pq = T_p X_pq T_q^T`` (T_e = A, T_o = B). The output at signs (sy, sx) is
    ``Q_ee + i sx Q_eo + i sy Q_oe - sy sx Q_oo``. ``work``: 16 n_out n_in floats.
    """
    n_out, n_in = a.shape
    m = n_out * n_in
    y_e = work[: 4 * m].reshape((n_out, 4 * n_in))
    y_o = work[4 * m : 8 * m].reshape((n_out, 4 * n_in))
    z_ex = work[8 * m : 12 * m].reshape((4, n_out, n_in))
    z_ox = work[12 * m : 16 * m].reshape((4, n_out, n_in))
    np.dot(a, x_ey, y_e)  # along y: the y-even blocks by A, the y-odd ones by B
    np.dot(b, x_oy, y_o)
    # Regroup by x parity for the products along x.
    for r in range(n_out):
        for c in range(n_in):
            z_ex[0, r, c] = y_e[r, c]
            z_ex[1, r, c] = y_e[r, n_in + c]
            z_ox[0, r, c] = y_e[r, 2 * n_in + c]
            z_ox[1, r, c] = y_e[r, 3 * n_in + c]
            z_ex[2, r, c] = y_o[r, c]
            z_ex[3, r, c] = y_o[r, n_in + c]
            z_ox[2, r, c] = y_o[r, 2 * n_in + c]
            z_ox[3, r, c] = y_o[r, 3 * n_in + c]
    np.dot(z_ex.reshape((4 * n_out, n_in)), a_t, w_e.reshape((4 * n_out, n_out)))
    np.dot(z_ox.reshape((4 * n_out, n_in)), b_t, w_o.reshape((4 * n_out, n_out)))


@njit(cache=True, nogil=True, fastmath=True)
def _focal_pass(
    w_e: np.ndarray,
    w_o: np.ndarray,
    scale: float,
    image: np.ndarray,
    window: np.ndarray,
    a2: np.ndarray,
    weight: np.ndarray,
    update: bool,
    change: np.ndarray,
) -> float:
    """The focal field F (``scale`` times the transform's), its misfit
    ``sum (w (I - |F|^2))^2`` of one image, returned, and with ``update`` the
    error-reduction change ``dF = F (sqrt(I_w) / |F| - 1)`` into ``change``
    (2, 4, na, na), real and imaginary parts.

    ``image`` is F&F's filtered image ``a^2 + w (I - a^2)`` (``w`` = ``window``), so the
    target ``I_w = w I + (1 - w) |F|^2 = image - (1 - w) a^2 + (1 - w) |F|^2``: each pixel
    is trusted as F&F's adaptive filter trusts it, the model keeping its own modulus where
    the filter calls the image noise. Quadrant layout; ``weight`` 0 drops a copy.
    """
    size = w_e.shape[1] * w_e.shape[2]  # every array has the same layout: flat loops
    qe, qo = w_e.reshape((4, size)), w_o.reshape((4, size))
    img, win, ref = image.reshape((4, size)), window.reshape((4, size)), a2.reshape((4, size))
    wt, dfr, dfi = (
        weight.reshape((4, size)),
        change[0].reshape((4, size)),
        change[1].reshape((4, size)),
    )
    c = np.float32(scale)
    tiny, one, zero = np.float32(TINY), np.float32(1.0), np.float32(0.0)  # float32 throughout
    misfit = 0.0
    for q in range(4):
        sy = np.float32(SY_[q])
        sx = np.float32(SX_[q])
        ss = sy * sx
        part = zero  # float32 partial sums of a quarter of the pixels: the loop vectorises
        for k in range(size):
            re = qe[0, k] - sx * qo[1, k] - sy * qe[3, k] - ss * qo[2, k]
            im = qe[1, k] + sx * qo[0, k] + sy * qe[2, k] - ss * qo[3, k]
            re *= c
            im *= c
            m2 = re * re + im * im
            wq = win[q, k]
            d = img[q, k] - (one - wq) * ref[q, k] - wq * m2  # I_w - |F|^2
            keep = wt[q, k]
            part += keep * (d * d)
            if update:
                m = np.sqrt(m2)
                # selects, not branches: the loop vectorises
                g = np.sqrt(max(m2 + d, zero)) / max(m, tiny) - one
                g = keep * g if m > tiny else zero
                dfr[q, k] = re * g
                dfi[q, k] = im * g
        misfit += float(part)
    return misfit


@njit(cache=True, nogil=True, fastmath=True)
def _pupil_pass(
    w_e: np.ndarray,
    w_o: np.ndarray,
    update: bool,
    constrain: bool,
    field: np.ndarray,
    support: np.ndarray,
    amplitude: np.ndarray,
    sample: np.ndarray,
    rot: np.ndarray,
    rot_sign: float,
) -> None:
    """The pupil field's update and rotation, in place (quadrant layout; ``field`` and
    ``rot`` are (2, 4, nh, nh): real and imaginary parts):

    with ``update``, ``E = (E + dE) on the support`` (``dE`` the inverse transform in
    ``w_e``, ``w_o``), then with ``constrain`` its modulus saved in ``sample`` and
    replaced by ``amplitude`` (the pupil constraint); then ``E *= rot`` (``rot_sign`` -1:
    by its conjugate).
    """
    size = field.shape[2] * field.shape[3]  # every array has the same layout: flat loops
    de, do = w_e.reshape((4, size)), w_o.reshape((4, size))
    f_re, f_im = field[0].reshape((4, size)), field[1].reshape((4, size))
    r_re, r_im = rot[0].reshape((4, size)), rot[1].reshape((4, size))
    sup, amp, smp = (
        support.reshape((4, size)),
        amplitude.reshape((4, size)),
        sample.reshape((4, size)),
    )
    rs = np.float32(rot_sign)
    tiny = np.float32(TINY)
    for q in range(4):
        sy = np.float32(SY_[q])
        sx = np.float32(SX_[q])
        ss = sy * sx
        for k in range(size):
            er, ei = f_re[q, k], f_im[q, k]
            if update:
                dr = de[0, k] - sx * do[1, k] - sy * de[3, k] - ss * do[2, k]
                di = de[1, k] + sx * do[0, k] + sy * de[2, k] - ss * do[3, k]
                inside = sup[q, k]  # 0 or 1
                er = (er + dr) * inside
                ei = (ei + di) * inside
                if constrain:
                    m = np.sqrt(er * er + ei * ei)
                    smp[q, k] = m
                    a = amp[q, k] * inside
                    g = a / max(m, tiny)
                    big = m > tiny
                    er = er * g if big else a
                    ei = ei * g if big else np.float32(0.0)
            cr, ci = r_re[q, k], rs * r_im[q, k]
            f_re[q, k] = er * cr - ei * ci
            f_im[q, k] = er * ci + ei * cr


@njit(cache=True, nogil=True, fastmath=True)
def _fold(field: np.ndarray, weight: np.ndarray, x_ey: np.ndarray, x_oy: np.ndarray) -> None:
    """Fold a quadrant-layout field (2, 4, h, h) into :func:`folded_transform`'s input:
    ee = sum over the quadrants, eo = sum sx, oe = sum sy, oo = sum sy sx (weighted)."""
    half = field.shape[2]
    f_re, f_im = field[0], field[1]
    for j in range(half):
        for i in range(half):
            r0, i0 = weight[0, j, i] * f_re[0, j, i], weight[0, j, i] * f_im[0, j, i]
            r1, i1 = weight[1, j, i] * f_re[1, j, i], weight[1, j, i] * f_im[1, j, i]
            r2, i2 = weight[2, j, i] * f_re[2, j, i], weight[2, j, i] * f_im[2, j, i]
            r3, i3 = weight[3, j, i] * f_re[3, j, i], weight[3, j, i] * f_im[3, j, i]
            x_ey[j, i] = (r0 + r1) + (r2 + r3)
            x_ey[j, half + i] = (i0 + i1) + (i2 + i3)
            x_ey[j, 2 * half + i] = (r0 - r1) + (r2 - r3)
            x_ey[j, 3 * half + i] = (i0 - i1) + (i2 - i3)
            x_oy[j, i] = (r0 + r1) - (r2 + r3)
            x_oy[j, half + i] = (i0 + i1) - (i2 + i3)
            x_oy[j, 2 * half + i] = (r0 - r1) - (r2 - r3)
            x_oy[j, 3 * half + i] = (i0 - i1) - (i2 - i3)


@njit(cache=True, nogil=True, fastmath=True)
def _model_flux(w_e: np.ndarray, w_o: np.ndarray, weight: np.ndarray) -> float:
    """sum |F|^2 over the focal pixels of a transform's output."""
    half = w_e.shape[1]
    flux = 0.0
    for q in range(4):
        sy = np.float32(SY_[q])
        sx = np.float32(SX_[q])
        ss = sy * sx
        for j in range(half):
            row = 0.0
            for i in range(half):
                re = w_e[0, j, i] - sx * w_o[1, j, i] - sy * w_e[3, j, i] - ss * w_o[2, j, i]
                im = w_e[1, j, i] + sx * w_o[0, j, i] + sy * w_e[2, j, i] - ss * w_o[3, j, i]
                row += weight[q, j, i] * (re * re + im * im)
            flux += row
    return flux


def work_size(n_half_pupil: int, n_half_focal: int) -> int:
    """Floats of work space :func:`retrieve` needs."""
    nh, na = n_half_pupil, n_half_focal
    return 16 * nh * nh + 24 * na * na + 16 * na * nh


@njit(cache=True, nogil=True)
def retrieve(
    n_iter: int,
    field: np.ndarray,
    start: np.ndarray,
    rot: np.ndarray,
    amplitude: np.ndarray,
    sample: np.ndarray,
    support: np.ndarray,
    pupil_weight: np.ndarray,
    focal: np.ndarray,
    focal_weight: np.ndarray,
    mats: np.ndarray,
    mats_t: np.ndarray,
    work: np.ndarray,
) -> tuple[bool, float, float, float]:
    """The GS iterations from ``start`` (the pupil field ``A exp(i phi_ff)``); returns
    (ran, misfit of the start field, misfit of the retrieved one, the misfits' scale
    :func:`misfit_scale`) over both images.

    Each iteration corrects the field against the current image, then, through
    ``rot = exp(-i delta)`` (the known diversity), against the previous one, keeping it on
    the pupil's support and, after the previous image, its modulus at the amplitude
    estimate; a last pass only measures. ``ran`` is False when the model or the image has
    no flux. ``start`` is scaled to the image's flux and ``amplitude`` set to its modulus;
    ``field`` ends as the retrieved field, ``sample`` holds its modulus before the last
    constraint.

    Pupil arrays are in quadrant layout, (4, nh, nh), float32: ``field``, ``start`` and
    ``rot`` as (2, 4, nh, nh), real and imaginary parts; ``amplitude``, ``sample``,
    ``support`` (0 or 1), ``pupil_weight``. ``focal`` is (6, 4, na, na) float32: [image,
    window, a^2] of the current image, then of the previous one (F&F's filtered images
    and windows); ``focal_weight`` (4, na, na). ``mats`` (4, na, nh) = [A, B] of the
    forward transform, then of the inverse transposed; ``mats_t`` their transposes
    (4, nh, na); ``work``: float32, :func:`work_size` floats.
    """
    nh, na = mats_t.shape[1], mats_t.shape[2]
    a_f, b_f, ai_t, bi_t = mats[0], mats[1], mats[2], mats[3]
    af_t, bf_t, a_i, b_i = mats_t[0], mats_t[1], mats_t[2], mats_t[3]
    p4, f4 = 4 * nh * nh, 4 * na * na
    px_ey = work[:p4].reshape((nh, 4 * nh))
    px_oy = work[p4 : 2 * p4].reshape((nh, 4 * nh))
    pd_e = work[2 * p4 : 3 * p4].reshape((4, nh, nh))
    pd_o = work[3 * p4 : 4 * p4].reshape((4, nh, nh))
    off = 4 * p4
    fg_ey = work[off : off + f4].reshape((na, 4 * na))
    fg_oy = work[off + f4 : off + 2 * f4].reshape((na, 4 * na))
    fq_e = work[off + 2 * f4 : off + 3 * f4].reshape((4, na, na))
    fq_o = work[off + 3 * f4 : off + 4 * f4].reshape((4, na, na))
    twork = work[off + 4 * f4 : off + 4 * f4 + 16 * na * nh]
    off += 4 * f4 + 16 * na * nh
    change = work[off : off + 2 * f4].reshape((2, 4, na, na))
    image, window, a2 = focal[0], focal[1], focal[2]
    image_p, window_p, a2_p = focal[3], focal[4], focal[5]

    st, am = start.reshape((2, p4)), amplitude.ravel()
    for k in range(p4):  # start = A exp(i phi_ff), A the amplitude estimate
        st[0, k] *= am[k]
        st[1, k] *= am[k]
    _fold(start, pupil_weight, px_ey, px_oy)
    folded_transform(px_ey, px_oy, a_f, b_f, af_t, bf_t, twork, fq_e, fq_o)
    model_flux = _model_flux(fq_e, fq_o, focal_weight)
    image_flux = 0.0
    im_flat = image.ravel()
    for k in range(f4):
        image_flux += im_flat[k]
    if not (model_flux > 0.0 and image_flux > 0.0):
        return False, 0.0, 0.0, 0.0
    # The image is normalised to the assumed pupil's flux: scale the model to it.
    scale = math.sqrt(image_flux / model_flux)
    fl = field.reshape((2, p4))
    s32 = np.float32(scale)
    for k in range(p4):
        er, ei = st[0, k] * s32, st[1, k] * s32
        st[0, k], st[1, k] = er, ei
        fl[0, k], fl[1, k] = er, ei
        am[k] = math.sqrt(er * er + ei * ei)
    misfit_start = misfit = 0.0
    for it in range(n_iter + 1):
        update = it < n_iter  # the last pass only measures the retrieved field
        if it > 0:
            folded_transform(px_ey, px_oy, a_f, b_f, af_t, bf_t, twork, fq_e, fq_o)
        focal_scale = scale if it == 0 else 1.0  # the start's transform is unscaled
        misfit = _focal_pass(
            fq_e, fq_o, focal_scale, image, window, a2, focal_weight, update, change
        )
        if update:
            _fold(change, focal_weight, fg_ey, fg_oy)
            folded_transform(fg_ey, fg_oy, a_i, b_i, ai_t, bi_t, twork, pd_e, pd_o)
        # Then the previous image, through the diversity: E exp(-i delta).
        _pupil_pass(pd_e, pd_o, update, False, field, support, amplitude, sample, rot, 1.0)
        _fold(field, pupil_weight, px_ey, px_oy)
        folded_transform(px_ey, px_oy, a_f, b_f, af_t, bf_t, twork, fq_e, fq_o)
        misfit += _focal_pass(
            fq_e, fq_o, 1.0, image_p, window_p, a2_p, focal_weight, update, change
        )
        if update:
            _fold(change, focal_weight, fg_ey, fg_oy)
            folded_transform(fg_ey, fg_oy, a_i, b_i, ai_t, bi_t, twork, pd_e, pd_o)
        _pupil_pass(pd_e, pd_o, update, True, field, support, amplitude, sample, rot, -1.0)
        if update:
            _fold(field, pupil_weight, px_ey, px_oy)
        if it == 0:
            misfit_start = misfit
    return True, misfit_start, misfit, misfit_scale(focal, focal_weight)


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
def prepare(
    trig: np.ndarray,
    amplitude_estimate: np.ndarray,
    index: np.ndarray,
    weight: np.ndarray,
    start: np.ndarray,
    rot: np.ndarray,
    amplitude: np.ndarray,
) -> None:
    """The pupil inputs of :func:`retrieve` in quadrant layout, from ``trig`` = [cos, sin]
    of [phi_ff, delta] ((2, 2 n*n)): ``start`` = exp(i phi_ff), ``rot`` = exp(-i delta),
    ``amplitude`` the estimate."""
    ix, w = index.ravel(), weight.ravel()
    st, rt, am = start.reshape((2, ix.size)), rot.reshape((2, ix.size)), amplitude.ravel()
    est = amplitude_estimate.ravel()
    n_px = est.size
    for k in range(ix.size):
        p, wk = ix[k], w[k]
        st[0, k] = trig[0, p] * wk
        st[1, k] = trig[1, p] * wk
        rt[0, k] = trig[0, n_px + p] * wk
        rt[1, k] = -trig[1, n_px + p] * wk
        am[k] = est[p] * wk


@njit(cache=True, nogil=True)
def misfit_scale(focal: np.ndarray, weight: np.ndarray) -> float:
    """``sum (w I)^2`` over both images of ``focal`` (:func:`retrieve`'s): the misfit's
    scale. ``w I = image - (1 - w) a^2`` (the filtered image's definition)."""
    total = 0.0
    for base in (0, 3):
        image, window, a2 = focal[base].ravel(), focal[base + 1].ravel(), focal[base + 2].ravel()
        w = weight.ravel()
        for k in range(w.size):
            d = np.float64(image[k]) - (1.0 - np.float64(window[k])) * np.float64(a2[k])
            total += w[k] * d * d
    return total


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
