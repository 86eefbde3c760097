"""The compiled stages of the F&F step against plain numpy, stage by stage."""

import numpy as np
import pytest

from ffloop.ff import kernels
from ffloop.ff.engine import MIN_FLUX_SNR, FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.focal_filter import RC_STEP_PX, AdaptiveFilter
from ffloop.optics.fourier import focal_coordinates, mft_folded, mft_matrix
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
    got_re = ee[ay[:, None], ay[None, :]] - (sy[:, None] * sy[None, :]) * oo[ay[:, None], ay[None, :]]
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
    kernels.diversity_transform(tip.ravel(), np.zeros(n * n), pupil.ravel(), fwd,
                                np.zeros(kernels.diversity_work_size(n, na, nh)), quad)
    assert np.all(quad[0] == 0.0) and np.all(quad[3] == 0.0)  # EE, OO
    assert np.abs(quad[1]).max() > 1e-3


def test_window_table_is_the_sigmoid_of_each_radius():
    fov, q = 32, 3.5
    u = focal_coordinates(fov, q)
    radius = np.hypot(u[:, None], u[None, :]) * q
    f = AdaptiveFilter(np.ones((fov, fov)), radius)
    for rc, width in [(3.27, 1.0), (0.0, 0.5), (7.01, 2.0), (3.27, 1.0)]:
        rounded = round(rc / RC_STEP_PX) * RC_STEP_PX
        expected = 1 / (1 + np.exp(np.clip((radius - rounded) / width, -60, 60)))
        np.testing.assert_allclose(f.window(rc, width), expected, rtol=1e-14, atol=1e-300)
    # The table's second half stays ones: the weights of no filter.
    assert np.all(f.table[f.radii_px.size:] == 1.0)


@pytest.mark.parametrize("basis", ["ptt+zernike", "zernike", "ptt"])
def test_factored_projection_and_synthesis_match_the_full_matrices(basis):
    """The low-rank parity factors reproduce proj @ folded and c @ synth (float64)."""
    pupil = vlt_pupil(40)
    e = FastAndFurious(FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5, basis=basis))
    rng = np.random.default_rng(2)
    folded = rng.standard_normal(e._folded.size)
    n_v = folded.size - e._n_pairs
    coefficients = np.zeros(e.basis.shape[0], dtype=np.float32)
    correction = np.zeros(40 * 40)
    kernels.modal_correction(folded, n_v, e._proj_v, e._proj_y, e._lift, e._synth_e,
                             e._synth_o, e._synth_cols, e._fwork, coefficients, correction)
    # The unfactored float64 matrices, as the engine builds them.
    fy_inv = mft_matrix(40, 32, 3.5, inverse=True)
    gmat = np.einsum("yk,myx,xl->mkl", fy_inv, e.basis * e.pupil, fy_inv) * e.a0
    pv, py = gmat.real.reshape(len(gmat), -1), gmat.imag.reshape(len(gmat), -1)
    lo, hi = e._pair_lo, e._pair_hi
    proj = np.hstack([pv[:, e._self_idx], pv[:, lo] + pv[:, hi], py[:, lo] - py[:, hi]])
    c = proj @ folded
    np.testing.assert_allclose(coefficients, c, atol=3e-6 * np.abs(c).max())
    expected = c @ e._synth.astype(float)
    np.testing.assert_allclose(correction, expected, atol=3e-6 * np.abs(expected).max())
    # Each mode is even or odd: the factors stream about half the full matrices.
    n_modes = len(gmat)
    assert e._proj_v.shape[0] + e._proj_y.shape[0] <= n_modes + 2
    assert e._synth_e.shape[0] + e._synth_o.shape[0] <= n_modes + 2


def test_rejected_frame_leaves_the_loop_state_alone():
    pupil = vlt_pupil(40)
    e = FastAndFurious(FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5))
    image = e.a2 * 1e4
    cmd = np.full((40, 40), 0.01)
    e.step(image, np.zeros((40, 40)))
    command = e.step(image, cmd).copy()
    state = (e._fstate[1:].copy(), e._applied_prev.copy(), e.coefficients.copy(), e.iteration)
    noise = np.random.default_rng(0).normal(0, 1, (32, 32))
    faint = noise - noise.mean() + 1e-3  # positive flux far below MIN_FLUX_SNR sigmas
    assert 0 < faint.sum() < MIN_FLUX_SNR * 32
    for bad, message in [(np.zeros((32, 32)), "no positive flux"), (faint, "too low")]:
        with pytest.raises(ValueError, match=message):
            e.step(bad, cmd)
    np.testing.assert_array_equal(e._fstate[1:], state[0])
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
        for img, cmd in zip(images, cmds):
            out = e.step(img, cmd).copy()
        return out, e.last_cutoff_px

    base, rc = run()
    half, _ = run(gain=0.5)
    leaky, _ = run(leak=0.5)
    _, rc_noisy = run(noise_sigma=50.0)
    # command = (1 - leak) applied - gain correction, the correction the same in all runs
    np.testing.assert_allclose(half - cmds[-1], 0.5 * (base - cmds[-1]), atol=1e-12)
    np.testing.assert_allclose(leaky - base, -0.5 * cmds[-1], atol=1e-12)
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
        runs.append(np.array([e.step(img.copy(), cmd).copy() for img, cmd in zip(images, cmds)]))
    for other in runs[1:]:
        np.testing.assert_array_equal(other, runs[0])
