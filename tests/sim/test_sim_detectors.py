import numpy as np
import pytest

from ffloop.drivers.sim.detectors import CoolSnapDetector, Hawaii1Detector, coolsnap_native_fov
from ffloop.drivers.sim.noise import bitgen_pointers, draw_noise, poisson_table


def test_read_noise_std_matches_the_noise_floor():
    det = Hawaii1Detector(np.random.default_rng(0), read_noise_e=12.0)
    frames = np.stack([det.readout(np.zeros((32, 32))) for _ in range(50)])
    assert frames.mean() == pytest.approx(0.0, abs=0.2)
    assert frames.std() == pytest.approx(12.0, rel=0.02)
    assert det.noise_floor_e == pytest.approx(np.sqrt(144 + 0.1 + 4 / 12), rel=1e-6)


def test_photon_noise_is_poisson():
    det = Hawaii1Detector(
        np.random.default_rng(1), read_noise_e=0.0, dark_e_per_s=0.0, adc_bits=None
    )
    frames = np.stack([det.readout(np.full((32, 32), 100.0)) for _ in range(40)])
    assert frames.mean() == pytest.approx(100.0, rel=0.01)
    assert frames.var() == pytest.approx(100.0, rel=0.05)
    assert np.all(frames == np.round(frames))  # counts


def test_dark_current_adds_shot_noise_and_is_subtracted():
    det = Hawaii1Detector(
        np.random.default_rng(2),
        read_noise_e=0.0,
        dark_e_per_s=400.0,
        adc_bits=None,
        frame_rate_hz=1.0,
    )
    frames = np.stack([det.readout(np.zeros((32, 32))) for _ in range(40)])
    assert frames.mean() == pytest.approx(0.0, abs=0.5)
    assert frames.var() == pytest.approx(400.0, rel=0.05)


def test_coolsnap_saturates_at_fourteen_bits():
    # Gain 0.5 e-/ADU: the 14-bit ADC (16383 ADU = 8.2 ke-) saturates before the well.
    det = CoolSnapDetector(np.random.default_rng(3), gain_e_per_adu=0.5)
    n = det.native_fov_px
    frame = det.readout(np.full((n, n), 2.0e4))
    assert det.last_saturated and det.last_n_saturated == n * n
    assert det.raw_adu.max() == 2**14 - 1
    assert det.saturation_e == pytest.approx((2**14 - 1 - 100) * 0.5 - det.dark_mean_e)
    # Every native pixel clipped at the same level: binned pixels are whole multiples.
    assert frame.max() <= det.saturation_e * (9.6 / 3.3) ** 2 + 1e-6
    det.readout(np.full((n, n), 10.0))
    assert not det.last_saturated


def test_coolsnap_full_well_also_flags_saturation():
    det = CoolSnapDetector(np.random.default_rng(4), sampling_px_per_lod=None)
    det.readout(np.full((32, 32), 1.0e5))
    assert det.last_saturated
    assert det.raw_adu.max() == pytest.approx(16000 + 100, abs=30)  # + read noise


def test_coolsnap_binning_conserves_flux_and_scales_the_noise_floor():
    det = CoolSnapDetector(np.random.default_rng(5))
    n = det.native_fov_px
    assert n == coolsnap_native_fov(32, 9.6, 3.3) and n % 2 == 1
    flat = det.bin(np.ones((n, n)))
    assert flat.shape == (32, 32)
    np.testing.assert_allclose(flat, (9.6 / 3.3) ** 2)  # the window covers the whole FOV
    frames = np.stack([det.readout(np.zeros((n, n))) for _ in range(200)])
    assert frames.std() == pytest.approx(det.noise_floor_e, rel=0.02)
    np.testing.assert_allclose(frames.std(axis=0), det.pixel_noise_e(), rtol=0.2)
    assert det.noise_floor_e > 4.5 * 2.5  # ~sqrt(8.5) native pixels per binned pixel


def test_native_window_is_centred_on_the_axis():
    det = CoolSnapDetector(np.random.default_rng(6))
    n = det.native_fov_px
    point = np.zeros((n, n))
    point[n // 2, n // 2] = 1.0
    out = det.bin(point)
    assert np.unravel_index(np.argmax(out), out.shape) == (16, 16)
    assert out.sum() == pytest.approx(1.0)


def test_fault_knobs():
    det = Hawaii1Detector(np.random.default_rng(7))
    det.bad_pixels[(3, 4)] = np.nan
    seen = []
    det.hooks.append(lambda frame, d: seen.append(float(frame[0, 0])))
    frame = det.readout(np.zeros((32, 32)))
    assert np.isnan(frame[3, 4]) and np.isfinite(np.delete(frame.ravel(), 3 * 32 + 4)).all()
    assert len(seen) == 1 and not det.last_saturated
    det.bad_pixels[(5, 5)] = det.saturation_e
    det.readout(np.zeros((32, 32)))
    assert det.last_saturated


def test_spectral_channels():
    mono = Hawaii1Detector(np.random.default_rng(0))
    f, w = mono.spectral_channels()
    assert f.tolist() == [1.0] and w.tolist() == [1.0]
    poly = Hawaii1Detector(np.random.default_rng(0), bandwidth_frac=0.03)
    f, w = poly.spectral_channels()
    assert len(f) == 5 and f.min() == pytest.approx(0.985) and f.max() == pytest.approx(1.015)
    assert w.sum() == pytest.approx(1.0)


def test_detector_arguments_are_checked():
    with pytest.raises(ValueError, match="1 Hz - 4 kHz"):
        Hawaii1Detector(np.random.default_rng(0), frame_rate_hz=5000.0)
    with pytest.raises(ValueError, match="exposure_s"):
        CoolSnapDetector(np.random.default_rng(0), exposure_s=1.0, frame_rate_hz=10.0)
    with pytest.raises(ValueError, match="native"):
        CoolSnapDetector(np.random.default_rng(0), sampling_px_per_lod=12.0)
    det = Hawaii1Detector(np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        det.readout(np.zeros((31, 31)))


def _numpy_readout(det, expected_e):
    """The noise chain step by step in numpy (the model the compiled pass must reproduce)."""
    e = np.maximum(expected_e + det.dark_mean_e, 0.0)
    e = det.rng.poisson(e).astype(float)
    n_sat = 0
    if det.full_well_e is not None:
        n_sat = int((e >= det.full_well_e).sum())
        e = np.minimum(e, det.full_well_e)
    if det.read_noise_e > 0:
        e = e + det.rng.standard_normal(e.shape) * det.read_noise_e
    raw = e * (1.0 / det.gain_e_per_adu) + det.bias_adu
    if det.adc_bits is not None:
        raw = np.rint(raw)
        n_sat = max(n_sat, int((raw >= det.adc_max_adu).sum()))
        raw = np.clip(raw, 0.0, det.adc_max_adu)
    frame = (raw - det.bias_adu) * det.gain_e_per_adu - det.dark_mean_e
    return frame, raw, n_sat


@pytest.mark.parametrize(
    "options",
    [
        {},  # Hawaii defaults: full well, 16-bit ADC, read noise
        {"adc_bits": None, "full_well_e": None},
        {"read_noise_e": 0.0, "adc_bits": 12},  # ADC saturation
        {"full_well_e": 3.0e4, "gain_e_per_adu": 2.5},  # full-well saturation
        {"bias_adu": 0.0},  # negative ADU clipped at 0
    ],
)
def test_the_compiled_noise_chain_equals_the_numpy_steps_to_the_bit(options):
    expected = np.random.default_rng(7).uniform(0, 8.0e4, (32, 32))
    expected[0, :4] = [0.0, -5.0, 1.0e6, 2.0e5]
    det = Hawaii1Detector(np.random.default_rng(3), **options)
    ref = Hawaii1Detector(np.random.default_rng(3), **options)
    for _ in range(3):
        frame = det.readout(expected).copy()
        want, raw, n_sat = _numpy_readout(ref, expected)
        np.testing.assert_array_equal(frame, want)
        np.testing.assert_array_equal(det.raw_adu, raw)
        assert det.last_n_saturated == n_sat and det.last_saturated == (n_sat > 0)


def test_the_compiled_poisson_and_normal_draws_are_numpys_to_the_bit():
    # Both Poisson branches (multiplication below 10, PTRS above) and the Gaussian tail.
    lam = np.concatenate(
        [
            [0.0, 1e-300, 1e-3, 9.999999, 10.0, 10.000001],
            np.random.default_rng(1).uniform(0.0, 12.0, 20_000),
            10.0 ** np.random.default_rng(2).uniform(-3.0, 9.0, 20_000),
        ]
    )
    mine, ref = np.random.default_rng(11), np.random.default_rng(11)
    expected, e, noise = np.empty_like(lam), np.empty_like(lam), np.empty_like(lam)
    pointers, table = bitgen_pointers(mine), poisson_table(lam.size)
    for _ in range(2):  # the per-pixel constants computed, then reused
        assert draw_noise(lam, 1.0, 0.0, True, pointers, table, expected, e, noise)
        np.testing.assert_array_equal(expected, lam)
        np.testing.assert_array_equal(e, ref.poisson(lam))
        np.testing.assert_array_equal(noise, ref.standard_normal(lam.size))
    assert mine.random() == ref.random()  # the generator state moved on identically


def test_a_nan_or_huge_expected_signal_is_refused_before_any_draw():
    det = Hawaii1Detector(np.random.default_rng(3))
    state = det.rng.bit_generator.state
    for bad in (np.nan, 1e30):
        expected = np.zeros((32, 32))
        expected[3, 4] = bad
        with pytest.raises(ValueError, match="Poisson"):
            det.readout(expected)
    assert det.rng.bit_generator.state == state
