"""The loop's states and transitions, driven directly: no worker, no socket, no clock."""

from __future__ import annotations

import pytest

from ffloop.commands import CommandFailed
from ffloop.daemon.loop_state import FramesBack, LoopState, LoopStateMachine, Stalled

S = 1_000_000_000
TIMEOUT = 2 * S


def closed(at_ns: int = 0) -> LoopStateMachine:
    return LoopStateMachine(closed=True, stall_timeout_ns=TIMEOUT, now_ns=at_ns)


def test_start_and_stop_change_the_state_once():
    loop = LoopStateMachine(closed=False, stall_timeout_ns=TIMEOUT)
    assert loop.state is LoopState.OPEN
    assert not loop.stop()  # already open: nothing to do
    assert loop.start(5 * S) and loop.state is LoopState.CLOSED and loop.closed_ns == 5 * S
    assert not loop.start(6 * S) and loop.closed_ns == 5 * S
    assert loop.stop() and loop.state is LoopState.OPEN and loop.opened_reason == "user"


def test_a_fault_opens_the_loop_and_an_open_loop_takes_only_the_new_reason():
    loop = closed()
    assert loop.open("diverged")
    assert loop.status() == {"loop": "open", "paused_reason": None, "opened_reason": "diverged"}
    assert not loop.open("actuator_error: the restore failed too")
    assert loop.opened_reason == "actuator_error: the restore failed too"
    assert loop.start(S) and loop.opened_reason is None


def test_only_a_closed_loop_pauses_and_only_a_paused_one_resumes():
    loop = LoopStateMachine(closed=False, stall_timeout_ns=TIMEOUT)
    with pytest.raises(CommandFailed, match="open, not closed") as not_closed:
        loop.pause()
    assert not_closed.value.type == "invalid_state"
    with pytest.raises(CommandFailed, match="open, not paused"):
        loop.resume(S)
    loop.start(S)
    assert loop.pause() and loop.status()["paused_reason"] == "user"
    with pytest.raises(CommandFailed, match="paused, not closed"):
        loop.pause()  # paused by the user already
    loop.resume(3 * S)
    assert loop.state is LoopState.CLOSED and loop.closed_ns == 3 * S
    assert loop.paused_reason is None


def test_a_stall_pauses_a_closed_loop_until_frames_come_back():
    loop = closed(at_ns=10 * S)
    assert loop.watch_frames(11 * S, last_frame_ns=0) is None  # no frame yet: no stall
    # silence is timed from the last frame or from the close, whichever came later
    assert loop.watch_frames(11 * S, last_frame_ns=5 * S) is None
    assert loop.watch_frames(12 * S, last_frame_ns=5 * S) == Stalled(silent_ns=2 * S)
    assert loop.status()["paused_reason"] == "camera_stalled" and loop.stalled_ns == 12 * S
    assert loop.waiting_for(True, True, False) == "frames"
    assert loop.watch_frames(13 * S, last_frame_ns=5 * S) is None  # still silent
    assert loop.watch_frames(14 * S, last_frame_ns=13 * S) == FramesBack(stalled_ns=2 * S)
    assert loop.state is LoopState.CLOSED and loop.closed_ns == 14 * S


def test_a_stall_timeout_of_zero_never_pauses():
    loop = LoopStateMachine(closed=True, stall_timeout_ns=0)
    assert loop.watch_frames(100 * S, last_frame_ns=S) is None
    assert loop.state is LoopState.CLOSED


def test_frames_back_do_not_end_a_users_pause_nor_a_camera_restart():
    loop = closed()
    loop.watch_frames(3 * S, last_frame_ns=S)
    assert not loop.pause()  # the user takes the stall's pause over: nothing more to drop
    assert loop.paused_reason == "user"
    assert loop.watch_frames(5 * S, last_frame_ns=4 * S) is None
    assert loop.waiting_for(True, True, False) == "resume"
    restarted = closed()
    assert restarted.camera_restarted()
    assert restarted.paused_reason == "camera_restarted"
    assert restarted.watch_frames(5 * S, last_frame_ns=4 * S) is None
    assert restarted.waiting_for(True, True, False) == "resume"


def test_a_camera_restart_leaves_an_open_loop_and_a_users_pause_alone():
    loop = LoopStateMachine(closed=False, stall_timeout_ns=TIMEOUT)
    assert not loop.camera_restarted() and loop.state is LoopState.OPEN
    loop.start(S)
    loop.pause()
    assert not loop.camera_restarted() and loop.paused_reason == "user"
    stalled = closed()
    stalled.watch_frames(3 * S, last_frame_ns=S)
    assert stalled.camera_restarted() and stalled.paused_reason == "camera_restarted"


def test_a_closed_loop_says_what_it_waits_for():
    loop = closed()
    assert loop.waiting_for(False, False, False) == "frames"
    assert loop.waiting_for(True, False, False) == "actuator"
    assert loop.waiting_for(True, True, True) == "applied"
    assert loop.waiting_for(True, True, False) is None
    loop.stop()
    assert loop.waiting_for(False, False, False) is None
