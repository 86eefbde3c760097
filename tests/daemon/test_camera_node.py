"""The camera node over inproc://: headers, zero-copy buffers, lost frames, rate changes."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import zmq
from daemon_helpers import PacedCamera
from polling import wait_until

from ffloop import bus
from ffloop.commands import CommandFailed, NoArgs, SetArgs
from ffloop.daemon.camera import CameraNode

_names = itertools.count()


def start(camera: PacedCamera, rate_hz: float = 200.0, **options):
    ctx = zmq.Context()
    endpoint = f"inproc://camera-test-{next(_names)}"
    camera.open()
    node = CameraNode(ctx, camera, publish=endpoint, frame_rate_hz=rate_hz, **options)
    node.start()
    return ctx, endpoint, node


def test_frames_go_out_with_their_header_and_pixels():
    ctx, endpoint, node = start(PacedCamera(shape=(8, 8), dtype=np.uint16))
    sub = bus.make_sub(ctx, endpoint, "frames.cam0", 100)
    try:
        assert sub.poll(3000)
        message = bus.recv(sub)
        header = message.header
        assert message.topic == "frames.cam0"
        assert header["kind"] == "frame" and header["exposure_s"] == 1e-3
        assert header["saturated"] is False and header["command_id"] == -1
        assert header["timestamp_ns"] <= header["host_ns"] <= time.monotonic_ns()
        frame = message.arrays[0]
        assert frame.dtype == np.uint16 and frame.shape == (8, 8)
        assert (frame == header["frame_number"]).all()
    finally:
        sub.close(linger=0)
        node.stop()
        ctx.destroy(linger=0)


def test_zero_copy_buffers_are_not_reused_while_zeromq_holds_them():
    # 100x100 float64 = 80 kB: above pyzmq's copy threshold, so sent by reference.
    camera = PacedCamera(shape=(100, 100))
    ctx, endpoint, node = start(camera, rate_hz=500.0, send_buffers=4)
    sub = bus.make_sub(ctx, endpoint, "frames.cam0", 1000)
    held = []
    try:
        while len(held) < 20:
            assert sub.poll(3000)
            held.append(bus.recv(sub))  # kept: ZeroMQ cannot release these buffers
        # Every held frame still shows its own number: none was overwritten in place.
        for message in held:
            assert (message.arrays[0] == message.header["frame_number"]).all()
        numbers = [m.header["frame_number"] for m in held]
        assert numbers == list(range(numbers[0], numbers[0] + 20))
        assert node.frames_copied >= 20 - 4 - 1  # the pool ran out: ZeroMQ copied the rest
        held.clear()
        copied = node.frames_copied
        wait_until(lambda: node.frames_published > numbers[-1] + 20, 3.0, "more frames")
        # Released buffers are reused: copies stop growing once nothing is held.
        for _ in range(20):
            bus.recv(sub)
        assert node.frames_copied - copied < 20
    finally:
        sub.close(linger=0)
        node.stop()
        ctx.destroy(linger=0)


def test_frames_the_driver_skipped_are_counted():
    ctx, _, node = start(PacedCamera(shape=(8, 8), gap_after=3, gap=5))
    try:
        wait_until(lambda: node.frames_published > 6, 3.0, "frames")
        assert node.handlers()["status"](NoArgs())["frames_missed"] == 5
    finally:
        node.stop()
        ctx.destroy(linger=0)


def test_a_camera_that_delivers_nothing_times_out_and_keeps_serving():
    camera = PacedCamera(shape=(8, 8))
    camera.block = True
    ctx, _, node = start(camera)
    try:
        wait_until(lambda: node.timeouts >= 1, 3.0, "a timeout")
        assert node.handlers()["get"](NoArgs())["frame_rate_hz"] == 200.0
    finally:
        node.stop()
        ctx.destroy(linger=0)


def test_set_frame_rate_restarts_the_camera_between_frames():
    camera = PacedCamera(shape=(8, 8), max_rate_hz=400.0)
    ctx, _, node = start(camera)
    set_ = node.handlers()["set"]
    try:
        reply = set_(SetArgs(frame_rate_hz=100.0))
        assert reply["frame_rate_hz"] == 100.0 and camera.rate_hz == 100.0
        with pytest.raises(CommandFailed, match="maximum 400"):
            set_(SetArgs(frame_rate_hz=1000.0))
        with pytest.raises(CommandFailed, match="frame_rate_hz only"):
            set_(SetArgs(gain=0.5))
        assert camera.rate_hz == 100.0
    finally:
        node.stop()
        ctx.destroy(linger=0)
