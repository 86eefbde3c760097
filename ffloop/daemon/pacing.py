"""When the worker's loop thread may leave frames queued, and when it warms the path up.

Frames that cannot drive a step (the loop is not closed, or the last command is still
settling, so that every frame exposed until then is skipped by design) are left to queue in
the socket and taken together, at most ``FRAME_BATCH_MS`` later, when the command has settled,
or before half the ring's worth has come, instead of waking the loop for each one. Plain
arithmetic on the times the worker passes, so that tests drive it directly.
"""

from __future__ import annotations

__all__ = ["BATCH_LEAD_MS", "FRAME_BATCH_MS", "batch_wait_ms", "warm_up_due"]

# Frames that cannot be used are taken in batches at most this far apart (much less than the
# stall timeout; fewer than half the ring's capacity).
FRAME_BATCH_MS = 10
BATCH_LEAD_MS = 2  # a batch is taken this long before the first usable frame can come


def batch_wait_ms(
    now_ns: int,
    ring_capacity: int | None,
    frame_period_ns: int,
    usable: bool,
    usable_from_ns: int,
) -> int:
    """How long the loop may sleep with frames queued (<= 0: wake for each frame).

    ``ring_capacity`` is ``None`` before the first frame sized the ring; ``frame_period_ns`` is
    0 while the frame rate is not known; ``usable``: the loop is closed and the actuator ready,
    so that frames exposed from ``usable_from_ns`` on may drive a step."""
    if ring_capacity is None or frame_period_ns <= 0:
        return 0
    wait_ms = min(FRAME_BATCH_MS, ring_capacity * frame_period_ns // 2_000_000)
    if usable:
        # awake early enough to work through the batch before the first usable frame
        wait_ms = min(wait_ms, (usable_from_ns - now_ns) // 1_000_000 - BATCH_LEAD_MS)
    return wait_ms


def warm_up_due(now_ns: int, frame_period_ns: int, usable_from_ns: int, n_stack: int) -> bool:
    """Whether the next frame of a usable loop may bring a correction: then a warm-up goes
    down the correction path ahead of it (until a stack's worth of frames after settling)."""
    return frame_period_ns > 0 and now_ns < usable_from_ns + n_stack * frame_period_ns
