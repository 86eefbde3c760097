"""The camera node over inproc://: headers, zero-copy buffers, lost frames, rate changes."""

from __future__ import annotations

import itertools
import threading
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
        # who numbered it: this process (a random id) and the driver's first start
        assert header["camera_boot_id"] == node.boot_id > 0 and header["camera_run"] == 1
        frame = message.arrays[0]
        assert frame.dtype == np.uint16 and frame.shape == (8, 8)
        assert (frame == header["frame_number"]).all()
    finally:
        sub.close(linger=0)
        node.stop()
        ctx.destroy(linger=0)


def test_zero_copy_buffers_are_not_reused_while_zeromq_holds_them():
    # 100x100 float64 = 80 kB: above pyzmq's copy threshold, so sent by reference. 100 Hz
    # leaves the reader 40 ms (the pool of 4) to release each one on a busy machine.
    camera = PacedCamera(shape=(100, 100))
    ctx, endpoint, node = start(camera, rate_hz=100.0, send_buffers=4)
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
        # Released buffers are reused: once frames are dropped as they come, copies stop.
        # (Frames queued unread hold their buffers too, so the wait is for a run of frames
        # sent without a copy, not a count that depends on how fast this thread runs.)
        since = {"copied": node.frames_copied, "published": node.frames_published}

        def ten_sent_without_a_copy() -> bool:
            while sub.poll(0):
                bus.recv(sub)  # dropped at once: its buffer goes back to the pool
            copied, published = node.frames_copied, node.frames_published
            if copied != since["copied"]:
                since.update(copied=copied, published=published)
            return published - since["published"] >= 10

        wait_until(ten_sent_without_a_copy, 30.0, "ten frames sent from the pool", poll_s=0.005)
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


def start_on_a_simulated_bench(rate_hz: float = 200.0, bench_interval_s: float = 0.0):
    from ffloop.drivers.sim.bench import OpticalBench
    from ffloop.drivers.sim.benchspec import BenchSpec
    from ffloop.drivers.sim.cameras import SimHawaiiCamera
    from ffloop.drivers.sim.shared import SimulatedBench

    sim = SimulatedBench.of(OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="random", seed=3)))
    camera = SimHawaiiCamera(bench=sim, exposure_s=1.0 / rate_hz)
    ctx = zmq.Context()
    endpoint = f"inproc://camera-test-{next(_names)}"
    camera.open()
    node = CameraNode(
        ctx,
        camera,
        publish=endpoint,
        frame_rate_hz=rate_hz,
        bench=sim,
        bench_interval_s=bench_interval_s,
    )
    node.start()
    return ctx, endpoint, node, sim


def test_a_new_command_on_the_bench_reaches_telemetry_bench_and_status_with_its_truth():
    ctx, endpoint, node, sim = start_on_a_simulated_bench()
    sub = bus.make_sub(ctx, endpoint, bus.TOPIC_BENCH, 100)
    try:
        n = sim.bench.corrector.ff_px
        command = 0.2 * np.random.default_rng(0).standard_normal((n, n))
        time.sleep(0.2)  # the subscription is in place
        sim.schedule(7, time.monotonic_ns(), lambda: sim.bench.apply(command))

        def truth_of_7():
            while sub.poll(0):
                header = bus.recv(sub).header
                if header["command_id"] == 7:
                    return header
            return None

        header = wait_until(truth_of_7, 30.0, "telemetry.bench of command 7")
        with sim.lock:
            want_strehl, want_rms = sim.bench.true_strehl(), sim.bench.rms_nm()
        assert header["true_strehl"] == pytest.approx(want_strehl, rel=1e-12)
        assert header["rms_nm"] == pytest.approx(want_rms, rel=1e-12)
        assert header["timestamp_ns"] <= time.monotonic_ns()
        status = node.handlers()["status"](NoArgs())
        assert status["bench_command_id"] == 7 and status["true_strehl"] == header["true_strehl"]
        assert 0.0 <= status["bench_age_s"] < 1.0
    finally:
        sub.close(linger=0)
        node.stop()
        ctx.destroy(linger=0)


def test_a_slow_truth_computation_holds_up_neither_frames_nor_status(monkeypatch):
    ctx, _, node, sim = start_on_a_simulated_bench()
    computing = threading.Event()
    real_truth = sim.truth

    def slow_truth(**kwargs):
        computing.set()
        time.sleep(0.6)
        return real_truth(**kwargs)

    monkeypatch.setattr(sim, "truth", slow_truth)
    try:
        n = sim.bench.corrector.ff_px
        sim.schedule(1, time.monotonic_ns(), lambda: sim.bench.apply(np.zeros((n, n))))
        assert computing.wait(3.0)
        published = node.frames_published
        started = time.monotonic()
        status = node.handlers()["status"](NoArgs())
        assert time.monotonic() - started < 0.1  # served from the latest value
        assert status["bench_command_id"] == -1  # the new truth is not there yet
        time.sleep(0.4)
        assert node.frames_published - published >= 40  # 200 Hz: frames flowed meanwhile
    finally:
        node.stop()
        ctx.destroy(linger=0)


def test_status_gets_a_truth_taken_after_it_asked_whatever_the_telemetry_interval():
    # telemetry.bench at most every 30 s: status must not be held to that
    ctx, _, node, sim = start_on_a_simulated_bench(bench_interval_s=30.0)
    try:
        time.sleep(0.1)  # the first truth of the run is taken; the next waits 30 s for frames
        n = sim.bench.corrector.ff_px
        sim.schedule(5, time.monotonic_ns(), lambda: sim.bench.apply(np.zeros((n, n))))
        time.sleep(0.05)  # frames exposed under command 5
        asked = time.monotonic()
        status = node.handlers()["status"](NoArgs())
        assert status["bench_command_id"] == 5
        assert status["bench_age_s"] <= time.monotonic() - asked + 1e-3
    finally:
        node.stop()
        ctx.destroy(linger=0)
