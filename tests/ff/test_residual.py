"""The compiled reconstructed-wavefront RMS against its numpy definition."""

from __future__ import annotations

import numpy as np
import pytest

from ffloop.ff.residual import reconstructed_rms


@pytest.mark.parametrize(("leak", "gain"), [(0.0, 1.0), (0.05, 0.4)])
def test_it_is_the_pupil_weighted_rms_without_piston(leak: float, gain: float) -> None:
    rng = np.random.default_rng(5)
    n = 24
    y, x = np.mgrid[:n, :n] - (n - 1) / 2
    pupil = (np.hypot(x, y) < n / 2).astype(float)
    weight = pupil / pupil.sum()
    applied = rng.normal(size=(n, n))
    correction = rng.normal(size=(n, n)) + 3.0  # a piston: not part of the RMS
    wavefront = ((1.0 - leak) * applied - correction) / gain
    mean = np.sum(weight * wavefront)
    expected = np.sqrt(np.sum(weight * (wavefront - mean) ** 2))
    got = reconstructed_rms(applied.ravel(), correction.ravel(), 1.0 - leak, gain, weight.ravel())
    assert got == pytest.approx(expected, rel=1e-12)
    outside = correction.copy()
    outside[pupil == 0] = 1e6  # what lies outside the pupil does not count
    assert reconstructed_rms(
        applied.ravel(), outside.ravel(), 1.0 - leak, gain, weight.ravel()
    ) == pytest.approx(expected, rel=1e-12)
