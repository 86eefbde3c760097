"""SPHERE DTTS frames from an instrument-side gateway, over a ZeroMQ SUB socket.

The gateway publishes every DTTS frame as a three-part message (see ``docs/dtts-gateway.md``)::

    [b"dtts.frame", msgpack header, raw pixel bytes]

    header = {"v": 1, "frame_number": int, "timestamp_ns": int, "exposure_s": float,
              "dtype": "<u2" | "<f4" | ..., "shape": [ny, nx], "saturated": bool (optional)}

:class:`DttsStreamCamera` validates the header before touching the caller's buffer, then
receives the pixel bytes straight into it (``zmq.Socket.recv_into``, no intermediate frame).
Messages that do not match (bad msgpack, missing or mistyped fields, wrong version, shape, dtype
or size, frame numbers or timestamps going backwards) are dropped, counted per reason in
:attr:`DttsStreamCamera.rejected` and logged (the first of each reason at once, then at most one
summary per reason every ``log_interval_s``). Gaps in accepted frame numbers are counted in
:attr:`DttsStreamCamera.dropped`.

``FrameMeta.timestamp_ns`` is the gateway's timestamp. The exposure time is set on the instrument:
``exposure_s`` reports the last frame's and cannot be assigned. The stream rate is the
gateway's too; ``start(rate_hz)`` only checks ``rate_hz`` against ``max_rate_hz``. After a
gateway restart (frame numbers start again), ``stop()`` and ``start()`` the camera to resync.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np
import zmq
from pydantic import Field

from ffloop.bus import unique_map
from ffloop.drivers._validate import as_int, positive
from ffloop.drivers.camera import Camera, FrameMeta, saturation_flag
from ffloop.drivers.errors import CameraError, FrameTimeout
from ffloop.drivers.options import DriverOptions, Shape

__all__ = ["DTTS_TOPIC", "REJECT_REASONS", "WIRE_VERSION", "DttsStreamCamera"]

DTTS_TOPIC = b"dtts.frame"
WIRE_VERSION = 1
_MAX_HEADER_BYTES = 4096
_REQUIRED = ("frame_number", "timestamp_ns", "exposure_s", "dtype", "shape")
# Integers are signed 64-bit, as the frame ring and the bus hold them (msgpack also carries
# 2**63 to 2**64 - 1, which nothing downstream can store).
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
# Longer than any DIT the DTTS has; keeps exposure_s * 1e9 a 64-bit number downstream.
_MAX_EXPOSURE_S = 3600.0
# In the order of docs/dtts-gateway.md's table.
REJECT_REASONS = (
    "topic",
    "parts",
    "msgpack",
    "header",
    "version",
    "missing_field",
    "shape",
    "dtype",
    "size",
    "non_monotonic_frame_number",
    "non_monotonic_timestamp",
)


class DttsOptions(DriverOptions):
    """``dtts``: real DTTS frames from the instrument gateway's ZeroMQ stream."""

    endpoint: str = Field(pattern=r"^[a-z]+://.+")
    shape: Shape = (32, 32)
    dtype: str = "<u2"
    sampling_px_per_lod: float = Field(3.5, gt=0)
    wavelength_nm: float = Field(1536.0, gt=0)
    nominal_exposure_s: float = Field(1e-3, gt=0)
    max_rate_hz: float = Field(1000.0, gt=0)
    saturation_level: float | None = None
    rcvhwm: int = Field(64, ge=1)
    topic: str = Field(DTTS_TOPIC.decode(), min_length=1)  # sent as bytes
    log_interval_s: float = Field(10.0, gt=0)

    def driver_options(self) -> dict[str, Any]:
        options = super().driver_options()
        options["topic"] = self.topic.encode()
        return options


class _Reject(Exception):
    """A message failed validation; ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class DttsStreamCamera(Camera):
    """Subscriber to the DTTS gateway's frame stream.

    Parameters
    ----------
    endpoint : str
        ZeroMQ endpoint the gateway publishes on, e.g. ``"tcp://dtts-gw:5560"``.
    shape : (int, int)
        Expected frame shape ``(ny, nx)``; default 32x32.
    dtype : str
        Expected pixel dtype as sent, e.g. ``"<u2"`` or ``"<f4"``.
    sampling_px_per_lod, wavelength_nm : float
        DTTS sampling (3.5 px per lambda/D) and wavelength (1536 nm) by default.
    nominal_exposure_s : float
        Reported by ``exposure_s`` until the first frame arrives.
    max_rate_hz : float
        Highest stream rate expected from the gateway.
    saturation_level : float, optional
        ADU level flagged as saturated when a header has no ``saturated`` field.
    rcvhwm : int
        ZeroMQ receive high-water mark, in messages.
    topic : bytes
        First message part to subscribe to and require exactly.
    log_interval_s : float
        Minimum time between two rejection log lines of the same reason.
    context : zmq.Context, optional
        Context to use (needed for ``inproc://`` endpoints); default the global instance.
    """

    Options = DttsOptions

    def __init__(
        self,
        *,
        endpoint: str,
        shape: Sequence[int] = (32, 32),
        dtype: str = "<u2",
        sampling_px_per_lod: float = 3.5,
        wavelength_nm: float = 1536.0,
        nominal_exposure_s: float = 1e-3,
        max_rate_hz: float = 1000.0,
        saturation_level: float | None = None,
        rcvhwm: int = 64,
        topic: bytes = DTTS_TOPIC,
        log_interval_s: float = 10.0,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        super().__init__(sampling_px_per_lod=sampling_px_per_lod, wavelength_nm=wavelength_nm)
        if not isinstance(endpoint, str) or "://" not in endpoint:
            raise ValueError(f"endpoint must look like tcp://host:port, got {endpoint!r}")
        if len(shape) != 2:
            raise ValueError(f"shape must be (ny, nx), got {shape!r}")
        self._shape = (
            as_int("shape[0]", shape[0], minimum=1),
            as_int("shape[1]", shape[1], minimum=1),
        )
        self._wire_dtype = np.dtype(dtype)
        if self._wire_dtype.kind not in "uif" or self._wire_dtype.shape:
            raise ValueError(f"dtype must be an integer or float pixel type, got {dtype!r}")
        self._dtype = self._wire_dtype.newbyteorder("=")
        if self._dtype != self._wire_dtype:
            raise ValueError(
                f"dtype {dtype!r} is not in this host's byte order; the gateway must send "
                f"{self._dtype.str!r}"
            )
        self._endpoint = endpoint
        self._exposure_s = positive("nominal_exposure_s", nominal_exposure_s)
        self._max_rate_hz = positive("max_rate_hz", max_rate_hz)
        self._saturation_level = None if saturation_level is None else float(saturation_level)
        self._rcvhwm = as_int("rcvhwm", rcvhwm, minimum=1)
        if not isinstance(topic, bytes) or not topic:
            raise ValueError("topic must be non-empty bytes")
        self._topic = topic
        self._log_interval_ns = int(positive("log_interval_s", log_interval_s) * 1e9)
        self._context = context
        self._socket: zmq.Socket[Any] | None = None
        self._poller: zmq.Poller | None = None
        self._last_frame_number = -1
        self._last_timestamp_ns = -(2**63)
        self._discard = bytearray()
        self._rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self._dropped = 0
        self._last_log_ns: dict[str, int] = {}
        self._log = self._log.bind(endpoint=endpoint)

    # ------------------------------------------------------------------ properties
    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    @property
    def endpoint(self) -> str:
        return self._endpoint

    @property
    def rejected(self) -> dict[str, int]:
        """Rejected messages per reason since construction (a copy; every reason, 0 until
        seen)."""
        return dict(self._rejected)

    @property
    def dropped(self) -> int:
        """Frames missing between accepted frame numbers (the publisher or the link lost them)."""
        return self._dropped

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        if not hasattr(zmq.Socket, "recv_into"):
            raise CameraError(f"the dtts driver needs pyzmq >= 26.4, found {zmq.__version__}")
        context = self._context if self._context is not None else zmq.Context.instance()
        socket = context.socket(zmq.SUB)
        try:
            socket.setsockopt(zmq.LINGER, 0)
            socket.setsockopt(zmq.RCVHWM, self._rcvhwm)
            socket.connect(self._endpoint)
        except zmq.ZMQError as exc:
            socket.close(linger=0)
            raise CameraError(f"cannot connect to DTTS gateway {self._endpoint}: {exc}") from exc
        self._socket = socket
        self._poller = zmq.Poller()
        self._poller.register(socket, zmq.POLLIN)

    def _close_hw(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
        self._socket = None
        self._poller = None

    def _start_hw(self, rate_hz: float) -> None:
        assert self._socket is not None
        self._last_frame_number = -1
        self._last_timestamp_ns = -(2**63)
        self._socket.setsockopt(zmq.SUBSCRIBE, self._topic)

    def _stop_hw(self) -> None:
        assert self._socket is not None
        self._socket.setsockopt(zmq.UNSUBSCRIBE, self._topic)
        # Frames already queued belong to the old run: discard them.
        while self._socket.poll(0):
            self._socket.recv_into(self._discard)
            self._drain()

    def _get_exposure_s(self) -> float:
        return self._exposure_s

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        assert self._socket is not None and self._poller is not None
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = math.ceil(max(0.0, deadline - time.monotonic()) * 1000.0)
            try:
                ready = self._poller.poll(remaining_ms)
            except zmq.ZMQError as exc:
                raise CameraError(f"DTTS socket poll failed: {exc}") from exc
            if not ready:
                raise FrameTimeout(f"no DTTS frame from {self._endpoint} within {timeout_s} s")
            try:
                return self._receive(out)
            except _Reject as rejection:
                self._count_rejection(rejection)
            except zmq.ZMQError as exc:
                raise CameraError(f"DTTS socket receive failed: {exc}") from exc

    # ------------------------------------------------------------------ internals
    def _receive(self, out: np.ndarray) -> FrameMeta:
        socket = self._socket
        assert socket is not None
        topic = socket.recv()
        if topic != self._topic:
            self._drain()
            raise _Reject("topic", f"unexpected topic {topic[:64]!r}")
        if not socket.getsockopt(zmq.RCVMORE):
            raise _Reject("parts", "message has only a topic")
        raw_header = socket.recv()
        if not socket.getsockopt(zmq.RCVMORE):
            raise _Reject("parts", "message has no pixel part")
        try:
            header = self._parse_header(raw_header)
        except _Reject:
            self._drain()
            raise
        frame_number, timestamp_ns, exposure_s, saturated = header
        nbytes = socket.recv_into(out.data)
        if socket.getsockopt(zmq.RCVMORE):
            self._drain()
            raise _Reject("parts", "message has more than three parts")
        if nbytes != out.nbytes:
            raise _Reject("size", f"pixel part has {nbytes} bytes, expected {out.nbytes}")
        if frame_number <= self._last_frame_number:
            raise _Reject(
                "non_monotonic_frame_number",
                f"frame_number {frame_number} after {self._last_frame_number} "
                "(gateway restarted? stop() and start() the camera to resync)",
            )
        if timestamp_ns < self._last_timestamp_ns:
            raise _Reject(
                "non_monotonic_timestamp",
                f"timestamp_ns {timestamp_ns} before previous {self._last_timestamp_ns}",
            )
        if self._last_frame_number >= 0:
            self._dropped += frame_number - self._last_frame_number - 1
        self._last_frame_number = frame_number
        self._last_timestamp_ns = timestamp_ns
        self._exposure_s = exposure_s
        if saturated is None:
            saturated = saturation_flag(out, self._saturation_level)
        return FrameMeta(
            frame_number=frame_number,
            timestamp_ns=timestamp_ns,
            exposure_s=exposure_s,
            saturated=saturated,
            command_id=-1,
        )

    def _parse_header(self, raw: bytes) -> tuple[int, int, float, bool | None]:
        if len(raw) > _MAX_HEADER_BYTES:
            raise _Reject("msgpack", f"header of {len(raw)} bytes exceeds {_MAX_HEADER_BYTES}")
        try:
            header = msgpack.unpackb(
                raw, raw=False, strict_map_key=True, object_pairs_hook=unique_map
            )
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise _Reject("msgpack", f"header is not valid msgpack: {exc}") from None
        if not isinstance(header, dict):
            raise _Reject("header", f"header is a {type(header).__name__}, not a map")
        version = header.get("v")
        if type(version) is not int or version != WIRE_VERSION:  # 1.0 and True are not 1
            raise _Reject("version", f"header version {version!r}, expected {WIRE_VERSION}")
        missing = [key for key in _REQUIRED if key not in header]
        if missing:
            raise _Reject("missing_field", f"header lacks {', '.join(missing)}")
        frame_number = header["frame_number"]
        timestamp_ns = header["timestamp_ns"]
        exposure_s = header["exposure_s"]
        if not _is_int(frame_number) or not 0 <= frame_number <= _INT64_MAX:
            raise _Reject(
                "header", f"frame_number must be an int, 0 to 2**63 - 1, got {frame_number!r}"
            )
        if not _is_int(timestamp_ns) or not _INT64_MIN <= timestamp_ns <= _INT64_MAX:
            raise _Reject(
                "header", f"timestamp_ns must be a 64-bit signed int, got {timestamp_ns!r}"
            )
        if (
            isinstance(exposure_s, bool)
            or not isinstance(exposure_s, (int, float))
            or not 0 < exposure_s <= _MAX_EXPOSURE_S
        ):
            raise _Reject(
                "header",
                f"exposure_s must be a number, 0 < exposure_s <= {_MAX_EXPOSURE_S}, "
                f"got {exposure_s!r}",
            )
        shape = header["shape"]
        if (
            not isinstance(shape, list)
            or len(shape) != 2
            or not all(_is_int(n) for n in shape)
            or tuple(shape) != self._shape
        ):
            raise _Reject("shape", f"shape {shape!r}, expected {list(self._shape)}")
        dtype = header["dtype"]
        try:
            wire_dtype = np.dtype(dtype) if isinstance(dtype, str) else None
        except (TypeError, ValueError):
            wire_dtype = None
        if wire_dtype is None or wire_dtype != self._wire_dtype:
            raise _Reject("dtype", f"dtype {dtype!r}, expected {self._wire_dtype.str!r}")
        saturated = header.get("saturated")
        if saturated is not None and not isinstance(saturated, bool):
            raise _Reject("header", f"saturated must be a bool, got {saturated!r}")
        return frame_number, timestamp_ns, float(exposure_s), saturated

    def _drain(self) -> None:
        """Discard the remaining parts of the current message."""
        socket = self._socket
        assert socket is not None
        while socket.getsockopt(zmq.RCVMORE):
            socket.recv_into(self._discard)

    def _count_rejection(self, rejection: _Reject) -> None:
        reason = rejection.reason
        count = self._rejected.get(reason, 0) + 1
        self._rejected[reason] = count
        now = time.monotonic_ns()
        last = self._last_log_ns.get(reason)
        if last is None or now - last >= self._log_interval_ns:
            self._last_log_ns[reason] = now
            self._log.warning(
                "dtts frame rejected", reason=reason, detail=rejection.detail, count=count
            )


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
