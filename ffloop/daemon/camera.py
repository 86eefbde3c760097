"""The camera node: reads frames from a camera driver and publishes them.

Each frame is one multipart message on ``frames.<camera>``: a msgpack header and the frame's
own buffer. The driver fills one buffer of a small preallocated pool in place and ZeroMQ sends
that buffer by reference, so there is no copy in between. A buffer is reused only once ZeroMQ
has released it (its ``MessageTracker`` is done); if a slow subscriber still holds every
buffer, the frame is read into a spare buffer and handed to ZeroMQ to copy, and counted in
``frames_copied``. Frames below ``zmq.COPY_THRESHOLD`` (64 KiB) are copied by pyzmq anyway,
which is cheaper than tracking them.

When the endpoint is ``ipc://PATH`` the frames also go down a lane (:mod:`ffloop.lane`,
``PATH.lane``) to the worker, in one kernel hop instead of ZeroMQ's three thread wake-ups; the
worker then takes them from there, and other subscribers from ZeroMQ.

Besides the driver's ``timestamp_ns``, the header carries ``host_ns``: the host's monotonic
clock when the frame came out of the driver. The worker compares it with the actuator's
applied timestamps (same host, same clock) to skip frames exposed while a command settles.
It also carries ``camera_boot_id``, drawn at random when the node is made, and ``camera_run``,
+1 at each start of the driver: a driver's frame numbers may start again at each start, and a
new process's do, so the worker tells a new numbering, and a restarted camera process, from
the header rather than from the numbers.

On the simulated bench the node also reports the bench's true Strehl ratio (``telemetry.bench``
after each new command, at most every ``control.bench_interval_s``, and in ``status``). Each
computation takes milliseconds on the bench's grid: a thread of its own does it, from a copy
of the bench's state taken under the bench's lock in tens of microseconds, once per new
command on the frames (at most every ``bench_interval_s``) and at least every
``TRUTH_REFRESH_S``. The frame loop only publishes the latest value; ``status``, whose thread
can wait, asks for a truth taken after the request (``TRUTH_STATUS_WAIT_S`` at most, else the
latest) and says how old it is (``bench_age_s``). Neither holds up the frames.
"""

from __future__ import annotations

import contextlib
import secrets
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import zmq

from ffloop import bus, params
from ffloop.commands import CommandFailed, Handler, NoArgs, SetArgs
from ffloop.daemon.node import Node
from ffloop.drivers.camera import Camera
from ffloop.drivers.errors import CameraError, EndOfData, FrameTimeout
from ffloop.lane import LaneSender, lane_path

__all__ = ["CameraNode"]

READ_TIMEOUT_S = 0.25  # bounds how long a command or a stop waits for the next frame
ERROR_BACKOFF_S = (0.5, 1.0, 2.0, 5.0)
TRUTH_REFRESH_S = 0.5  # the truth is recomputed at least this often
# status waits this long at most for a truth newer than its request (one computation is a
# few ms), then serves the latest: a slow computation must not hold up the command thread
TRUTH_STATUS_WAIT_S = 0.05


class CameraNode(Node):
    """Drive one camera and publish its frames.

    Parameters
    ----------
    ctx : zmq.Context
        Context of the node's sockets.
    camera : ffloop.drivers.camera.Camera
        An opened camera; the node starts and stops it.
    publish : str
        Endpoint the node's PUB socket binds (frames and camera telemetry).
    camera_name : str
        Frames go out on ``frames.<camera_name>``.
    frame_rate_hz : float
        Rate the camera is started at.
    hwm : int
        Send high-water mark of the PUB socket.
    send_buffers : int
        Size of the zero-copy buffer pool.
    bench : ffloop.drivers.sim.shared.SimulatedBench, optional
        The simulated bench the camera images, for the true Strehl ratio.
    bench_interval_s : float
        Least time between two ``telemetry.bench`` messages.
    **kwargs
        Passed to :class:`~ffloop.daemon.node.Node`.
    """

    name = "camera"

    def __init__(
        self,
        ctx: zmq.Context,
        camera: Camera,
        *,
        publish: str,
        camera_name: str = "cam0",
        frame_rate_hz: float,
        hwm: int = 1000,
        send_buffers: int = 8,
        bench: Any = None,
        bench_interval_s: float = 0.1,
        **kwargs: Any,
    ) -> None:
        super().__init__(ctx, **kwargs)
        self.camera = camera
        self.topic = bus.frames_topic(camera_name)
        self._publish_endpoint = publish
        self._hwm = hwm
        self.frame_rate_hz = float(frame_rate_hz)
        self.bench = bench
        self._bench_interval_ns = round(bench_interval_s * 1e9)
        shape, dtype = camera.shape, camera.dtype
        self._buffers = [np.zeros(shape, dtype) for _ in range(send_buffers)]
        self._trackers: list[zmq.MessageTracker | None] = [None] * send_buffers
        self._spare = np.zeros(shape, dtype)
        self._small = self._spare.nbytes < zmq.COPY_THRESHOLD
        self._encode = bus.FrameEncoder(self.topic, bus.KIND_FRAME, self._spare)
        self._next_buffer = 0
        self._pub: zmq.Socket | None = None
        self._lane: LaneSender | None = None
        self._send_part = zmq.backend.Socket.send  # below the per-call checks of pyzmq's sugar
        self._bench_command_id: int | None = None  # of the last telemetry.bench sent
        self._frames_command_id: int | None = None  # on the last frame
        self._truth: Any = (
            None  # ffloop.drivers.sim.shared.BenchTruth, replaced whole by _truth_loop
        )
        self._truth_wanted = threading.Event()
        self._truth_updated = threading.Condition()
        self._truth_asked = threading.Event()  # by status: skip the bench_interval_s pause
        self._truth_stop = threading.Event()
        self._truth_thread: threading.Thread | None = None
        self._bench_sent_ns = 0
        self._errors_in_row = 0
        self._retry_at_ns = 0
        self._ended = False
        self.frames_published = 0
        self.frames_copied = 0
        self.frames_missed = 0
        self.timeouts = 0
        self.errors = 0
        self.last_frame_number = -1
        self.last_error: str | None = None
        self.boot_id = secrets.randbits(62)  # a positive int64: this process's frames
        self.run = 0  # +1 at each start of the driver

    # -- loop -------------------------------------------------------------------------------

    def _setup(self) -> None:
        self._pub = bus.make_pub(self.ctx, self._publish_endpoint, self._hwm)
        try:
            lane = lane_path(self._publish_endpoint)
            if lane is not None:
                self._lane = LaneSender(lane)
            if self.bench is not None:
                # The simulated camera warms the bench up itself when it starts (_start_hw).
                truth = self._truth = self.bench.truth()
                self.log.info(
                    "simulated bench",
                    true_strehl=round(truth.true_strehl, 4),
                    rms_nm=round(truth.rms_nm, 2),
                )
            self._start_camera(self.frame_rate_hz)
        except BaseException:
            if self._lane is not None:
                self._lane.close()
            self._pub.close(linger=0)
            raise
        if self.bench is not None:
            self._truth_thread = threading.Thread(
                target=self._truth_loop, name=f"ffloop-{self.name}-truth", daemon=True
            )
            self._truth_thread.start()

    def _teardown(self) -> None:
        try:
            self._stop_truth()
            self.camera.stop()
        finally:
            if self._lane is not None:
                self._lane.close()
            if self._pub is not None:
                self._event("camera_stopped")
                self._pub.close()

    def _pass(self) -> None:
        self.mailbox.run_pending()
        self._summarise()
        if self._lane is not None:
            self._lane.tend(time.monotonic_ns())  # new receivers in, gone ones out
        if self._ended or time.monotonic_ns() < self._retry_at_ns:
            self._stopping.wait(READ_TIMEOUT_S)
            return
        if self._errors_in_row and not self.camera.is_running:
            self._restart()
            return
        index, buf = (-1, self._spare) if self._small else self._free_buffer()
        try:
            meta = self.camera.read_into(buf, READ_TIMEOUT_S)
        except FrameTimeout:
            self.timeouts += 1
            return
        except EndOfData as exc:
            self._ended = True
            self.last_error = str(exc)
            self.log.warning("camera has no more frames", error=str(exc))
            self._event("camera_ended", error=str(exc))
            return
        except CameraError as exc:
            self._camera_failed(exc)
            return
        host_ns = time.monotonic_ns()
        self._errors_in_row = 0
        header = {
            "kind": bus.KIND_FRAME,
            "frame_number": meta.frame_number,
            "timestamp_ns": meta.timestamp_ns,
            "exposure_s": meta.exposure_s,
            "saturated": meta.saturated,
            "command_id": meta.command_id,
            "host_ns": host_ns,
            "camera_boot_id": self.boot_id,
            "camera_run": self.run,
        }
        frames = self._encode(header, buf)  # checked once, then packed per frame
        if self._lane is not None:
            self._lane.send_multipart(frames)  # first: it is the loop's path
        pub = self._pub
        assert pub is not None
        if self._small:
            # pyzmq copies parts below its threshold whatever we ask: say so, track nothing.
            # Part by part through the socket's own send: send_multipart's checks and the
            # wrappers are most of the cost of three small parts, paid at every frame.
            send, last = self._send_part, len(frames) - 1
            for part in frames[:last]:
                send(pub, part, zmq.SNDMORE)
            send(pub, frames[last], 0)
        elif index < 0:
            # Every pool buffer is still held by ZeroMQ (a slow subscriber): ZeroMQ copies.
            pub.send_multipart(frames, copy=True)
            self.frames_copied += 1
        else:
            self._trackers[index] = pub.send_multipart(frames, copy=False, track=True)
        self.frames_published += 1
        if self.last_frame_number >= 0 and meta.frame_number > self.last_frame_number + 1:
            # Frames the driver never delivered (a late read, a stall): lost before the bus.
            self.frames_missed += meta.frame_number - self.last_frame_number - 1
        self.last_frame_number = meta.frame_number
        if self.bench is not None:
            self._bench_telemetry(meta.command_id)

    def _free_buffer(self) -> tuple[int, np.ndarray]:
        if self._small:
            return -1, self._spare
        n = len(self._buffers)
        for _ in range(n):
            index = self._next_buffer
            self._next_buffer = (index + 1) % n
            tracker = self._trackers[index]
            if tracker is None or tracker.done:
                self._trackers[index] = None
                return index, self._buffers[index]
        return -1, self._spare

    def _camera_failed(self, exc: CameraError) -> None:
        self.errors += 1
        self.last_error = str(exc)
        delay = ERROR_BACKOFF_S[min(self._errors_in_row, len(ERROR_BACKOFF_S) - 1)]
        self._errors_in_row += 1
        self._retry_at_ns = time.monotonic_ns() + round(delay * 1e9)
        self.log.error("camera error", error=str(exc), retry_in_s=delay)
        self._event("camera_error", error=str(exc), retry_in_s=delay)
        with contextlib.suppress(CameraError):  # already failing: the restart is what counts
            self.camera.stop()

    def _start_camera(self, rate_hz: float) -> None:
        self.camera.start(rate_hz)
        self.run += 1  # the driver may number its frames afresh

    def _restart(self) -> None:
        try:
            self._start_camera(self.frame_rate_hz)
        except CameraError as exc:
            self._camera_failed(exc)
        else:
            self.log.info("camera restarted", frame_rate_hz=self.frame_rate_hz)
            self._event("camera_restarted", frame_rate_hz=self.frame_rate_hz)

    def _bench_telemetry(self, command_id: int) -> None:
        """Per frame: ask for the truth of a new command, publish a new truth once."""
        if command_id != self._frames_command_id:
            self._frames_command_id = command_id
            self._truth_wanted.set()
        truth = self._truth
        if truth.command_id == self._bench_command_id:
            return
        now = time.monotonic_ns()
        if now - self._bench_sent_ns < self._bench_interval_ns:
            return
        self._bench_command_id = truth.command_id
        self._bench_sent_ns = now
        header = {
            "kind": bus.KIND_BENCH,
            "timestamp_ns": truth.at_ns,
            "seq": self._next_seq(bus.TOPIC_BENCH),
            "true_strehl": truth.true_strehl,
            "rms_nm": truth.rms_nm,
            "command_id": truth.command_id,
        }
        assert self._pub is not None
        bus.send(self._pub, bus.TOPIC_BENCH, header)

    def _truth_loop(self) -> None:
        """The truth thread: recompute when a frame shows a new command (at most every
        ``bench_interval_s``), when ``status`` asks, or when the value is ``TRUTH_REFRESH_S``
        old."""
        sim, stop, wanted = self.bench, self._truth_stop, self._truth_wanted
        interval_s = self._bench_interval_ns / 1e9
        while not stop.is_set():
            wanted.wait(TRUTH_REFRESH_S)
            wanted.clear()
            if stop.is_set():
                return
            self._truth_asked.clear()
            try:
                # No settling here: the camera commits each command as its frames' exposures
                # start; committing it earlier would put it on a late frame exposed before.
                truth = sim.truth(settle=not self.camera.is_running)
            except Exception:
                self.log.exception("bench truth failed")
            else:
                with self._truth_updated:
                    self._truth = truth
                    self._truth_updated.notify_all()
            self._truth_asked.wait(interval_s)  # telemetry's rate limit; status need not wait

    def _fresh_truth(self) -> Any:
        """A truth taken after this call, from the truth thread (computing it here would
        stall the frames): the latest one if none comes within ``TRUTH_STATUS_WAIT_S``."""
        asked_ns = time.monotonic_ns()
        if self._truth_thread is not None:
            self._truth_asked.set()
            self._truth_wanted.set()
            with self._truth_updated:
                self._truth_updated.wait_for(
                    lambda: self._truth is not None and self._truth.at_ns >= asked_ns,
                    TRUTH_STATUS_WAIT_S,
                )
        return self._truth

    def _stop_truth(self) -> None:
        thread = self._truth_thread
        if thread is None:
            return
        self._truth_stop.set()
        self._truth_wanted.set()
        self._truth_asked.set()
        thread.join(5.0)
        self._truth_thread = None

    def _event(self, event: str, **fields: Any) -> None:
        self._send_event(self._pub, event, fields)

    def summary_fields(self) -> dict[str, Any]:
        return {
            "frames_published": self.frames_published,
            "frames_copied": self.frames_copied,
            "frames_missed": self.frames_missed,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "frame_rate_hz": self.frame_rate_hz,
            "last_frame_number": self.last_frame_number,
        }

    # -- commands ---------------------------------------------------------------------------

    def handlers(self) -> Mapping[str, Handler]:
        return {
            "status": self._status,
            "set": self._set,
            "get": self._get,
            "shutdown": self._shutdown,
        }

    def _status(self, args: NoArgs) -> dict[str, Any]:
        status = {
            **self.common_status(),
            "frames_published": self.frames_published,
            "frames_copied": self.frames_copied,
            "frames_missed": self.frames_missed,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "last_error": self.last_error,
            "last_frame_number": self.last_frame_number,
            "camera_boot_id": self.boot_id,
            "camera_run": self.run,
            "rejected": self.camera.rejected,  # by the driver, by reason
            "frame_rate_hz": self.frame_rate_hz,
            "streaming": self.camera.is_running and not self._ended,
            "shape": list(self.camera.shape),
            "dtype": self.camera.dtype.str,
            "lane": None if self._lane is None else self._lane.status(),
        }
        truth = self._fresh_truth() if self.bench is not None else None
        if truth is not None:
            status["true_strehl"] = truth.true_strehl
            status["rms_nm"] = truth.rms_nm
            status["bench_command_id"] = truth.command_id
            status["bench_age_s"] = round((time.monotonic_ns() - truth.at_ns) / 1e9, 3)
        return status

    def _get(self, args: NoArgs) -> dict[str, Any]:
        return {"frame_rate_hz": self.frame_rate_hz, "exposure_s": self.camera.exposure_s}

    def _set(self, args: SetArgs) -> dict[str, Any]:
        changes = args.changes()
        other = sorted(set(changes) - set(params.owned_by("camera", changes)))
        if other:
            mine = ", ".join(p.name for p in params.settable() if p.owner == "camera")
            raise CommandFailed(
                f"the camera node sets {mine} only, not {', '.join(other)}", "unsupported"
            )
        rate = changes["frame_rate_hz"]
        if rate > self.camera.max_rate_hz:
            raise CommandFailed(
                f"frame_rate_hz={rate} exceeds this camera's maximum {self.camera.max_rate_hz}",
                "invalid_args",
            )
        return self.mailbox.call(lambda: self._change_rate(rate), timeout_s=2.0)

    def _change_rate(self, rate: float) -> dict[str, Any]:
        try:
            self._start_camera(rate)
        except (CameraError, ValueError) as exc:
            raise CommandFailed(f"the camera refused frame_rate_hz={rate}: {exc}") from exc
        self.frame_rate_hz = float(rate)
        self._event("set", frame_rate_hz=self.frame_rate_hz)
        return {"frame_rate_hz": self.frame_rate_hz, "frame_number": self.last_frame_number}
