"""The MITHIC CoolSnap HQ2, simulated: its read-out timing, sensor window and binning.

The frame clock, the rendering on the shared bench and the fault knobs are those of every
simulated camera (:class:`~ffloop.drivers.sim.cameras.SimCamera`); this module adds what is the
CoolSnap's own: an interline CCD's read-out time, the ROI and on-chip binning of its native
pixels, and who bins them to the F&F sampling (``numerical_binning``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Literal, Self

import numpy as np
from pydantic import Field, model_validator

from ffloop.drivers._validate import as_int
from ffloop.drivers.camera import Roi
from ffloop.drivers.errors import NotSupported
from ffloop.drivers.options import Binning, DeliveredFrames, PixelYX, SensorRoi
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.cameras import SimCamera, SimCameraOptions
from ffloop.drivers.sim.detectors import CoolSnapDetector
from ffloop.drivers.sim.shared import SimulatedBench

__all__ = [
    "COOLSNAP_FULL_FRAME_RATE_HZ",
    "COOLSNAP_SENSOR_SHAPE",
    "SimCoolsnapCamera",
    "SimCoolsnapOptions",
    "coolsnap_readout_s",
]

# ---------------------------------------------------------------------- CoolSnap HQ2 timing
COOLSNAP_SENSOR_SHAPE = CoolSnapDetector.SENSOR_SHAPE  # (rows, cols) = (1040, 1392), Sony ICX285
COOLSNAP_PIXEL_TIME_S = 50e-9  # 20 MHz digitiser
COOLSNAP_FULL_FRAME_RATE_HZ = 11.0  # Photometrics CoolSNAP HQ2 specification, 20 MHz, 1x1
# Readout time of an interline CCD: rows x (line time + pixels x pixel time) (Princeton
# Instruments' interline-camera manual gives this form). The line time is what makes the full
# frame read at the specified 11 fps; rows outside the window are dumped by fast vertical shifts.
COOLSNAP_ROW_TIME_S = (
    1.0 / COOLSNAP_FULL_FRAME_RATE_HZ
    - COOLSNAP_SENSOR_SHAPE[0] * COOLSNAP_SENSOR_SHAPE[1] * COOLSNAP_PIXEL_TIME_S
) / COOLSNAP_SENSOR_SHAPE[0]
COOLSNAP_ROW_SKIP_TIME_S = 2e-6


def coolsnap_readout_s(width_px: int, height_px: int, binning: int = 1) -> float:
    """Modelled CoolSnap HQ2 readout time of a ``width_px`` x ``height_px`` window (unbinned
    sensor pixels) with square on-chip ``binning``, in seconds.

    The interline CCD exposes while it reads the previous frame, so the frame period is
    ``max(readout, exposure)``. The full frame reads in 1/11 s, the specified rate; windowed
    and binned rates follow from the model (an estimate, not a datasheet figure).
    """
    rows_total = COOLSNAP_SENSOR_SHAPE[0]
    rows, cols = height_px // binning, width_px // binning
    return (
        rows * (COOLSNAP_ROW_TIME_S + cols * COOLSNAP_PIXEL_TIME_S)
        + (rows_total - height_px) * COOLSNAP_ROW_SKIP_TIME_S
    )


class SimCoolsnapOptions(SimCameraOptions):
    """``sim-coolsnap``: the MITHIC CoolSnap HQ2, simulated.

    ``fov_px`` and ``sampling_px_per_lod`` are the F&F frame (32 px at 3.3 on MITHIC);
    ``numerical_binning`` says who bins the native 9.6 px per lambda/D to it: the simulated
    camera (``"camera"``) or the worker (``"worker"``: the camera delivers the CCD's own pixels,
    the ``roi`` (default the full frame) with on-chip ``binning``).
    """

    sampling_px_per_lod: float = Field(3.3, gt=1.0, le=9.6)
    frame_rate_hz: float = Field(10.0, gt=0, le=100)
    numerical_binning: Literal["camera", "worker"] = "camera"
    exposure_s: float = Field(1e-3, ge=1e-5, le=60.0)
    roi: SensorRoi | None = None
    binning: Binning = (1, 1)
    psf_xy_px: PixelYX | None = None

    def delivered_frames(self) -> DeliveredFrames | None:
        """With ``"worker"`` binning, the native ``roi`` (default the sensor) at 9.6 /
        ``binning`` px per lambda/D, the axis on ``psf_xy_px`` (default the sensor's centre);
        with ``"camera"``, None: the frames are the F&F frame."""
        if self.numerical_binning == "camera":
            return None
        rows, cols = COOLSNAP_SENSOR_SHAPE
        x0, y0, w, h = self.roi if self.roi is not None else (0, 0, cols, rows)
        bx, by = self.binning
        px, py = self.psf_xy_px if self.psf_xy_px is not None else (cols // 2, rows // 2)
        axis = ((py - y0 + 0.5) / by - 0.5, (px - x0 + 0.5) / bx - 0.5)
        native = CoolSnapDetector.NATIVE_SAMPLING
        return DeliveredFrames((h // by, w // bx), native / bx, axis)

    @model_validator(mode="after")
    def _sensor_options_need_native_frames(self) -> Self:
        if self.numerical_binning == "camera":
            used = [k for k in ("roi", "psf_xy_px") if getattr(self, k) is not None]
            if self.binning != (1, 1):
                used.append("binning")
            if used:
                raise ValueError(
                    f"{', '.join(used)} need numerical_binning = 'worker' (allowed: "
                    "'camera', 'worker'); with 'camera' the frames are binned numerically"
                )
        return self


class SimCoolsnapCamera(SimCamera):
    """The MITHIC CoolSnap HQ2 (1392x1040 interline CCD, 14 bit), simulated.

    Native sampling 9.6 px per lambda/D at the bench wavelength (677 nm on MITHIC). The bench
    simulates light only in a square patch of native pixels around the PSF (the bench
    detector's window); the rest of the sensor holds background noise.

    Two ways to deliver frames (``numerical_binning``), as the bench was built for them:

    ``"camera"``
        Frames arrive binned to the F&F sampling (the bench's
        :class:`~ffloop.drivers.sim.detectors.CoolSnapDetector`: flux-conserving fractional binning,
        e.g. to 3.3 px per lambda/D) and cropped to its ``fov_px`` square, centred on the
        optical axis. What F&F takes directly. ROI and binning are not supported (the
        sensor window read out is the native patch; its readout time sets ``max_rate_hz``).
    ``"worker"``
        Frames arrive as the CCD reads them: the ``roi`` (default the full 1392x1040 frame) at
        9.6 / ``binning`` px per lambda/D, the optical axis on sensor pixel ``psf_xy_px``. The
        worker bins them to the F&F sampling and crops, as for the real camera. On-chip binning
        is modelled by summing native pixels after readout: the read noise adds once per
        native pixel (sqrt(binning^2) times the on-chip figure) and saturation is per native
        pixel.

    The frame period is ``max(readout, exposure)`` (:func:`coolsnap_readout_s`): 11 fps at full
    frame, faster windowed or binned. ``saturated`` is set when a native pixel reached the full
    well or the 14-bit ADC range.

    Parameters
    ----------
    bench : OpticalBench or SimulatedBench
        A bench with a ``CoolSnapDetector`` (binned for ``"camera"``, native for ``"worker"``).
    numerical_binning : {"camera", "worker"}
        See above.
    exposure_s : float
        Integration time, 10 us to 60 s; the bench's S/N holds at the bench's nominal exposure
        and the flux scales with it.
    roi : Roi or (x, y, width, height), optional
        ``"worker"`` only: window in unbinned sensor pixels (default the full sensor).
    binning : (int, int)
        ``"worker"`` only: square on-chip binning.
    psf_xy_px : (int, int), optional
        ``"worker"`` only: sensor pixel ``(x, y)`` of the optical axis (default the centre).
    stall_after_frames, stall_s, nan_pixels, saturated_pixels, error_every_n_frames
        Fault knobs (module docstring).
    """

    Options = SimCoolsnapOptions

    SENSOR_SHAPE = COOLSNAP_SENSOR_SHAPE
    NATIVE_SAMPLING = CoolSnapDetector.NATIVE_SAMPLING

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        numerical_binning: Literal["camera", "worker"] = "camera",
        exposure_s: float = 1e-3,
        roi: Roi | tuple[int, int, int, int] | None = None,
        binning: tuple[int, int] = (1, 1),
        psf_xy_px: tuple[int, int] | None = None,
        stall_after_frames: int | None = None,
        stall_s: float | None = None,
        nan_pixels: Iterable[Iterable[int]] | None = None,
        saturated_pixels: Iterable[Iterable[int]] | None = None,
        error_every_n_frames: int | None = None,
    ) -> None:
        sim = SimulatedBench.of(bench)
        detector = sim.bench.detector
        if not isinstance(detector, CoolSnapDetector):
            raise TypeError(f"sim-coolsnap needs a bench with a CoolSnapDetector, got {detector!r}")
        if numerical_binning not in ("camera", "worker"):
            raise ValueError(
                f"numerical_binning must be 'camera' or 'worker', got {numerical_binning!r}"
            )
        native = detector.sampling_px_per_lod == detector.native_sampling_px_per_lod
        self._worker = numerical_binning == "worker"
        if self._worker and not native:
            raise ValueError(
                "numerical_binning='worker' needs a bench detector at the native sampling "
                f"({detector.native_sampling_px_per_lod}), got {detector.sampling_px_per_lod}"
            )
        if not self._worker and (roi is not None or tuple(binning) != (1, 1) or psf_xy_px):
            raise ValueError("roi, binning and psf_xy_px apply to numerical_binning='worker' only")
        super().__init__(
            bench=sim,
            exposure_s=exposure_s,
            sampling_px_per_lod=detector.native_sampling_px_per_lod,
            stall_after_frames=stall_after_frames,
            stall_s=stall_s,
            nan_pixels=None,
            saturated_pixels=None,
            error_every_n_frames=error_every_n_frames,
        )
        self._patch_px = detector.native_fov_px
        rows, cols = self.SENSOR_SHAPE
        if psf_xy_px is None:
            psf = (cols // 2, rows // 2)
        else:
            psf = (as_int("psf_xy_px[0]", psf_xy_px[0]), as_int("psf_xy_px[1]", psf_xy_px[1]))
        half = self._patch_px // 2
        px0, py0 = psf[0] - half, psf[1] - half
        if px0 < 0 or py0 < 0 or px0 + self._patch_px > cols or py0 + self._patch_px > rows:
            raise ValueError(
                f"psf_xy_px={psf}: the {self._patch_px}-px light patch must lie on the sensor"
            )
        self._psf_xy = psf
        self._binning = (1, 1)
        self._roi = Roi(psf[0] - half, psf[1] - half, self._patch_px, self._patch_px)
        self._patch = np.empty((self._patch_px, self._patch_px))
        if self._worker:
            self._noise_std_e = math.sqrt(detector.native_noise_var_e2())
            self._set_geometry(Roi(0, 0, cols, rows) if roi is None else _as_roi(roi), binning)
        self._pending_nan, self._pending_saturated = nan_pixels, saturated_pixels
        self._init_pixel_faults()

    # ------------------------------------------------------------------ geometry
    @property
    def numerical_binning(self) -> str:
        return "worker" if self._worker else "camera"

    @property
    def psf_xy_px(self) -> tuple[int, int]:
        """Sensor pixel ``(x, y)`` (unbinned) of the optical axis."""
        return self._psf_xy

    @property
    def shape(self) -> tuple[int, int]:
        if not self._worker:
            fov = self._sim.bench.detector.fov_px
            return (fov, fov)
        return (self._roi.height_px // self._binning[1], self._roi.width_px // self._binning[0])

    @property
    def sampling_px_per_lod(self) -> float:
        if not self._worker:
            return self._sim.bench.detector.sampling_px_per_lod
        return self.NATIVE_SAMPLING / self._binning[0]

    @property
    def readout_s(self) -> float:
        """Modelled readout time of the current window and binning."""
        return coolsnap_readout_s(self._roi.width_px, self._roi.height_px, self._binning[0])

    @property
    def max_rate_hz(self) -> float:
        return 1.0 / max(self.readout_s, self._exposure_s)

    @property
    def saturation_level_e(self) -> float:
        return self._sim.bench.detector.saturation_e * self._binning[0] * self._binning[1]

    def _get_roi(self) -> Roi:
        if not self._worker:
            raise NotSupported("sim-coolsnap with numerical_binning='camera' has a fixed window")
        return self._roi

    def _set_roi_hw(self, roi: Roi) -> None:
        if not self._worker:
            raise NotSupported("sim-coolsnap with numerical_binning='camera' has a fixed window")
        self._set_geometry(roi, self._binning)

    def _get_binning(self) -> tuple[int, int]:
        if not self._worker:
            raise NotSupported("sim-coolsnap with numerical_binning='camera' bins numerically")
        return self._binning

    def _set_binning_hw(self, binning: tuple[int, int]) -> None:
        if not self._worker:
            raise NotSupported("sim-coolsnap with numerical_binning='camera' bins numerically")
        self._set_geometry(self._roi, binning)

    def _set_geometry(self, roi: Roi, binning: tuple[int, int]) -> None:
        bin_x, bin_y = (as_int("binning", b, minimum=1) for b in binning)
        if bin_x != bin_y:
            raise ValueError(f"binning must be square (F&F assumes square pixels), got {binning}")
        rows, cols = self.SENSOR_SHAPE
        if roi.x_px + roi.width_px > cols or roi.y_px + roi.height_px > rows:
            raise ValueError(f"roi {roi} exceeds the {cols}x{rows} sensor")
        if roi.width_px % bin_x or roi.height_px % bin_x:
            raise ValueError(f"roi {roi} is not a whole number of {bin_x}x{bin_x} bins")
        self._roi, self._binning = roi, (bin_x, bin_x)
        # Native-resolution work buffer (the frame itself when unbinned) and the patch overlap.
        self._native = None if bin_x == 1 else np.empty((roi.height_px, roi.width_px))
        half = self._patch_px // 2
        px0, py0 = self._psf_xy[0] - half, self._psf_xy[1] - half
        x0, x1 = max(px0, roi.x_px), min(px0 + self._patch_px, roi.x_px + roi.width_px)
        y0, y1 = max(py0, roi.y_px), min(py0 + self._patch_px, roi.y_px + roi.height_px)
        if x1 <= x0 or y1 <= y0:
            self._paste = None
        else:
            self._paste = (
                (slice(y0 - roi.y_px, y1 - roi.y_px), slice(x0 - roi.x_px, x1 - roi.x_px)),
                (slice(y0 - py0, y1 - py0), slice(x0 - px0, x1 - px0)),
            )

    # ------------------------------------------------------------------ frames
    def _render(self, out: np.ndarray) -> bool:
        if not self._worker:
            return super()._render(out)
        bench = self._sim.bench
        native = out if self._native is None else self._native
        bench.detector.rng.standard_normal(out=native)
        native *= self._noise_std_e
        bench.expose(self._patch)  # advances the bench clock by one frame
        if self._paste is not None:
            frame_slice, patch_slice = self._paste
            native[frame_slice] = self._patch[patch_slice]
        if self._native is not None:
            b = self._binning[0]
            ny, nx = out.shape
            np.sum(native.reshape(ny, b, nx, b), axis=(1, 3), out=out)
        return bool(bench.detector.last_saturated)


def _as_roi(roi: Roi | tuple[int, int, int, int]) -> Roi:
    return roi if isinstance(roi, Roi) else Roi(*roi)
