import numpy as np
import pytest

from ffloop.drivers.sim.aberrations import (
    PAPER_LWE_PV_NM,
    PAPER_LWE_RMS_NM,
    DriftingLwe,
    XaoHalo,
    low_order,
    lwe,
    lwe_support,
    ncpe,
)
from ffloop.metrics import residual_rms as weighted_rms
from ffloop.optics.modes import zernike
from ffloop.optics.pupils import clear_pupil, segment_labels, vlt_pupil


@pytest.mark.parametrize(("n", "rot", "seed"), [(273, 0.0, 1), (240, 17.0, 2), (120, -40.0, 3)])
def test_random_lwe_has_the_requested_pv_and_is_ptt_per_quadrant(n, rot, seed):
    screen = lwe(n, 250.0, np.random.default_rng(seed), rot, "random")
    s = lwe_support(n, rot)
    assert np.ptp(screen[s]) == pytest.approx(250.0, rel=1e-12)
    assert screen[s].mean() == pytest.approx(0.0, abs=1e-9)
    assert np.all(screen[~s] == 0.0)  # obscuration and spiders at zero phase
    # Each quadrant is exactly a plane.
    labels = segment_labels(n, rot)
    y, x = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    for k in range(4):
        sel = s & (labels == k)
        design = np.stack([np.ones(sel.sum()), x[sel], y[sel]], axis=1)
        res = np.linalg.lstsq(design, screen[sel], rcond=None)[1]
        assert res[0] < 1e-12 * sel.sum() * 250.0**2


@pytest.mark.parametrize(("n", "rot"), [(273, 0.0), (240, 0.0), (240, 30.0), (200, -12.5)])
def test_paper_lwe_has_the_paper_rms_over_pv(n, rot):
    screen = lwe(n, rotation_deg=rot, pattern="paper")
    s = lwe_support(n, rot)
    assert np.ptp(screen[s]) == pytest.approx(PAPER_LWE_PV_NM)
    ratio = screen[s].std() / np.ptp(screen[s])
    assert ratio == pytest.approx(PAPER_LWE_RMS_NM / PAPER_LWE_PV_NM, rel=0.01)


def test_paper_lwe_turns_rigidly_with_the_pupil():
    n = 273
    a = lwe(n, pattern="paper", rotation_deg=0.0)
    b = lwe(n, pattern="paper", rotation_deg=90.0)
    # +90 deg counter-clockwise in (x, y) with y the row index.
    np.testing.assert_allclose(np.rot90(a, -1), b, atol=1e-9)


def test_paper_lwe_scales_and_is_deterministic():
    a = lwe(240, 724.0, pattern="paper")
    b = lwe(240, 724.0, np.random.default_rng(5), pattern="paper")
    np.testing.assert_array_equal(a, b)
    assert np.ptp(a[lwe_support(240)]) == pytest.approx(724.0)


def test_extreme_lwe_is_piston_on_two_opposite_quadrants():
    n = 240
    screen = lwe(n, pattern="extreme")
    s = lwe_support(n)
    labels = segment_labels(n)
    values = [np.unique(np.round(screen[s & (labels == k)], 9)) for k in range(4)]
    assert all(len(v) == 1 for v in values)
    assert values[0][0] == values[2][0] and values[1][0] == values[3][0]
    assert values[0][0] - values[1][0] == pytest.approx(600.0)
    assert np.ptp(lwe(n, 300.0, pattern="extreme")[s]) == pytest.approx(300.0)


def test_random_lwe_needs_a_generator_and_an_amplitude():
    with pytest.raises(ValueError, match="Generator"):
        lwe(64, 100.0, None, pattern="random")
    with pytest.raises(ValueError, match="pv_nm"):
        lwe(64, None, np.random.default_rng(0), pattern="random")
    with pytest.raises(ValueError, match="allowed"):
        lwe(64, 100.0, pattern="spiral")


def test_low_order_rms_and_content():
    n = 200
    pupil = clear_pupil(n)
    screen = low_order(n, 39.0, np.random.default_rng(3), pupil=pupil)
    assert weighted_rms(screen, pupil) == pytest.approx(39.0, rel=1e-12)
    # No tip or tilt; all of it in Noll 4..22 (plus the removed piston).
    disc = pupil == 1.0
    for j in (1, 2, 3):
        z = zernike(j, n)
        assert abs((screen * z)[disc].mean()) < 0.02 * 39.0
    zs = np.stack([zernike(j, n)[disc] for j in (1, *range(4, 23))], axis=1)
    fit = np.linalg.lstsq(zs, screen[disc], rcond=None)[1][0]
    assert fit < 1e-20 * disc.sum()


def test_low_order_rms_on_the_vlt_pupil():
    pupil = vlt_pupil(160)
    screen = low_order(160, 20.0, np.random.default_rng(0), pupil=pupil)
    assert weighted_rms(screen, pupil) == pytest.approx(20.0)


def test_ncpe_has_a_one_over_f_squared_spectrum():
    n = 128
    rng = np.random.default_rng(11)
    window = np.outer(np.hanning(n), np.hanning(n))
    power = np.zeros((n, n))
    for _ in range(8):
        screen = ncpe(n, 30.0, rng)
        assert weighted_rms(screen, clear_pupil(n)) == pytest.approx(30.0)
        power += np.abs(np.fft.fft2(screen * window)) ** 2
    f = np.fft.fftfreq(n, 1.0 / n)
    fr = np.hypot(f[:, None], f[None, :])
    bins = np.arange(3, 40)
    profile = [power[(fr >= b) & (fr < b + 1)].mean() for b in bins]
    slope = np.polyfit(np.log(bins + 0.5), np.log(profile), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.2)


def test_drifting_lwe_starts_on_the_pattern_and_decorrelates_with_tau():
    n, tau = 64, 10.0
    d = DriftingLwe(n, 319.0, tau, np.random.default_rng(4), pattern="paper")
    np.testing.assert_allclose(d.screen_nm(), lwe(n, 319.0, pattern="paper"), atol=1e-9)
    start = d.coefficients_nm.copy()
    d.step(0.0)
    np.testing.assert_array_equal(d.coefficients_nm, start)
    d.step(tau / 1000)
    assert np.corrcoef(start, d.coefficients_nm)[0, 1] > 0.99
    # Long run: lag-tau autocorrelation ~ 1/e, stationary RMS ~ the initial RMS.
    dt, steps = tau / 10, 20000
    hist = np.empty((steps, 12))
    rms = np.empty(steps)
    for i in range(steps):
        d.step(dt)
        hist[i] = d.coefficients_nm
        if i % 20 == 0:
            rms[i // 20] = d.screen_nm()[d.support].std()
    norm = hist / d.sigma_nm
    lag = 10
    acf = (norm[:-lag] * norm[lag:]).mean() / (norm**2).mean()
    assert acf == pytest.approx(np.exp(-1.0), abs=0.05)
    ms = (rms[: steps // 20] ** 2).mean()
    assert np.sqrt(ms) == pytest.approx(d.initial_rms_nm, rel=0.1)
    assert d.t_s == pytest.approx(tau / 1000 + steps * dt)


def test_xao_halo_is_fresh_high_frequency_and_scaled():
    n = 128
    halo = XaoHalo(n, 50.0, np.random.default_rng(8))
    a, b = halo.draw(), halo.draw()
    assert not np.allclose(a, b)
    pupil = clear_pupil(n)
    assert weighted_rms(a, pupil) == pytest.approx(50.0)
    spec = np.abs(np.fft.fft2(a)) ** 2
    f = np.fft.fftfreq(n, 1.0 / n)
    inside = (np.abs(f)[:, None] < 20) & (np.abs(f)[None, :] < 20)
    inside[0, 0] = False  # the piston removal leaves a constant
    assert spec[inside].sum() < 1e-20 * spec.sum()
    # Flat beyond the cut-off: the power at 25-35 cycles ~ the power at 50-60 cycles.
    fr = np.maximum(np.abs(f)[:, None], np.abs(f)[None, :])
    low, high = spec[(fr >= 25) & (fr < 35)].mean(), spec[(fr >= 50) & (fr < 60)].mean()
    assert low / high == pytest.approx(1.0, rel=0.2)
