"""What a simulated bench is made of, as plain data, and the bench built from it.

:class:`BenchSpec` holds every knob of a bench (``docs/bench.md``), checks them
(:meth:`BenchSpec.validate`) and has the two instruments' presets; :func:`build_bench` makes the
pupil, aberrations, corrector, detector and tip-tilt mirror it describes and hands them to
:class:`~ffloop.drivers.sim.bench.OpticalBench`, which does the optics
(``OpticalBench.from_spec`` is the usual way in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from ffloop.drivers.sim.aberrations import (
    LWE_PATTERNS,
    DriftingLwe,
    XaoHalo,
    low_order,
    lwe_screen,
    ncpe,
)
from ffloop.drivers.sim.apodisers import APODISER_NAMES, apodiser
from ffloop.drivers.sim.correctors import DmCorrector, SlmCorrector
from ffloop.drivers.sim.detectors import CoolSnapDetector, Detector, Hawaii1Detector
from ffloop.drivers.sim.registration import Registration
from ffloop.drivers.sim.rotation import turned_pupil
from ffloop.drivers.sim.tiptilt import TipTilt
from ffloop.optics.pupils import make_pupil

if TYPE_CHECKING:
    from ffloop.drivers.sim.bench import OpticalBench

__all__ = [
    "CORRECTOR_NAMES",
    "DETECTOR_NAMES",
    "PUPIL_NAMES",
    "BenchSpec",
    "Corrector",
    "build_bench",
]

PUPIL_NAMES = ("clear", "vlt")
DETECTOR_NAMES = ("hawaii", "coolsnap")
CORRECTOR_NAMES = ("slm", "dm")

Corrector = SlmCorrector | DmCorrector


@dataclass
class BenchSpec:
    """Everything that defines a simulated bench. Plain data; :meth:`validate` checks it.

    Attributes
    ----------
    wavelength_nm : bench (and corrector) wavelength; the detector sampling is given at it
    pupil, pupil_px, pupil_rotation_deg : bench aperture ``clear`` or ``vlt``, grid size
        (273 = the MITHIC SLM; ~240 for the VLT/DTTS case), rotation of pupil and segments
    apodiser : one of ``ffloop.drivers.sim.apodisers.APODISER_NAMES``
    lwe_pv_nm, lwe_pattern : LWE amplitude (0: none) and pattern (random/paper/extreme)
    low_order_rms_nm : random Noll 4..22 aberration (0: none)
    ncpe_rms_nm : 1/f^2 quasi-static screen (0: none)
    drift : LWE coherence time in s (None: static LWE)
    xao_halo_rms_nm : fresh per-frame XAO residual beyond 20 cycles/pupil (0: none)
    snr : central pixel of the diffraction-limited PSF over the background noise floor
    seed : seeds every random stream of the bench
    noise_seed : separate seed of the detector noise only (None: derived from ``seed``),
        to repeat a run with the same aberrations and new pixel noise
    detector, fov_px, sampling_px_per_lod : ``hawaii`` or ``coolsnap``, output frame size
        and sampling (pixels per lambda/D)
    corrector, ff_pupil_px : ``slm`` or ``dm``, F&F command grid size
    actuator_gain_error_rms : DM per-actuator gain error (RMS fraction)
    bandwidth_frac : full fractional bandwidth (0.03 for the DTTS), 0 = monochromatic
    read_noise_e, frame_rate_hz : detector overrides (None: the detector's default)
    tip_tilt_loop, tip_tilt_loop_gain, tip_tilt_zero_point_px : the DTTS centroid loop on
        its own tip-tilt mirror, its gain, and where it puts the centroid ((y, x) pixels of
        the detector frame from pixel ``fov_px // 2``); see :mod:`ffloop.drivers.sim.tiptilt`
    tip_tilt_jitter_lod : fresh global tilt of every frame, standard deviation per axis in
        lambda/D (0: none)
    actuator_shift_px, actuator_rotation_deg, actuator_magnification : registration of the
        corrector's command grid on the pupil ((y, x) in F&F pixels, degrees
        counter-clockwise, size ratio); see :mod:`ffloop.drivers.sim.registration`
    slm_lut_gain : phase the SLM makes per phase asked of a grey level (1: calibrated)
    pupil_rotation_rate_deg_s : the pupil (spiders, LWE) turns at this rate with the bench
        clock (field tracking; 0: fixed)
    """

    wavelength_nm: float = 677.0
    pupil: str = "clear"
    pupil_px: int = 273
    pupil_rotation_deg: float = 0.0
    apodiser: str = "none"
    lwe_pv_nm: float = 0.0
    lwe_pattern: str = "paper"
    low_order_rms_nm: float = 0.0
    ncpe_rms_nm: float = 0.0
    drift: float | None = None
    xao_halo_rms_nm: float = 0.0
    snr: float = 1000.0
    seed: int | None = 0
    noise_seed: int | None = None
    detector: str = "coolsnap"
    fov_px: int = 32
    sampling_px_per_lod: float = 3.3
    corrector: str = "slm"
    ff_pupil_px: int = 48
    actuator_gain_error_rms: float = 0.0
    bandwidth_frac: float = 0.0
    read_noise_e: float | None = None
    frame_rate_hz: float | None = None
    tip_tilt_loop: bool = False
    tip_tilt_loop_gain: float = 0.5
    tip_tilt_zero_point_px: tuple[float, float] = (0.0, 0.0)
    tip_tilt_jitter_lod: float = 0.0
    actuator_shift_px: tuple[float, float] = (0.0, 0.0)
    actuator_rotation_deg: float = 0.0
    actuator_magnification: float = 1.0
    slm_lut_gain: float = 1.0
    pupil_rotation_rate_deg_s: float = 0.0

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        choices = {
            "pupil": PUPIL_NAMES,
            "apodiser": APODISER_NAMES,
            "lwe_pattern": LWE_PATTERNS,
            "detector": DETECTOR_NAMES,
            "corrector": CORRECTOR_NAMES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        positive = (
            "wavelength_nm",
            "pupil_px",
            "snr",
            "fov_px",
            "sampling_px_per_lod",
            "ff_pupil_px",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        non_negative = (
            "lwe_pv_nm",
            "low_order_rms_nm",
            "ncpe_rms_nm",
            "xao_halo_rms_nm",
            "actuator_gain_error_rms",
            "bandwidth_frac",
            "tip_tilt_jitter_lod",
        )
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.drift is not None and not self.drift > 0:
            raise ValueError(f"drift (LWE coherence time, s) must be > 0 or None, got {self.drift}")
        if self.read_noise_e is not None and self.read_noise_e < 0:
            raise ValueError(f"read_noise_e must be >= 0, got {self.read_noise_e}")
        if self.frame_rate_hz is not None and not self.frame_rate_hz > 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {self.frame_rate_hz}")
        if not 0 < self.tip_tilt_loop_gain <= 1:
            raise ValueError(f"tip_tilt_loop_gain must be in (0, 1], got {self.tip_tilt_loop_gain}")
        if not self.slm_lut_gain > 0:
            raise ValueError(f"slm_lut_gain must be > 0, got {self.slm_lut_gain}")
        if not math.isfinite(self.pupil_rotation_rate_deg_s):
            raise ValueError("pupil_rotation_rate_deg_s must be finite")
        self.registration()  # checks shift, rotation and magnification
        # a knob of the other corrector would be silently ignored
        if self.slm_lut_gain != 1.0 and self.corrector != "slm":
            raise ValueError(
                f"slm_lut_gain={self.slm_lut_gain} is a knob of the SLM, but the corrector is "
                f"{self.corrector!r}"
            )
        if self.actuator_gain_error_rms > 0 and self.corrector != "dm":
            raise ValueError(
                f"actuator_gain_error_rms={self.actuator_gain_error_rms} is a knob of the DM, "
                f"but the corrector is {self.corrector!r}"
            )

    def registration(self) -> Registration:
        """The corrector's registration on the pupil these fields describe."""
        return Registration(
            shift_px=(float(self.actuator_shift_px[0]), float(self.actuator_shift_px[1])),
            rotation_deg=float(self.actuator_rotation_deg),
            magnification=float(self.actuator_magnification),
        )

    @classmethod
    def mithic(cls, **changes: object) -> BenchSpec:
        """MITHIC (Table 1, row 7): clear 273-px pupil, SLM, CoolSnap binned to 3.3, 32 px."""
        base = cls(lwe_pv_nm=319.0, lwe_pattern="paper")
        return replace(base, **changes)  # type: ignore[arg-type]

    @classmethod
    def dtts(cls, **changes: object) -> BenchSpec:
        """SPHERE DTTS: VLT 240-px pupil, 41x41 DM, Hawaii 32 px at 3.5, H band, 3%, 1 Hz."""
        base = cls(
            wavelength_nm=1536.0,
            pupil="vlt",
            pupil_px=240,
            lwe_pv_nm=600.0,
            lwe_pattern="paper",
            snr=100.0,
            detector="hawaii",
            sampling_px_per_lod=3.5,
            corrector="dm",
            bandwidth_frac=0.03,
            frame_rate_hz=1.0,
        )
        return replace(base, **changes)  # type: ignore[arg-type]


class _DetectorOverrides(TypedDict, total=False):
    """The detector options a BenchSpec sets only when given (else the detector's default)."""

    read_noise_e: float
    frame_rate_hz: float


def _fit_weight(kind: str, n_px: int, rotation_deg: float) -> np.ndarray:
    """Binary F&F-resolution pupil for the DM fit (pixel centres inside the aperture)."""
    return (make_pupil(kind, n_px, rotation_deg) >= 0.5).astype(float)


def build_bench(bench_class: type[OpticalBench], spec: BenchSpec) -> OpticalBench:
    """The bench ``spec`` describes (validated first), as a ``bench_class``.

    Independent random streams are spawned from ``seed`` in a fixed order (static
    aberrations, corrector gains, LWE drift, XAO halo, detector noise, tip-tilt jitter),
    so switching one term on or off does not change the realisation of the others.
    """
    spec.validate()
    root = np.random.default_rng(spec.seed)
    rng_static, rng_corrector, rng_drift, rng_halo, rng_noise, rng_jitter = root.spawn(6)
    if spec.noise_seed is not None:
        rng_noise = np.random.default_rng(spec.noise_seed)
    n, rot = spec.pupil_px, spec.pupil_rotation_deg
    pupil = turned_pupil(spec.pupil, n, rot)

    static = np.zeros((n, n))
    static_lwe = None
    drifting = None
    if spec.lwe_pv_nm > 0:
        if spec.drift is None:
            static_lwe = lwe_screen(n, spec.lwe_pv_nm, rng_static, rot, spec.lwe_pattern)
        else:
            drifting = DriftingLwe(n, spec.lwe_pv_nm, spec.drift, rng_drift, rot, spec.lwe_pattern)
    if spec.low_order_rms_nm > 0:
        static += low_order(n, spec.low_order_rms_nm, rng_static, pupil=pupil)
    if spec.ncpe_rms_nm > 0:
        static += ncpe(n, spec.ncpe_rms_nm, rng_static, pupil=pupil)
    halo = (
        XaoHalo(n, spec.xao_halo_rms_nm, rng_halo, pupil=pupil)
        if spec.xao_halo_rms_nm > 0
        else None
    )

    m = spec.ff_pupil_px
    corrector: Corrector
    registration = spec.registration()
    if spec.corrector == "slm":
        corrector = SlmCorrector(n, m, registration=registration, lut_gain=spec.slm_lut_gain)
    else:
        corrector = DmCorrector(
            n,
            m,
            fit_weight=_fit_weight(spec.pupil, m, rot),
            gain_error_rms=spec.actuator_gain_error_rms,
            rng=rng_corrector,
            registration=registration,
        )

    overrides: _DetectorOverrides = {}
    if spec.read_noise_e is not None:
        overrides["read_noise_e"] = spec.read_noise_e
    if spec.frame_rate_hz is not None:
        overrides["frame_rate_hz"] = spec.frame_rate_hz
    detector: Detector
    if spec.detector == "hawaii":
        detector = Hawaii1Detector(
            rng_noise,
            spec.fov_px,
            spec.sampling_px_per_lod,
            bandwidth_frac=spec.bandwidth_frac,
            **overrides,
        )
    else:
        detector = CoolSnapDetector(
            rng_noise,
            spec.fov_px,
            spec.sampling_px_per_lod,
            bandwidth_frac=spec.bandwidth_frac,
            **overrides,
        )
    tip_tilt = None
    if spec.tip_tilt_loop or spec.tip_tilt_jitter_lod > 0:
        tip_tilt = TipTilt(
            n,
            loop=spec.tip_tilt_loop,
            loop_gain=spec.tip_tilt_loop_gain,
            zero_point_px=spec.tip_tilt_zero_point_px,
            sampling_px_per_lod=detector.sampling_px_per_lod,
            fov_px=detector.fov_px,
            jitter_lod=spec.tip_tilt_jitter_lod,
            rng=rng_jitter,
        )
    bench = bench_class(
        spec.wavelength_nm,
        pupil,
        corrector,
        detector,
        spec.snr,
        apodisation=apodiser(spec.apodiser, n),
        static_nm=static,
        drifting_lwe=drifting,
        halo=halo,
        ff_pupil=turned_pupil(spec.pupil, m, rot),
        static_lwe=static_lwe,
        tip_tilt=tip_tilt,
        pupil_kind=spec.pupil,
        pupil_rotation_deg=rot,
        pupil_rotation_rate_deg_s=spec.pupil_rotation_rate_deg_s,
    )
    bench.spec = spec
    return bench
