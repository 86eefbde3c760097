"""The worker over ipc://: frames in from the camera's lane, corrections out down its own."""

from __future__ import annotations

import os
import shutil
import tempfile
import time

import numpy as np
import pytest
import zmq
from daemon_helpers import Subscriber
from polling import wait_until

from ffloop import bus, lane
from ffloop.commands import NoArgs
from ffloop.config import load_config
from ffloop.daemon.worker import Worker
from ffloop.ff.configure import ff_geometry, ff_settings
from ffloop.ff.engine import FastAndFurious
from ffloop.lane import LaneReceiver, LaneSender

CONFIG = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "mithic-sim.toml")


class LaneLoop:
    """A worker between a fake camera on a lane and a fake actuator node reading its lane."""

    def __init__(self, reference_dir) -> None:
        cfg = load_config(CONFIG, ["ff.pupil_px=24", "ff.n_zernike=10"])
        # short: a Unix socket's path is at most 107 bytes
        self.dir = tempfile.mkdtemp(prefix="ffl-")
        self.ctx = zmq.Context()
        self.camera = LaneSender(f"{self.dir}/frames.lane")
        self.applied_pub = bus.make_pub(self.ctx, f"ipc://{self.dir}/applied", 10000)
        engine = FastAndFurious(ff_geometry(cfg), ff_settings(cfg))
        self.worker = Worker(
            self.ctx,
            ff_geometry(cfg),
            ff_settings(cfg),
            frames=f"ipc://{self.dir}/frames",
            applied=f"ipc://{self.dir}/applied",
            publish=f"ipc://{self.dir}/worker",
            engine=engine,
            reference_dir=reference_dir,
            n_stack=1,
            applied_timeout_s=5.0,
            heartbeat_s=60.0,
            stall_timeout_s=60.0,
        )
        self.worker.start()
        self.telemetry = Subscriber(self.ctx, f"ipc://{self.dir}/worker", ["telemetry."])
        self.actuator: LaneReceiver | None = None
        n = self.worker.command_shape[0]
        self.zero = np.zeros((n, n))
        self.image = np.ascontiguousarray(engine.a2 * 1e4)
        self.frame_number = 0
        handlers = self.worker.handlers()
        self.start = lambda: handlers["start"](NoArgs())
        self.status = lambda: handlers["status"](NoArgs())

    def connect_actuator(self) -> None:
        self.actuator = LaneReceiver(f"{self.dir}/worker.lane")
        assert self.actuator.connected
        wait_until(
            lambda: self.worker.corrections.heard_by_actuator, 30.0, "the worker to accept the lane"
        )

    def frame(self, command_id: int = 0) -> None:
        self.camera.accept()
        now = time.monotonic_ns()
        header = {
            "kind": "frame",
            "frame_number": self.frame_number,
            "timestamp_ns": now,
            "exposure_s": 1e-3,
            "saturated": False,
            "command_id": command_id,
            "host_ns": now,
        }
        self.frame_number += 1
        self.camera.send_multipart(bus.encode("frames.cam0", header, self.image))

    def applied(self, command_id: int, array: np.ndarray) -> None:
        header = {
            "kind": "applied",
            "command_id": command_id,
            "timestamp_ns": time.monotonic_ns() - 10**9,
            "iteration": -1,
            "clipped": False,
            "settle_time_s": 0.0,
        }
        bus.send(self.applied_pub, "applied", header, array)

    def join(self) -> None:
        """Until the worker has a ring (a frame came down the lane) and the actuator's state."""

        def heard() -> bool:
            self.applied(0, self.zero)
            self.frame()
            return self.worker.applied.command_id == 0 and self.worker.ring is not None

        wait_until(heard, 30.0, "the worker to hear the camera's lane and the actuator")

    def correction(self, timeout_s: float = 3.0) -> bus.Message:
        assert self.actuator is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                message = bus.decode(self.actuator.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                time.sleep(0.001)
                continue
            if message.topic == bus.TOPIC_CORRECTION:
                return message
        raise AssertionError(f"no correction on the lane within {timeout_s} s")

    def close(self) -> None:
        self.worker.stop()
        if self.actuator is not None:
            self.actuator.close()
        self.telemetry.close()
        self.applied_pub.close(linger=0)
        self.camera.close()
        self.ctx.destroy(linger=0)
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def lanes(tmp_path):
    harness = LaneLoop(tmp_path)
    yield harness
    harness.close()


def test_frames_come_down_the_camera_lane_and_corrections_go_down_the_workers(lanes):
    lanes.connect_actuator()
    lanes.join()
    others = Subscriber(lanes.ctx, f"ipc://{lanes.dir}/worker", ["correction"])
    wait_until(
        lambda: b"correction" in lanes.worker.corrections.subscribed, 30.0, "the ZeroMQ subscriber"
    )
    lanes.start()
    lanes.frame()
    first = lanes.correction()
    assert first.header["command_id"] == 1
    # a subscriber that is not the actuator node still hears corrections on ZeroMQ
    assert others.recv_topic("correction", 3.0).header["command_id"] == 1
    others.close()
    status = lanes.status()
    assert status["lanes"]["frames"]["connected"] is True
    assert status["lanes"]["corrections"]["peers"] == 1
    assert lanes.camera.peers == 1 and lanes.camera.dropped == 0


def test_no_step_until_the_actuator_lane_connects_and_none_after_it_left(lanes):
    lanes.join()
    lanes.start()
    unused = lanes.worker.counts.frames_unused
    lanes.frame()
    wait_until(lambda: lanes.worker.counts.frames_unused > unused, 30.0, "the frame held back")
    assert lanes.worker.counts.commands_sent == 0
    assert lanes.status()["waiting_for"] == "actuator"
    lanes.connect_actuator()
    lanes.frame()
    assert lanes.correction().header["command_id"] == 1
    lanes.applied(1, lanes.zero)
    assert lanes.actuator is not None
    lanes.actuator.close()
    wait_until(
        lambda: not lanes.worker.corrections.heard_by_actuator,
        3 * lane.TEND_S + 30.0,
        "the worker to see the lane's receiver gone",
    )
    assert lanes.status()["waiting_for"] == "actuator"
    assert lanes.status()["lanes"]["corrections"]["peers_lost"] == 1


def test_the_worker_takes_frames_again_from_a_restarted_camera(lanes):
    lanes.connect_actuator()
    lanes.join()
    lanes.camera.close()
    lanes.camera = LaneSender(f"{lanes.dir}/frames.lane")

    def reconnected() -> bool:
        lanes.camera.accept()
        return lanes.status()["lanes"]["frames"]["connects"] == 2

    wait_until(reconnected, 30.0, "the worker to connect to the restarted camera")
    assert lanes.status()["lanes"]["frames"]["disconnects"] == 1
    received = lanes.worker.frames_received
    lanes.frame()
    wait_until(lambda: lanes.worker.frames_received == received + 1, 30.0, "its frame")
