"""Simulated focal-plane detectors: the SPHERE DTTS Hawaii-I and the MITHIC CoolSnap HQ2.

A detector tells the bench what to simulate (a *native* window: ``native_fov_px`` pixels
at ``native_sampling_px_per_lod``, optical axis on pixel ``native_fov_px // 2``, and its
spectral channels), then turns the expected electrons per native pixel into a
background-subtracted frame: photon (Poisson) noise on signal and dark current, Gaussian
read noise, ADC quantisation with gain, bias and saturation, then (CoolSnap) numerical
binning to the F&F sampling with a flux-conserving fractional rebin and a crop to the
requested FOV, centred on the optical-axis pixel ``fov_px // 2``.

Frames are float64 in electrons (ADU times gain, bias and mean dark removed). Sampling is
in pixels per lambda/D at the bench wavelength. Every draw comes from the Generator
passed in (the bench's). Fault knobs: ``bad_pixels`` (pixel -> value, e.g. NaN or
:attr:`Detector.saturation_e`) and ``hooks`` (callables run on each finished frame).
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

from ffloop.optics.fourier import rebin_matrix

FrameHook = Callable[[np.ndarray, "Detector"], None]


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
def _draw_noise(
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
def _readout_pass(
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
    """:func:`_draw_noise` then :func:`_noise_chain`: one call per frame. Returns (drawn,
    full-well and ADC saturated counts)."""
    if not _draw_noise(
        signal, scale, dark_mean_e, read_noise_e > 0.0, pointers, table, expected, e, noise
    ):
        return False, 0, 0
    n_full, n_adc = _noise_chain(
        e, noise, read_noise_e, full_well_e, inv_gain, gain, bias_adu, adc_max_adu, dark_mean_e, raw
    )
    return True, n_full, n_adc


class Detector:
    """Base detector model: geometry, spectral channels, noise chain and fault knobs.

    Parameters
    ----------
    rng : Generator for every noise draw
    fov_px : output frame size (square)
    sampling_px_per_lod : output sampling
    native_fov_px, native_sampling_px_per_lod : the window the bench must simulate
        (equal to the output geometry when there is no binning)
    read_noise_e : Gaussian read noise per native pixel (e- RMS)
    dark_e_per_s : dark current per native pixel
    gain_e_per_adu : conversion gain
    adc_bits : ADC depth (None: no quantisation or ADC saturation)
    bias_adu : ADC offset, removed from the frame
    full_well_e : native pixel full well (None: unlimited)
    exposure_s : integration time per frame
    frame_rate_hz : frames per second (the bench advances time by ``1 / frame_rate_hz``)
    bandwidth_frac : full fractional bandwidth (0: monochromatic)
    n_wavelengths : spectral channels across the band when ``bandwidth_frac > 0``
    """

    def __init__(
        self,
        rng: np.random.Generator,
        fov_px: int,
        sampling_px_per_lod: float,
        native_fov_px: int,
        native_sampling_px_per_lod: float,
        read_noise_e: float,
        dark_e_per_s: float,
        gain_e_per_adu: float,
        adc_bits: int | None,
        bias_adu: float,
        full_well_e: float | None,
        exposure_s: float,
        frame_rate_hz: float,
        bandwidth_frac: float = 0.0,
        n_wavelengths: int = 5,
    ):
        if read_noise_e < 0 or dark_e_per_s < 0:
            raise ValueError("read noise and dark current must be >= 0")
        if not gain_e_per_adu > 0:
            raise ValueError(f"gain_e_per_adu must be > 0, got {gain_e_per_adu}")
        if not frame_rate_hz > 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {frame_rate_hz}")
        if not 0 < exposure_s <= 1.0 / frame_rate_hz * (1 + 1e-9):
            raise ValueError(f"exposure_s must be in (0, 1/frame_rate_hz], got {exposure_s}")
        if not 0 <= bandwidth_frac < 0.5:
            raise ValueError(f"bandwidth_frac must be in [0, 0.5), got {bandwidth_frac}")
        self.rng = rng
        self.fov_px = int(fov_px)
        self.sampling_px_per_lod = float(sampling_px_per_lod)
        self.native_fov_px = int(native_fov_px)
        self.native_sampling_px_per_lod = float(native_sampling_px_per_lod)
        self.read_noise_e = float(read_noise_e)
        self.dark_e_per_s = float(dark_e_per_s)
        self.gain_e_per_adu = float(gain_e_per_adu)
        self.adc_bits = adc_bits
        self.bias_adu = float(bias_adu)
        self.full_well_e = None if full_well_e is None else float(full_well_e)
        self.exposure_s = float(exposure_s)
        self.frame_rate_hz = float(frame_rate_hz)
        self.bandwidth_frac = float(bandwidth_frac)
        self.n_wavelengths = int(n_wavelengths) if bandwidth_frac > 0 else 1
        self.bad_pixels: dict[tuple[int, int], float] = {}
        self.hooks: list[FrameHook] = []
        self.last_saturated = False
        self.last_n_saturated = 0
        self.frames_read = 0
        n = self.native_fov_px
        self._e = np.empty((n, n))
        self._raw = np.empty((n, n))
        self._noise = np.empty((n, n))
        self._lam = np.empty((n, n))
        self._e1d, self._raw1d, self._noise1d = (
            a.reshape(-1) for a in (self._e, self._raw, self._noise)
        )
        self._pointers_rng: np.random.Generator | None = None
        self._pointers = np.zeros(4, dtype=np.uint64)
        self._poisson_table = poisson_table(n * n)
        self._binning = self._make_binning()

    # -- geometry ------------------------------------------------------------------

    def _make_binning(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(B, B.T) with frame = B @ native @ B.T, or None when native = output."""
        return None

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    @property
    def adc_max_adu(self) -> float:
        return np.inf if self.adc_bits is None else float(2**self.adc_bits - 1)

    @property
    def saturation_e(self) -> float:
        """Background-subtracted value of a saturated output pixel, in e- (per native px)."""
        well = np.inf if self.full_well_e is None else self.full_well_e
        adc = (self.adc_max_adu - self.bias_adu) * self.gain_e_per_adu
        return min(well, adc) - self.dark_mean_e

    @property
    def dark_mean_e(self) -> float:
        return self.dark_e_per_s * self.exposure_s

    def spectral_channels(self) -> tuple[np.ndarray, np.ndarray]:
        """(wavelength / central wavelength, weight) of each channel; weights sum to 1.

        Flat spectrum sampled at ``n_wavelengths`` points spanning the full band.
        """
        k = self.n_wavelengths
        if k == 1:
            return np.ones(1), np.ones(1)
        factors = 1.0 + self.bandwidth_frac * (np.arange(k) / (k - 1) - 0.5)
        return factors, np.full(k, 1.0 / k)

    # -- noise ---------------------------------------------------------------------

    def native_noise_var_e2(self) -> float:
        """Background noise variance of one native pixel: read + dark shot + ADC step."""
        adc = self.gain_e_per_adu**2 / 12.0 if self.adc_bits is not None else 0.0
        return self.read_noise_e**2 + self.dark_mean_e + adc

    @property
    def noise_floor_e(self) -> float:
        """Background noise std per output pixel (after binning), in e-.

        The denominator of the paper's S/N (central PSF pixel over the noise floor): the
        RMS over the frame of each pixel's background std, i.e. what the std of a dark
        frame measures. Fractional binning gives pixels slightly different noise (up to
        ~8% at 9.6 -> 3.3 px per lambda/D); :meth:`pixel_noise_e` has the map.
        """
        return float(np.sqrt(np.mean(self.pixel_noise_e() ** 2)))

    def pixel_noise_e(self) -> np.ndarray:
        """(fov, fov) background noise std of each output pixel, in e- (new array)."""
        var = self.native_noise_var_e2()
        if self._binning is None:
            return np.full((self.fov_px, self.fov_px), np.sqrt(var))
        w2 = (self._binning[0] ** 2).sum(axis=1)
        std: np.ndarray = np.sqrt(np.outer(w2, w2) * var)
        return std

    def bin(self, native: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Noise-free map from the native window to the output frame (binning, crop)."""
        if self._binning is None:
            if out is None:
                return native.copy()
            np.copyto(out, native)
            return out
        b, bt = self._binning
        return np.matmul(b @ native, bt, out=out)

    def readout(self, expected_e: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One noisy, background-subtracted frame from expected signal e- per native pixel.

        Parameters
        ----------
        expected_e : (native_fov_px, native_fov_px) mean signal electrons in the exposure
        out : optional (fov_px, fov_px) float64 buffer to fill

        Returns
        -------
        (fov_px, fov_px) float64 frame in e-; ``last_saturated`` / ``last_n_saturated``
        report native pixels that hit the full well or the ADC range.
        """
        n = self.native_fov_px
        if expected_e.shape != (n, n):
            raise ValueError(f"expected_e must have shape {(n, n)}, got {expected_e.shape}")
        return self._readout(np.ascontiguousarray(expected_e, dtype=float), 1.0, self._lam, out)

    def _readout(
        self, signal: np.ndarray, scale: float, expected: np.ndarray, out: np.ndarray | None
    ) -> np.ndarray:
        """:meth:`readout` of ``signal * scale`` (C-contiguous float64 of the native shape),
        whose product is left in ``expected``; the bench's per-frame path."""
        rng = self.rng
        if rng is not self._pointers_rng:  # the rng attribute may be replaced
            self._pointers = bitgen_pointers(rng)
            self._pointers_rng = rng
        # Poisson and read-noise draws exactly as rng.poisson(max(expected + dark, 0)) then
        # rng.standard_normal would make them (same generator, same order, same values), then
        # full well, read noise, ADC and background subtraction (bias, mean dark): one
        # compiled pass without the GIL instead of a dozen small numpy calls, the same
        # arithmetic.
        with rng.bit_generator.lock:
            drawn, n_full, n_adc = _readout_pass(
                signal.reshape(-1),
                scale,
                self._pointers,
                self._poisson_table,
                expected.reshape(-1),
                self._e1d,
                self._noise1d,
                self._raw1d,
                self.read_noise_e,
                -1.0 if self.full_well_e is None else self.full_well_e,
                1.0 / self.gain_e_per_adu,
                self.gain_e_per_adu,
                self.bias_adu,
                -1.0 if self.adc_bits is None else self.adc_max_adu,
                self.dark_mean_e,
            )
        if not drawn:
            raise ValueError("expected electrons are NaN or too large for a Poisson draw")
        e = self._e
        n_sat = max(n_full, n_adc) if self.adc_bits is not None else n_full
        self.last_n_saturated = n_sat
        self.last_saturated = n_sat > 0
        frame = self.bin(e, out=out)
        for (y, x), value in self.bad_pixels.items():
            frame[y, x] = value
            if value >= self.saturation_e:
                self.last_saturated = True
        for hook in self.hooks:
            hook(frame, self)
        self.frames_read += 1
        return frame

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the noise chain now, not on the first frame:
        that takes tens to hundreds of ms. No draw, no state change."""
        empty = np.zeros(0)
        pointers, table = bitgen_pointers(self.rng), poisson_table(0)
        _readout_pass(empty, 1.0, pointers, table, *(empty,) * 4, *(1.0,) * 7)

    @property
    def raw_adu(self) -> np.ndarray:
        """Raw native ADU image of the last readout (bias included), before binning."""
        return self._raw


class Hawaii1Detector(Detector):
    """SPHERE DTTS camera: Hawaii-I HgCdTe array read as a 32x32 window.

    3.5 px per lambda/D at 1536 nm, 1 Hz - 1 kHz, H band with an optional 3% bandwidth
    (``bandwidth_frac=0.03``: 5 channels). No binning: the bench simulates the window
    directly. Read noise 12 e- (10-15 on the real sensor).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        fov_px: int = 32,
        sampling_px_per_lod: float = 3.5,
        read_noise_e: float = 12.0,
        dark_e_per_s: float = 0.1,
        gain_e_per_adu: float = 2.0,
        adc_bits: int | None = 16,
        bias_adu: float = 1000.0,
        full_well_e: float | None = 1.0e5,
        frame_rate_hz: float = 1.0,
        exposure_s: float | None = None,
        bandwidth_frac: float = 0.0,
        n_wavelengths: int = 5,
    ):
        if not 1.0 <= frame_rate_hz <= 4000.0:  # the real DTTS: 1 kHz; the sim goes beyond
            raise ValueError(f"the simulated DTTS runs at 1 Hz - 4 kHz, got {frame_rate_hz} Hz")
        super().__init__(
            rng,
            fov_px,
            sampling_px_per_lod,
            fov_px,
            sampling_px_per_lod,
            read_noise_e,
            dark_e_per_s,
            gain_e_per_adu,
            adc_bits,
            bias_adu,
            full_well_e,
            1.0 / frame_rate_hz if exposure_s is None else exposure_s,
            frame_rate_hz,
            bandwidth_frac,
            n_wavelengths,
        )


def coolsnap_native_fov(fov_px: int, native_sampling: float, sampling: float) -> int:
    """Smallest odd native window whose axis pixel ``n // 2`` lets the binned FOV fit."""
    factor = native_sampling / sampling
    half = int(np.ceil((fov_px // 2 + 0.5) * factor - 0.5))
    return 2 * half + 1


class CoolSnapDetector(Detector):
    """MITHIC imaging camera: CoolSnap HQ2 interline CCD (1392x1040, 9.6 px per lambda/D).

    Only a window around the PSF is simulated, at the native sampling; the frame is then
    numerically binned to ``sampling_px_per_lod`` (3.3 on MITHIC, as for the paper's
    DTTS-like images) with a flux-conserving fractional rebin, and cropped to ``fov_px``
    centred on the optical axis. ``sampling_px_per_lod=None`` keeps the native sampling
    (no binning, ``fov_px`` native pixels). 14-bit ADC, full well 16 ke-, read noise 4.5 e-.
    """

    NATIVE_SAMPLING = 9.6
    SENSOR_SHAPE = (1040, 1392)

    def __init__(
        self,
        rng: np.random.Generator,
        fov_px: int = 32,
        sampling_px_per_lod: float | None = 3.3,
        native_sampling_px_per_lod: float = NATIVE_SAMPLING,
        read_noise_e: float = 4.5,
        dark_e_per_s: float = 0.001,
        gain_e_per_adu: float = 1.0,
        adc_bits: int | None = 14,
        bias_adu: float = 100.0,
        full_well_e: float | None = 16000.0,
        exposure_s: float = 1e-3,
        frame_rate_hz: float = 10.0,
        bandwidth_frac: float = 0.0,
        n_wavelengths: int = 5,
    ):
        native = native_sampling_px_per_lod
        sampling = native if sampling_px_per_lod is None else sampling_px_per_lod
        if sampling > native:
            raise ValueError(f"binning cannot raise the sampling above the native {native}")
        self._binned = sampling_px_per_lod is not None and sampling != native
        native_fov = coolsnap_native_fov(fov_px, native, sampling) if self._binned else fov_px
        if native_fov > min(self.SENSOR_SHAPE):
            raise ValueError(f"window of {native_fov} native px exceeds the sensor")
        super().__init__(
            rng,
            fov_px,
            sampling,
            native_fov,
            native,
            read_noise_e,
            dark_e_per_s,
            gain_e_per_adu,
            adc_bits,
            bias_adu,
            full_well_e,
            exposure_s,
            frame_rate_hz,
            bandwidth_frac,
            n_wavelengths,
        )

    def _make_binning(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self._binned:
            return None
        factor = self.native_sampling_px_per_lod / self.sampling_px_per_lod
        n = self.native_fov_px
        b = rebin_matrix(n, factor, self.fov_px, n // 2, self.fov_px // 2)
        return b, b.T.copy()
