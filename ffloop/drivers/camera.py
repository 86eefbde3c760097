"""Camera interface: one abstract base class, small hardware hooks.

The public methods check their arguments and the camera state, then call one hook that a driver
writes. The core owns frame buffers and threads: it hands :meth:`Camera.read_into` a preallocated
slot and the driver fills it, without allocating a frame-sized array and without starting threads
of its own. A camera is used from one thread at a time (the core's acquisition thread).

Writing a driver
----------------
Implement ``_open_hw``, ``_close_hw``, ``_read_into``, ``_get_exposure_s`` and the properties
``shape``, ``dtype`` and ``max_rate_hz``. Optionally override ``_start_hw``/``_stop_hw``,
``exposure_settable``/``exposure_range_s``/``_set_exposure_hw``, ``_get_roi``/``_set_roi_hw`` and
``_get_binning``/``_set_binning_hw``. A simulated camera implements ``_read_into`` by asking its
bench for an image::

    class SimCamera(Camera):
        def _read_into(self, out, timeout_s):
            self._bench.image_into(out, self.exposure_s)       # fills out in place
            return FrameMeta(frame_number=..., timestamp_ns=time.monotonic_ns(),
                             exposure_s=self.exposure_s, saturated=...,
                             command_id=self._bench.command_id)

Conventions
-----------
* Images are indexed ``[row=y, col=x]``; ``shape`` is ``(ny, nx)``.
* ROIs are given in unbinned sensor pixels, binning as ``(bin_x, bin_y)``.
* ``FrameMeta.timestamp_ns`` is the host's ``time.monotonic_ns()`` clock unless the driver
  documents another source (the DTTS stream passes the gateway's timestamp through).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Self

import numpy as np
import structlog

from ffloop.drivers._validate import as_int, as_real, positive
from ffloop.drivers.errors import CameraError, NotSupported
from ffloop.drivers.options import CameraOptions, DriverOptions

__all__ = ["Camera", "FrameMeta", "Roi"]


@dataclass(slots=True)
class FrameMeta:
    """What a camera knows about one frame.

    Attributes
    ----------
    frame_number : int
        Strictly increasing within one ``start()``..``stop()`` run (gaps mean dropped frames).
    timestamp_ns : int
        Non-decreasing time of the frame, in nanoseconds (see the driver for the clock).
    exposure_s : float
        Exposure time of this frame, in seconds.
    saturated : bool
        True when at least one pixel reached the saturation level.
    command_id : int
        Id of the actuator command the frame was taken with, ``-1`` when unknown.
    """

    frame_number: int
    timestamp_ns: int
    exposure_s: float
    saturated: bool
    command_id: int = -1


@dataclass(frozen=True, slots=True)
class Roi:
    """Region of interest in unbinned sensor pixels: origin ``(x_px, y_px)``, size."""

    x_px: int
    y_px: int
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        for name in ("x_px", "y_px"):
            as_int(name, getattr(self, name), minimum=0)
        for name in ("width_px", "height_px"):
            as_int(name, getattr(self, name), minimum=1)


def _optional_positive(name: str, value: float | None) -> float | None:
    return None if value is None else positive(name, value)


class Camera(abc.ABC):
    """Base class of every camera driver (template methods around small hooks).

    Parameters
    ----------
    sampling_px_per_lod : float, optional
        Focal-plane sampling in pixels per lambda/D at ``wavelength_nm`` (unbinned pixels).
        A driver may read it from its data instead (FITS header).
    wavelength_nm : float, optional
        Central wavelength of the images, in nanometres.
    """

    Options: ClassVar[type[DriverOptions]] = CameraOptions  # what a configuration may give

    def __init__(
        self,
        *,
        sampling_px_per_lod: float | None = None,
        wavelength_nm: float | None = None,
    ) -> None:
        self._sampling_px_per_lod = _optional_positive("sampling_px_per_lod", sampling_px_per_lod)
        self._wavelength_nm = _optional_positive("wavelength_nm", wavelength_nm)
        self._is_open = False
        self._running = False
        self._rate_hz: float | None = None
        self._log = structlog.get_logger("ffloop.drivers").bind(camera=type(self).__name__)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Connect to the device. Calling it on an open camera does nothing."""
        if self._is_open:
            return
        self._open_hw()
        self._is_open = True
        self._log.info("camera opened")

    def close(self) -> None:
        """Stop streaming and release the device. Calling it again does nothing."""
        if not self._is_open:
            return
        try:
            self.stop()
        finally:
            try:
                self._close_hw()
            finally:
                self._is_open = False
                self._log.info("camera closed")

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def is_running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._running

    @property
    def rate_hz(self) -> float | None:
        """Frame rate requested by the last :meth:`start`, ``None`` when stopped."""
        return self._rate_hz

    def start(self, rate_hz: float) -> None:
        """Start acquiring at ``rate_hz`` frames per second (restarts a running camera).

        Raises
        ------
        ValueError
            ``rate_hz`` is not in ``(0, max_rate_hz]``.
        CameraError
            The camera is not open or refused to start.
        """
        self._require_open()
        rate = positive("rate_hz", rate_hz)
        if rate > self.max_rate_hz:
            raise ValueError(f"rate_hz={rate} exceeds max_rate_hz={self.max_rate_hz}")
        if self._running:
            self.stop()
        self._start_hw(rate)
        self._running = True
        self._rate_hz = rate
        self._log.info("camera started", rate_hz=rate)

    def stop(self) -> None:
        """Stop acquiring. Calling it on a stopped camera does nothing."""
        if not self._running:
            return
        try:
            self._stop_hw()
        finally:
            self._running = False
            self._rate_hz = None
            self._log.info("camera stopped")

    # ------------------------------------------------------------------ frames
    def read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        """Wait up to ``timeout_s`` for the next frame and write it into ``out``.

        ``out`` must be a writeable, C-contiguous array of exactly ``shape`` and ``dtype``; it is
        filled in place and never replaced. When an exception is raised the content of ``out``
        is unspecified.

        Raises
        ------
        TypeError, ValueError
            ``out`` or ``timeout_s`` is unsuitable.
        FrameTimeout
            No frame arrived in time; the camera stays usable.
        EndOfData
            A replay reached its end.
        CameraError
            The camera is not running or the device failed.
        """
        # Every check runs on every call (the caller may be anyone), each as cheaply as it can:
        # at 2 kHz this is part of the frame budget.
        if not self._running:
            raise CameraError(f"{type(self).__name__} is not started; call start(rate_hz) first")
        if not isinstance(out, np.ndarray):
            raise TypeError(f"out must be a numpy array, got {type(out).__name__}")
        if out.shape != self.shape or out.dtype != self.dtype:
            raise ValueError(
                f"out has shape {out.shape} dtype {out.dtype}; "
                f"this camera needs shape {self.shape} dtype {self.dtype}"
            )
        flags = out.flags
        if not (flags.c_contiguous and flags.writeable):
            raise ValueError("out must be C-contiguous and writeable")
        if type(timeout_s) is float and 0.0 <= timeout_s < math.inf:
            timeout = timeout_s  # what as_real and the sign check below accept, without calls
        else:
            timeout = as_real("timeout_s", timeout_s)
            if timeout < 0.0:
                raise ValueError(f"timeout_s must be >= 0, got {timeout_s!r}")
        return self._read_into(out, timeout)

    # ------------------------------------------------------------------ format
    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int]:
        """Frame shape ``(ny, nx)`` as delivered (after ROI and binning)."""

    @property
    @abc.abstractmethod
    def dtype(self) -> np.dtype:
        """Pixel dtype of delivered frames (native byte order)."""

    @property
    @abc.abstractmethod
    def max_rate_hz(self) -> float:
        """Highest frame rate :meth:`start` accepts, in Hz."""

    @property
    def rejected(self) -> dict[str, int]:
        """Frames the driver received and refused, by reason (a copy; every reason the driver
        knows, 0 until seen). Drivers that take frames off a link (``dtts``) refuse some;
        the camera node reports them."""
        return {}

    @property
    def sampling_px_per_lod(self) -> float:
        """Sampling of delivered frames, in pixels per lambda/D."""
        if self._sampling_px_per_lod is None:
            raise CameraError(
                f"{type(self).__name__}: sampling_px_per_lod is unknown; set it in the config"
            )
        return self._sampling_px_per_lod

    @property
    def wavelength_nm(self) -> float:
        """Central wavelength of the images, in nanometres."""
        if self._wavelength_nm is None:
            raise CameraError(
                f"{type(self).__name__}: wavelength_nm is unknown; set it in the config"
            )
        return self._wavelength_nm

    # ------------------------------------------------------------------ exposure
    @property
    def exposure_s(self) -> float:
        """Exposure time in seconds. Setting it is validated against ``exposure_range_s``."""
        return self._get_exposure_s()

    @exposure_s.setter
    def exposure_s(self, value: float) -> None:
        if not self.exposure_settable:
            raise NotSupported(f"{type(self).__name__}: the exposure time cannot be set")
        exposure = as_real("exposure_s", value)
        low, high = self.exposure_range_s
        if not low <= exposure <= high:
            raise ValueError(f"exposure_s={exposure} outside the camera's range [{low}, {high}] s")
        self._set_exposure_hw(exposure)
        self._log.info("exposure set", exposure_s=self._get_exposure_s())

    @property
    def exposure_settable(self) -> bool:
        """Whether ``exposure_s`` can be assigned."""
        return False

    @property
    def exposure_range_s(self) -> tuple[float, float]:
        """``(min, max)`` accepted exposure time in seconds."""
        exposure = self._get_exposure_s()
        return exposure, exposure

    # ------------------------------------------------------------------ roi and binning
    @property
    def roi(self) -> Roi:
        """Region of interest in unbinned sensor pixels (``NotSupported`` if there is none)."""
        return self._get_roi()

    @roi.setter
    def roi(self, value: Roi | tuple[int, int, int, int]) -> None:
        roi = value if isinstance(value, Roi) else Roi(*value)
        self._require_stopped("roi")
        self._set_roi_hw(roi)
        self._log.info("roi set", roi=roi)

    @property
    def binning(self) -> tuple[int, int]:
        """On-chip binning ``(bin_x, bin_y)`` (``NotSupported`` if the camera has none)."""
        return self._get_binning()

    @binning.setter
    def binning(self, value: tuple[int, int]) -> None:
        if isinstance(value, (tuple, list)) and len(value) == 2:
            bin_x, bin_y = (as_int("binning", v, minimum=1) for v in value)
        else:
            raise TypeError(f"binning must be a (bin_x, bin_y) pair, got {value!r}")
        self._require_stopped("binning")
        self._set_binning_hw((bin_x, bin_y))
        self._log.info("binning set", binning=(bin_x, bin_y))

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _open_hw(self) -> None:
        """Connect to the device; raise ``CameraError`` or ``MissingExtra`` on failure."""

    @abc.abstractmethod
    def _close_hw(self) -> None:
        """Release the device. Called once per successful open."""

    def _start_hw(self, rate_hz: float) -> None:  # noqa: B027 (optional hook, default no-op)
        """Start acquisition at ``rate_hz`` (validated). Default: nothing to do."""

    def _stop_hw(self) -> None:  # noqa: B027 (optional hook, default no-op)
        """Stop acquisition. Default: nothing to do."""

    @abc.abstractmethod
    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        """Fill ``out`` (checked) with the next frame within ``timeout_s`` seconds."""

    @abc.abstractmethod
    def _get_exposure_s(self) -> float:
        """Current exposure time in seconds."""

    def _set_exposure_hw(self, exposure_s: float) -> None:
        """Set the exposure (already range-checked). Override with ``exposure_settable``."""
        raise NotSupported(f"{type(self).__name__}: the exposure time cannot be set")

    def _get_roi(self) -> Roi:
        raise NotSupported(f"{type(self).__name__} has no region of interest")

    def _set_roi_hw(self, roi: Roi) -> None:
        raise NotSupported(f"{type(self).__name__} has no region of interest")

    def _get_binning(self) -> tuple[int, int]:
        raise NotSupported(f"{type(self).__name__} has no binning")

    def _set_binning_hw(self, binning: tuple[int, int]) -> None:
        raise NotSupported(f"{type(self).__name__} has no binning")

    # ------------------------------------------------------------------ helpers
    def _require_open(self) -> None:
        if not self._is_open:
            raise CameraError(f"{type(self).__name__} is not open")

    def _require_stopped(self, what: str) -> None:
        if self._running:
            raise CameraError(f"stop {type(self).__name__} before changing {what}")


def saturation_flag(frame: np.ndarray, level: float | None) -> bool:
    """True when ``frame`` reaches ``level`` (``False`` when no level is known)."""
    if level is None or math.isnan(level):
        return False
    return bool(frame.max() >= level)
