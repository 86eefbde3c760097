"""Replay a recorded FITS cube as a camera.

The cube has shape ``(n, ny, nx)`` (a 2-D image counts as one frame). Frame ``k`` of a run is due
at ``t_start + k / rate_hz`` on the monotonic clock: the schedule is absolute, so waiting never
accumulates drift, and each wait is one sleep to the due time (no polling). By default every
frame is delivered in order and a slow reader gets the backlog at once (deterministic replays);
with ``drop_late=True`` a late reader skips to the newest due frame, as a live camera would, and
the skipped frames are counted in :attr:`FitsReplayCamera.dropped`.

Header keys, read from the image HDU (then the primary header):

========  ====================================================
PIXLOD    sampling in pixels per lambda/D (else the config)
WAVELEN   wavelength in nm (else the config)
EXPTIME   exposure per frame in seconds (else the config)
SATURATE  saturation level in ADU (else the config)
========  ====================================================

``FrameMeta.frame_number`` counts delivered frames across loops and restarts;
``timestamp_ns`` is the frame's due time on ``time.monotonic_ns()``. At the end of a cube that
is not looping :class:`~ffloop.drivers.errors.EndOfData` is raised at once.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
from astropy.io import fits
from pydantic import Field

from ffloop.drivers._validate import as_bool, positive
from ffloop.drivers.camera import Camera, FrameMeta, saturation_flag
from ffloop.drivers.errors import CameraError, EndOfData, FrameTimeout
from ffloop.drivers.options import DriverOptions

__all__ = ["FitsReplayCamera"]


class FitsReplayOptions(DriverOptions):
    """``fits-replay``: a recorded FITS cube replayed at a chosen rate."""

    path: str = Field(min_length=1)
    hdu: int | str | None = None
    loop: bool = False
    drop_late: bool = False
    sampling_px_per_lod: float | None = Field(None, gt=0)
    wavelength_nm: float | None = Field(None, gt=0)
    exposure_s: float | None = Field(None, gt=0)
    saturation_level: float | None = None
    max_rate_hz: float = Field(10_000.0, gt=0)
    memmap: bool = True


class FitsReplayCamera(Camera):
    """A camera that replays a FITS cube at a chosen rate.

    Parameters
    ----------
    path : str or os.PathLike
        FITS file holding the cube.
    hdu : int or str, optional
        HDU index or name; default the first HDU with 2-D or 3-D image data.
    loop : bool
        Start again at the first frame after the last one.
    drop_late : bool
        Skip frames a late reader missed instead of delivering the backlog.
    sampling_px_per_lod, wavelength_nm, exposure_s, saturation_level : float, optional
        Used when the header has no PIXLOD, WAVELEN, EXPTIME, SATURATE.
    max_rate_hz : float
        Highest replay rate accepted by ``start``.
    memmap : bool
        Map the file instead of reading it (unscaled data only; scaled integer data is read).
    """

    Options = FitsReplayOptions

    def __init__(
        self,
        *,
        path: str | os.PathLike[str],
        hdu: int | str | None = None,
        loop: bool = False,
        drop_late: bool = False,
        sampling_px_per_lod: float | None = None,
        wavelength_nm: float | None = None,
        exposure_s: float | None = None,
        saturation_level: float | None = None,
        max_rate_hz: float = 10_000.0,
        memmap: bool = True,
    ) -> None:
        super().__init__(sampling_px_per_lod=sampling_px_per_lod, wavelength_nm=wavelength_nm)
        self._path = os.fspath(path)
        self._hdu_key = hdu
        self._loop = as_bool("loop", loop)
        self._drop_late = as_bool("drop_late", drop_late)
        self._config_sampling = self._sampling_px_per_lod
        self._config_wavelength = self._wavelength_nm
        self._config_exposure = None if exposure_s is None else positive("exposure_s", exposure_s)
        self._config_saturation = None if saturation_level is None else float(saturation_level)
        self._max_rate_hz = positive("max_rate_hz", max_rate_hz)
        self._memmap = as_bool("memmap", memmap)
        self._hdul: Any = None
        self._cube: np.ndarray | None = None
        self._shape: tuple[int, int] | None = None
        self._dtype: np.dtype | None = None
        self._exposure_s: float | None = None
        self._saturation_level: float | None = None
        self._n_frames = 0
        self._delivered = 0  # frames delivered since open: the next frame_number
        self._run_first = 0  # _delivered at the last start()
        self._run_t0_ns = 0
        self._period_ns = 0
        self._dropped = 0

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> str:
        return self._path

    @property
    def n_frames(self) -> int:
        """Frames in the cube (0 before open)."""
        return self._n_frames

    @property
    def loop(self) -> bool:
        return self._loop

    @property
    def dropped(self) -> int:
        """Frames skipped because the reader was late (``drop_late=True`` only)."""
        return self._dropped

    @property
    def shape(self) -> tuple[int, int]:
        if self._shape is None:
            raise CameraError("FitsReplayCamera: open() it to learn the frame shape")
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        if self._dtype is None:
            raise CameraError("FitsReplayCamera: open() it to learn the pixel type")
        return self._dtype

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        try:
            # memmap=None maps unscaled data and reads scaled (BZERO/BSCALE) data into memory;
            # memmap=True would refuse scaled data outright.
            hdul = fits.open(self._path, memmap=None if self._memmap else False, mode="readonly")
        except (OSError, ValueError) as exc:
            raise CameraError(f"cannot open FITS replay {self._path}: {exc}") from exc
        try:
            self._load(hdul)
        except BaseException:
            self._cube = None
            hdul.close()
            raise
        self._hdul = hdul
        self._delivered = 0
        self._dropped = 0

    def _load(self, hdul: Any) -> None:
        image = self._select_hdu(hdul)
        data = image.data
        if data.ndim == 2:
            data = data[np.newaxis]
        if data.shape[0] == 0 or data.shape[1] == 0 or data.shape[2] == 0:
            raise CameraError(f"{self._path}: the cube is empty (shape {data.shape})")
        if data.dtype.kind not in "uif":
            raise CameraError(f"{self._path}: unsupported pixel type {data.dtype}")
        headers = (image.header, hdul[0].header)
        self._sampling_px_per_lod = _header_positive(headers, "PIXLOD", self._config_sampling)
        self._wavelength_nm = _header_positive(headers, "WAVELEN", self._config_wavelength)
        if self._sampling_px_per_lod is None or self._wavelength_nm is None:
            raise CameraError(
                f"{self._path}: no PIXLOD/WAVELEN in the header; set sampling_px_per_lod and "
                "wavelength_nm in the config"
            )
        self._exposure_s = _header_positive(headers, "EXPTIME", self._config_exposure)
        if self._exposure_s is None:
            raise CameraError(f"{self._path}: no EXPTIME in the header; set exposure_s")
        saturation = _header_value(headers, "SATURATE")
        self._saturation_level = float(saturation) if saturation is not None else None
        if self._saturation_level is None:
            self._saturation_level = self._config_saturation
        self._cube = data
        self._n_frames = data.shape[0]
        self._shape = (int(data.shape[1]), int(data.shape[2]))
        # FITS data is big-endian; frames are delivered in native order (np.copyto swaps).
        self._dtype = data.dtype.newbyteorder("=")

    def _select_hdu(self, hdul: Any) -> Any:
        if self._hdu_key is not None:
            try:
                image = hdul[self._hdu_key]
            except (KeyError, IndexError):
                raise CameraError(f"{self._path}: no HDU {self._hdu_key!r}") from None
            if image.data is None or image.data.ndim not in (2, 3):
                raise CameraError(f"{self._path}: HDU {self._hdu_key!r} holds no 2-D/3-D image")
            return image
        for image in hdul:
            if image.is_image and image.data is not None and image.data.ndim in (2, 3):
                return image
        raise CameraError(f"{self._path}: no 2-D or 3-D image HDU")

    def _close_hw(self) -> None:
        self._cube = None
        if self._hdul is not None:
            self._hdul.close()
        self._hdul = None

    def _start_hw(self, rate_hz: float) -> None:
        if not self._loop and self._delivered >= self._n_frames:
            raise EndOfData(f"{self._path}: all {self._n_frames} frames were replayed")
        self._period_ns = round(1e9 / rate_hz)
        self._run_first = self._delivered
        self._run_t0_ns = time.monotonic_ns()

    def _get_exposure_s(self) -> float:
        if self._exposure_s is None:
            if self._config_exposure is None:
                raise CameraError("FitsReplayCamera: open() it to learn the exposure time")
            return self._config_exposure
        return self._exposure_s

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        cube = self._cube
        assert cube is not None
        if not self._loop and self._delivered >= self._n_frames:
            raise EndOfData(f"{self._path}: all {self._n_frames} frames were replayed")
        number = self._delivered
        due_ns = self._due_ns(number)
        now_ns = time.monotonic_ns()
        if due_ns > now_ns:
            wait_s = (due_ns - now_ns) / 1e9
            if wait_s > timeout_s:
                time.sleep(timeout_s)
                raise FrameTimeout(
                    f"next replay frame due in {wait_s:.3f} s, beyond timeout {timeout_s} s"
                )
            time.sleep(wait_s)
        elif self._drop_late:
            newest = self._run_first + (now_ns - self._run_t0_ns) // self._period_ns
            if not self._loop:
                newest = min(newest, self._n_frames - 1)
            if newest > number:
                self._dropped += newest - number
                number = newest
                due_ns = self._due_ns(number)
        np.copyto(out, cube[number % self._n_frames], casting="equiv")
        self._delivered = number + 1
        return FrameMeta(
            frame_number=number,
            timestamp_ns=due_ns,
            exposure_s=self._get_exposure_s(),
            saturated=saturation_flag(out, self._saturation_level),
            command_id=-1,
        )

    def _due_ns(self, number: int) -> int:
        return self._run_t0_ns + (number - self._run_first) * self._period_ns


def _header_value(headers: tuple[Any, ...], key: str) -> Any:
    for header in headers:
        if key in header:
            return header[key]
    return None


def _header_positive(headers: tuple[Any, ...], key: str, fallback: float | None) -> float | None:
    value = _header_value(headers, key)
    if value is None:
        return fallback
    try:
        return positive(key, value)
    except (TypeError, ValueError) as exc:
        raise CameraError(f"FITS header {key}={value!r} is invalid: {exc}") from None
