"""When the worker's loop leaves frames queued, and when it warms the correction path up."""

from __future__ import annotations

from ffloop.daemon.pacing import BATCH_LEAD_MS, FRAME_BATCH_MS, batch_wait_ms, warm_up_due

NOW = 10**12
MS = 1_000_000


def wait(*, period_us: int, usable: bool, settled_in_ms: float, capacity: int | None = 64) -> int:
    return batch_wait_ms(NOW, capacity, period_us * 1000, usable, NOW + round(settled_in_ms * MS))


def test_frames_that_cannot_be_used_are_taken_in_batches():
    # settling at 2 kHz: frames wait until shortly before the command has settled (the batch
    # lead, to work through them before the first usable frame)
    assert wait(period_us=500, usable=True, settled_in_ms=5.5) == 5 - BATCH_LEAD_MS
    assert wait(period_us=500, usable=True, settled_in_ms=2.5) <= 0
    # a long settling: at most FRAME_BATCH_MS, and never half the ring's worth
    assert wait(period_us=500, usable=True, settled_in_ms=500) == FRAME_BATCH_MS
    # open (or the actuator not ready): nothing to use, batches too
    assert wait(period_us=500, usable=False, settled_in_ms=-1) == FRAME_BATCH_MS
    # settled, or about to be: woken by each frame
    assert wait(period_us=500, usable=True, settled_in_ms=-1) <= 0
    assert wait(period_us=500, usable=True, settled_in_ms=0.5) <= 0
    # frame rate not known yet, or no ring yet: woken by each frame
    assert wait(period_us=0, usable=False, settled_in_ms=-1) <= 0
    assert wait(period_us=500, usable=False, settled_in_ms=-1, capacity=None) <= 0


def test_a_small_ring_bounds_the_batch():
    # 8 frames at 1 kHz: half the ring comes in 4 ms
    assert wait(period_us=1000, usable=False, settled_in_ms=-1, capacity=8) == 4
    # at 4 kHz half the ring comes in 1 ms: batches of at most 1 ms
    assert wait(period_us=250, usable=False, settled_in_ms=-1, capacity=8) == 1
    # at 10 kHz it would overflow within a millisecond: woken by each frame
    assert wait(period_us=100, usable=False, settled_in_ms=-1, capacity=8) <= 0


def due(*, period_us: int, settled_in_ms: float, n_stack: int = 1) -> bool:
    return warm_up_due(NOW, period_us * 1000, NOW + round(settled_in_ms * MS), n_stack)


def test_a_warm_up_goes_ahead_of_each_frame_that_may_bring_a_command():
    # about to settle, or settled less than a stack's worth of frames ago
    for settled_in_ms in (1.5, 0.5, -0.2):
        assert due(period_us=500, settled_in_ms=settled_in_ms)
    # a stack's worth of frames after: no command is on its way
    assert not due(period_us=500, settled_in_ms=-0.6)
    assert due(period_us=500, settled_in_ms=-0.6, n_stack=2)
    # the frame rate not known yet: nothing is due
    assert not due(period_us=0, settled_in_ms=0.5)
