"""The worker's frame receiver, driven directly: what a drain takes and what it leaves."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import structlog
import zmq
from polling import wait_until

from ffloop import bus
from ffloop.daemon.receiver import FrameReceiver, readable

_names = itertools.count()


@pytest.fixture
def feed():
    ctx = zmq.Context()
    endpoint = f"inproc://receiver-test-{next(_names)}"
    pub = bus.make_pub(ctx, endpoint, 1000)
    sub = bus.make_sub(ctx, endpoint, "frames.cam0", 1000)
    receiver = FrameReceiver("frames.cam0", (8, 8), 16, "drop_oldest", structlog.get_logger())
    receiver.attach(sub)
    numbers = itertools.count()

    def send(exposure_start_ns: int) -> None:
        header = {
            "kind": "frame",
            "frame_number": next(numbers),
            "timestamp_ns": exposure_start_ns + 1_000_000,
            "exposure_s": 1e-3,
            "saturated": False,
            "command_id": 0,
            "host_ns": exposure_start_ns + 1_000_000,
        }
        bus.send(pub, "frames.cam0", header, np.full((8, 8), 100.0))

    send(0)  # sizes the ring
    wait_until(lambda: receiver.drain() == 0 and receiver.ring is not None, 2.0, "the ring")
    yield receiver, send, sub
    receiver.close()
    pub.close(linger=0)
    ctx.destroy(linger=0)


def test_a_drain_until_one_queued_leaves_the_frames_behind_it_on_the_socket(feed):
    receiver, send, sub = feed
    settled_ns = time.monotonic_ns()
    send(settled_ns - 10**6)  # exposed while the command settled: skipped, not queued
    send(settled_ns)  # usable
    send(settled_ns + 10**6)  # came while the first usable one was taken
    wait_until(lambda: readable(sub), 2.0, "the frames")
    time.sleep(0.05)  # all three in the socket's queue
    assert receiver.drain(None, settled_ns, until_queued=1) == 2  # the skipped one and one
    assert receiver.skipped == 1 and len(receiver.ring) == 1
    assert readable(sub)  # the third waits for the consumer
    assert receiver.drain(None, settled_ns, until_queued=1) == 1
    assert len(receiver.ring) == 2 and not readable(sub)


def test_a_drain_without_a_limit_takes_everything_waiting(feed):
    receiver, send, sub = feed
    for k in range(3):
        send(time.monotonic_ns() + k)
    time.sleep(0.05)
    assert receiver.drain() == 3 and len(receiver.ring) == 3 and not readable(sub)
