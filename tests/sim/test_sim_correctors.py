import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.correctors import (
    DmCorrector,
    SlmCorrector,
    grid_coordinates,
    interpolation_matrix,
)
from ffloop.drivers.sim.detectors import CoolSnapDetector
from ffloop.optics.modes import segment_ptt_modes, zernike
from ffloop.optics.pupils import clear_pupil, pupil_coordinates

N, M = 273, 48


def wrap(x: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * x))


def rel_error(got: np.ndarray, want: np.ndarray, mask: np.ndarray) -> float:
    return float((got - want)[mask].std() / want[mask].std())


@pytest.mark.parametrize("order", [1, 3])
def test_interpolation_matrix_is_map_coordinates_on_the_pupil_grid(order):
    r = interpolation_matrix(M, N, order)
    x = np.random.default_rng(0).normal(size=(M, M))
    c = grid_coordinates(N) * M + (M - 1) / 2
    yy, xx = np.meshgrid(c, c, indexing="ij")
    direct = map_coordinates(x, [yy, xx], order=order, mode="nearest")
    np.testing.assert_allclose(r @ x @ r.T, direct, atol=1e-12)
    # Same physical coordinates: a ramp in D on the F&F grid is the same ramp on the bench.
    ramp_ff = pupil_coordinates(M)[1]
    ramp_bench = pupil_coordinates(N)[1]
    # Linear interpolation is exact; the cubic spline's edge effect decays inwards.
    inside = np.abs(ramp_bench) < 0.4
    atol = 1e-9 if order == 1 else 1e-4
    np.testing.assert_allclose((r @ ramp_ff @ r.T)[inside], ramp_bench[inside], atol=atol)


def test_slm_applies_within_half_a_grey_level_and_wraps():
    slm = SlmCorrector(N, M)
    cmd = 9.0 * zernike(5, M) + 3.0 * zernike(11, M)  # several waves: wraps many times
    applied = slm.apply(cmd)
    assert np.abs(applied - cmd).max() <= slm.grey_step_rad / 2 + 1e-12
    assert slm.grey.dtype == np.uint8
    s = slm.surface_rad
    assert s.min() >= 0.0 and s.max() < 2 * np.pi
    np.testing.assert_allclose(s, slm.grey * (2 * np.pi / 256))
    # The surface is the resampled command modulo 2 pi, quantised.
    up = interpolation_matrix(M, N, 1)
    requested = up @ cmd @ up.T + slm.phase_offset_rad
    assert np.abs(wrap(s - requested)).max() <= slm.grey_step_rad / 2 + 1e-9
    np.testing.assert_allclose(wrap(slm.surface_unwrapped_rad - s), 0.0, atol=1e-9)
    assert np.abs(slm.surface_unwrapped_rad - requested).max() <= slm.grey_step_rad / 2 + 1e-9


def test_slm_levels_and_flat_are_configurable():
    flat = 0.3 * zernike(4, N)
    slm = SlmCorrector(N, M, levels=16, flat_rad=flat, order=3)
    cmd = zernike(7, M)
    applied = slm.apply(cmd)
    assert np.abs(applied - cmd).max() <= np.pi / 16 + 1e-12
    assert slm.grey.max() < 16
    slm.reset()
    assert np.abs(wrap(slm.surface_rad - flat - slm.phase_offset_rad)).max() <= np.pi / 16 + 1e-9


def test_adding_two_pi_changes_neither_the_slm_nor_the_image():
    slm = SlmCorrector(N, M)
    det = CoolSnapDetector(np.random.default_rng(0))
    bench = OpticalBench(677.0, clear_pupil(N), slm, det, snr=100.0)
    cmd = 2.0 * zernike(6, M)
    bench.apply(cmd)
    grey, image = slm.grey.copy(), bench.noiseless_image()
    applied = bench.apply(cmd + 2 * np.pi)
    np.testing.assert_array_equal(slm.grey, grey)
    np.testing.assert_allclose(bench.noiseless_image(), image, rtol=1e-12, atol=1e-9)
    assert np.abs(applied - cmd - 2 * np.pi).max() <= slm.grey_step_rad / 2 + 1e-12


def test_slm_accepts_a_grey_image():
    slm = SlmCorrector(N, M)
    grey = np.random.default_rng(1).integers(0, 256, size=(N, N)).astype(np.uint8)
    slm.set_grey(grey)
    np.testing.assert_allclose(slm.surface_rad, grey * (2 * np.pi / 256))
    with pytest.raises(ValueError, match="shape"):
        slm.set_grey(grey[:-1])
    with pytest.raises(ValueError, match="integer"):
        slm.set_grey(grey.astype(float))
    with pytest.raises(ValueError, match="grey levels"):
        slm.set_grey(np.full((N, N), 300, dtype=np.int32))


def test_corrector_commands_are_checked():
    slm = SlmCorrector(N, M)
    with pytest.raises(ValueError, match="shape"):
        slm.apply(np.zeros((M + 1, M + 1)))
    bad = np.zeros((M, M))
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        slm.apply(bad)


def test_dm_geometry_and_coupling(dm_273):
    dm = dm_273
    assert dm.n_actuators == 41 and dm.pitch_d == pytest.approx(1 / 40)
    assert dm.actuator_positions_d[0] == pytest.approx(-0.5) and dm.actuator_positions_d[
        -1
    ] == pytest.approx(0.5)
    poke = np.zeros((41, 41))
    poke[20, 20] = 1.0
    dm.set_actuators(poke)
    x = pupil_coordinates(N)[1]
    # Influence at one pitch along x from the central actuator (bench grid, interpolated).
    row = dm.surface_rad[N // 2]
    assert np.interp(1 / 40, x[N // 2], row) == pytest.approx(0.15, abs=0.005)
    dm.reset()
    assert not dm.surface_rad.any()


def test_dm_fits_smooth_commands_closely_and_steps_only_roughly(dm_273):
    dm = dm_273
    ff_pupil = clear_pupil(M) >= 0.5
    bench_pupil = clear_pupil(N) == 1.0
    cmd = 0.7 * zernike(4, M) + 0.5 * zernike(6, M) - 0.3 * zernike(8, M)
    want = 0.7 * zernike(4, N) + 0.5 * zernike(6, N) - 0.3 * zernike(8, N)
    applied = dm.apply(cmd)
    smooth_ff = rel_error(applied, cmd, ff_pupil)
    smooth_bench = rel_error(dm.surface_rad, want, bench_pupil)
    assert smooth_ff < 0.05 and smooth_bench < 0.08
    # apply() reports the DM surface itself at the F&F pixel centres.
    g = np.exp(
        -0.5 * ((grid_coordinates(M)[:, None] - dm.actuator_positions_d[None, :]) / dm.sigma_d) ** 2
    )
    np.testing.assert_allclose(applied, g @ dm.actuators_rad @ g.T, atol=1e-12)

    step_ff = segment_ptt_modes(M)[0]
    step = segment_ptt_modes(N)[0]
    applied = dm.apply(step_ff)
    step_bench = rel_error(dm.surface_rad, step, bench_pupil)
    assert 2 * smooth_bench < step_bench < 0.3
    assert rel_error(applied, step_ff, ff_pupil) > 2 * smooth_ff


def test_dm_gain_errors_and_stroke_limit():
    # A coarser 21x21 DM keeps the reconstructors cheap; the logic is the same.
    n, m, k = 101, 24, 21
    cmd = 0.7 * zernike(4, m) + 0.5 * zernike(6, m)
    a = DmCorrector(n, m, n_actuators=k, gain_error_rms=0.1, rng=np.random.default_rng(0))
    b = DmCorrector(n, m, n_actuators=k, gain_error_rms=0.1, rng=np.random.default_rng(0))
    assert a.gains.std() == pytest.approx(0.1, rel=0.15)
    np.testing.assert_array_equal(a.apply(cmd), b.apply(cmd))
    np.testing.assert_allclose(a.actuators_rad, a.requested_actuators_rad * a.gains)
    with pytest.raises(ValueError, match="Generator"):
        DmCorrector(n, m, n_actuators=k, gain_error_rms=0.1)
    clipped = DmCorrector(n, m, n_actuators=k, stroke_rad=0.5)
    clipped.apply(cmd)
    assert clipped.n_clipped > 0 and np.abs(clipped.actuators_rad).max() == pytest.approx(0.5)


def test_dm_surfaces_without_subnormal_influence_tails_are_those_with_them():
    # The influences' subnormal tails are flushed to zero (speed); the surfaces they give
    # on the bench grid and at F&F resolution are the same, to the bit.
    dm = DmCorrector(240, 40)
    x_bench, x_ff = grid_coordinates(240), grid_coordinates(40)
    pos, sigma = dm.actuator_positions_d, dm.sigma_d
    full_bench = np.exp(-0.5 * ((x_bench[:, None] - pos[None, :]) / sigma) ** 2)
    full_ff = np.exp(-0.5 * ((x_ff[:, None] - pos[None, :]) / sigma) ** 2)
    tiny = np.finfo(float).tiny
    assert np.any((full_bench != 0) & (np.abs(full_bench) < tiny))  # there are tails to flush
    assert not np.any((dm._g_bench != 0) & (np.abs(dm._g_bench) < tiny))
    v = 0.2 * np.random.default_rng(3).standard_normal((dm.n_actuators,) * 2)
    ff = dm.set_actuators(v)
    np.testing.assert_array_equal(dm.surface_rad, full_bench @ v @ full_bench.T)
    np.testing.assert_array_equal(ff, full_ff @ v @ full_ff.T)
