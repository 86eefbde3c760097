"""ffloop.ff.smoothing.gaussian_filter against scipy.ndimage.gaussian_filter (mode constant)."""

import numpy as np
import pytest
from scipy import ndimage

from ffloop.ff.smoothing import gaussian_filter, gaussian_kernel


@pytest.mark.parametrize("shape", [(40, 40), (41, 41), (7, 12), (33,), (5, 6, 9), (3, 3)])
@pytest.mark.parametrize("sigma", [0.3, 0.85, 1.7, 2.5, 6.0])
def test_matches_scipy_on_odd_and_even_shapes(shape, sigma):
    x = np.random.default_rng(len(shape) * 100 + int(sigma * 10)).standard_normal(shape)
    expected = ndimage.gaussian_filter(x, sigma, mode="constant")
    got = gaussian_filter(x, sigma)
    assert got.shape == x.shape and got.dtype == x.dtype
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_matches_scipy_on_unit_impulses_as_the_engine_smooths_them():
    # gaussian_matrix filters the rows of an identity: edges and the kernel's tails matter.
    sigma = 1.9
    eye = np.eye(40)
    got = np.stack([gaussian_filter(row, sigma) for row in eye])
    expected = np.stack([ndimage.gaussian_filter(row, sigma, mode="constant") for row in eye])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_truncate_and_float32_follow_scipy():
    x = np.random.default_rng(1).standard_normal((20, 21)).astype(np.float32)
    expected = ndimage.gaussian_filter(x, 1.3, mode="constant", truncate=2.0)
    got = gaussian_filter(x, 1.3, truncate=2.0)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)


def test_kernel_is_normalised_and_truncated_at_four_sigma():
    w = gaussian_kernel(2.0)
    assert len(w) == 2 * 8 + 1
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_array_equal(w, w[::-1])


def test_does_not_modify_its_input_and_refuses_bad_arguments():
    x = np.arange(25.0).reshape(5, 5)
    before = x.copy()
    gaussian_filter(x, 1.0)
    np.testing.assert_array_equal(x, before)
    with pytest.raises(ValueError):
        gaussian_filter(x, 0.0)
    with pytest.raises(ValueError):
        gaussian_filter(x, 1.0, mode="reflect")
    with pytest.raises(TypeError):
        gaussian_filter(np.arange(25).reshape(5, 5), 1.0)
