"""The control loop's states and the transitions between them, as plain logic.

``open`` (no corrections), ``closed`` (stepping) or ``paused`` (closed, holding the command).
No socket and no clock here: the caller passes the time, and each transition says whether it
happened, so that the worker does what it entails (drop a partial stack, restart F&F's
history, publish the event). A loop that closes always closes afresh: the corrector held
still, so no diversity links the next image to the last one.

A camera stall pauses a closed loop (``camera_stalled``) and frames coming back close it
again; a restarted camera process pauses it until the user says (``camera_restarted``); a
user's pause ends only with ``resume`` or ``start`` (docs/state.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

from ffloop.commands import CommandFailed

__all__ = ["FramesBack", "LoopState", "LoopStateMachine", "Stalled"]


class LoopState(Enum):
    """State of the control loop."""

    OPEN = "open"
    CLOSED = "closed"
    PAUSED = "paused"


@dataclass(frozen=True)
class Stalled:
    """No frame for the stall timeout: the loop paused."""

    silent_ns: int


@dataclass(frozen=True)
class FramesBack:
    """Frames came back after a stall: the loop closed again."""

    stalled_ns: int


class LoopStateMachine:
    """The loop's state, why it is paused or open, and the camera-stall watch.

    Parameters
    ----------
    closed : bool
        Start closed (``autostart``) instead of open.
    stall_timeout_ns : int
        No frame for this long with the loop closed pauses it (0: never).
    now_ns : int
        The time the loop is taken to have closed, if ``closed``.
    """

    def __init__(self, closed: bool, stall_timeout_ns: int, now_ns: int = 0) -> None:
        self.state = LoopState.CLOSED if closed else LoopState.OPEN
        self.paused_reason: str | None = None  # "user", "camera_stalled", "camera_restarted"
        self.opened_reason: str | None = None  # why the loop last opened
        self.stall_timeout_ns = stall_timeout_ns
        self.closed_ns = now_ns  # when the loop last closed: a stall is timed from here at most
        self.stalled_ns = 0

    def close_afresh(self, now_ns: int) -> None:
        self.state = LoopState.CLOSED
        self.paused_reason = None
        self.opened_reason = None
        self.closed_ns = now_ns

    def start(self, now_ns: int) -> bool:
        """``start``: close the loop unless it is closed; returns whether it closed."""
        if self.state is LoopState.CLOSED:
            return False
        self.close_afresh(now_ns)
        return True

    def stop(self) -> bool:
        """``stop``: open the loop unless it is open; returns whether it opened."""
        return self.state is not LoopState.OPEN and self.open("user")

    def open(self, reason: str) -> bool:
        """Open the loop for ``reason``; returns whether it was closed or paused (an open loop
        only takes the new reason, e.g. the watchdog's restore command failed too)."""
        was_open = self.state is LoopState.OPEN
        self.state = LoopState.OPEN
        self.paused_reason = None
        self.opened_reason = reason
        return not was_open

    def pause(self) -> bool:
        """``pause``: hold a closed loop, or take over a pause the loop made itself (it then no
        longer ends by itself); returns whether the loop was closed.

        Raises
        ------
        CommandFailed
            The loop is open, or already paused by the user.
        """
        if self.state is LoopState.PAUSED and self.paused_reason != "user":
            self.paused_reason = "user"
            return False
        if self.state is not LoopState.CLOSED:
            raise CommandFailed(f"the loop is {self.state.value}, not closed", "invalid_state")
        self.state = LoopState.PAUSED
        self.paused_reason = "user"
        return True

    def resume(self, now_ns: int) -> None:
        """``resume``: close a paused loop.

        Raises
        ------
        CommandFailed
            The loop is not paused.
        """
        if self.state is not LoopState.PAUSED:
            raise CommandFailed(f"the loop is {self.state.value}, not paused", "invalid_state")
        self.close_afresh(now_ns)

    def camera_restarted(self) -> bool:
        """A restarted camera process: pause a closed (or stall-paused) loop until the user
        says; returns whether the loop was closed or paused before."""
        if self.state is LoopState.OPEN or self.paused_reason == "user":
            return False
        self.state = LoopState.PAUSED
        self.paused_reason = "camera_restarted"
        return True

    def watch_frames(self, now_ns: int, last_frame_ns: int) -> Stalled | FramesBack | None:
        """Pause a closed loop that had no frame for the stall timeout; close it again when
        frames come back (not after a user's pause, nor after a camera restart).

        ``last_frame_ns`` is when the last frame came (0: none yet, which is no stall: status
        says ``waiting_for: frames``)."""
        if self.stall_timeout_ns <= 0 or last_frame_ns == 0:
            return None
        if self.state is LoopState.CLOSED:
            silent_ns = now_ns - max(last_frame_ns, self.closed_ns)
            if silent_ns < self.stall_timeout_ns:
                return None
            self.state = LoopState.PAUSED
            self.paused_reason = "camera_stalled"
            self.stalled_ns = now_ns
            return Stalled(silent_ns)
        if (
            self.state is LoopState.PAUSED
            and self.paused_reason == "camera_stalled"
            and last_frame_ns > self.stalled_ns
        ):
            self.close_afresh(now_ns)
            return FramesBack(now_ns - self.stalled_ns)
        return None

    def waiting_for(
        self, frames_seen: bool, actuator_ready: bool, applied_pending: bool
    ) -> str | None:
        """What the loop waits for (status ``waiting_for``), or ``None``."""
        if self.state is LoopState.PAUSED:
            # a stall ends with the frames; a hold only with the user's resume (or start)
            return "frames" if self.paused_reason == "camera_stalled" else "resume"
        if self.state is not LoopState.CLOSED:
            return None
        if not frames_seen:
            return "frames"
        if not actuator_ready:
            return "actuator"
        if applied_pending:
            return "applied"
        return None

    def status(self) -> dict[str, Any]:
        """``loop`` and the reason that goes with its state (the other one is ``None``)."""
        return {
            "loop": self.state.value,
            "paused_reason": self.paused_reason if self.state is LoopState.PAUSED else None,
            "opened_reason": self.opened_reason if self.state is LoopState.OPEN else None,
        }
