"""CACAO / milk shared-memory streams: a camera that reads one, an actuator that writes one.

The streams are ImageStreamIO 2.x files (:mod:`ffloop.drivers.milk_stream` reads and writes their
layout). :class:`MilkCamera` delivers each new ``cnt0`` of a stream as a frame (frame number
``cnt0``; frames overwritten before they were read are counted in ``dropped``). With
``wake = "semaphore"`` it sleeps on its own stream semaphore through libc's
``sem_clockwait``: a frame wakes it at once and costs no CPU while none comes.
``wake = "poll"`` reads ``cnt0`` every ``poll_interval_s`` instead, for a stream without
semaphores or a libc without ``sem_clockwait``/``sem_timedwait``. A copy that raced a write
(``write`` set, or ``cnt0`` moved during the copy) is taken again.

:class:`MilkActuator` writes a DM channel (``dm00disp05`` and the like, which CACAO's
``dmcomb`` sums): it resamples the F&F phase onto the actuator grid, converts radians to
the channel's units and writes as ImageStreamIO does, posting the channel's semaphores. The
truth it reports is the actuator map interpolated back onto the F&F grid (bilinear, a model
of the DM's influence functions).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import numpy as np
import scipy.sparse as sp
from pydantic import Field

from ffloop.drivers._validate import as_bool, as_int, as_real, positive
from ffloop.drivers.actuator import Actuator, Conversion, LimitPolicy
from ffloop.drivers.camera import Camera, FrameMeta, saturation_flag
from ffloop.drivers.errors import ActuatorError, CameraError, DriverError, FrameTimeout
from ffloop.drivers.milk_stream import MilkStream, semaphores_available, stream_path
from ffloop.drivers.options import ActuatorOptions, DriverOptions, Shape

__all__ = ["MilkActuator", "MilkCamera"]

Wake = Literal["semaphore", "poll"]


# ------------------------------------------------------------------ camera
MilkStreamName = Annotated[str, Field(pattern=r"^[^/\x00]{1,79}$")]


class MilkCameraOptions(DriverOptions):
    """``milk``: frames from a CACAO / milk shared-memory stream (``docs/milk.md``)."""

    stream: MilkStreamName
    shm_dir: str | None = None  # None: $MILK_SHM_DIR, /milk/shm, /tmp (as ImageStreamIO)
    shape: Shape | None = None
    sampling_px_per_lod: float = Field(gt=0)
    wavelength_nm: float = Field(gt=0)
    exposure_s: float = Field(1e-3, gt=0)
    max_rate_hz: float = Field(10_000.0, gt=0)
    saturation_level: float | None = None
    wake: Literal["semaphore", "poll"] = "semaphore"
    semaphore_index: int | None = Field(None, ge=0, le=65535)
    poll_interval_s: float = Field(1e-4, gt=0, le=1)


class MilkCamera(Camera):
    """Frames from a milk stream, as a camera process writes them.

    Parameters
    ----------
    stream : str
        Stream name: the file ``<shm_dir>/<stream>.im.shm``.
    shm_dir : str, optional
        Directory of the streams; default as ImageStreamIO (``$MILK_SHM_DIR``, ``/milk/shm``,
        ``/tmp``).
    shape : (int, int), optional
        Expected ``(ny, nx)``; opening a stream of another shape fails. Default: the stream's.
    sampling_px_per_lod, wavelength_nm : float
        Of the stream's images (milk does not record them).
    exposure_s : float
        Reported exposure (the camera process sets the real one).
    max_rate_hz : float
        Highest rate ``start()`` accepts (the stream's rate is the camera process's).
    saturation_level : float, optional
        Pixel value flagged as saturated.
    wake : {"semaphore", "poll"}
        Sleep on a stream semaphore, or read ``cnt0`` every ``poll_interval_s``.
    semaphore_index : int, optional
        Semaphore to wait on; default the first free one (as ImageStreamIO's readers).
    poll_interval_s : float
        Pause between two reads of ``cnt0`` with ``wake = "poll"``.
    """

    Options = MilkCameraOptions

    def __init__(
        self,
        *,
        stream: str,
        shm_dir: str | None = None,
        shape: Sequence[int] | None = None,
        sampling_px_per_lod: float,
        wavelength_nm: float,
        exposure_s: float = 1e-3,
        max_rate_hz: float = 10_000.0,
        saturation_level: float | None = None,
        wake: Wake = "semaphore",
        semaphore_index: int | None = None,
        poll_interval_s: float = 1e-4,
    ) -> None:
        super().__init__(sampling_px_per_lod=sampling_px_per_lod, wavelength_nm=wavelength_nm)
        self._path = stream_path(stream, shm_dir)
        if shape is not None:
            if len(shape) != 2:
                raise ValueError(f"shape must be (ny, nx), got {shape!r}")
            shape = tuple(as_int("shape", n, minimum=1) for n in shape)
        self._expected_shape = shape
        self._exposure_s = positive("exposure_s", exposure_s)
        self._max_rate_hz = positive("max_rate_hz", max_rate_hz)
        self._saturation = (
            None if saturation_level is None else as_real("saturation_level", saturation_level)
        )
        if wake not in ("semaphore", "poll"):
            raise ValueError(f"wake must be 'semaphore' or 'poll', got {wake!r}")
        self._wake = wake
        self._preferred = (
            None
            if semaphore_index is None
            else as_int("semaphore_index", semaphore_index, minimum=0)
        )
        self._poll_s = positive("poll_interval_s", poll_interval_s)
        self._stream: MilkStream | None = None
        self._semaphore: int | None = None
        self._last = -1
        self._dropped = 0
        self._log = self._log.bind(stream=str(self._path))

    @property
    def shape(self) -> tuple[int, int]:
        if self._stream is not None:
            return self._stream.shape  # type: ignore[return-value]
        if self._expected_shape is not None:
            return self._expected_shape  # type: ignore[return-value]
        raise CameraError(f"open the camera to know the shape of {self._path}, or set shape")

    @property
    def dtype(self) -> np.dtype:
        if self._stream is None:
            raise CameraError(f"open the camera to know the dtype of {self._path}")
        return self._stream.dtype.newbyteorder("=")

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    @property
    def dropped(self) -> int:
        """Frames written to the stream that were overwritten before they were read."""
        return self._dropped

    @property
    def semaphore_index(self) -> int | None:
        """The semaphore this camera waits on (``None`` when polling or closed)."""
        return self._semaphore

    def _open_hw(self) -> None:
        try:
            stream = MilkStream(self._path)
        except DriverError as exc:
            raise CameraError(f"milk camera: {exc}") from None
        try:
            if stream.naxis != 2:
                raise CameraError(
                    f"{self._path}: a camera stream must be 2-D, it has {stream.naxis} axes"
                )
            if self._expected_shape is not None and stream.shape != self._expected_shape:
                raise CameraError(
                    f"{self._path} holds {stream.shape} images, the configuration says "
                    f"shape = {self._expected_shape}"
                )
            if self._wake == "semaphore":
                if not semaphores_available() or stream.n_semaphores == 0:
                    why = "no libc semaphores here" if stream.n_semaphores else "it has none"
                    raise CameraError(
                        f"{self._path}: cannot wait on semaphores ({why}); set wake = 'poll'"
                    )
                self._semaphore = stream.claim_semaphore(self._preferred)
        except BaseException:
            stream.close()
            raise
        self._stream = stream
        self._log.info(
            "milk stream opened",
            shape=stream.shape,
            dtype=str(stream.dtype),
            semaphore=self._semaphore,
        )

    def _close_hw(self) -> None:
        if self._stream is not None:
            if self._semaphore is not None:
                self._stream.release_semaphore(self._semaphore)
            self._stream.close()
        self._stream = None
        self._semaphore = None

    def _start_hw(self, rate_hz: float) -> None:
        assert self._stream is not None
        if self._semaphore is not None:
            self._stream.flush(self._semaphore)
        self._last = self._stream.cnt0  # only frames written from now on

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        stream = self._stream
        assert stream is not None
        deadline = time.monotonic() + timeout_s
        while True:
            if stream.cnt0 != self._last:
                number = stream.read_into(out)
                if number is not None and number != self._last:
                    return self._meta(number, out)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if stream.replaced():
                    raise CameraError(f"{self._path} was re-created: stop() and start() the camera")
                stuck = " (its write flag is set: the writer may have stopped mid-frame)"
                raise FrameTimeout(
                    f"no new frame in {self._path} within {timeout_s} s"
                    f"{stuck if stream.writing else ''}"
                )
            if self._semaphore is not None:
                stream.wait(self._semaphore, remaining)
            else:
                time.sleep(min(self._poll_s, remaining))

    def _meta(self, number: int, out: np.ndarray) -> FrameMeta:
        if number < self._last:
            raise CameraError(
                f"{self._path}: cnt0 went back from {self._last} to {number}; "
                "the writer restarted: stop() and start() the camera"
            )
        self._dropped += number - self._last - 1
        self._last = number
        return FrameMeta(
            frame_number=number,
            timestamp_ns=time.monotonic_ns(),
            exposure_s=self._exposure_s,
            saturated=saturation_flag(out, self._saturation),
        )

    def _get_exposure_s(self) -> float:
        return self._exposure_s


# ------------------------------------------------------------------ actuator
def _bilinear_matrix(
    rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], reach: float = 1.0
) -> sp.csr_matrix:
    """The bilinear interpolant of a ``shape`` grid at (``rows``, ``cols``), one row per point.

    Points up to ``reach`` samples beyond the outer samples extend the edge cell linearly
    (the actuators just outside the pupil follow its edge); farther ones are taken at that
    limit.
    """
    ny, nx = shape
    rows = np.clip(rows, -reach, ny - 1 + reach)
    cols = np.clip(cols, -reach, nx - 1 + reach)
    r0 = np.clip(np.floor(rows), 0, max(ny - 2, 0)).astype(np.intp)
    c0 = np.clip(np.floor(cols), 0, max(nx - 2, 0)).astype(np.intp)
    r1, c1 = np.minimum(r0 + 1, ny - 1), np.minimum(c0 + 1, nx - 1)
    ty, tx = rows - r0, cols - c0
    index = np.stack([r0 * nx + c0, r0 * nx + c1, r1 * nx + c0, r1 * nx + c1], axis=-1)
    weight = np.stack([(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx], axis=-1)
    n = rows.size
    matrix = sp.csr_matrix(
        (weight.ravel(), (np.repeat(np.arange(n), 4), index.ravel())), shape=(n, ny * nx)
    )
    matrix.sum_duplicates()
    return matrix


class MilkActuatorOptions(ActuatorOptions):
    """``milk``: commands written to a CACAO DM channel stream (``docs/milk.md``)."""

    stream: MilkStreamName
    shm_dir: str | None = None
    wavelength_nm: float = Field(gt=0)
    wavefront_nm_per_unit: float = Field(gt=0)  # 2000: a channel in um of DM surface
    pupil_diameter_act: float = Field(gt=0)
    pupil_center_xy_act: tuple[float, float] | None = None  # None: the actuator grid's centre
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    settle_time_s: float = Field(1e-3, ge=0)


class MilkActuator(Actuator):
    """F&F commands written to a milk DM channel stream (CACAO's ``dmNNdispMM``).

    Registration (actuator grid: x = column, y = row, actuator centres at integers): an F&F
    sample at ``[row, col]`` sits at ``u = (col - (N-1)/2) / N``, ``v = (row - (N-1)/2) / N``
    pupil diameters; ``flip_x``/``flip_y`` negate ``u``/``v``, the point turns by
    ``rotation_deg`` (+x towards +y), is scaled by ``pupil_diameter_act`` and shifted to
    ``pupil_center_xy_act``.

    Parameters
    ----------
    stream : str
        The DM channel stream (2-D, float32 or float64), created by CACAO.
    shm_dir : str, optional
        As :class:`MilkCamera`.
    wavelength_nm : float
        Wavelength at which the F&F phases are radians.
    wavefront_nm_per_unit : float
        Wavefront (optical path) change made by one unit of the channel, in nm: 2000 for a
        channel in micrometres of a reflective DM's surface.
    pupil_diameter_act : float
        Pupil diameter on the DM, in actuator pitches.
    pupil_center_xy_act : (float, float), optional
        Pupil centre ``(x, y)`` on the actuator grid; default the grid centre.
    rotation_deg : float
    flip_x, flip_y : bool
        Registration of the F&F grid on the DM (see above).
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        As :class:`~ffloop.drivers.actuator.Actuator`.
    """

    Options = MilkActuatorOptions

    def __init__(
        self,
        *,
        stream: str,
        shm_dir: str | None = None,
        wavelength_nm: float,
        wavefront_nm_per_unit: float,
        pupil_diameter_act: float,
        pupil_center_xy_act: Sequence[float] | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        n_pupil: int = 48,
        stroke_rad: float,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 1e-3,
    ) -> None:
        super().__init__(
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
        )
        self._path = stream_path(stream, shm_dir)
        wavelength = positive("wavelength_nm", wavelength_nm)
        per_unit = positive("wavefront_nm_per_unit", wavefront_nm_per_unit)
        self._units_per_rad = wavelength / (2.0 * math.pi) / per_unit
        self._diameter = positive("pupil_diameter_act", pupil_diameter_act)
        if pupil_center_xy_act is not None:
            if len(pupil_center_xy_act) != 2:
                raise ValueError(f"pupil_center_xy_act must be (x, y), got {pupil_center_xy_act!r}")
            pupil_center_xy_act = tuple(
                as_real("pupil_center_xy_act", v) for v in pupil_center_xy_act
            )
        self._center = pupil_center_xy_act
        self._rotation = as_real("rotation_deg", rotation_deg)
        self._flip = (as_bool("flip_x", flip_x), as_bool("flip_y", flip_y))
        self._stream: MilkStream | None = None
        self._to_dm: sp.csr_matrix | None = None
        self._from_dm: sp.csr_matrix | None = None
        self._log = self._log.bind(stream=str(self._path))

    @property
    def dm_shape(self) -> tuple[int, int]:
        """The channel's actuator grid ``(ny, nx)`` (open actuators only)."""
        if self._stream is None:
            raise ActuatorError(f"open the actuator to know the shape of {self._path}")
        return self._stream.shape  # type: ignore[return-value]

    def _registration(self, shape: tuple[int, int]) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """(F&F map -> actuators, actuators -> F&F map) bilinear matrices."""
        ny, nx = shape
        n = self.n_pupil
        cx, cy = self._center if self._center is not None else ((nx - 1) / 2, (ny - 1) / 2)
        theta = math.radians(self._rotation)
        cos, sin = math.cos(theta), math.sin(theta)
        sx, sy = (-1.0 if self._flip[0] else 1.0), (-1.0 if self._flip[1] else 1.0)
        # F&F pixels on the DM.
        row, col = np.mgrid[0:n, 0:n].astype(float)
        u, v = sx * (col - (n - 1) / 2) / n, sy * (row - (n - 1) / 2) / n
        dm_col = (u * cos - v * sin) * self._diameter + cx
        dm_row = (u * sin + v * cos) * self._diameter + cy
        from_dm = _bilinear_matrix(dm_row.ravel(), dm_col.ravel(), (ny, nx))
        # Actuators on the F&F grid: the inverse transform.
        arow, acol = np.mgrid[0:ny, 0:nx].astype(float)
        du, dv = (acol - cx) / self._diameter, (arow - cy) / self._diameter
        u, v = du * cos + dv * sin, -du * sin + dv * cos
        ff_col, ff_row = sx * u * n + (n - 1) / 2, sy * v * n + (n - 1) / 2
        # The ring of actuators around the pupil, one pitch wide, follows its edge.
        to_dm = _bilinear_matrix(
            ff_row.ravel(), ff_col.ravel(), (n, n), reach=1.0 + n / self._diameter
        )
        return to_dm, from_dm

    def _open_hw(self) -> None:
        try:
            stream = MilkStream(self._path)
        except DriverError as exc:
            raise ActuatorError(f"milk actuator: {exc}") from None
        try:
            if stream.naxis != 2 or stream.dtype.kind != "f":
                raise ActuatorError(
                    f"{self._path}: a DM channel must be a 2-D float stream, it "
                    f"is {stream.naxis}-D {stream.dtype}"
                )
            if stream.n_semaphores and not semaphores_available():
                raise ActuatorError(
                    f"{self._path}: its readers wait on semaphores, which "
                    "cannot be posted here (no libc semaphores)"
                )
            self._to_dm, self._from_dm = self._registration(stream.shape)  # type: ignore[arg-type]
        except BaseException:
            stream.close()
            raise
        self._stream = stream
        self._log.info("milk DM channel opened", shape=stream.shape, dtype=str(stream.dtype))

    def _close_hw(self) -> None:
        if self._stream is not None:
            self._stream.close()
        self._stream = None

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        assert self._stream is not None and self._to_dm is not None and self._from_dm is not None
        stream = self._stream
        device = (self._to_dm @ command_rad.ravel() * self._units_per_rad).astype(stream.dtype)
        if not np.isfinite(device).all():
            raise ActuatorError(f"{self._path}: command overflows the channel's {stream.dtype}")
        applied = self._from_dm @ device.astype(np.float64) / self._units_per_rad
        return Conversion(
            device=device.reshape(stream.shape), applied_rad=applied.reshape(self.shape)
        )

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        assert self._stream is not None
        if self._stream.replaced():
            raise ActuatorError(f"{self._path} was re-created since it was opened: reopen")
        self._stream.write(device_command)
