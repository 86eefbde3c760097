"""Photometrics CoolSnap HQ2 (and other PVCAM cameras) through PyPI ``pyvcam``.

``pyvcam`` is imported inside :meth:`PvcamCamera.open` only; without it ``open()`` raises
:class:`~ffloop.drivers.errors.MissingExtra`. The driver uses pyvcam's documented API:
``pvc.init_pvcam()``, ``Camera.detect_camera()`` / ``Camera.select_camera(name)``,
``cam.open()``, ``cam.exp_res``, ``cam.exp_time``, ``cam.binning``, ``cam.reset_rois()`` /
``cam.set_roi(s1, p1, w, h)``, ``cam.start_live()``, ``cam.poll_frame()`` and ``cam.finish()``.

Acquisition is PVCAM live mode (a circular buffer of ``buffer_frame_count`` frames): the CCD
free-runs at the rate its exposure and readout allow, and ``start(rate_hz)`` only checks
``rate_hz`` against ``max_rate_hz``. Each frame is polled without pyvcam's copy and copied
once into the caller's buffer; gaps in PVCAM's frame counter are counted in
:attr:`PvcamCamera.dropped`. ``timestamp_ns`` is the host's ``time.monotonic_ns()`` when the
frame was received (the CoolSnap HQ2 has no embedded metadata).

The configured ``sampling_px_per_lod`` is for unbinned pixels; the property reports the sampling
of delivered (binned) frames. Binning must be square because F&F assumes square pixels.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from pydantic import Field

from ffloop.drivers._validate import as_int, positive
from ffloop.drivers.camera import Camera, FrameMeta, Roi, saturation_flag
from ffloop.drivers.errors import CameraError, FrameTimeout, MissingExtra
from ffloop.drivers.options import Binning, DeliveredFrames, DriverOptions, SensorRoi

__all__ = ["PVCAM_EXTRA_MESSAGE", "PvcamCamera"]

PVCAM_EXTRA_MESSAGE = "pvcam driver needs the 'pvcam' extra: pip install 'ffloop[pvcam]'"

# PVCAM exposure resolutions (PL_EXP_RES_MODES) in seconds.
_RESOLUTION_S = {0: 1e-3, 1: 1e-6, 2: 1.0}
# (rows, cols): the CoolSnap HQ2's Sony ICX285, the full frame when no roi is configured
COOLSNAP_HQ2_SENSOR_SHAPE = (1040, 1392)
_EXP_RES_MICROSEC = 1
_EXP_RES_MILLISEC = 0


def _import_pyvcam() -> tuple[Any, Any, Any]:
    try:
        from pyvcam import constants, pvc
        from pyvcam.camera import Camera as PyvcamCamera
    except ImportError as exc:
        raise MissingExtra(PVCAM_EXTRA_MESSAGE) from exc
    return pvc, PyvcamCamera, constants


class PvcamOptions(DriverOptions):
    """``pvcam``: the CoolSnap HQ2 through Photometrics PVCAM (extra ``pvcam``)."""

    camera_name: str | None = None
    sampling_px_per_lod: float = Field(9.6, gt=0)  # unbinned pixels
    wavelength_nm: float = Field(677.0, gt=0)
    exposure_s: float = Field(1e-3, gt=0)
    roi: SensorRoi | None = None
    binning: Binning = (1, 1)
    buffer_frame_count: int = Field(16, ge=2)
    max_rate_hz: float = Field(30.0, gt=0)
    saturation_level: float | None = None
    readout_port: int | None = None
    gain: int | None = None
    clear_mode: str | int | None = None

    def delivered_frames(self) -> DeliveredFrames:
        frames = super().delivered_frames()
        if frames is not None:
            return frames
        bx, by = self.binning
        rows, cols = COOLSNAP_HQ2_SENSOR_SHAPE
        return DeliveredFrames((rows // by, cols // bx), self.sampling_px_per_lod / bx)


class PvcamCamera(Camera):
    """A PVCAM camera (CoolSnap HQ2 on the MITHIC bench).

    Parameters
    ----------
    camera_name : str, optional
        PVCAM camera name; default the first camera detected.
    sampling_px_per_lod : float
        Sampling of unbinned pixels, in pixels per lambda/D (9.6 on MITHIC).
    wavelength_nm : float
        Bench wavelength (677 nm on MITHIC).
    exposure_s : float
        Initial exposure time.
    roi : Roi or (x, y, width, height), optional
        Region of interest in unbinned pixels; default the full sensor.
    binning : (int, int)
        Square on-chip binning.
    buffer_frame_count : int
        Frames in PVCAM's circular buffer.
    max_rate_hz : float
        Highest rate ``start`` accepts.
    saturation_level : float, optional
        Default ``2**bit_depth - 1``.
    readout_port, gain : int, optional
        PVCAM readout port and gain index, left at the camera default when ``None``.
    clear_mode : str or int, optional
        PVCAM clear mode (e.g. ``"Pre-Sequence"``), default left as is.
    """

    Options = PvcamOptions

    def __init__(
        self,
        *,
        camera_name: str | None = None,
        sampling_px_per_lod: float = 9.6,
        wavelength_nm: float = 677.0,
        exposure_s: float = 1e-3,
        roi: Roi | tuple[int, int, int, int] | None = None,
        binning: tuple[int, int] = (1, 1),
        buffer_frame_count: int = 16,
        max_rate_hz: float = 30.0,
        saturation_level: float | None = None,
        readout_port: int | None = None,
        gain: int | None = None,
        clear_mode: str | int | None = None,
    ) -> None:
        super().__init__(sampling_px_per_lod=sampling_px_per_lod, wavelength_nm=wavelength_nm)
        self._camera_name = camera_name
        self._requested_exposure_s = positive("exposure_s", exposure_s)
        self._roi = None if roi is None else (roi if isinstance(roi, Roi) else Roi(*roi))
        self._binning = _square_binning(binning)
        self._buffer_frame_count = as_int("buffer_frame_count", buffer_frame_count, minimum=2)
        self._max_rate_hz = positive("max_rate_hz", max_rate_hz)
        self._config_saturation = None if saturation_level is None else float(saturation_level)
        self._readout_port = readout_port
        self._gain = gain
        self._clear_mode = clear_mode
        self._pvc: Any = None
        self._const: Any = None
        self._cam: Any = None
        self._resolution_s = 1e-3
        self._exposure_counts = 0
        self._shape: tuple[int, int] | None = None
        self._dtype = np.dtype(np.uint16)
        self._saturation_level: float | None = self._config_saturation
        self._sensor_xy: tuple[int, int] | None = None
        self._last_count: int | None = None
        self._dropped = 0

    # ------------------------------------------------------------------ properties
    @property
    def shape(self) -> tuple[int, int]:
        if self._shape is None:
            raise CameraError("PvcamCamera: open() it to learn the frame shape")
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    @property
    def sampling_px_per_lod(self) -> float:
        return super().sampling_px_per_lod / self._binning[0]

    @property
    def dropped(self) -> int:
        """Frames PVCAM delivered that this driver never saw (counter gaps)."""
        return self._dropped

    @property
    def exposure_settable(self) -> bool:
        return True

    @property
    def exposure_range_s(self) -> tuple[float, float]:
        if self._cam is None:
            raise CameraError("PvcamCamera: open() it to learn the exposure range")
        const = self._const
        low = self._cam.get_param(const.PARAM_EXPOSURE_TIME, const.ATTR_MIN)
        high = self._cam.get_param(const.PARAM_EXPOSURE_TIME, const.ATTR_MAX)
        return low * self._resolution_s, high * self._resolution_s

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        pvc, pyvcam_camera, const = _import_pyvcam()
        try:
            pvc.init_pvcam()
        except RuntimeError as exc:
            raise CameraError(f"PVCAM initialisation failed: {exc}") from exc
        self._pvc, self._const = pvc, const
        try:
            cam = self._find_camera(pyvcam_camera)
            cam.open()
            self._cam = cam
            self._configure()
        except BaseException:
            self._release()
            raise

    def _find_camera(self, pyvcam_camera: Any) -> Any:
        try:
            if self._camera_name is not None:
                return pyvcam_camera.select_camera(self._camera_name)
            camera = next(pyvcam_camera.detect_camera(), None)
        except RuntimeError as exc:
            raise CameraError(f"PVCAM camera lookup failed: {exc}") from exc
        if camera is None:
            raise CameraError("no PVCAM camera detected")
        return camera

    def _configure(self) -> None:
        cam = self._cam
        try:
            resolutions = set(cam.exp_resolutions.values())
        except (AttributeError, RuntimeError):
            resolutions = set()
        if _EXP_RES_MICROSEC in resolutions:
            cam.exp_res = _EXP_RES_MICROSEC
            self._resolution_s = _RESOLUTION_S[_EXP_RES_MICROSEC]
        else:
            self._resolution_s = _RESOLUTION_S[_EXP_RES_MILLISEC]
        if self._readout_port is not None:
            cam.readout_port = self._readout_port
        if self._gain is not None:
            cam.gain = self._gain
        if self._clear_mode is not None:
            cam.clear_mode = self._clear_mode
        self._sensor_xy = (int(cam.sensor_size[0]), int(cam.sensor_size[1]))
        bits = int(cam.bit_depth)
        self._dtype = np.dtype(f"u{max(1, math.ceil(bits / 8))}")
        if self._config_saturation is None:
            self._saturation_level = float(2**bits - 1)
        self._apply_geometry(self._roi, self._binning)
        low, high = self.exposure_range_s
        if not low <= self._requested_exposure_s <= high:
            raise CameraError(
                f"exposure_s={self._requested_exposure_s} outside the camera's range "
                f"[{low}, {high}] s"
            )
        self._set_exposure_counts(self._requested_exposure_s)

    def _apply_geometry(self, roi: Roi | None, binning: tuple[int, int]) -> None:
        cam = self._cam
        sensor_x, sensor_y = self._sensor_xy or (0, 0)
        if roi is not None and (
            roi.x_px + roi.width_px > sensor_x or roi.y_px + roi.height_px > sensor_y
        ):
            raise ValueError(f"{roi} does not fit the {sensor_x}x{sensor_y} sensor")
        try:
            cam.reset_rois()
            cam.binning = binning
            if roi is not None:
                cam.set_roi(roi.x_px, roi.y_px, roi.width_px, roi.height_px)
            width, height = cam.shape(0)
        except (RuntimeError, ValueError) as exc:
            raise CameraError(f"PVCAM refused roi={roi} binning={binning}: {exc}") from exc
        self._roi, self._binning = roi, binning
        self._shape = (int(height), int(width))

    def _release(self) -> None:
        cam, pvc = self._cam, self._pvc
        self._cam = None
        self._pvc = None
        try:
            if cam is not None:
                cam.close()
        finally:
            if pvc is not None:
                pvc.uninit_pvcam()

    def _close_hw(self) -> None:
        try:
            self._release()
        except RuntimeError as exc:
            raise CameraError(f"PVCAM close failed: {exc}") from exc

    def _start_hw(self, rate_hz: float) -> None:
        self._start_live()

    def _start_live(self) -> None:
        self._last_count = None
        try:
            self._cam.start_live(
                exp_time=self._exposure_counts,
                buffer_frame_count=self._buffer_frame_count,
                reset_frame_counter=True,
            )
        except (RuntimeError, ValueError) as exc:
            raise CameraError(f"PVCAM start_live failed: {exc}") from exc

    def _stop_hw(self) -> None:
        try:
            self._cam.finish()
        except (RuntimeError, ValueError) as exc:
            raise CameraError(f"PVCAM finish failed: {exc}") from exc

    def _get_exposure_s(self) -> float:
        if self._cam is None:
            return self._requested_exposure_s
        return self._exposure_counts * self._resolution_s

    def _set_exposure_hw(self, exposure_s: float) -> None:
        self._set_exposure_counts(exposure_s)
        if self.is_running:
            # live mode takes the exposure at setup: restart the acquisition
            self._stop_hw()
            self._start_live()

    def _set_exposure_counts(self, exposure_s: float) -> None:
        counts = max(1, round(exposure_s / self._resolution_s))
        try:
            self._cam.exp_time = counts
        except ValueError as exc:
            raise ValueError(f"PVCAM refused exposure_s={exposure_s}: {exc}") from exc
        self._exposure_counts = counts

    def _get_roi(self) -> Roi:
        if self._roi is not None:
            return self._roi
        if self._sensor_xy is None:
            raise CameraError("PvcamCamera: open() it to learn the sensor size")
        return Roi(0, 0, self._sensor_xy[0], self._sensor_xy[1])

    def _set_roi_hw(self, roi: Roi) -> None:
        if self._cam is None:
            self._roi = roi
            return
        self._apply_geometry(roi, self._binning)

    def _get_binning(self) -> tuple[int, int]:
        return self._binning

    def _set_binning_hw(self, binning: tuple[int, int]) -> None:
        binning = _square_binning(binning)
        if self._cam is None:
            self._binning = binning
            return
        self._apply_geometry(self._roi, binning)

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        timeout_ms = math.ceil(timeout_s * 1000.0)
        try:
            frame, _fps, count = self._cam.poll_frame(
                timeout_ms=timeout_ms, oldestFrame=True, copyData=False
            )
        except RuntimeError as exc:
            if "timeout" in str(exc).lower():
                raise FrameTimeout(f"no PVCAM frame within {timeout_s} s") from exc
            raise CameraError(f"PVCAM poll_frame failed: {exc}") from exc
        received_ns = time.monotonic_ns()
        pixels = frame["pixel_data"]
        if pixels.shape != out.shape:
            raise CameraError(f"PVCAM frame has shape {pixels.shape}, expected {out.shape}")
        np.copyto(out, pixels, casting="same_kind")
        count = int(count)
        if self._last_count is not None and count > self._last_count + 1:
            self._dropped += count - self._last_count - 1
        self._last_count = count
        return FrameMeta(
            frame_number=count,
            timestamp_ns=received_ns,
            exposure_s=self._exposure_counts * self._resolution_s,
            saturated=saturation_flag(out, self._saturation_level),
            command_id=-1,
        )


def _square_binning(binning: tuple[int, int]) -> tuple[int, int]:
    if not isinstance(binning, (tuple, list)) or len(binning) != 2:
        raise TypeError(f"binning must be a (bin_x, bin_y) pair, got {binning!r}")
    bin_x = as_int("binning", binning[0], minimum=1)
    bin_y = as_int("binning", binning[1], minimum=1)
    if bin_x != bin_y:
        raise ValueError(f"binning must be square for F&F, got {binning!r}")
    return bin_x, bin_y
