"""The simulated optical bench shared by the simulated camera and the simulated corrector.

One :class:`OpticalBench` holds the pupil (with an apodiser F&F is not told about), the
aberrations (static, drifting LWE, per-frame XAO halo), one corrector, an optional tip-tilt
mirror with its own centroid loop (:mod:`ffloop.drivers.sim.tiptilt`) and one detector. Whatever the
corrector applies is in the phase of the next exposure: the phase is aberration + corrector
+ tip-tilt mirror. The pupil (spiders and LWE) can turn at run time (field tracking).

The imperfections of a real instrument are knobs of
:class:`~ffloop.drivers.sim.benchspec.BenchSpec` (``docs/bench.md``);
what a result can be read against comes from :meth:`OpticalBench.fitting_limit_strehl`,
:meth:`OpticalBench.raw_contrast` and :meth:`OpticalBench.rms_to_target_nm`. Images are formed
with the matrix Fourier transform of ``ffloop.optics.fourier`` (focal field
``W @ (A e^{i phi}) @ W.T``, optical axis on pixel ``n // 2``), the convention of the F&F
engine, so no orientation or sign is lost between the two.

This module is the optics of a bench already made; what it is made of, and making it, is
:mod:`ffloop.drivers.sim.benchspec`. Build one from a plain ``BenchSpec`` (the configuration
maps the TOML file onto it) with :meth:`OpticalBench.from_spec`, or from components with the
constructor.
"""

from __future__ import annotations

import math

import numpy as np

from ffloop import metrics
from ffloop.drivers.sim import coronagraph, fitting
from ffloop.drivers.sim.aberrations import DriftingLwe, LweScreen, XaoHalo
from ffloop.drivers.sim.benchspec import PUPIL_NAMES, BenchSpec, Corrector, build_bench
from ffloop.drivers.sim.correctors import interpolation_matrix
from ffloop.drivers.sim.detectors import Detector
from ffloop.drivers.sim.rotation import pupil_rotation_step_deg, turned_pupil
from ffloop.drivers.sim.tiptilt import TipTilt
from ffloop.optics.fourier import mft_matrix

__all__ = ["OpticalBench", "TruthState"]


class TruthState:
    """What the bench's true Strehl and residual RMS depend on, frozen at one instant.

    Taken under the bench's lock by :meth:`OpticalBench.truth_state` (a copy of the corrector
    surface, tens of us), computed from outside it (:meth:`strehl_and_rms_nm`, milliseconds
    on the 240-px grid), so that whoever renders frames is not held up meanwhile.
    """

    __slots__ = ("_aberration_rad", "_amplitude", "_nm_to_rad", "_pupil", "_result", "_surface_rad")

    def __init__(
        self,
        aberration_rad: np.ndarray,
        surface_rad: np.ndarray,
        pupil: np.ndarray,
        amplitude: np.ndarray,
        nm_to_rad: float,
    ) -> None:
        self._aberration_rad = aberration_rad
        self._surface_rad = surface_rad
        self._pupil = pupil
        self._amplitude = amplitude
        self._nm_to_rad = nm_to_rad
        self._result: tuple[float, float] | None = None

    def residual_phase_rad(self) -> np.ndarray:
        """:meth:`OpticalBench.residual_phase_rad` of that instant (new array)."""
        return _residual_phase_rad(self._aberration_rad, self._surface_rad, self._pupil)

    def strehl_and_rms_nm(self) -> tuple[float, float]:
        """(:meth:`OpticalBench.true_strehl`, :meth:`OpticalBench.rms_nm`) of that instant, the
        same values; computed once."""
        if self._result is None:
            phi = self.residual_phase_rad()
            strehl = metrics.true_strehl(phi, self._amplitude)
            rms_nm = metrics.residual_rms(phi, self._pupil) / self._nm_to_rad
            self._result = (strehl, rms_nm)
        return self._result


def _residual_phase_rad(
    aberration_rad: np.ndarray, surface_rad: np.ndarray, pupil: np.ndarray
) -> np.ndarray:
    phi: np.ndarray = aberration_rad + surface_rad
    phi -= float((pupil * phi).sum()) / float(pupil.sum())
    return phi


class OpticalBench:
    """Pupil, aberrations, one corrector and one detector, imaged by the MFT.

    Parameters
    ----------
    wavelength_nm : bench wavelength (aberrations in nm are converted at it; corrector
        commands and surfaces are in rad at it)
    pupil : (n, n) geometric pupil transmission (weight of RMS and piston)
    corrector : an :class:`SlmCorrector` or :class:`DmCorrector` on the same n-px grid
    detector : a :class:`Detector`; its sampling is at ``wavelength_nm``
    snr : central-pixel S/N of the diffraction-limited PSF (sets the source brightness)
    apodisation : (n, n) amplitude transmission multiplied into the pupil (default 1)
    static_nm : (n, n) static aberration in nm (default 0)
    drifting_lwe : optional time-varying LWE, stepped by :meth:`advance`
    halo : optional per-frame XAO residual, drawn afresh for every exposure
    ff_pupil : (m, m) pupil F&F should assume (geometric, no apodiser), for convenience
    static_lwe : optional static LWE, part of the static aberration, that turns with the pupil
    tip_tilt : optional tip-tilt mirror, loop and jitter (:class:`~ffloop.drivers.sim.tiptilt.TipTilt`)
    pupil_kind, pupil_rotation_deg : what ``pupil`` is (``clear`` or ``vlt``) and its angle,
        so that :meth:`set_pupil_rotation_deg` can turn it (``None``: it cannot turn)
    pupil_rotation_rate_deg_s : the pupil turns at this rate as :meth:`advance` goes
    """

    def __init__(
        self,
        wavelength_nm: float,
        pupil: np.ndarray,
        corrector: Corrector,
        detector: Detector,
        snr: float,
        apodisation: np.ndarray | None = None,
        static_nm: np.ndarray | None = None,
        drifting_lwe: DriftingLwe | None = None,
        halo: XaoHalo | None = None,
        ff_pupil: np.ndarray | None = None,
        static_lwe: LweScreen | None = None,
        tip_tilt: TipTilt | None = None,
        pupil_kind: str | None = None,
        pupil_rotation_deg: float = 0.0,
        pupil_rotation_rate_deg_s: float = 0.0,
    ):
        n = pupil.shape[0]
        if pupil.shape != (n, n):
            raise ValueError("pupil must be square")
        if corrector.n_px != n:
            raise ValueError(f"corrector grid {corrector.n_px} != pupil grid {n}")
        if not snr > 0:
            raise ValueError(f"snr must be > 0, got {snr}")
        self.wavelength_nm = float(wavelength_nm)
        self.n_px = n
        self.pupil = np.array(pupil, dtype=float)
        self.pupil.flags.writeable = False
        self._apodisation = (
            np.ones((n, n)) if apodisation is None else np.asarray(apodisation, float)
        )
        self._amplitude = self.pupil * self._apodisation
        # static aberration = the instrument's (fixed) + a static LWE (turns with the pupil)
        self._instrument_nm = np.zeros((n, n)) if static_nm is None else np.array(static_nm, float)
        self._static_lwe = static_lwe
        self.drifting_lwe = drifting_lwe
        self.halo = halo
        self.tip_tilt = tip_tilt
        self.corrector = corrector
        self.detector = detector
        self.ff_pupil = ff_pupil
        self.spec: BenchSpec | None = None  # set by build_bench
        self.snr = float(snr)
        self.time_s = 0.0
        self.frames = 0
        if pupil_kind is not None and pupil_kind not in PUPIL_NAMES:
            raise ValueError(f"pupil_kind must be one of {PUPIL_NAMES}, got {pupil_kind!r}")
        if not math.isfinite(pupil_rotation_rate_deg_s):
            raise ValueError("pupil_rotation_rate_deg_s must be finite")
        self._pupil_kind = pupil_kind
        self.pupil_rotation_deg = float(pupil_rotation_deg)
        self.pupil_rotation_rate_deg_s = float(pupil_rotation_rate_deg_s)
        self._rotation_target_deg = self.pupil_rotation_deg
        self._nm_to_rad = 2.0 * np.pi / self.wavelength_nm
        self._static_version = 0
        self._sum_static()

        # One MFT per spectral channel: sampling scales with wavelength, the phase (an
        # optical path) scales inversely; weights conserve photons per channel.
        factors, weights = detector.spectral_channels()
        nf = detector.native_fov_px
        self._channels = []
        # Single precision for the image formation: float32 sin/cos are vectorised and many
        # times faster than float64 (docs/performance.md), and a frame is then ~1e-6 relative
        # from the float64 one, far below photon noise. The intensity accumulates in float64.
        for f, w in zip(factors, weights, strict=True):
            mat = mft_matrix(n, nf, detector.native_sampling_px_per_lod * f).astype(np.complex64)
            self._channels.append((mat, mat.T.copy(), 1.0 / f, w / f**2))
        self._phase = np.empty((n, n))
        self._scaled = np.empty((n, n), dtype=np.float32)
        self._amplitude32 = self._amplitude.astype(np.float32)
        self._field = np.empty((n, n), dtype=np.complex64)
        self._half = np.empty((nf, n), dtype=np.complex64)
        self._focal = np.empty((nf, nf), dtype=np.complex64)
        self._intensity = np.empty((nf, nf))
        self._sq = np.empty((nf, nf), dtype=np.float32)
        self._cached_phase: np.ndarray | None = None
        # What the cached intensity was formed from on a static bench (corrector, its
        # surface version, static-aberration version, tip-tilt mirror, pupil): equal means
        # the same wavefront, known without comparing the 240x240 phase each frame.
        self._intensity_key: tuple[object, ...] | None = None
        self._truth_cache: tuple[tuple[object, ...], TruthState] | None = None

        # Source brightness from the S/N of the diffraction-limited image.
        dl = detector.bin(self._native_intensity(np.zeros((n, n))))
        c = detector.fov_px // 2
        self.peak_e = self.snr * detector.noise_floor_e
        self.electrons_scale = self.peak_e / float(dl[c, c])
        self._dl_image: np.ndarray | None = dl * self.electrons_scale
        self.reference_ee = metrics.encircled_energy_ratio(
            self._dl_image, detector.sampling_px_per_lod
        )
        self._expected = np.empty((nf, nf))

    def _sum_static(self) -> None:
        """Static aberration = the instrument's + the static LWE at the pupil's angle now."""
        self._static_nm = self._instrument_nm.copy()
        if self._static_lwe is not None:
            self._static_nm += self._static_lwe.screen_nm()
        self._static_nm.flags.writeable = False
        self._static_rad = self._static_nm * self._nm_to_rad
        self._static_version += 1

    # -- construction --------------------------------------------------------------

    @classmethod
    def from_spec(cls, spec: BenchSpec) -> OpticalBench:
        """Build the bench a :class:`BenchSpec` describes (validated first; see
        :func:`~ffloop.drivers.sim.benchspec.build_bench`)."""
        return build_bench(cls, spec)

    # -- optics --------------------------------------------------------------------

    @property
    def apodisation(self) -> np.ndarray:
        """Amplitude transmission multiplied into the pupil (read-only view)."""
        view = self._apodisation.view()
        view.flags.writeable = False
        return view

    @property
    def amplitude(self) -> np.ndarray:
        """Pupil amplitude seen by the light: pupil times apodisation (read-only view)."""
        view: np.ndarray = self._amplitude.view()
        view.flags.writeable = False
        return view

    @property
    def static_nm(self) -> np.ndarray:
        """Static aberration in nm (read-only view; change it with :meth:`set_static_nm`)."""
        view = self._static_nm.view()
        view.flags.writeable = False
        return view

    def set_static_nm(self, screen_nm: np.ndarray) -> None:
        """Replace the static aberration (nm), e.g. to inject a new bench aberration.

        The static LWE is replaced with the rest: nothing of the new screen turns with the
        pupil.
        """
        a = np.asarray(screen_nm, dtype=float)
        if a.shape != (self.n_px, self.n_px):
            raise ValueError(f"static aberration must have shape {(self.n_px, self.n_px)}")
        self._instrument_nm = a.copy()
        self._static_lwe = None
        self._sum_static()

    def set_apodisation(self, apodisation: np.ndarray) -> None:
        """Change the apodiser (e.g. a misalignment fault). The source is unchanged, so
        the flux and the S/N change with the transmission."""
        a = np.asarray(apodisation, dtype=float)
        if a.shape != (self.n_px, self.n_px):
            raise ValueError(f"apodisation must have shape {(self.n_px, self.n_px)}")
        self._apodisation = a.copy()
        self._amplitude = self.pupil * self._apodisation
        self._amplitude32 = self._amplitude.astype(np.float32)
        self._cached_phase = None
        self._intensity_key = None

    def aberration_rad(self) -> np.ndarray:
        """Current aberration (static + drifting LWE, no halo) in rad: a new array."""
        ab = self._static_rad.copy()
        if self.drifting_lwe is not None:
            ab += self.drifting_lwe.screen_nm() * self._nm_to_rad
        return ab

    def _correction_rad(self) -> np.ndarray:
        """Corrector surface (unwrapped) plus the tip-tilt mirror: a new array."""
        surface = self.corrector.surface_unwrapped_rad.copy()
        if self.tip_tilt is not None:
            surface += self.tip_tilt.mirror_phase_rad()
        return surface

    def residual_phase_rad(self) -> np.ndarray:
        """Aberration plus corrector surface (unwrapped) plus tip-tilt mirror, piston removed
        over the pupil.

        Excludes the XAO halo and the tip-tilt jitter, random frame-to-frame terms (the
        halo's expected Strehl factor is ``exp(-(2 pi rms / lambda)^2)``). New (n, n) array
        in rad at the bench wavelength.
        """
        return _residual_phase_rad(self.aberration_rad(), self._correction_rad(), self.pupil)

    def truth_state(self) -> TruthState:
        """The inputs of :meth:`true_strehl` and :meth:`rms_nm` now, frozen (see
        :class:`TruthState`): cheap enough to take under the lock a renderer shares.

        The corrector surface is copied (it changes in place); the static aberration, the
        pupil and the amplitude are shared, as they are replaced, never changed in place. On a
        static bench whose corrector and static aberration have not changed since the last
        call, that state (and its computed values) is returned again.
        """
        key = (*self._static_key(), id(self._amplitude))
        cached = self._truth_cache
        if self.drifting_lwe is None and cached is not None and cached[0] == key:
            return cached[1]
        aberration = self._static_rad if self.drifting_lwe is None else self.aberration_rad()
        state = TruthState(
            aberration, self._correction_rad(), self.pupil, self._amplitude, self._nm_to_rad
        )
        self._truth_cache = (key, state)  # the state holds the amplitude: its id stays unique
        return state

    def true_strehl(self) -> float:
        """``|sum A e^{i phi}|^2 / |sum A|^2`` of the residual phase (A: apodised pupil)."""
        return metrics.true_strehl(self.residual_phase_rad(), self._amplitude)

    def rms_nm(self) -> float:
        """Residual wavefront RMS over the pupil, piston removed, in nm."""
        return metrics.residual_rms(self.residual_phase_rad(), self.pupil) / self._nm_to_rad

    def _native_intensity(self, phase_rad: np.ndarray) -> np.ndarray:
        """Polychromatic intensity on the detector's native window (internal buffer).

        The last phase is remembered: an unchanged wavefront (static bench, no new command,
        frames stacked between corrections) reuses the previous intensity. Comparing the
        phase, rather than tracking who changed what, stays right whichever path modified
        the corrector.
        """
        if self._cached_phase is not None and np.array_equal(phase_rad, self._cached_phase):
            return self._intensity
        inten = self._intensity
        inten[...] = 0.0
        f = self._field
        for mat, mat_t, phase_scale, weight in self._channels:
            np.multiply(phase_rad, phase_scale, out=self._scaled)
            np.cos(self._scaled, out=f.real)
            np.sin(self._scaled, out=f.imag)
            f *= self._amplitude32
            np.matmul(mat, f, out=self._half)
            np.matmul(self._half, mat_t, out=self._focal)
            np.abs(self._focal, out=self._sq)
            self._sq *= self._sq
            self._sq *= weight
            inten += self._sq
        if self._cached_phase is None:
            self._cached_phase = np.empty_like(phase_rad)
        np.copyto(self._cached_phase, phase_rad)
        return inten

    def _exposure_intensity(self, include_halo: bool) -> np.ndarray:
        """Intensity of the current state (internal buffer, see :meth:`_native_intensity`).

        On a static bench (no drift, no halo in this exposure) whose corrector and static
        aberration have not changed since the cached intensity, that intensity is reused
        without forming and comparing the phase: the same result, most of a frame's cost.
        """
        fresh = include_halo and (
            self.halo is not None or (self.tip_tilt is not None and self.tip_tilt.jitters)
        )
        static = self.drifting_lwe is None and not fresh
        key = self._static_key() if static else None
        if key is not None and self._cached_phase is not None and key == self._intensity_key:
            return self._intensity
        inten = self._native_intensity(self._exposure_phase(include_halo))
        self._intensity_key = key
        return inten

    def _static_key(self) -> tuple[object, ...]:
        """What the wavefront of a bench without time-varying terms depends on."""
        corrector, tip_tilt = self.corrector, self.tip_tilt
        tilt_version = None if tip_tilt is None else tip_tilt.version
        return (corrector, corrector.surface_version, self._static_version, tilt_version)

    def _exposure_phase(self, include_halo: bool) -> np.ndarray:
        """The phase of an exposure; ``include_halo``: with this frame's random terms (XAO
        halo, tip-tilt jitter), drawn afresh."""
        phi = self._phase
        if self.drifting_lwe is None and (not include_halo or self.halo is None):
            # the common static case in one pass (same sum, same bits)
            np.add(self._static_rad, self.corrector.surface_rad, out=phi)
        else:
            np.copyto(phi, self._static_rad)
            if self.drifting_lwe is not None:
                phi += self.drifting_lwe.screen_nm() * self._nm_to_rad
            if include_halo and self.halo is not None:
                phi += self.halo.draw() * self._nm_to_rad
            phi += self.corrector.surface_rad
        if self.tip_tilt is not None:
            self.tip_tilt.add_to(phi, jitter=include_halo)
        return phi

    # -- the camera side -----------------------------------------------------------

    def expose(self, out: np.ndarray | None = None) -> np.ndarray:
        """One detector frame of the current state, then advance time by a frame period.

        Parameters
        ----------
        out : optional (fov, fov) float64 buffer to fill

        Returns
        -------
        (fov, fov) background-subtracted frame in e-, optical axis on pixel fov // 2.
        """
        inten = self._exposure_intensity(include_halo=True)
        # readout(inten * electrons_scale) with the product fused into the noise pass
        frame = self.detector._readout(inten, self.electrons_scale, self._expected, out)
        self.frames += 1
        if self.tip_tilt is not None:
            self.tip_tilt.update(frame)  # the DTTS loop corrects after each frame
        self.advance(self.detector.frame_period_s)
        return frame

    def dark_frame(self, out: np.ndarray | None = None) -> np.ndarray:
        """A frame with the source off (background noise only); advances time likewise."""
        self._expected[...] = 0.0
        frame = self.detector.readout(self._expected, out=out)
        self.advance(self.detector.frame_period_s)
        return frame

    def noiseless_image(self) -> np.ndarray:
        """Expected frame (e-) of the current state: no noise, no saturation, no halo."""
        inten = self._exposure_intensity(include_halo=False)
        return self.detector.bin(inten * self.electrons_scale)

    def diffraction_limited_image(self) -> np.ndarray:
        """Expected frame (e-) with no aberration and a flat corrector (new array)."""
        if self._dl_image is None:
            zero = np.zeros((self.n_px, self.n_px))
            self._dl_image = self.detector.bin(self._native_intensity(zero)) * self.electrons_scale
            self._cached_phase = None
            self._intensity_key = None
        return self._dl_image.copy()

    def advance(self, dt_s: float) -> None:
        """Advance the time-varying aberrations (and the pupil's rotation) by ``dt_s`` s."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        if self.drifting_lwe is not None:
            self.drifting_lwe.step(dt_s)
        if self.pupil_rotation_rate_deg_s != 0.0 and dt_s > 0:
            self._rotation_target_deg += self.pupil_rotation_rate_deg_s * dt_s
            # the pupil is rebuilt in steps too small to see (pupil_rotation_step_deg)
            step = pupil_rotation_step_deg(self.n_px)
            angle = round(self._rotation_target_deg / step) * step
            if abs(angle - self.pupil_rotation_deg) >= step / 2:
                self._turn_pupil(angle)
        self.time_s += dt_s

    # -- pupil rotation (field tracking) -------------------------------------------

    def set_pupil_rotation_deg(self, rotation_deg: float) -> None:
        """Turn the telescope pupil (spiders, segments and the LWE on them) to an angle.

        The instrument's side stays: apodiser, static instrument aberration, corrector, its
        fit (the DM's fit weight keeps the angle the bench was built at) and detector. The
        source is unchanged; the diffraction-limited image follows, its EE reference
        (:meth:`ee_strehl`) stays that of the start (a radial ratio: the spiders' angle
        changes it only through the pixels).
        """
        angle = float(rotation_deg)
        if not math.isfinite(angle):
            raise ValueError(f"pupil_rotation_deg must be finite, got {rotation_deg!r}")
        if self._pupil_kind is None:
            raise ValueError(
                "this bench's pupil cannot turn: it was built from an array without its kind "
                "(build it with OpticalBench.from_spec, or give pupil_kind)"
            )
        self._rotation_target_deg = angle
        if angle != self.pupil_rotation_deg:
            self._turn_pupil(angle)

    def _turn_pupil(self, angle: float) -> None:
        kind = self._pupil_kind
        assert kind is not None
        self.pupil = turned_pupil(kind, self.n_px, angle)
        self._amplitude = self.pupil * self._apodisation
        self._amplitude32 = self._amplitude.astype(np.float32)
        if self.ff_pupil is not None:
            self.ff_pupil = turned_pupil(kind, self.ff_pupil.shape[0], angle)
        if self._static_lwe is not None:
            self._static_lwe.rotate_to(angle)
            self._sum_static()
        if self.drifting_lwe is not None:
            self.drifting_lwe.rotate_to(angle)
        self.pupil_rotation_deg = angle
        self._cached_phase = None
        self._intensity_key = None
        self._dl_image = None  # formed again when asked: a frame's worth of work per turn

    # -- the corrector side --------------------------------------------------------

    def apply(self, cmd_ff_rad: np.ndarray) -> np.ndarray:
        """Put an F&F-resolution command (rad) on the corrector; return what was applied."""
        return self.corrector.apply(cmd_ff_rad)

    def reset_corrector(self) -> None:
        self.corrector.reset()

    # -- what a result is read against ---------------------------------------------

    def fitting_limit_strehl(self, basis: np.ndarray | None = None) -> float:
        """The best true Strehl the correction can reach on the aberration now.

        The aberration (static + LWE, no halo, no jitter) is projected, by pupil-weighted
        least squares, onto what the corrector can make from any F&F command (the DM: any
        actuator values; the SLM: any command resampled onto its pixels; registration
        included, quantisation and wrapping left out), plus global tip-tilt when the bench's
        tip-tilt loop runs; the result is the Strehl of what is left. Call it before a run
        for the initial aberration.

        Parameters
        ----------
        basis : optional (n_modes, m, m) F&F modes on the F&F command grid: the projection
            is then onto what the corrector makes of their combinations (F&F's reach when
            its basis is smaller than the corrector's).
        """
        tip_tilt = self.tip_tilt is not None and self.tip_tilt.loop
        residual = fitting.fit_residual_rad(
            self.aberration_rad(), self._amplitude, self.corrector, basis, tip_tilt
        )
        return metrics.true_strehl(residual, self._amplitude)

    def raw_contrast(self, lo_lod: float = 2.0, hi_lod: float = 4.0) -> float:
        """Raw contrast of the residual behind a perfect coronagraph, in an annulus.

        The coronagraph removes the coherent part of the pupil field (its projection on the
        unaberrated field): a flat wavefront leaves nothing. The result is the mean
        intensity between ``lo_lod`` and ``hi_lod`` lambda/D (bench wavelength), over the
        peak of the unaberrated non-coronagraphic image, over the bench's spectral band; the
        residual excludes the halo and the jitter (:meth:`residual_phase_rad`).
        """
        factors, weights = self.detector.spectral_channels()
        return coronagraph.perfect_coronagraph_contrast(
            self.residual_phase_rad(), self._amplitude, factors, weights, lo_lod, hi_lod
        )

    def rms_to_target_nm(self, target_rad: np.ndarray) -> float:
        """Residual wavefront RMS relative to a target phase, piston removed, in nm.

        ``target_rad`` is in rad at the bench wavelength, on the bench grid (n, n) or on
        the F&F command grid (m, m), resampled then; a zero target gives :meth:`rms_nm`.
        """
        target = np.asarray(target_rad, dtype=float)
        n, m = self.n_px, self.corrector.ff_px
        if target.shape == (m, m) and m != n:
            up = interpolation_matrix(m, n, order=3)
            target = up @ target @ up.T
        elif target.shape != (n, n):
            raise ValueError(
                f"target must have shape {(n, n)} (bench) or {(m, m)} (F&F), got {target.shape}"
            )
        if not np.isfinite(target).all():
            raise ValueError("target contains non-finite values")
        phi = self.residual_phase_rad() - target
        return metrics.residual_rms(phi, self.pupil) / self._nm_to_rad

    # -- image metrics -------------------------------------------------------------

    @property
    def noise_floor_e(self) -> float:
        """Background noise std of the central pixel (the S/N denominator), in e-."""
        return self.detector.noise_floor_e

    def ee_reference(self) -> tuple[float, float]:
        """(true Strehl, EE) of the noiseless image of the current state: a matched
        simulation for :meth:`ee_strehl`, as in the paper's Eq. 10."""
        return self.true_strehl(), metrics.encircled_energy_ratio(
            self.noiseless_image(), self.detector.sampling_px_per_lod
        )

    def ee_strehl(self, image: np.ndarray, reference: tuple[float, float] | None = None) -> float:
        """Encircled-energy Strehl of ``image`` (Eqs. 10-11).

        ``reference`` is ``(S_sim, EE(p_sim))``; default the diffraction-limited noiseless
        image of this bench, ``(1, EE(p_dl))``.
        """
        s_ref, ee_ref = (1.0, self.reference_ee) if reference is None else reference
        return metrics.ee_strehl(image, self.detector.sampling_px_per_lod, ee_ref, s_ref)

    def psf_centroid_px(self, image: np.ndarray | None = None) -> tuple[float, float]:
        """Centre of light (y, x) of ``image`` (default the noiseless image), in pixels."""
        return metrics.centroid_px(self.noiseless_image() if image is None else image)
