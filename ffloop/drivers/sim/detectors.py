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

from collections.abc import Callable

import numpy as np

from ffloop.drivers.pvcam import COOLSNAP_HQ2_SENSOR_SHAPE
from ffloop.drivers.sim.noise import bitgen_pointers, poisson_table, readout_pass
from ffloop.optics.fourier import rebin_matrix

FrameHook = Callable[[np.ndarray, "Detector"], None]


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
            drawn, n_full, n_adc = readout_pass(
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
        readout_pass(empty, 1.0, pointers, table, *(empty,) * 4, *(1.0,) * 7)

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
    SENSOR_SHAPE = COOLSNAP_HQ2_SENSOR_SHAPE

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
