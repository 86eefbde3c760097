"""ffloop.ff.sgemm: products on slices of flat buffers, as numba's np.dot computes them."""

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from ffloop.ff.sgemm import product


@njit(cache=False)
def _dot(a, b, out):  # type: ignore[no-untyped-def]
    np.dot(a, b, out)


@njit(cache=False)
def _product(a, a_at, b, b_at, c, c_at, m, k, n):  # type: ignore[no-untyped-def]
    product(a, a_at, b, b_at, c, c_at, m, k, n)


def test_a_product_inside_buffers_has_the_bits_of_numbas_dot() -> None:
    rng = np.random.default_rng(3)
    m, k, n = 16, 20, 40
    a_buf = rng.standard_normal(5 + m * k).astype(np.float32)
    b_buf = rng.standard_normal((2, 7 + k * n)).astype(np.float32)  # 2-D: offsets are flat
    c_buf = np.full(3 + m * n + 4, 9.0, dtype=np.float32)
    _product(a_buf, 5, b_buf, 7, c_buf, 3, m, k, n)
    expected = np.zeros((m, n), dtype=np.float32)
    _dot(a_buf[5:].reshape(m, k), b_buf.ravel()[7 : 7 + k * n].reshape(k, n), expected)
    assert np.array_equal(c_buf[3 : 3 + m * n].reshape(m, n), expected)
    assert np.allclose(
        expected, a_buf[5:].reshape(m, k) @ b_buf.ravel()[7 : 7 + k * n].reshape(k, n), atol=1e-4
    )
    # nothing around the product is touched
    assert np.all(c_buf[:3] == 9.0) and np.all(c_buf[3 + m * n :] == 9.0)


@pytest.mark.parametrize(
    "a_at, b_at, c_at, m, k, n",
    [
        (1, 0, 0, 4, 4, 4),
        (0, 1, 0, 4, 4, 4),
        (0, 0, 1, 4, 4, 4),
        (0, 0, 0, 5, 4, 4),
        (-1, 0, 0, 2, 2, 2),
    ],
)
def test_a_product_reaching_outside_a_buffer_is_refused_and_writes_nothing(
    a_at: int, b_at: int, c_at: int, m: int, k: int, n: int
) -> None:
    a, b = np.ones(16, dtype=np.float32), np.ones(16, dtype=np.float32)
    c = np.zeros(16, dtype=np.float32)
    with pytest.raises(ValueError, match="matrix product"):
        _product(a, a_at, b, b_at, c, c_at, m, k, n)
    assert not c.any()


def test_only_contiguous_float32_buffers_are_accepted() -> None:
    a = np.ones(16)  # float64
    c = np.zeros(16, dtype=np.float32)
    with pytest.raises(TypingError):
        _product(a, 0, c, 0, c, 0, 4, 4, 4)
