"""What the worker publishes beside its corrections: telemetry, decimated, and fault reports.

Frames and corrections go out decimated (``telemetry_frame_interval_s``,
``telemetry_correction_interval_s``); an ``applied`` report is republished decimated like the
corrections, but always when it answers the last correction published on telemetry, so that a
recording holds each recorded correction's outcome. Every message carries a per-topic ``seq``
(the node's counter). Called from the loop thread, which owns the publishing socket.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import zmq

from ffloop import bus
from ffloop.daemon.applied import AppliedTracker
from ffloop.daemon.receiver import FrameReceiver
from ffloop.daemon.worker_status import WorkerCounts

__all__ = ["FaultReports", "Reporter", "WorkerTelemetry", "count_reporter"]

# ReasonCounts.report's callback: (reason, new, total, first, detail)
Reporter = Callable[[str, int, int, bool, str], None]


class WorkerTelemetry:
    """Publish the worker's telemetry on the socket ``attach`` hands it.

    Parameters
    ----------
    next_seq : callable
        The node's ``seq`` of a topic (``Node._next_seq``).
    correction : numpy.ndarray
        The worker's correction buffer (what the encoders are checked against, once).
    frame_interval_ns, correction_interval_ns : int
        Least time between two decimated frames / corrections (0: every one).
    """

    def __init__(
        self,
        next_seq: Callable[[str], int],
        correction: np.ndarray,
        frame_interval_ns: int,
        correction_interval_ns: int,
    ) -> None:
        self.pub: zmq.Socket | None = None
        self._next_seq = next_seq
        self._frame_interval_ns = frame_interval_ns
        self._correction_interval_ns = correction_interval_ns
        self._encode_correction = bus.FrameEncoder(
            bus.TOPIC_TELEMETRY_CORRECTION, bus.KIND_CORRECTION, correction
        )
        self._encode_amplitude = bus.FrameEncoder(
            bus.TOPIC_TELEMETRY_AMPLITUDE, bus.KIND_AMPLITUDE, correction
        )
        self._frame: np.ndarray | None = None
        self._last_frame_ns = 0
        self._last_correction_ns = 0
        self._last_applied_ns = 0
        self._correction_id = -1  # the last correction published on telemetry

    def attach(self, pub: zmq.Socket) -> None:
        self.pub = pub

    def frame(self, slot: Any, iteration: int, now_ns: int) -> None:
        """A frame taken from the ring, unless one went out less than the interval ago."""
        interval = self._frame_interval_ns
        if interval != 0 and now_ns - self._last_frame_ns < interval:
            return
        self._last_frame_ns = now_ns
        if self._frame is None:
            self._frame = np.empty_like(slot.data)
        np.copyto(self._frame, slot.data)
        header = {
            "kind": bus.KIND_FRAME,
            "frame_number": slot.frame_number,
            "timestamp_ns": slot.timestamp_ns,
            "exposure_s": slot.exposure_s,
            "saturated": slot.saturated,
            "command_id": slot.command_id,
            "iteration": iteration,
            "seq": self._next_seq(bus.TOPIC_TELEMETRY_FRAME),
        }
        assert self.pub is not None
        self.pub.send_multipart(
            bus.encode(bus.TOPIC_TELEMETRY_FRAME, header, self._frame), copy=True
        )

    def correction(
        self,
        command_id: int,
        now_ns: int,
        iteration: int,
        correction: np.ndarray,
        engine: Any,
    ) -> None:
        """A correction just sent, unless one went out less than the interval ago; with it the
        engine's pupil amplitude estimate, if it keeps one (FF-GS; ``set algorithm`` swaps
        engines, so asked each time)."""
        interval = self._correction_interval_ns
        if interval != 0 and now_ns - self._last_correction_ns < interval:
            return
        self._last_correction_ns = now_ns
        self._correction_id = command_id
        header = {
            "kind": bus.KIND_CORRECTION,
            "command_id": command_id,
            "timestamp_ns": now_ns,
            "iteration": iteration,
            "seq": self._next_seq(bus.TOPIC_TELEMETRY_CORRECTION),
        }
        assert self.pub is not None
        # Copied by ZeroMQ: the next step rewrites the correction and the estimate.
        self.pub.send_multipart(self._encode_correction(header, correction), copy=True)
        amplitude = getattr(engine, "amplitude_estimate", None)
        if amplitude is None:
            return
        header = {
            "kind": bus.KIND_AMPLITUDE,
            "command_id": command_id,
            "timestamp_ns": now_ns,
            "iteration": iteration,
            "seq": self._next_seq(bus.TOPIC_TELEMETRY_AMPLITUDE),
        }
        self.pub.send_multipart(self._encode_amplitude(header, amplitude), copy=True)

    def applied(self, header: Mapping[str, Any], command: np.ndarray, force: bool = False) -> None:
        """Republish an ``applied`` report (its array is ``command``) on ``telemetry.applied``.
        ``force``: whatever the interval (the loop closes: the first step's diversity)."""
        now = time.monotonic_ns()
        interval = self._correction_interval_ns
        if (
            not force
            and interval != 0
            and now - self._last_applied_ns < interval
            and header["command_id"] != self._correction_id
        ):
            return
        self._last_applied_ns = now
        out = {k: v for k, v in header.items() if k not in ("v", "arrays", "seq")}
        out["seq"] = self._next_seq(bus.TOPIC_TELEMETRY_APPLIED)
        assert self.pub is not None
        # Copied by ZeroMQ: the array is overwritten by the next applied message.
        self.pub.send_multipart(bus.encode(bus.TOPIC_TELEMETRY_APPLIED, out, command), copy=True)

    def republish_applied(self, applied: AppliedTracker) -> None:
        """The applied state the next step starts from, whatever the interval (the loop just
        closed): a recording begun shortly before then has its first diversity too."""
        if applied.header is not None and self.pub is not None:
            header = {**applied.header, "iteration": -1, "reason": "republish"}
            self.applied(header, applied.command, force=True)

    def metrics(self, header: dict[str, Any]) -> None:
        """One iteration's metrics (``seq`` added here)."""
        header["seq"] = self._next_seq(bus.TOPIC_METRICS)
        assert self.pub is not None
        bus.send(self.pub, bus.TOPIC_METRICS, header)


def count_reporter(
    log: Any,
    event: Callable[..., None],
    name: str,
    message: str,
    by_reason: bool = True,
) -> Reporter:
    """A :meth:`ReasonCounts.report` callback: a warning and an event ``name`` per report
    (``by_reason``: both say the reason; a count of one reason says none)."""

    def report(reason: str, new: int, total: int, first: bool, detail: str) -> None:
        if by_reason:
            log.warning(message, reason=reason, count=new, total=total, last=detail)
            event(name, reason=reason, count=new, total=total, first=first, detail=detail)
        else:
            log.warning(message, count=new, total=total)
            event(name, count=new, total=total, first=first, detail=detail)

    return report


class FaultReports:
    """Rate-limited log lines and events for what was refused (counted on any thread), and
    the camera's numbering starting again: reported by the loop thread, once per pass."""

    def __init__(
        self, log: Any, event: Callable[..., None], receiver: FrameReceiver, counts: WorkerCounts
    ) -> None:
        self._log = log
        self._event = event
        self._receiver = receiver
        self._resets_seen = 0
        self._counts = (
            (receiver.rejected, count_reporter(log, event, "frames_rejected", "frames rejected")),
            (
                counts.steps_rejected_by,
                count_reporter(log, event, "steps_rejected", "steps rejected"),
            ),
            (
                counts.commands_refused_by,
                count_reporter(log, event, "corrections_refused", "corrections refused"),
            ),
            (
                counts.clipped,
                count_reporter(
                    log,
                    event,
                    "corrections_clipped",
                    "corrections clipped by the actuator limits",
                    by_reason=False,
                ),
            ),
        )

    def report(self) -> None:
        for counts, report in self._counts:
            counts.report(report)
        resets = self._receiver.frame_number_resets
        if resets != self._resets_seen:
            self._resets_seen = resets
            self._log.info("camera frame numbers started again", resets=resets)
            self._event("frame_numbers_restarted", resets=resets)
