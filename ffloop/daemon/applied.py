"""What the actuator node holds, and the correction the worker waits to hear about.

The actuator node reports every command it applied (or refused) on ``applied``. The worker
keeps the last report's array (the real diversity of the next step: the device's
reproduction, clipping and quantisation included) and waits for the report of each
correction it sent before it uses another frame. Apart from ``receive``, which takes a report
off the socket, this is plain bookkeeping on the headers (tests drive ``on_applied``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import zmq

from ffloop import bus

__all__ = ["REFUSED_REASONS", "AppliedTracker", "Outcome", "Pending", "refusal"]

# refused_reason of an ``applied`` message (the actuator node's); "error" is a driver failure.
REFUSED_REASONS = ("stale", "shape", "rejected", "error", "unknown")


@dataclass
class Pending:
    """A correction sent and not yet reported, with what its metrics will say."""

    command_id: int
    iteration: int
    frame_host_ns: int
    frame_taken_ns: int  # the loop took the step's last frame from the ring
    step_done_ns: int
    sent_ns: int
    step_us: float
    stack_us: float
    strehl_estimate: float
    residual_estimate_rad: float
    cutoff_px: float
    first_frame_number: int
    last_frame_number: int
    deadline_ns: int
    applied_command_id: int = -1  # the step's diversity: the command its frames were exposed under
    metrics: bool = True  # False for a reset or a loaded reference: no step behind it

    @classmethod
    def without_step(cls, command_id: int, iteration: int, now_ns: int, timeout_ns: int) -> Pending:
        """A command no step made (a reset, a reference, a restore): no metrics for it."""
        nan = float("nan")
        return cls(
            command_id=command_id,
            iteration=iteration,
            frame_host_ns=now_ns,
            frame_taken_ns=now_ns,
            step_done_ns=now_ns,
            sent_ns=now_ns,
            step_us=0.0,
            stack_us=0.0,
            strehl_estimate=nan,
            residual_estimate_rad=nan,
            cutoff_px=nan,
            first_frame_number=-1,
            last_frame_number=-1,
            deadline_ns=now_ns + timeout_ns,
            metrics=False,
        )


class Outcome(Enum):
    """What an ``applied`` report says of the pending correction."""

    CONFIRMED = "confirmed"
    REFUSED = "refused"


class AppliedTracker:
    """The applied command, the last correction sent, and the one awaited.

    Parameters
    ----------
    command_shape : tuple of int
        Shape of the commands.
    """

    def __init__(self, command_shape: tuple[int, int]) -> None:
        # Written in place by the receive (``bus.recv_into``): the array of the last report.
        self.command = np.zeros(command_shape)
        self.command_id: int | None = None  # None: nothing heard from the actuator yet
        self.header: Mapping[str, Any] | None = None  # of the last applied message
        self.usable_from_ns = 0  # frames exposed from then on show the applied command settled
        self.fresh = False  # what the actuator holds is known (False after a timeout)
        self.pending: Pending | None = None
        self.settled: Pending | None = None  # the pending the last report confirmed or refused
        # The last correction sent and its id: what the watchdog sends back to give the
        # device a state again. A device reproduces a correction, not its own reproduction
        # (SAXO's fit of a fit differs from the fit), so the applied array sent back would
        # not put back the state the best image was exposed under.
        self.sent = np.zeros(command_shape)
        self.sent_id: int | None = None
        self._last_id = 0

    def record_sent(self, correction: np.ndarray) -> int:
        """Keep ``correction``, about to be sent; returns its id (after any the actuator
        reported)."""
        self._last_id = max(self._last_id, self.command_id or 0) + 1
        np.copyto(self.sent, correction)
        self.sent_id = self._last_id
        return self._last_id

    def producer(self) -> np.ndarray:
        """What to send to put the applied state back on the device: the correction it
        answers, else (an applied state the worker did not command: a restore at start, a
        flat) the applied command itself."""
        return self.sent if self.command_id == self.sent_id else self.command

    def receive(self, sock: zmq.Socket, log: Any) -> Mapping[str, Any] | None:
        """Take one report off ``sock``, its array into ``command``; returns its header
        (``None``: nothing there, or not an ``applied`` report; a malformed one is logged)."""
        try:
            message = bus.recv_into(sock, self.command, zmq.NOBLOCK)
        except zmq.Again:
            return None
        except bus.MalformedMessage as exc:
            log.warning("malformed applied message", reason=exc.reason, error=str(exc))
            return None
        header = message.header
        return header if header["kind"] == bus.KIND_APPLIED else None

    def on_applied(self, header: Mapping[str, Any]) -> Outcome | None:
        """Take the header of a report whose array is in ``command``; returns what it says of
        the pending correction (which is then in ``settled``), ``None`` if nothing."""
        self.header = header
        self.command_id = header["command_id"]
        self.usable_from_ns = header["timestamp_ns"] + round(header.get("settle_time_s", 0.0) * 1e9)
        self.fresh = True
        pending = self.pending
        if pending is None:
            return None
        if header["command_id"] == pending.command_id:
            outcome = Outcome.CONFIRMED
        elif header.get("refused_command_id") == pending.command_id:
            outcome = Outcome.REFUSED
        else:
            return None
        self.settled = pending
        self.pending = None
        return outcome

    def timed_out(self, now_ns: int) -> Pending | None:
        """Give up the pending correction if its deadline passed; returns it then. What the
        actuator holds is unknown until it reports again (its heartbeat)."""
        pending = self.pending
        if pending is None or now_ns < pending.deadline_ns:
            return None
        self.pending = None
        self.fresh = False
        return pending

    def unusable_before_ns(self, closed: bool) -> int:
        """Frames exposed before this cannot drive a step, whatever comes: the loop is closed
        and waits for a command it sent (frames older than the send show an older command) or
        for one to settle (the gate would skip them)."""
        if not closed:
            return 0
        if self.pending is not None:
            return self.pending.sent_ns
        return self.usable_from_ns if self.fresh else 0


def refusal(header: Mapping[str, Any]) -> tuple[str, str | None]:
    """The counted reason of a refusal report, and the driver's error if it gave one."""
    reason = header.get("refused_reason")
    if reason not in REFUSED_REASONS:
        reason = "unknown"
    error = header.get("refused_error")
    return reason, error if isinstance(error, str) else None
