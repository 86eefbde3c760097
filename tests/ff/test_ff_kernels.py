"""The compiled stages of the F&F step against plain numpy, stage by stage."""

import numpy as np
import pytest

from ffloop.ff import kernels, modal_kernels
from ffloop.ff.engine import MIN_FLUX_SNR, FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.focal_filter import RC_STEP_PX, WINDOW_CACHE, AdaptiveFilter
from ffloop.optics.fourier import focal_coordinates, mft_folded, mft_matrix, point_reflect_index
from ffloop.optics.pupils import clear_pupil, vlt_pupil


@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-12), (np.float32, 1e-6)])
@pytest.mark.parametrize("n, fov", [(40, 32), (41, 33), (40, 33), (41, 32)])
def test_diversity_transform_is_the_full_mft(n, fov, dtype, rtol):
    """The parity-block transform gives FT[A dphi] on every pixel, even and odd grids,
    in float64 and in float32 (as the modal step runs it)."""
    q = 3.5
    rng = np.random.default_rng(1)
    pupil = clear_pupil(n)
    applied, prev = rng.standard_normal((2, n, n))
    fy = mft_matrix(n, fov, q)
    expected = fy @ (pupil * (applied - prev)) @ fy.T
    fwd = np.ascontiguousarray(np.stack(mft_folded(n, fov, q)), dtype=dtype)
    na, nh = fwd.shape[1:]
    quad = np.zeros((4, na, na), dtype=dtype)
    work = np.zeros(kernels.diversity_work_size(n, na, nh), dtype=dtype)
    kernels.diversity_transform(applied.ravel(), prev.ravel(), pupil.ravel(), fwd, work, quad)
    ee, eo, oe, oo = quad
    c = fov // 2
    iy = np.arange(fov)
    ay, sy = np.abs(iy - c), np.where(iy >= c, 1.0, -1.0)
    got_re = (
        ee[ay[:, None], ay[None, :]] - (sy[:, None] * sy[None, :]) * oo[ay[:, None], ay[None, :]]
    )
    got_im = sy[None, :] * eo[ay[:, None], ay[None, :]] + sy[:, None] * oe[ay[:, None], ay[None, :]]
    scale = np.abs(expected).max()
    np.testing.assert_allclose(got_re, expected.real, atol=rtol * scale)
    np.testing.assert_allclose(got_im, expected.imag, atol=rtol * scale)


def test_odd_diversity_has_exactly_no_even_part():
    """A tip (odd) diversity gives v_d = 0 exactly, so the sign falls back to v_prev."""
    n, fov, q = 40, 32, 3.5
    pupil = clear_pupil(n)
    x = np.arange(n) - (n - 1) / 2
    tip = np.tile(x, (n, 1)) * 0.01
    fwd = np.ascontiguousarray(np.stack(mft_folded(n, fov, q)))
    na, nh = fwd.shape[1:]
    quad = np.ones((4, na, na))
    kernels.diversity_transform(
        tip.ravel(),
        np.zeros(n * n),
        pupil.ravel(),
        fwd,
        np.zeros(kernels.diversity_work_size(n, na, nh)),
        quad,
    )
    assert np.all(quad[0] == 0.0) and np.all(quad[3] == 0.0)  # EE, OO
    assert np.abs(quad[1]).max() > 1e-3


@pytest.mark.parametrize("fov", [32, 33])
def test_slots_hold_each_informative_pixel_once(fov):
    """One slot per point-reflection pair, pairs first: on an even grid every pixel but
    the unpaired first row and column, on an odd grid every pixel; one self-symmetric
    slot (the axis pixel) either way."""
    e = FastAndFurious(
        FFGeometry(
            pupil=clear_pupil(40),
            fov_px=fov,
            sampling_px_per_lod=3.5,
            orientation=("transpose", "flip_x"),
        )
    )
    ks, rs, cls, _, src_k, src_r = e._slot_idx
    reflect = point_reflect_index((fov, fov))
    np.testing.assert_array_equal(rs, reflect[ks])
    paired = ks != rs
    n_pairs = e._n_pairs
    assert np.all(paired[:n_pairs]) and not np.any(paired[n_pairs:])
    c = fov // 2
    np.testing.assert_array_equal(ks[n_pairs:], [c * fov + c])
    covered = np.concatenate([ks, rs[paired]])
    iy, ix = np.divmod(np.arange(fov * fov), fov)
    expected = np.flatnonzero((iy > 0) & (ix > 0)) if fov % 2 == 0 else np.arange(fov * fov)
    np.testing.assert_array_equal(np.sort(covered), expected)  # each pixel exactly once
    radius_class = e.filter.radius_class.ravel()
    np.testing.assert_array_equal(cls, radius_class[ks])
    np.testing.assert_array_equal(cls, radius_class[rs])
    assert e._folded.size == ks.size + n_pairs
    # Where the step reads each slot's pixels in the camera image.
    np.testing.assert_array_equal(src_k, e._orient_idx[ks])
    np.testing.assert_array_equal(src_r, e._orient_idx[rs])


@pytest.mark.parametrize("n, fov", [(40, 32), (41, 33)])
def test_slot_tables_read_the_diversity_transform_at_their_pixel(n, fov):
    """Each slot's quad index and signs give FT[A dphi] = v_d - i y_d at its pixel k."""
    q = 3.5
    e = FastAndFurious(FFGeometry(pupil=clear_pupil(n), fov_px=fov, sampling_px_per_lod=q))
    rng = np.random.default_rng(5)
    applied, prev = rng.standard_normal((2, n, n))
    fy = mft_matrix(n, fov, q)
    expected = (fy @ (e.pupil * (applied - prev)) @ fy.T).ravel()
    na = e._quad.shape[1]  # the distances |u| the slots have
    fwd = np.ascontiguousarray(np.stack(mft_folded(n, fov, q))[:, :na])
    nh = fwd.shape[2]
    quad = np.zeros((4, na, na))
    kernels.diversity_transform(
        applied.ravel(),
        prev.ravel(),
        e.pupil.ravel(),
        fwd,
        np.zeros(kernels.diversity_work_size(n, na, nh)),
        quad,
    )
    ks, _, _, qs = e._slot_idx[:4]
    sysx, sx, sy = e._slot_const[3:]
    qf, nb = quad.ravel(), na * na
    vd = qf[qs] - sysx * qf[qs + 3 * nb]
    yd = -(sx * qf[qs + nb] + sy * qf[qs + 2 * nb])
    scale = np.abs(expected).max()
    np.testing.assert_allclose(vd, expected[ks].real, atol=1e-12 * scale)
    np.testing.assert_allclose(yd, -expected[ks].imag, atol=1e-12 * scale)


@pytest.mark.parametrize("filter_name", ["adaptive", "none"])
def test_image_is_the_oriented_normalised_filtered_frame(filter_name):
    """The step reads the camera image at its slots; ``image`` shows what it used."""
    ops = ("flip_y", "transpose")
    e = FastAndFurious(
        FFGeometry(pupil=vlt_pupil(40), fov_px=32, sampling_px_per_lod=3.5, orientation=ops),
        FFSettings(filter=filter_name),
    )
    rng = np.random.default_rng(7)
    frame = e.a2 * 1e3 + rng.normal(0.0, 3.0, e.a2.shape)
    frame[3, 5] += 200.0  # an asymmetric feature, to see the orientation
    e.step(frame, np.zeros((40, 40)))
    p = frame.ravel()[e._orient_idx].reshape(frame.shape)
    p = p / (frame.sum() / e.a2_sum)
    if filter_name == "adaptive":
        w = e.filter.window(e.last_cutoff_px, 1.0)
        p = e.a2 + w * (p - e.a2)
    np.testing.assert_allclose(e.image, p, rtol=1e-12, atol=1e-15)
    assert e.normalise(frame) > 0  # normalise() alone shows the unfiltered image
    np.testing.assert_allclose(
        e.image,
        frame.ravel()[e._orient_idx].reshape(frame.shape) / (frame.sum() / e.a2_sum),
        rtol=1e-12,
    )


@pytest.mark.parametrize("filter_name", ["adaptive", "none"])
def test_the_step_image_source_gives_what_the_step_read(filter_name):
    """``step_image_source`` (what FF-GS reads the image through, in its own kernel) rebuilds
    ``image`` and the window of the last step; before a step there is nothing to read."""
    e = FastAndFurious(
        FFGeometry(
            pupil=vlt_pupil(40), fov_px=32, sampling_px_per_lod=3.5, orientation=("flip_y",)
        ),
        FFSettings(filter=filter_name),
    )
    with pytest.raises(RuntimeError, match="no step"):
        e.step_image_source()
    rng = np.random.default_rng(3)
    frame = e.a2 * 1e3 + rng.normal(0.0, 3.0, e.a2.shape)
    e.step(frame, np.zeros((40, 40)))
    source, orient, scale, windowed = e.step_image_source()
    assert windowed == (filter_name == "adaptive")
    p = source[orient].reshape(frame.shape) / scale
    w = e.filter.table[e.filter.radius_class] if windowed else np.ones_like(p)
    np.testing.assert_allclose(e.a2 + w * (p - e.a2), e.image, rtol=1e-12, atol=1e-15)
    image, window = np.zeros_like(p), np.zeros_like(p)
    e.filtered_image(image, window)
    np.testing.assert_allclose(image, e.image, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(window, w)


def test_window_table_is_the_sigmoid_of_each_radius():
    fov, q = 32, 3.5
    u = focal_coordinates(fov, q)
    radius = np.hypot(u[:, None], u[None, :]) * q
    f = AdaptiveFilter(np.ones((fov, fov)), radius)
    # The last width is small enough for the factored exponential to overflow: the
    # kernel then takes one exponential per radius.
    for rc, width in [(3.27, 1.0), (0.0, 0.5), (7.01, 2.0), (3.27, 1.0), (5.3, 1.0), (3.27, 0.02)]:
        rounded = round(rc / RC_STEP_PX) * RC_STEP_PX
        expected = 1 / (1 + np.exp(np.clip((radius - rounded) / width, -60, 60)))
        np.testing.assert_allclose(f.window(rc, width), expected, rtol=1e-14, atol=1e-300)
    # The table's second third stays ones: the weights of no filter.
    n = f.radii_px.size
    assert np.all(f.table[n : 2 * n] == 1.0)


def test_window_tables_reused_from_the_cache_are_the_sigmoid_of_their_key():
    """r_c dithering over more steps than the cache holds, the width changing between
    them: every table, computed or taken from the cache, is its own key's sigmoid."""
    fov, q = 32, 3.5
    u = focal_coordinates(fov, q)
    radius = np.hypot(u[:, None], u[None, :]) * q
    f = AdaptiveFilter(np.ones((fov, fov)), radius)
    rng = np.random.default_rng(3)
    keys = [(rc, width) for rc in (3.0, 3.05, 3.1, 3.15, 3.2) for width in (1.0, 0.7)]
    for k in rng.integers(0, len(keys), 4 * (WINDOW_CACHE + len(keys))):
        rc, width = keys[k]
        expected = 1 / (1 + np.exp(np.clip((radius - rc) / width, -60, 60)))
        np.testing.assert_allclose(f.window(rc, width), expected, rtol=1e-14, atol=1e-300)


def _fields_to_modes(e, folded, coefficients, correction, lift=None):
    modal_kernels.fields_to_modes(
        folded,
        folded.size - e._n_pairs,
        e._cell_idx,
        e._cell_coef,
        e._inv,
        e._iwork,
        e._pquad,
        e._proj_v,
        e._proj_y,
        e._lift if lift is None else lift,
        e._synth_e,
        e._synth_o,
        e._synth_cols,
        e._fwork,
        coefficients,
        correction,
    )


@pytest.mark.parametrize(
    "basis, fov, n",
    [
        ("ptt+zernike", 32, 40),
        ("zernike", 32, 40),
        ("ptt", 32, 40),
        ("ptt+zernike", 100, 40),
        ("ptt+zernike", 101, 41),
    ],
)
def test_factored_projection_and_synthesis_match_the_full_matrices(basis, fov, n):
    """The low-rank parity factors, and the pupil-plane projection by parity blocks (a
    field of view wider than the pupil grid), reproduce the focal-plane projection
    proj @ folded and c @ synth (float64)."""
    pupil = vlt_pupil(n)
    e = FastAndFurious(FFGeometry(pupil=pupil, fov_px=fov, sampling_px_per_lod=3.5, basis=basis))
    assert (e._pquad.size > 0) == (fov > n)
    rng = np.random.default_rng(2)
    folded = rng.standard_normal(e._folded.size)
    coefficients = np.zeros(e.basis.shape[0], dtype=np.float32)
    correction = np.zeros(n * n)
    _fields_to_modes(e, folded, coefficients, correction)
    # The unfactored float64 matrices, as the engine builds them.
    fy_inv = mft_matrix(n, fov, 3.5, inverse=True)
    gmat = np.einsum("yk,myx,xl->mkl", fy_inv, e.basis * e.pupil, fy_inv) * e.a0
    pv, py = gmat.real.reshape(len(gmat), -1), gmat.imag.reshape(len(gmat), -1)
    ks, rs = e._slot_idx[:2]
    paired = ks != rs
    proj = np.hstack(
        [pv[:, ks] + np.where(paired, pv[:, rs], 0.0), (py[:, ks] - py[:, rs])[:, paired]]
    )
    c = proj @ folded
    n_modes = len(gmat)
    np.testing.assert_allclose(coefficients, c, atol=3e-6 * np.abs(c).max())
    expected = c @ e._synth.astype(float)
    np.testing.assert_allclose(correction, expected, atol=3e-6 * np.abs(expected).max())
    # The general form of the lift, [c; t] rows, gives the same with t = I z.
    if e._lift.shape[0] == n_modes:
        general = np.vstack([e._lift, np.eye(e._lift.shape[1])])
        again = np.zeros_like(correction)
        _fields_to_modes(e, folded, coefficients, again, lift=general)
        np.testing.assert_allclose(again, correction, atol=1e-6 * np.abs(expected).max())
    # Each mode is even or odd: the factors stream about half the full matrices.
    assert e._proj_v.shape[0] + e._proj_y.shape[0] <= n_modes + 2
    assert e._synth_e.shape[0] + e._synth_o.shape[0] <= n_modes + 2


def test_rejected_frame_leaves_the_loop_state_alone():
    pupil = vlt_pupil(40)
    e = FastAndFurious(FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5))
    image = e.a2 * 1e4
    cmd = np.full((40, 40), 0.01)
    e.step(image, np.zeros((40, 40)))
    command = e.step(image, cmd).copy()
    state = (e._pstate.copy(), e._applied_prev.copy(), e.coefficients.copy(), e.iteration)
    noise = np.random.default_rng(0).normal(0, 1, (32, 32))
    faint = noise - noise.mean() + 1e-3  # positive flux far below MIN_FLUX_SNR sigmas
    assert 0 < faint.sum() < MIN_FLUX_SNR * 32
    for bad, message in [(np.zeros((32, 32)), "no positive flux"), (faint, "too low")]:
        with pytest.raises(ValueError, match=message):
            e.step(bad, cmd)
    np.testing.assert_array_equal(e._pstate, state[0])
    np.testing.assert_array_equal(e._applied_prev, state[1])
    np.testing.assert_array_equal(e.coefficients, state[2])
    assert e.iteration == state[3]
    np.testing.assert_array_equal(e._command, command)


def test_settings_reach_the_compiled_step():
    """gain, leak and the noise setting are read at each step, not frozen at build time."""
    pupil = vlt_pupil(40)
    geometry = FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5)
    rng = np.random.default_rng(3)
    images = [FastAndFurious(geometry).a2 * 1e4 + rng.normal(0, 1, (32, 32)) for _ in range(3)]
    cmds = [rng.standard_normal((40, 40)) * 0.01 for _ in range(3)]

    def run(**settings):
        e = FastAndFurious(geometry, FFSettings(**settings))
        outs = [e.step(img, cmd).copy() for img, cmd in zip(images, cmds, strict=True)]
        return outs, e.last_cutoff_px

    base, rc = run()
    half, _ = run(gain=0.5)
    leaky, _ = run(leak=0.5)
    _, rc_noisy = run(noise_sigma=50.0)
    # The corrections are the same in all runs (same images, same applied commands); the
    # first step integrates from the applied command, the next ones from the engine's own.
    corrections = [cmds[0] - base[0], base[0] - base[1], base[1] - base[2]]

    def law(gain, leak):
        out = cmds[0]
        for c in corrections:
            out = (1 - leak) * out - gain * c
        return out

    np.testing.assert_allclose(half[-1], law(0.5, 0.0), atol=1e-12)
    np.testing.assert_allclose(leaky[-1], law(1.0, 0.5), atol=1e-12)
    assert rc_noisy < rc


def test_commands_are_bitwise_reproducible_across_engines():
    """Replay recomputes recorded steps with a fresh engine: the vectorised float32 sums
    must not depend on where the arrays happen to be allocated."""
    pupil = vlt_pupil(40)
    geometry = FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5)
    rng = np.random.default_rng(4)
    a2 = FastAndFurious(geometry).a2
    images = [a2 * 1e4 + rng.normal(0, 1, a2.shape) for _ in range(4)]
    cmds = [rng.standard_normal((40, 40)) * 0.01 for _ in range(4)]
    runs = []
    for shift in (1, 7, 33):
        _ = np.empty(shift)  # moves the next allocations
        e = FastAndFurious(geometry)
        runs.append(
            np.array(
                [e.step(img.copy(), cmd).copy() for img, cmd in zip(images, cmds, strict=True)]
            )
        )
    for other in runs[1:]:
        np.testing.assert_array_equal(other, runs[0])


@pytest.mark.parametrize("fov, n, ops", [(100, 40, ()), (101, 41, ("transpose", "flip_x"))])
@pytest.mark.parametrize("have_div", [True, False])
def test_cell_layout_fields_write_the_gathered_parity_blocks(fov, n, ops, have_div):
    """The step's fields in the cell layout (a field wider than the pupil grid) give bit
    for bit what the general fields and the gather into the cells give: the same parity
    blocks, the same inverse transform, the same state for the next step."""
    q = 3.3
    pupil = clear_pupil(n)
    e = FastAndFurious(FFGeometry(pupil=pupil, fov_px=fov, sampling_px_per_lod=q, orientation=ops))
    assert e._pquad.size > 0
    rng = np.random.default_rng(6)
    w = mft_matrix(n, fov, q)
    for _ in range(3):  # a loop state to start from
        phase = rng.standard_normal((n, n)) * 0.1
        frame = np.abs(w @ (pupil * np.exp(1j * phase)) @ w.T) ** 2 * 1e4
        e.step(frame + rng.normal(0, 1, frame.shape), rng.standard_normal((n, n)) * 0.01)
    image = frame.ravel()
    na = e._quad.shape[1]
    quad = rng.standard_normal(e._quad.shape).astype(np.float32)
    common = (image, 1.0 / e._image_scale, e.filter.table)
    rest = (e._core, e._core_ref, e._core_norm, quad, have_div)
    place = e._cell_place

    pstate_general, folded = e._pstate[:, place].copy(), np.zeros(e._folded.size)
    work = np.zeros((4, place.size))
    s_general = kernels.fields(
        *common, e._slot_idx, e._slot_const, *rest, pstate_general, work, folded
    )
    general = np.zeros_like(e._pquad)
    modal_kernels.pupil_quadrants(
        folded, e._cell_idx, e._cell_coef, e._inv, np.zeros_like(e._iwork), general
    )
    pstate_cells, iwork = e._pstate.copy(), np.zeros_like(e._iwork)
    s_cells = kernels.fields_cells(
        *common,
        e._cell_src,
        e._cell_const,
        *rest,
        pstate_cells,
        np.zeros_like(e._swork),
        iwork[: 4 * na * na],
    )
    cells = np.zeros_like(e._pquad)
    modal_kernels.quadrant_transforms(e._inv, iwork, cells)
    assert s_cells == s_general
    np.testing.assert_array_equal(pstate_cells[:, place], pstate_general)
    np.testing.assert_array_equal(cells, general)
    assert np.abs(cells).max() > 0


@pytest.mark.parametrize("fov, n, ops", [(100, 40, ()), (101, 40, ("flip_y", "transpose"))])
def test_pupil_plane_step_matches_the_reference_step(fov, n, ops):
    """A field wider than the pupil grid (MITHIC's): the cell-layout fields and the
    pupil-plane projection give the plain padded-FFT step's commands, with the filter and
    the diversity (the same tolerance as the focal-plane path's test in tests/test_engine.py)."""
    from ffloop.ff.reference import ReferenceFF

    q = 3.3
    pupil = clear_pupil(n)
    geometry = FFGeometry(pupil=pupil, fov_px=fov, sampling_px_per_lod=q, orientation=ops)
    engine, ref = FastAndFurious(geometry), ReferenceFF(geometry)
    assert engine._pquad.size > 0
    rng = np.random.default_rng(8)
    w = mft_matrix(n, fov, q)
    x = np.arange(n) - (n - 1) / 2
    aberration = 0.4 * np.sin(2 * np.pi * x / n)[:, None] + 0.3 * (x[None, :] / n) ** 2 * 8
    orient = engine._orient_idx
    inverse = np.argsort(orient)
    cmd = np.zeros((n, n))
    for _ in range(4):
        field = w @ (pupil * np.exp(1j * (aberration + cmd))) @ w.T
        img = np.abs(field) ** 2 / engine.a0**2 * 2e3 + rng.normal(0, 1.0, (fov, fov))
        camera = img.ravel()[inverse].reshape(fov, fov)  # what the oriented camera sees
        assert np.array_equal(camera.ravel()[orient], img.ravel())
        c_ref = ref.step(camera, cmd)
        c_engine = engine.step(camera, cmd).copy()
        np.testing.assert_allclose(c_engine, c_ref, atol=2e-5 * np.abs(c_ref).max())
        cmd = c_engine
