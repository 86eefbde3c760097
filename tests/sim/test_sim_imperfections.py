"""The imperfection knobs of the simulated bench (docs/bench.md) and what results are read
against (fitting limit, raw contrast, residual to a target)."""

from __future__ import annotations

import numpy as np
import pytest

from ffloop import metrics
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.correctors import DmCorrector, SlmCorrector, interpolation_matrix
from ffloop.drivers.sim.registration import Registration
from ffloop.drivers.sim.rotation import pupil_rotation_step_deg, turned_pupil
from ffloop.optics.modes import zernike
from ffloop.optics.pupils import make_pupil, pupil_coordinates

N, M = 273, 48


def quiet_dtts(**changes: object) -> OpticalBench:
    """The DTTS bench with no aberration, monochromatic, bright (the centroid to 1/100 px)."""
    base = {"lwe_pv_nm": 0.0, "snr": 2000.0, "bandwidth_frac": 0.0}
    return OpticalBench.from_spec(BenchSpec.dtts(**{**base, **changes}))


# ---------------------------------------------------------------------- tip-tilt


def test_jitter_has_the_rms_asked_for_per_axis_and_is_not_in_the_truth():
    bench = quiet_dtts(tip_tilt_jitter_lod=0.2, snr=50.0)
    draws = []
    for _ in range(400):
        bench.expose()
        draws.append(bench.tip_tilt.last_jitter_lod.copy())
    std = np.array(draws).std(axis=0)
    np.testing.assert_allclose(std, 0.2, rtol=0.12)
    # a random frame-to-frame term, as the halo: the truth is the mirror's (still flat)
    assert bench.true_strehl() == pytest.approx(1.0, abs=1e-12)
    # and it reaches the frames: the centroid wanders by about the jitter
    centroids = [metrics.centroid_px(bench.expose(), -np.inf) for _ in range(50)]
    assert np.std(centroids, axis=0).min() > 0.5 * 0.2 * bench.detector.sampling_px_per_lod


def test_tip_tilt_loop_cancels_a_static_tilt_and_centres_on_its_own_zero_point():
    zero_point = (0.4, -0.25)  # px of the frame, sub-pixel: not F&F's reference
    bench = quiet_dtts(tip_tilt_loop=True, tip_tilt_zero_point_px=zero_point)
    y, x = pupil_coordinates(bench.n_px)
    bench.set_static_nm((1.5 * y - 1.0 * x) * bench.wavelength_nm)  # (1.5, -1) lambda/D
    assert bench.true_strehl() < 0.05
    for _ in range(40):
        bench.expose()
    c = bench.detector.fov_px // 2
    cy, cx = metrics.centroid_px(bench.noiseless_image(), -np.inf)
    assert cy - c == pytest.approx(zero_point[0], abs=0.03)
    assert cx - c == pytest.approx(zero_point[1], abs=0.03)
    # the static tilt is gone but for the zero point's offset (a fraction of lambda/D)
    s = bench.detector.sampling_px_per_lod
    np.testing.assert_allclose(
        bench.tip_tilt.mirror_lod, [-1.5 + zero_point[0] / s, 1.0 + zero_point[1] / s], atol=0.02
    )
    assert bench.true_strehl() > 0.95


def test_the_loops_centroid_of_a_perfect_image_is_on_the_axis_pixel():
    # the even frame's first row and column have no mirror pixel: counted, they pull it off
    bench = quiet_dtts(tip_tilt_loop=True)
    np.testing.assert_allclose(
        bench.tip_tilt.centroid_error_lod(bench.noiseless_image()), 0, atol=1e-9
    )


def test_tip_tilt_mirror_is_separate_from_the_corrector():
    bench = quiet_dtts(tip_tilt_loop=True)
    bench.tip_tilt.set_mirror_lod((0.5, 0.0))
    assert np.abs(bench.corrector.surface_rad).max() == 0.0
    assert bench.true_strehl() < 0.9  # the mirror is in the truth ...
    bench.reset_corrector()
    assert bench.true_strehl() < 0.9  # ... and the corrector's reset leaves it


# ---------------------------------------------------------------------- registration


def test_dm_registration_moves_the_surface_as_a_shift_rotation_and_magnification_should():
    n, m = 120, 40
    nominal = DmCorrector(n, m)
    actuators = np.zeros((41, 41))
    actuators[14, 25] = 1.0  # one poke off-centre
    nominal.set_actuators(actuators)
    surface = nominal.surface_rad.copy()
    y, x = pupil_coordinates(n)

    def poke_centre(s: np.ndarray) -> np.ndarray:
        w = np.clip(s, 0, None)
        return np.array([(w * y).sum(), (w * x).sum()]) / w.sum()

    centre = poke_centre(surface)
    reg = Registration(shift_px=(2.0, -1.0), rotation_deg=30.0, magnification=1.1)
    moved = DmCorrector(n, m, registration=reg)
    moved.set_actuators(actuators)
    t = np.deg2rad(30.0)
    rot = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])  # (y, x) ccw from +x
    want = 1.1 * rot @ centre + np.array([2.0, -1.0]) / m
    np.testing.assert_allclose(poke_centre(moved.surface_rad), want, atol=2e-3)
    # the poke keeps its height (to the pixel sampling) and grows with the magnification
    assert moved.surface_rad.max() == pytest.approx(surface.max(), rel=0.1)

    def poke_width(s: np.ndarray) -> float:
        w = np.clip(s, 0, None)
        cy, cx = poke_centre(s)
        return float(np.sqrt((w * ((y - cy) ** 2 + (x - cx) ** 2)).sum() / w.sum()))

    assert poke_width(moved.surface_rad) == pytest.approx(1.1 * poke_width(surface), rel=0.02)
    # what the DM reports it applied is what the pupil sees, at the F&F pixels
    # (F&F pixel j has its centre on bench pixel 3 j + 1)
    ff = moved.set_actuators(actuators)
    np.testing.assert_allclose(ff, moved.surface_rad[1::3, 1::3], atol=1e-5)


def test_slm_registration_shifts_the_panel_under_the_pupil():
    shift_px = (1.0, 0.0)  # one F&F pixel = N / M SLM pixels
    slm = SlmCorrector(N, M, registration=Registration(shift_px=shift_px))
    ref = SlmCorrector(N, M)
    cmd = 1.5 * zernike(7, M)
    ref.apply(cmd)
    applied = slm.apply(cmd)
    step = round(N / M)  # the nearest panel pixel: whole SLM pixels
    inner = slice(20, N - 20)
    np.testing.assert_array_equal(
        slm.surface_unwrapped_rad[inner, inner],
        ref.surface_unwrapped_rad[20 - step : N - 20 - step, inner],
    )
    # the reported applied phase moved too (not the command back)
    assert np.abs(applied - cmd).max() > 10 * slm.grey_step_rad


def test_slm_lut_gain_scales_the_phase_it_makes():
    slm = SlmCorrector(N, M, lut_gain=0.9, phase_offset_rad=0.0)
    ref = SlmCorrector(N, M, phase_offset_rad=0.0)
    cmd = np.full((M, M), 2.0)  # within one wave: no wrap
    ref.apply(cmd)
    applied = slm.apply(cmd)
    np.testing.assert_allclose(slm.surface_rad, 0.9 * ref.surface_rad, atol=1e-12)
    np.testing.assert_allclose(applied, 0.9 * ref.apply(cmd), atol=1e-9)
    # a wrap steps by lut_gain * 2 pi: the unwrapped truth keeps the LUT's error
    slm.apply(np.full((M, M), 2 * np.pi + 1.0))
    assert np.abs(slm.surface_unwrapped_rad - (2 * np.pi + 0.9)).max() < slm.grey_step_rad


def test_with_the_mid_range_offset_a_lut_gain_scales_a_command_and_cuts_no_step():
    """A command crossing zero within half a wave: with the default offset the LUT's error
    is a gain (and a piston) the loop integrates away; with none, each zero crossing is a
    wrap, which steps by (1 - lut_gain) 2 pi."""
    cmd = 1.5 * zernike(7, M) / np.abs(zernike(7, M)).max()  # -1.5..1.5 rad
    up = interpolation_matrix(M, N, 1)
    requested = up @ cmd @ up.T
    inside = make_pupil("clear", N) > 0
    for offset, step in ((None, 0.0), (0.0, 0.2 * np.pi)):
        kwargs = {} if offset is None else {"phase_offset_rad": offset}
        slm = SlmCorrector(N, M, lut_gain=0.9, **kwargs)
        slm.apply(cmd)
        error = slm.surface_unwrapped_rad - 0.9 * requested
        error -= error[inside].mean()
        assert np.ptp(error[inside]) == pytest.approx(step, abs=3 * slm.grey_step_rad)


def test_a_knob_of_the_other_corrector_is_refused():
    with pytest.raises(ValueError, match="slm_lut_gain"):
        BenchSpec.dtts(slm_lut_gain=0.9).validate()
    with pytest.raises(ValueError, match="actuator_gain_error_rms"):
        BenchSpec.mithic(actuator_gain_error_rms=0.05).validate()
    with pytest.raises(ValueError, match="magnification"):
        BenchSpec.mithic(actuator_magnification=0.0).validate()


# ---------------------------------------------------------------------- fitting limit


def test_fitting_limit_is_one_in_the_correctors_space_and_below_outside():
    bench = quiet_dtts(snr=100.0)
    v = 0.3 * np.random.default_rng(0).standard_normal((41, 41))
    bench.set_static_nm(bench.corrector.reachable(v) / (2 * np.pi / bench.wavelength_nm))
    assert bench.true_strehl() < 0.95
    assert bench.fitting_limit_strehl() == pytest.approx(1.0, abs=1e-9)
    # a phase step across a spider: the continuous DM cannot make it
    lwe = OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="extreme", lwe_pv_nm=600.0))
    limit = lwe.fitting_limit_strehl()
    assert lwe.true_strehl() < limit < 0.999


def test_fitting_limit_with_a_basis_is_that_of_the_basis():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, low_order_rms_nm=40.0))
    # Noll 4..22: within the SLM's reach but for the half F&F pixel at the rim
    assert bench.fitting_limit_strehl() > 0.998
    focus_only = zernike(4, M)[None]
    limited = bench.fitting_limit_strehl(basis=focus_only)
    assert bench.true_strehl() < limited < bench.fitting_limit_strehl()
    with pytest.raises(ValueError, match="basis"):
        bench.fitting_limit_strehl(basis=np.zeros((2, M + 1, M + 1)))


# ---------------------------------------------------------------------- raw contrast


def test_raw_contrast_of_a_flat_wavefront_is_zero_and_rises_with_aberration():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0))
    assert bench.raw_contrast() < 1e-12
    contrasts = []
    for rms in (5.0, 20.0):
        bench.set_static_nm(rms * zernike(8, N) / metrics.residual_rms(zernike(8, N), bench.pupil))
        contrasts.append(bench.raw_contrast())
    assert 1e-6 < contrasts[0] < contrasts[1]
    # small aberrations: the contrast goes as the phase variance
    assert contrasts[1] / contrasts[0] == pytest.approx(16.0, rel=0.15)


# ---------------------------------------------------------------------- residual to target


def test_rms_to_target_is_rms_for_a_zero_target_and_zero_at_the_target():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, low_order_rms_nm=30.0))
    assert bench.rms_to_target_nm(np.zeros((N, N))) == pytest.approx(bench.rms_nm(), rel=1e-12)
    assert bench.rms_to_target_nm(np.zeros((M, M))) == pytest.approx(bench.rms_nm(), rel=1e-12)
    assert bench.rms_to_target_nm(bench.residual_phase_rad()) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="shape"):
        bench.rms_to_target_nm(np.zeros((5, 5)))


# ---------------------------------------------------------------------- pupil rotation


def test_pupil_rotation_at_run_time_turns_the_spiders_and_the_lwe():
    bench = OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="paper"))
    turned = OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="paper", pupil_rotation_deg=20.0))
    before = bench.pupil.copy()
    bench.set_pupil_rotation_deg(20.0)
    assert np.abs(bench.pupil - before).max() > 0.5  # the vanes moved
    np.testing.assert_array_equal(bench.pupil, turned.pupil)
    # the pattern turned rigidly; one built at 20 deg is rescaled to its PV on the new pixels
    np.testing.assert_allclose(bench.static_nm, turned.static_nm, atol=0.1)
    assert bench.true_strehl() == pytest.approx(turned.true_strehl(), abs=1e-4)
    np.testing.assert_allclose(
        bench.noiseless_image(), turned.noiseless_image(), rtol=3e-3, atol=1e-3 * turned.peak_e
    )
    bench.set_pupil_rotation_deg(0.0)
    np.testing.assert_array_equal(bench.pupil, before)


def test_pupil_turns_with_the_bench_clock():
    rate = 2.0
    bench = OpticalBench.from_spec(
        BenchSpec.dtts(lwe_pv_nm=0.0, pupil_px=96, pupil_rotation_rate_deg_s=rate)
    )
    bench.advance(1.5)
    step = pupil_rotation_step_deg(96)
    assert bench.pupil_rotation_deg == pytest.approx(3.0, abs=step)
    with pytest.raises(ValueError, match="finite"):
        bench.set_pupil_rotation_deg(float("nan"))


@pytest.mark.parametrize(("n", "angle"), [(240, 0.0), (240, 17.3), (96, -3.1), (273, 45.0)])
def test_a_turned_pupil_is_the_full_build_to_the_bit(n, angle):
    np.testing.assert_array_equal(turned_pupil("vlt", n, angle), make_pupil("vlt", n, angle))
