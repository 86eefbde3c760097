from dataclasses import replace

import numpy as np
import pytest

from ffloop import metrics
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.correctors import SlmCorrector
from ffloop.drivers.sim.detectors import CoolSnapDetector
from ffloop.optics.modes import zernike
from ffloop.optics.pupils import clear_pupil, pupil_coordinates

N, M = 273, 48


def reflect(x: np.ndarray) -> np.ndarray:
    """Point reflection through the optical-axis pixel n // 2 (even n)."""
    return np.roll(x[::-1, ::-1], 1, axis=(0, 1))


def measured_snr(bench: OpticalBench, frames: int = 100) -> float:
    c = bench.detector.fov_px // 2
    peak = np.mean([bench.expose()[c, c] for _ in range(frames)])
    floor = np.std([bench.dark_frame() for _ in range(frames // 2)])
    return float(peak / floor)


def test_snr_definition_on_mithic():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, snr=50.0))
    assert measured_snr(bench) == pytest.approx(50.0, rel=0.03)
    assert bench.peak_e == pytest.approx(50.0 * bench.noise_floor_e)


def test_snr_definition_on_the_dtts(dtts_bench):
    assert dtts_bench.detector.n_wavelengths == 5
    assert measured_snr(dtts_bench) == pytest.approx(50.0, rel=0.03)


# Images are formed in float32; how symmetric they come out depends on the BLAS kernel's
# summation order (1e-8 of the peak on an AMD EPYC, below 1e-9 on a Xeon).
FLOAT32_IMAGE_ATOL = 1e-6


def test_diffraction_limited_image_is_centred_and_point_symmetric(mithic_bench):
    img = mithic_bench.noiseless_image()
    assert np.unravel_index(np.argmax(img), img.shape) == (16, 16)
    # the image is formed in float32: symmetric to its rounding (a wrong centre is O(1))
    np.testing.assert_allclose(reflect(img), img, rtol=0, atol=FLOAT32_IMAGE_ATOL * img.max())
    np.testing.assert_allclose(mithic_bench.diffraction_limited_image(), img, atol=1e-9 * img.max())
    assert img[16, 16] == pytest.approx(mithic_bench.peak_e)


def test_vlt_polychromatic_image_is_centred_and_point_symmetric(dtts_bench):
    img = dtts_bench.noiseless_image()
    assert np.unravel_index(np.argmax(img), img.shape) == (16, 16)
    # Row and column 0 reflect outside the window (their partners are at +fov/2), and the
    # offset VLT spiders are point- but not mirror-symmetric: compare the rest.
    np.testing.assert_allclose(
        reflect(img)[1:, 1:], img[1:, 1:], rtol=0, atol=FLOAT32_IMAGE_ATOL * img.max()
    )


def test_true_strehl_is_one_without_aberration_and_marechal_for_small_ones(mithic_bench):
    assert mithic_bench.true_strehl() == pytest.approx(1.0, abs=1e-12)
    assert mithic_bench.rms_nm() == pytest.approx(0.0, abs=1e-9)
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, low_order_rms_nm=20.0))
    assert bench.rms_nm() == pytest.approx(20.0, rel=1e-9)
    sigma = 2 * np.pi * 20.0 / 677.0
    assert bench.true_strehl() == pytest.approx(np.exp(-(sigma**2)), abs=0.003)


def test_paper_lwe_on_the_clear_mithic_pupil():
    bench = OpticalBench.from_spec(BenchSpec.mithic())
    # 59 nm RMS over the segments; zero phase on the spider and obscuration areas.
    assert bench.rms_nm() == pytest.approx(58.0, abs=1.5)
    assert 0.72 < bench.true_strehl() < 0.78


def test_ee_strehl_of_a_perfect_psf_is_one(mithic_bench):
    # 1e-9, not 1e-12: the SLM's mid-range piston (a global phase) moves only the FFT's rounding
    assert mithic_bench.ee_strehl(mithic_bench.noiseless_image()) == pytest.approx(1.0, abs=1e-9)
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, snr=2000.0))
    frames = [bench.ee_strehl(bench.expose()) for _ in range(5)]
    assert np.mean(frames) == pytest.approx(1.0, abs=0.02)


def test_ee_strehl_with_a_matched_reference_returns_the_true_strehl():
    bench = OpticalBench.from_spec(BenchSpec.mithic(low_order_rms_nm=39.0))
    reference = bench.ee_reference()
    assert reference[0] == pytest.approx(bench.true_strehl())
    assert bench.ee_strehl(bench.noiseless_image(), reference) == pytest.approx(bench.true_strehl())
    # Uncalibrated (diffraction-limited reference) the EE metric over-estimates the Strehl.
    assert bench.ee_strehl(bench.noiseless_image()) > bench.true_strehl()


def test_same_seed_gives_identical_frames_and_noise_seed_only_changes_the_noise():
    spec = BenchSpec.mithic(
        lwe_pattern="random",
        low_order_rms_nm=20.0,
        ncpe_rms_nm=10.0,
        drift=2.0,
        xao_halo_rms_nm=20.0,
        seed=7,
    )
    a, b = OpticalBench.from_spec(spec), OpticalBench.from_spec(spec)
    for _ in range(3):
        np.testing.assert_array_equal(a.expose(), b.expose())
    np.testing.assert_array_equal(a.residual_phase_rad(), b.residual_phase_rad())
    # A separate noise seed: same aberrations, new pixel noise.
    c = OpticalBench.from_spec(replace(spec, noise_seed=99))
    np.testing.assert_array_equal(c.static_nm, a.static_nm)
    for _ in range(3):
        c.advance(c.detector.frame_period_s)
    np.testing.assert_array_equal(c.residual_phase_rad(), a.residual_phase_rad())
    assert not np.array_equal(c.expose(), b.expose())
    # The static aberrations do not depend on which other terms are switched on.
    d = OpticalBench.from_spec(replace(spec, xao_halo_rms_nm=0.0, drift=None, lwe_pv_nm=0.0))
    e = OpticalBench.from_spec(replace(spec, lwe_pv_nm=0.0))
    np.testing.assert_array_equal(d.static_nm, e.static_nm)


def test_expose_fills_the_buffer_and_advances_time(mithic_bench):
    out = np.empty((32, 32))
    frame = mithic_bench.expose(out=out)
    assert frame is out
    assert mithic_bench.time_s == pytest.approx(mithic_bench.detector.frame_period_s)
    assert mithic_bench.frames == 1


def test_what_the_corrector_applies_is_what_the_camera_sees(dm_273):
    static = 50.0 * zernike(5, N) + 30.0 * zernike(9, N)
    cmd = -2 * np.pi / 677.0 * (50.0 * zernike(5, M) + 30.0 * zernike(9, M))
    det = CoolSnapDetector(np.random.default_rng(0))
    slm_bench = OpticalBench(
        677.0, clear_pupil(N), SlmCorrector(N, M), det, 100.0, static_nm=static
    )
    before = slm_bench.true_strehl()
    assert before < 0.9
    slm_bench.apply(cmd)
    assert slm_bench.true_strehl() > 0.99  # bilinear resampling of the 48-px command
    img = slm_bench.noiseless_image()
    assert img[16, 16] / slm_bench.peak_e == pytest.approx(slm_bench.true_strehl(), abs=0.01)
    dm_273.reset()
    dm_bench = OpticalBench(677.0, clear_pupil(N), dm_273, det, 100.0, static_nm=static)
    dm_bench.apply(cmd)
    assert dm_bench.true_strehl() > 0.98
    dm_273.reset()


def test_a_tilt_command_moves_the_psf_along_plus_x():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0))
    x = pupil_coordinates(M)[1]
    bench.apply(2 * np.pi * 1.0 * x)  # one wave across the pupil: +1 lambda/D
    cy, cx = bench.psf_centroid_px()
    assert cy == pytest.approx(16.0, abs=0.05)
    assert cx == pytest.approx(16.0 + 3.3, abs=0.3)
    img = bench.noiseless_image()
    assert np.unravel_index(np.argmax(img), img.shape) == (16, 19)


def test_drifting_lwe_changes_the_wavefront_with_time():
    bench = OpticalBench.from_spec(BenchSpec.mithic(drift=1.0))
    start = bench.residual_phase_rad()
    bench.advance(0.0)
    np.testing.assert_array_equal(bench.residual_phase_rad(), start)
    for _ in range(20):  # 2 s at 10 Hz: two coherence times
        bench.expose()
    assert bench.time_s == pytest.approx(2.0)
    moved = bench.residual_phase_rad() - start
    assert metrics.residual_rms(moved, bench.pupil) > 0.3 * metrics.residual_rms(start, bench.pupil)


def test_xao_halo_lowers_the_core_by_its_strehl():
    rms = 40.0
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, xao_halo_rms_nm=rms, snr=5000.0))
    assert bench.true_strehl() == pytest.approx(1.0)  # the halo is a per-frame term
    core = np.mean([bench.expose()[16, 16] for _ in range(20)]) / bench.peak_e
    assert core == pytest.approx(np.exp(-((2 * np.pi * rms / 677.0) ** 2)), abs=0.03)


def test_apodisers_lower_the_flux_but_keep_the_snr():
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, apodiser="aplc"))
    assert bench.noiseless_image()[16, 16] == pytest.approx(bench.peak_e)
    assert bench.true_strehl() == pytest.approx(1.0)
    assert bench.amplitude.sum() < 0.8 * bench.pupil.sum()


def test_spec_validation():
    for bad in (
        {"pupil": "hex"},
        {"detector": "ccd"},
        {"corrector": "mems"},
        {"apodiser": "x"},
        {"snr": 0.0},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            OpticalBench.from_spec(BenchSpec(**bad))
    with pytest.raises(ValueError, match="drift"):
        BenchSpec(drift=0.0).validate()


def test_images_follow_every_change_of_the_wavefront(mithic_bench):
    bench = mithic_bench
    flat = bench.noiseless_image()
    grey = np.zeros((N, N), dtype=np.uint8)
    grey[:, : N // 2] = 128  # half the pupil at pi: bypasses bench.apply()
    bench.corrector.set_grey(grey)
    assert bench.noiseless_image()[16, 16] < 0.5 * flat[16, 16]
    bench.reset_corrector()
    np.testing.assert_allclose(bench.noiseless_image(), flat)
    bench.set_static_nm(20.0 * zernike(4, N))
    assert bench.noiseless_image()[16, 16] < 0.99 * flat[16, 16]
    bench.set_static_nm(np.zeros((N, N)))
    bench.set_apodisation(np.full((N, N), 0.5))
    np.testing.assert_allclose(bench.noiseless_image(), 0.25 * flat)
    with pytest.raises(ValueError, match="read-only"):
        bench.static_nm[0, 0] = 1.0


def test_unchanged_wavefront_fast_path_gives_the_frames_of_the_full_path():
    # The bench reuses the last image while corrector and static aberration keep their
    # versions; the reference bench forms and compares the phase for every frame.
    spec = BenchSpec.dtts(lwe_pv_nm=300.0, snr=50.0, seed=7)
    fast, full = OpticalBench.from_spec(spec), OpticalBench.from_spec(spec)
    full._exposure_intensity = lambda include_halo: full._native_intensity(
        full._exposure_phase(include_halo)
    )
    k = fast.corrector.n_actuators
    rng = np.random.default_rng(1)
    changes = [
        lambda b, v: b.corrector.set_actuators(v),
        lambda b, v: None,  # unchanged: reused
        lambda b, v: b.apply(np.resize(v, (b.corrector.ff_px,) * 2)),
        lambda b, v: b.reset_corrector(),
        lambda b, v: b.set_static_nm(b.static_nm + 10.0 * zernike(5, b.n_px)),
        lambda b, v: b.set_apodisation(np.full((b.n_px, b.n_px), 0.7)),
    ]
    for change in changes:
        v = 0.2 * rng.standard_normal((k, k))
        for bench in (fast, full):
            change(bench, v)
        for _ in range(2):
            np.testing.assert_array_equal(fast.expose(), full.expose())
        np.testing.assert_array_equal(fast.noiseless_image(), full.noiseless_image())


@pytest.mark.parametrize("drift", [None, 2.0])
def test_a_truth_state_gives_the_truth_of_its_instant_to_the_bit(drift):
    bench = OpticalBench.from_spec(
        BenchSpec.dtts(lwe_pattern="random", low_order_rms_nm=30.0, drift=drift, seed=5)
    )
    n = bench.corrector.ff_px
    bench.apply(0.1 * np.random.default_rng(1).standard_normal((n, n)))
    state = bench.truth_state()
    assert state.strehl_and_rms_nm() == (bench.true_strehl(), bench.rms_nm())
    np.testing.assert_array_equal(state.residual_phase_rad(), bench.residual_phase_rad())
    before = state.strehl_and_rms_nm()
    # Later changes (a command, the drift) do not reach a state already taken.
    bench.apply(np.zeros((n, n)))
    bench.advance(1.0)
    assert state.strehl_and_rms_nm() == before
    assert bench.truth_state().strehl_and_rms_nm() == (bench.true_strehl(), bench.rms_nm())
    assert bench.true_strehl() != before[0]


def test_an_unchanged_static_bench_reuses_its_truth_state():
    bench = OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="random", seed=5))
    state = bench.truth_state()
    assert bench.truth_state() is state
    n = bench.corrector.ff_px
    bench.apply(np.full((n, n), 0.05))
    assert bench.truth_state() is not state
    bench.set_static_nm(np.zeros((bench.n_px, bench.n_px)))
    assert bench.truth_state().strehl_and_rms_nm() == (bench.true_strehl(), bench.rms_nm())
