"""Compiled modal parts of the F&F step (numba): the projection of the fields on the modes
and their smoothed synthesis, the control law, and :func:`step_modal`, the whole step with
a modal basis in one call on three packed buffers. Kernels write into the buffers they are
handed and allocate nothing.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ffloop.ff.kernels import OK, StepResult, focal_stages


@njit(cache=True, nogil=True, fastmath=True)
def rows_dot(m: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = m @ x (float32 rows and sums). Pass slices, not offsets: an offset index
    (x[x0 + j]) stops the loop from being vectorised."""
    for i in range(m.shape[0]):
        row = m[i]
        s = np.float32(0.0)
        for j in range(row.size):
            s += row[j] * x[j]
        out[i] = s


@njit(cache=True, nogil=True, fastmath=True)
def rows_combine(t: np.ndarray, m: np.ndarray, out: np.ndarray) -> None:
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

    ``folded`` is [v; y]: the fields on the focal slots or on the pupil's parity blocks
    (:func:`fields_to_modes`). z = [P_v @ v, P_y @ y] (``folded`` split at ``n_v``), then the mode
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
    rows_dot(proj_v, x[:n_v], z[:r_v])
    rows_dot(proj_y, x[n_v:], z[r_v:])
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
    rows_combine(t[:r_e], synth_e, me)
    rows_combine(t[r_e:], synth_o, mo)
    last = correction.size - 1
    for j in range(n_cols):
        k = cols[j]
        correction[last - k] = me[j] - mo[j]
        correction[k] = me[j] + mo[j]  # after the mirror: an odd grid's centre is even


@njit(cache=True, nogil=True, fastmath=True)
def pupil_quadrants(
    folded: np.ndarray,
    cell_idx: np.ndarray,
    cell_coef: np.ndarray,
    inv: np.ndarray,
    work: np.ndarray,
    out: np.ndarray,
) -> None:
    """Re FT^-1[v - i y] on a quarter of the pupil by parity blocks, from the folded
    fields (:func:`ffloop.ff.kernels.fields`).

    The modal projection then reads ~n^2 pupil values instead of the ~fov^2 / 2 focal
    slots: the focal-plane projection matrices were most of the step's memory traffic.
    Each distance cell (|u_y|, |u_x|) holds at most two slots; the fields are gathered
    into the cells' parity blocks, v (even) into [Vee, Voo], y (odd) into [Yoe, Yeo]:
    ``cell_idx`` (4, na*na) int holds each cell's two places in ``folded`` for v, then
    for y, and ``cell_coef`` (8, na*na) float32 their weights [Vee, Voo, Yoe, Yeo], two
    rows each (the engine's ``_cell_tables``: a pair counts for two pixels, signed by
    side; a missing slot weighs 0). A gather, not a scatter into the cells: each cell is
    written once and the loop vectorises. ``inv`` (2, na, nh) float32 holds the real
    (even) and imaginary (odd) parts of one inverse MFT axis for the distances and the
    pupil half j < nh, transposed (see :func:`quadrant_transforms`). Writes ``out`` (4, nh, nh) = [T_ee, T_oo (from v), T_eo, T_oe
    (from y)]; the map at the pupil pixel (sy j, sx i), mirrors counted by sign, is
    T_ee - sy sx T_oo + sx T_eo + sy T_oe. ``work`` is float32, >= 4 na (na + nh).
    """
    na, nh = inv.shape[1], inv.shape[2]
    nb = na * na
    if work.size < 4 * na * (na + nh) or cell_idx.shape[1] != nb:
        raise ValueError("pupil_quadrants: work array too small or cell tables misshapen")
    # [Vee; Yoe] meet the even part along x, [Voo; Yeo] the odd part.
    blocks = work[: 4 * nb].reshape((2, 2 * na, na))
    flat = blocks.ravel()
    v1, v2, y1, y2 = cell_idx[0], cell_idx[1], cell_idx[2], cell_idx[3]
    for q in range(nb):
        a, b = folded[v1[q]], folded[v2[q]]
        c, d = folded[y1[q]], folded[y2[q]]
        flat[q] = cell_coef[0, q] * a + cell_coef[1, q] * b  # Vee
        flat[2 * nb + q] = cell_coef[2, q] * a + cell_coef[3, q] * b  # Voo
        flat[nb + q] = cell_coef[4, q] * c + cell_coef[5, q] * d  # Yoe
        flat[3 * nb + q] = cell_coef[6, q] * c + cell_coef[7, q] * d  # Yeo
    quadrant_transforms(inv, work, out)


@njit(cache=True, nogil=True, fastmath=True)
def quadrant_transforms(inv: np.ndarray, work: np.ndarray, out: np.ndarray) -> None:
    """:func:`pupil_quadrants`' folded inverse MFT of the cells' parity blocks, which
    ``work`` starts with: (2, 2 na, na) = [[Vee; Yoe], [Voo; Yeo]] (the step's fields
    write them there, kernels.fields_cells). ``inv`` is stored transposed, (2, na, nh):
    OpenBLAS is slower when the right operand is a transposed view (the first products)
    than when the left one is (the second), so each gets its operands the fast way."""
    na, nh = inv.shape[1], inv.shape[2]
    nb = na * na
    blocks = work[: 4 * nb].reshape((2, 2 * na, na))
    half = work[4 * nb : 4 * nb + 4 * na * nh].reshape((2, 2 * na, nh))
    re_t, im_t = inv[0], inv[1]
    re, im = re_t.T, im_t.T
    np.dot(blocks[0], re_t, half[0])
    np.dot(blocks[1], im_t, half[1])
    np.dot(re, half[0, :na], out[0])  # T_ee
    np.dot(im, half[1, :na], out[1])  # T_oo
    np.dot(re, half[1, na:], out[2])  # T_eo
    np.dot(im, half[0, na:], out[3])  # T_oe


@njit(cache=True, nogil=True)
def fields_to_modes(
    folded: np.ndarray,
    n_v: int,
    cell_idx: np.ndarray,
    cell_coef: np.ndarray,
    inv: np.ndarray,
    iwork: np.ndarray,
    pquad: np.ndarray,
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
    """:func:`modal_correction` of the folded fields (``n_v`` slots of v), projected in
    the pupil plane through :func:`pupil_quadrants` when the engine gave it its arrays
    (``pquad`` not empty: the projection matrices then act on the pupil's parity blocks),
    else in the focal plane."""
    if pquad.size > 0:
        pupil_quadrants(folded, cell_idx, cell_coef, inv, iwork, pquad)
        x = pquad.ravel()
        modal_correction(
            x,
            x.size // 2,
            proj_v,
            proj_y,
            lift,
            synth_e,
            synth_o,
            cols,
            fwork,
            coefficients,
            correction,
        )
    else:
        modal_correction(
            folded,
            n_v,
            proj_v,
            proj_y,
            lift,
            synth_e,
            synth_o,
            cols,
            fwork,
            coefficients,
            correction,
        )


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
# dimensions 1; the engine packs the buffers in this order (F64_SLOTS, then I32_SLOTS,
# then F32_SLOTS, one layout row each).
F64_SLOTS = (
    "filt",
    "w_table",
    "w_key",
    "applied_prev",
    "pupil",
    "slot_const",
    "cell_const",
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
I32_SLOTS = ("corner", "slot_idx", "cell_src", "core", "cols", "cell_idx")
F32_SLOTS = (
    "fwd_t",
    "dwork",
    "quad",
    "cell_coef",
    "inv",
    "iwork",
    "pquad",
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
    CELL_CONST,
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
CORNER, SLOT_IDX, CELL_SRC, CORE, COLS, CELL_IDX = range(
    len(F64_SLOTS), len(F64_SLOTS) + len(I32_SLOTS)
)
(
    FWD_T,
    DWORK,
    QUAD,
    CELL_COEF,
    INV,
    IWORK,
    PQUAD,
    PROJ_V,
    PROJ_Y,
    SYNTH_E,
    SYNTH_O,
    FWORK,
    COEFFICIENTS,
) = range(len(F64_SLOTS) + len(I32_SLOTS), len(F64_SLOTS) + len(I32_SLOTS) + len(F32_SLOTS))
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
def _project(
    x: np.ndarray,
    n_v: int,
    f64: np.ndarray,
    i32: np.ndarray,
    f32: np.ndarray,
    layout: np.ndarray,
    coefficients: np.ndarray,
    correction: np.ndarray,
) -> None:
    """:func:`modal_correction` of ``x`` (the focal slots' fields or the pupil's parity
    blocks) with the packed projection and synthesis."""
    modal_correction(
        x,
        n_v,
        _mat(f32, layout, PROJ_V),
        _mat(f32, layout, PROJ_Y),
        _mat(f64, layout, LIFT),
        _mat(f32, layout, SYNTH_E),
        _mat(f32, layout, SYNTH_O),
        _flat(i32, layout, COLS),
        _flat(f32, layout, FWORK),
        coefficients,
        correction,
    )


@njit(cache=True, nogil=True)
def step_modal(
    image: np.ndarray,
    applied: np.ndarray,
    f64: np.ndarray,
    i32: np.ndarray,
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
    # The pupil-plane projection: the fields write the cells' parity blocks, which start
    # its work array (the slots are in cell order); else they write ``folded``.
    iwork, pquad = _flat(f32, layout, IWORK), _cube(f32, layout, PQUAD)
    quad = _cube(f32, layout, QUAD)
    cells = pquad.size > 0
    blocks = iwork[: 4 * quad.shape[1] * quad.shape[2]] if cells else iwork[:0]
    status, scale, sigma, rc, strehl = focal_stages(
        image,
        scalars[0],
        _mat(i32, layout, CORNER),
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
        _cube(f32, layout, FWD_T),
        _flat(f32, layout, DWORK),
        quad,
        _mat(i32, layout, CELL_SRC if cells else SLOT_IDX),
        _mat(f64, layout, CELL_CONST if cells else SLOT_CONST),
        _mat(i32, layout, CORE),
        _flat(f64, layout, CORE_REF),
        scalars[1],
        _mat(f64, layout, FSTATE),
        _mat(f64, layout, PSTATE),
        _mat(f64, layout, SWORK),
        folded,
        blocks,
        False,
    )
    if status != OK:
        return status, scale, sigma, rc, strehl
    correction = _flat(f64, layout, CORRECTION)
    coefficients = _flat(f32, layout, COEFFICIENTS)
    if cells:
        quadrant_transforms(_cube(f32, layout, INV), iwork, pquad)
        x = pquad.ravel()
        _project(x, x.size // 2, f64, i32, f32, layout, coefficients, correction)
    else:
        _project(folded, layout[SLOT_IDX, 2], f64, i32, f32, layout, coefficients, correction)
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
