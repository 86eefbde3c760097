"""The simulated detectors' random draws and read-out noise chain, compiled with numba.

Photon (Poisson) noise, read noise, ADC quantisation with gain, bias and saturation, in one
pass over a frame, drawing from the bit generator of the numpy ``Generator`` passed in (its
addresses, :func:`bitgen_pointers`), so a seeded bench gives the same frames as numpy would.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.core.base import BaseContext
from numba.core.typing import Context, Signature
from numba.extending import intrinsic
from numba.np.random.distributions import random_standard_normal
from numba.np.random.generator_core import next_double

__all__ = ["POISSON_LAM_MAX", "bitgen_pointers", "draw_noise", "poisson_table", "readout_pass"]


# numpy's Generator.poisson refuses lam above this (int64 max minus 10 sigma).
POISSON_LAM_MAX = float(np.iinfo(np.int64).max - np.sqrt(np.iinfo(np.int64).max) * 10)
_BITGEN_TYPE = types.NumPyRandomBitGeneratorType("bit_generator")


def bitgen_pointers(rng: np.random.Generator) -> np.ndarray:
    """(state, next_uint64, next_uint32, next_double) addresses of ``rng``'s bit generator,
    for :func:`_bitgen`. Valid while the bit generator lives (the caller holds ``rng``)."""
    iface = rng.bit_generator.ctypes
    return np.array(
        [
            iface.state_address,
            ctypes.cast(iface.next_uint64, ctypes.c_void_p).value,
            ctypes.cast(iface.next_uint32, ctypes.c_void_p).value,
            ctypes.cast(iface.next_double, ctypes.c_void_p).value,
        ],
        dtype=np.uint64,
    )


@intrinsic
def _bitgen(
    typingctx: Context, pointers: types.Array
) -> tuple[Signature, Callable[[BaseContext, Any, Signature, Any], Any]]:
    """numba's bit-generator value from :func:`bitgen_pointers`: what numba builds when a
    Generator is passed in (three ``ctypes.cast`` per call), built once instead."""
    sig = _BITGEN_TYPE(pointers)

    # builder, args and the values are llvmlite's IR objects (llvmlite has no type hints).
    def codegen(context: BaseContext, builder: Any, signature: Signature, args: Any) -> Any:
        ptrs = context.make_array(signature.args[0])(context, builder, args[0])

        def load(i: int) -> Any:
            return builder.load(cgutils.gep(builder, ptrs.data, i))

        struct = cgutils.create_struct_proxy(_BITGEN_TYPE)(context, builder)
        struct.parent = cgutils.get_null_value(struct.parent.type)
        struct.state_address = load(0)
        struct.state = load(0)
        struct.fnptr_next_uint64 = load(1)
        struct.fnptr_next_uint32 = load(2)
        struct.fnptr_next_double = load(3)
        struct.bit_generator = cgutils.get_null_value(struct.bit_generator.type)
        return struct._getvalue()

    return sig, codegen


@njit(cache=True, nogil=True)
def _loggam(x: float) -> float:
    """numpy's random_loggam, operation for operation (numba's allocates a list per call)."""
    if x == 1.0 or x == 2.0:
        return 0.0
    n = int(7 - x) if x < 7.0 else 0
    x0 = x + n
    x2 = (1.0 / x0) * (1.0 / x0)
    a = (
        8.333333333333333e-02,
        -2.777777777777778e-03,
        7.936507936507937e-04,
        -5.952380952380952e-04,
        8.417508417508418e-04,
        -1.917526917526918e-03,
        6.410256410256410e-03,
        -2.955065359477124e-02,
        1.796443723688307e-01,
        -1.39243221690590e00,
    )
    gl0 = a[9]
    for k in range(8, -1, -1):
        gl0 *= x2
        gl0 += a[k]
    gl: float = gl0 / x0 + 0.5 * 1.8378770664093453e00 + (x0 - 0.5) * np.log(x0) - x0
    if x < 7.0:
        for _ in range(n):
            gl -= np.log(x0 - 1.0)
            x0 -= 1.0
    return gl


# Per-pixel constants of the Poisson draw, rows of a ``(POISSON_ROWS, n)`` table: the mean
# they were computed for, then exp(-lam) (multiplication method, lam < 10) or log(lam) and
# the PTRS set-up (lam >= 10). Each is what numpy computes at every draw, computed the same
# way; a frame of an unchanged bench reuses them instead of an exp per pixel. Rows, not
# columns: the common low-signal pixel reads two contiguous streams (lam, exp(-lam)).
_LAM, _ENLAM_OR_LOGLAM, _B, _A, _VR, _LOG_INVALPHA = range(6)
POISSON_ROWS = 6


def poisson_table(n: int) -> np.ndarray:
    """An empty constants table for ``n`` pixels (NaN means: not computed)."""
    return np.full((POISSON_ROWS, n), np.nan)


@njit(cache=True, nogil=True, inline="always")
def _poisson(bitgen, lam: float, table: np.ndarray, i: int) -> int:  # type: ignore[no-untyped-def]
    """numpy's random_poisson (multiplication below 10, PTRS above), the same draws; column
    ``i`` of ``table`` caches the constants of ``lam``."""
    if lam == 0:
        return 0
    if lam != table[_LAM, i]:
        table[_LAM, i] = lam
        if lam >= 10:
            b = 0.931 + 2.53 * np.sqrt(lam)
            table[_ENLAM_OR_LOGLAM, i] = np.log(lam)
            table[_B, i] = b
            table[_A, i] = -0.059 + 0.02483 * b
            table[_VR, i] = 0.9277 - 3.6224 / (b - 2)
            table[_LOG_INVALPHA, i] = np.log(1.1239 + 1.1328 / (b - 3.4))
        else:
            table[_ENLAM_OR_LOGLAM, i] = np.exp(-lam)
    if lam >= 10:
        loglam, b, a = table[_ENLAM_OR_LOGLAM, i], table[_B, i], table[_A, i]
        vr, log_invalpha = table[_VR, i], table[_LOG_INVALPHA, i]
        while True:
            u = next_double(bitgen) - 0.5
            v = next_double(bitgen)
            us = 0.5 - np.fabs(u)
            k = int(np.floor((2 * a / us + b) * u + lam + 0.43))  # numpy floors (numba truncates)
            if us >= 0.07 and v <= vr:
                return k
            if k < 0 or (us < 0.013 and v > us):
                continue
            if np.log(v) + log_invalpha - np.log(a / (us * us) + b) <= (
                -lam + k * loglam - _loggam(k + 1)
            ):
                return k
    enlam = table[_ENLAM_OR_LOGLAM, i]
    x = 0
    prod = 1.0
    while True:
        prod *= next_double(bitgen)
        if prod > enlam:
            x += 1
        else:
            return x


@njit(cache=True, nogil=True, inline="always")
def draw_noise(
    signal: np.ndarray,
    scale: float,
    dark_mean_e: float,
    draw_read_noise: bool,
    pointers: np.ndarray,
    table: np.ndarray,
    expected: np.ndarray,
    e: np.ndarray,
    noise: np.ndarray,
) -> bool:
    """``expected = signal * scale``, then ``e`` = Poisson(max(expected + dark, 0)) and (if
    ``draw_read_noise``) ``noise`` = standard normal, from the bit generator of ``pointers``:
    the numpy steps of :meth:`Detector.readout`, the same draws in the same order, without
    the GIL. 1-D, ``table`` from :func:`poisson_table`. False (nothing drawn) when a mean is
    NaN or above numpy's limit (numpy raises then)."""
    n = signal.size
    for i in range(n):
        if not signal[i] * scale + dark_mean_e <= POISSON_LAM_MAX:  # NaN fails too
            return False
    # numba's stubs type an intrinsic's call as its Python signature (with typingctx) and
    # its result as Never: in compiled code it is called without typingctx.
    bitgen: Any = _bitgen(pointers)  # type: ignore[call-arg, arg-type]
    for i in range(n):
        x = signal[i] * scale
        expected[i] = x
        e[i] = float(_poisson(bitgen, max(0.0, x + dark_mean_e), table, i))
    if draw_read_noise:
        for i in range(n):
            noise[i] = random_standard_normal(bitgen)
    return True


@njit(cache=True, nogil=True, inline="always")
def _noise_chain(
    e: np.ndarray,
    noise: np.ndarray,
    read_noise_e: float,
    full_well_e: float,
    inv_gain: float,
    gain: float,
    bias_adu: float,
    adc_max_adu: float,
    dark_mean_e: float,
    raw: np.ndarray,
) -> tuple[int, int]:
    """After the Poisson draw (``e``, 1-D): full well, read noise, ADC, background removal,
    in one pass and in the order (so to the bit) of the numpy steps it replaces; ``e`` becomes
    the background-subtracted e-, ``raw`` the ADU. A negative ``full_well_e``/``adc_max_adu``
    or zero ``read_noise_e`` switches that step off. Returns the full-well and ADC saturated
    pixel counts."""
    n_full = 0
    n_adc = 0
    for i in range(e.size):
        v = e[i]
        if full_well_e >= 0.0:
            if v >= full_well_e:
                n_full += 1
            v = min(v, full_well_e)
        if read_noise_e > 0.0:
            v = v + noise[i] * read_noise_e
        r = v * inv_gain
        r = r + bias_adu
        if adc_max_adu >= 0.0:
            r = np.rint(r)
            if r >= adc_max_adu:
                n_adc += 1
            r = min(max(r, 0.0), adc_max_adu)
        raw[i] = r
        v = r - bias_adu
        v = v * gain
        e[i] = v - dark_mean_e
    return n_full, n_adc


@njit(cache=True, nogil=True)
def readout_pass(
    signal: np.ndarray,
    scale: float,
    pointers: np.ndarray,
    table: np.ndarray,
    expected: np.ndarray,
    e: np.ndarray,
    noise: np.ndarray,
    raw: np.ndarray,
    read_noise_e: float,
    full_well_e: float,
    inv_gain: float,
    gain: float,
    bias_adu: float,
    adc_max_adu: float,
    dark_mean_e: float,
) -> tuple[bool, int, int]:
    """:func:`draw_noise` then :func:`_noise_chain`: one call per frame. Returns (drawn,
    full-well and ADC saturated counts)."""
    if not draw_noise(
        signal, scale, dark_mean_e, read_noise_e > 0.0, pointers, table, expected, e, noise
    ):
        return False, 0, 0
    n_full, n_adc = _noise_chain(
        e, noise, read_noise_e, full_well_e, inv_gain, gain, bias_adu, adc_max_adu, dark_mean_e, raw
    )
    return True, n_full, n_adc
