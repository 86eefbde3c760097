import numpy as np
import pytest

from ffloop.drivers.sim.apodisers import (
    APODISER_NAMES,
    OFF_AXIS_MOUNT_DIAMETER_D,
    OFF_AXIS_SHIFT_D,
    apodiser,
)
from ffloop.optics.pupils import clear_pupil, make_pupil, pupil_coordinates

N = 273


def radius(n: int = N) -> np.ndarray:
    y, x = pupil_coordinates(n)
    return np.hypot(x, y)


def test_bench_pupils_are_point_symmetric_and_fill_the_grid():
    for kind in ("clear", "vlt"):
        p = make_pupil(kind, N, 12.0)
        np.testing.assert_array_equal(p, p[::-1, ::-1])
    area = clear_pupil(N).sum() / N**2
    assert area == pytest.approx(np.pi / 4, rel=1e-3)


def test_none_is_uniform():
    np.testing.assert_array_equal(apodiser("none", N), np.ones((N, N)))


def test_weak_on_axis_is_a_weak_symmetric_radial_taper():
    t = apodiser("weak-on-axis", N)
    r = radius()
    assert t[N // 2, N // 2] == pytest.approx(1.0, abs=1e-3)
    edge = t[(r > 0.49) & (r <= 0.5)]
    assert edge.min() >= 0.8 and edge.max() <= 0.85
    np.testing.assert_allclose(t, t[::-1, ::-1])
    profile = t[N // 2, N // 2 :]
    assert np.all(np.diff(profile) <= 0)


def test_off_axis_is_decentred_asymmetric_and_vignettes_a_little():
    t = apodiser("off-axis", N)
    pupil = clear_pupil(N) == 1.0
    assert np.abs(t - t[::-1, ::-1])[pupil].max() > 0.05
    blocked = (t[pupil] == 0.0).mean()
    assert 0.002 < blocked < 0.05
    # The transmission peak sits ~10% of D off the centre.
    y, x = pupil_coordinates(N)
    peak = np.unravel_index(np.argmax(t), t.shape)
    assert np.hypot(y[peak], x[peak]) == pytest.approx(0.1, abs=0.01)
    # Away from the (anti-aliased) vignetting edge the weak profile stays above ~0.75.
    clear_of_mount = (
        np.hypot(y - OFF_AXIS_SHIFT_D[0], x - OFF_AXIS_SHIFT_D[1])
        < OFF_AXIS_MOUNT_DIAMETER_D / 2 - 2 / N
    )
    assert t[pupil & clear_of_mount].min() > 0.75


def test_aplc_profile_levels():
    t = apodiser("aplc", N)
    r = radius()
    assert t[N // 2, N // 2] == pytest.approx(0.8, abs=0.01)
    edge = t[(r > 0.49) & (r <= 0.5)]
    assert edge.min() >= 0.3 and edge.max() <= 0.4
    np.testing.assert_allclose(t, t[::-1, ::-1])


def test_all_profiles_are_transmissions():
    for kind in APODISER_NAMES:
        t = apodiser(kind, 64)
        assert t.shape == (64, 64) and t.min() >= 0.0 and t.max() <= 1.0


def test_unknown_apodiser_is_an_error():
    with pytest.raises(ValueError, match="allowed"):
        apodiser("strong", N)
