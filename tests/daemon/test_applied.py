"""Applied-command tracking, driven with the headers the actuator node sends."""

from __future__ import annotations

import numpy as np

from ffloop.daemon.applied import AppliedTracker, Outcome, Pending, refusal

SHAPE = (4, 4)
S = 1_000_000_000


def report(command_id: int, timestamp_ns: int = S, **extra) -> dict:
    return {"kind": "applied", "command_id": command_id, "timestamp_ns": timestamp_ns, **extra}


def waiting_for(tracker: AppliedTracker, command_id: int, sent_ns: int = S) -> Pending:
    pending = Pending.without_step(command_id, iteration=1, now_ns=sent_ns, timeout_ns=S)
    tracker.pending = pending
    return pending


def test_a_report_makes_the_applied_state_fresh_and_says_when_it_settles():
    tracker = AppliedTracker(SHAPE)
    assert tracker.command_id is None and not tracker.fresh
    assert tracker.on_applied(report(0, 5 * S, settle_time_s=0.25)) is None  # nothing pending
    assert tracker.command_id == 0 and tracker.fresh
    assert tracker.usable_from_ns == 5 * S + S // 4


def test_the_report_of_the_pending_correction_confirms_it():
    tracker = AppliedTracker(SHAPE)
    pending = waiting_for(tracker, 7)
    assert tracker.on_applied(report(6)) is None  # another command: still waiting
    assert tracker.pending is pending
    assert tracker.on_applied(report(7)) is Outcome.CONFIRMED
    assert tracker.settled is pending and tracker.pending is None


def test_a_refusal_of_the_pending_correction_releases_it():
    tracker = AppliedTracker(SHAPE)
    pending = waiting_for(tracker, 7)
    header = report(6, refused_command_id=7, refused_reason="rejected")
    assert tracker.on_applied(header) is Outcome.REFUSED
    assert tracker.settled is pending and tracker.command_id == 6  # the device kept command 6
    assert refusal(header) == ("rejected", None)
    assert refusal(report(6, refused_reason="error", refused_error="bus fault")) == (
        "error",
        "bus fault",
    )
    assert refusal(report(6, refused_reason="nonsense", refused_error=3)) == ("unknown", None)


def test_an_unreported_correction_is_given_up_at_its_deadline():
    tracker = AppliedTracker(SHAPE)
    tracker.on_applied(report(0))
    pending = waiting_for(tracker, 1, sent_ns=10 * S)
    assert tracker.timed_out(11 * S - 1) is None
    assert tracker.timed_out(11 * S) is pending
    assert tracker.pending is None and not tracker.fresh  # the device's state is unknown now
    assert tracker.timed_out(12 * S) is None


def test_frames_before_the_send_or_the_settling_cannot_drive_a_step():
    tracker = AppliedTracker(SHAPE)
    assert tracker.unusable_before_ns(closed=True) == 0  # nothing known: nothing to skip
    tracker.on_applied(report(0, 5 * S, settle_time_s=1.0))
    assert tracker.unusable_before_ns(closed=True) == 6 * S
    assert tracker.unusable_before_ns(closed=False) == 0
    waiting_for(tracker, 1, sent_ns=7 * S)
    assert tracker.unusable_before_ns(closed=True) == 7 * S


def test_ids_follow_the_actuators_and_the_producer_is_the_correction_it_answers():
    tracker = AppliedTracker(SHAPE)
    correction = np.full(SHAPE, 0.5)
    assert tracker.record_sent(correction) == 1
    tracker.command[:] = 0.25  # the device's reproduction of it
    tracker.on_applied(report(1))
    np.testing.assert_array_equal(tracker.producer(), correction)
    # an applied state the worker did not command (a flat at id 40): sent back as it is
    tracker.command[:] = 0.0
    tracker.on_applied(report(40))
    assert tracker.producer() is tracker.command
    assert tracker.record_sent(correction) == 41
