"""The parity-folded MFT axis is the matching half of the full one."""

import numpy as np
import pytest

from ffloop.optics.fourier import mft_folded, mft_matrix


@pytest.mark.parametrize("n, fov", [(40, 32), (41, 33), (40, 33), (41, 32)])
def test_folded_axis_is_half_of_the_full_axis(n, fov):
    q = 3.5
    full = mft_matrix(n, fov, q)
    even, odd = mft_folded(n, fov, q)
    c, nh = fov // 2, (n + 1) // 2
    assert even.shape == odd.shape == (c + 1, nh)
    for a in range(c + 1):
        if c + a < fov:  # the row at +|u| (an even grid has -fov/2 but not +fov/2)
            np.testing.assert_allclose(full[c + a, :nh], even[a] + 1j * odd[a], atol=1e-15)
        # the row at -|u|: same real part, opposite imaginary part
        np.testing.assert_allclose(full[c - a, :nh], even[a] - 1j * odd[a], atol=1e-15)
    # Along the pupil: the real part is even, the imaginary part odd about the centre.
    np.testing.assert_allclose(full[c:, ::-1].real, full[c:].real, atol=1e-15)
    np.testing.assert_allclose(full[c:, ::-1].imag, -full[c:].imag, atol=1e-15)
