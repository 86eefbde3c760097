"""gs_kernels' small helpers: the start field's sine and cosine, the diversity gate's even RMS."""

import numpy as np
from numba import njit

from ffloop.ff.gs_kernels import even_rms, sincos


@njit(cache=False)
def _sincos_all(x):  # type: ignore[no-untyped-def]
    s, c = np.empty_like(x), np.empty_like(x)
    for k in range(x.size):
        s[k], c[k] = sincos(x[k])
    return s, c


def test_sine_and_cosine_agree_with_numpy_in_every_quadrant() -> None:
    quarter = np.float32(np.pi / 2)
    edges = np.arange(-40, 41, dtype=np.float32) * quarter  # each quadrant's boundaries
    rng = np.random.default_rng(0)
    angles = np.concatenate(
        [edges, edges + 1e-3, edges - 1e-3, rng.uniform(-1e3, 1e3, 20000)]
    ).astype(np.float32)
    s, c = _sincos_all(angles)
    exact = angles.astype(np.float64)
    # float32 rounding of the reduced angle grows with |x|: 1e3 rad holds ~6e-5 rad of it
    tolerance = 2e-7 + 1.2e-7 * np.abs(exact)
    assert np.all(np.abs(s - np.sin(exact)) <= tolerance)
    assert np.all(np.abs(c - np.cos(exact)) <= tolerance)


def test_the_even_rms_is_the_weighted_rms_of_the_even_part_without_piston() -> None:
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((2, 9, 9))
    w = rng.random((9, 9))
    w /= w.sum()
    d = a - b
    even = 0.5 * (d + d[::-1, ::-1])
    mean = (w * even).sum()
    expected = np.sqrt((w * even**2).sum() - mean**2)
    assert abs(even_rms(a, b, w) - expected) < 1e-12
    odd = d - d[::-1, ::-1]  # no even part at all
    assert even_rms(odd, np.zeros_like(odd), w) < 1e-12
    assert even_rms(a + 3.0, a, w) < 1e-12  # a piston is not counted
