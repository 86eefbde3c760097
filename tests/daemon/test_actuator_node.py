"""The actuator node over inproc://: what it applies, what it refuses, what late joiners see."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from daemon_helpers import ClippingActuator, Subscriber
from polling import wait_until

from ffloop import bus
from ffloop.atomicfile import write_atomic
from ffloop.commands import NoArgs
from ffloop.daemon.actuator import ActuatorNode
from ffloop.daemon.actuator_state import ActuatorState
from ffloop.drivers.actuator import Actuator

_names = itertools.count()
N = 16


class Node:
    def __init__(self, device=None, **options) -> None:
        self.ctx = zmq.Context()
        name = f"inproc://actuator-test-{next(_names)}"
        self.device = device or ClippingActuator(n_pupil=N, settle_time_s=0.01)
        self.device.open()
        self.worker = bus.make_pub(self.ctx, f"{name}/worker", 100)
        self.node = ActuatorNode(
            self.ctx,
            self.device,
            publish=f"{name}/applied",
            corrections=f"{name}/worker",
            **{"heartbeat_s": 60.0, **options},
        )
        self.node.start()
        self.endpoint = f"{name}/applied"
        self.applied = Subscriber(self.ctx, self.endpoint, ["applied", "telemetry."])
        # The first message a subscriber gets is the current state (its welcome).
        self.welcome = self.applied.recv_topic("applied", 3.0)
        wait_until(self._connected, 3.0, "the node to hear the worker")

    def _connected(self) -> bool:
        # A stale correction (id -1) is refused and answered, proving the link is up.
        self.send(-1, np.zeros((N, N)))
        try:
            self.applied.recv_topic(
                "applied", 0.1, where=lambda m: "refused_command_id" in m.header
            )
        except AssertionError:
            return False
        return True

    def send(self, command_id: int, command: np.ndarray) -> None:
        header = {
            "kind": "correction",
            "command_id": command_id,
            "timestamp_ns": 0,
            "iteration": command_id,
        }
        bus.send(self.worker, "correction", header, np.ascontiguousarray(command, dtype=float))

    def next_applied(self, **match) -> bus.Message:
        return self.applied.recv_topic(
            "applied", 3.0, where=lambda m: all(m.header.get(k) == v for k, v in match.items())
        )

    def close(self) -> None:
        self.node.stop()
        self.applied.close()
        self.worker.close(linger=0)
        self.ctx.destroy(linger=0)


@pytest.fixture
def node():
    harness = Node()
    yield harness
    harness.close()


def test_publishes_what_the_device_holds_with_the_command_id(node):
    command = np.full((N, N), 0.5)
    command[0, 0] = 3.0  # beyond the 1 rad stroke: clipped by the driver
    node.send(7, command)
    applied = node.next_applied(command_id=7)
    header = applied.header
    assert header["reason"] == "correction" and header["clipped"] is True
    assert header["iteration"] == 7 and header["settle_time_s"] == 0.01
    assert header["timestamp_ns"] <= time.monotonic_ns()
    assert applied.arrays[0][0, 0] == 1.0 and applied.arrays[0][1, 1] == 0.5
    assert node.device.sent[-1] == 7
    assert node.node.commands_applied == 1 and node.node.commands_clipped == 1


def test_stale_and_malformed_corrections_are_refused_and_the_state_republished(node):
    node.send(5, np.full((N, N), 0.1))
    node.next_applied(command_id=5)
    node.send(5, np.full((N, N), 0.2))
    stale = node.next_applied(refused_command_id=5)
    assert stale.header["refused_reason"] == "stale" and stale.header["command_id"] == 5
    np.testing.assert_array_equal(stale.arrays[0], np.full((N, N), 0.1))
    node.send(6, np.zeros((N + 1, N + 1)))
    assert node.next_applied(refused_command_id=6).header["refused_reason"] == "shape"
    node.send(7, np.full((N, N), np.nan))
    assert node.next_applied(refused_command_id=7).header["refused_reason"] == "rejected"
    node.device.fail = True
    node.send(8, np.zeros((N, N)))
    assert node.next_applied(refused_command_id=8).header["refused_reason"] == "error"
    assert node.node.errors == 1 and node.device.current.command_id == 5


def test_a_warm_up_applies_and_answers_nothing(node):
    sent_before, malformed_before = list(node.device.sent), node.node.malformed
    for _ in range(2):
        bus.send(node.worker, bus.TOPIC_CORRECTION_WARM, {"kind": "warm"})
    # a warm-up's kind on the correction topic, or a correction on the warm-up topic: malformed
    bus.send(node.worker, bus.TOPIC_CORRECTION, {"kind": "warm"})
    header = {"kind": "correction", "command_id": 2, "timestamp_ns": 0, "iteration": 2}
    bus.send(node.worker, bus.TOPIC_CORRECTION_WARM, header, np.zeros((N, N)))
    node.send(3, np.full((N, N), 0.1))
    applied = node.applied.recv_topic("applied", 3.0)  # the first answer is the correction's
    assert applied.header["command_id"] == 3 and applied.header["reason"] == "correction"
    assert node.device.sent == [*sent_before, 3]
    assert node.node.warm_ups_received == 2 and node.node.malformed == malformed_before + 2
    assert node.node.handlers()["status"](NoArgs())["warm_ups_received"] == 2


def test_a_late_subscriber_gets_the_current_state_at_once(node):
    node.send(3, np.full((N, N), 0.25))
    node.next_applied(command_id=3)
    late = Subscriber(node.ctx, node.endpoint, "applied")
    try:
        started = time.monotonic()
        welcome = late.recv_topic("applied", 2.0)
        # heartbeat_s is 60: this came from the subscription, not from the timer.
        assert time.monotonic() - started < 1.0
        assert welcome.header["command_id"] == 3 and welcome.header["reason"] == "republish"
        np.testing.assert_array_equal(welcome.arrays[0], np.full((N, N), 0.25))
    finally:
        late.close()


def test_the_state_is_republished_periodically():
    harness = Node(heartbeat_s=0.05)
    try:
        beats = [harness.next_applied(reason="republish") for _ in range(3)]
        assert all(beat.header["command_id"] == -1 for beat in beats)
    finally:
        harness.close()


def test_flat_applies_zero_with_a_new_id(node):
    node.send(4, np.full((N, N), 0.3))
    node.next_applied(command_id=4)
    result = node.node.handlers()["flat"](NoArgs())
    assert result == {"command_id": 5}
    flat = node.next_applied(command_id=5)
    assert flat.header["reason"] == "flat" and not flat.arrays[0].any()
    status = node.node.handlers()["status"](NoArgs())
    assert status["command_id"] == 5 and status["command_peak_rad"] == 0.0


@pytest.mark.parametrize("on_exit", ["hold", "flat"])
def test_on_exit_holds_the_last_command_or_goes_flat(on_exit):
    harness = Node(on_exit=on_exit)
    try:
        harness.send(2, np.full((N, N), 0.4))
        harness.next_applied(command_id=2)
    finally:
        harness.close()
    held = harness.device.current.command_rad
    assert (held == 0.4).all() if on_exit == "hold" else not held.any()


# -- restarts: the state file ---------------------------------------------------------------


class RefusingActuator(ClippingActuator):
    """Refuses, rather than clips, commands beyond its 1 rad stroke."""

    def __init__(self) -> None:
        Actuator.__init__(self, n_pupil=N, stroke_rad=1.0, limit_policy="refuse")
        self.sent = []
        self.fail = False


def _saved(path, command, command_id=9, kind="ClippingActuator"):
    write_atomic(path, ActuatorState(command, command_id, kind).encode())


def _restore_report(harness):
    return harness.node.handlers()["status"](NoArgs())["state"]["restore"]


def test_the_last_command_is_saved_at_stop_and_restored_through_the_driver(tmp_path):
    path = tmp_path / "state.npz"
    first = Node(state_file=path)
    try:
        first.send(7, np.full((N, N), 0.5))
        first.next_applied(command_id=7)
    finally:
        first.close()
    assert ActuatorState.decode(path.read_bytes()).command_id == 7
    second = Node(state_file=path)  # a new process: a fresh device, opened flat
    try:
        assert second.device.sent[-1] == 7  # through the driver's apply, not around it
        np.testing.assert_array_equal(second.device.current.command_rad, np.full((N, N), 0.5))
        assert second.welcome.header["command_id"] == 7
        np.testing.assert_array_equal(second.welcome.arrays[0], np.full((N, N), 0.5))
        assert _restore_report(second)["outcome"] == "restored"
        second.send(7, np.zeros((N, N)))  # ids go on from the restored one
        assert second.next_applied(refused_command_id=7).header["refused_reason"] == "stale"
    finally:
        second.close()


def test_a_saved_command_beyond_the_limits_is_refused_not_clipped(tmp_path):
    # Issue 15, D3: +-1e6 rad was restored as "restored, clipped: true" (Strehl 0.87 -> 2e-5).
    # The device held what it was given within its stroke: a file beyond it is not its own.
    path = tmp_path / "state.npz"
    rng = np.random.default_rng(3)
    _saved(path, rng.choice([-1e6, 1e6], (N, N)))
    clipping = Node(state_file=path)  # limit_policy "clip": still refused
    try:
        report = _restore_report(clipping)
        assert report["outcome"] == "ignored" and "beyond the stroke" in report["reason"]
        assert not clipping.device.current.command_rad.any()  # flat, as opened
        assert clipping.device.sent == [-1]
        assert Path(report["set_aside_to"]).name == "state.npz.corrupt"
    finally:
        clipping.close()
    _saved(path, np.full((N, N), 0.75))  # within the stroke: restored as saved
    within = Node(state_file=path)
    try:
        assert (within.device.current.command_rad == 0.75).all()
        assert _restore_report(within)["outcome"] == "restored"
    finally:
        within.close()
    _saved(path, np.full((N, N), 3.0), kind="RefusingActuator")
    refusing = Node(RefusingActuator(), state_file=path)
    try:
        report = _restore_report(refusing)
        assert report["outcome"] == "ignored" and "beyond the stroke" in report["reason"]
        assert refusing.device.current.command_id == -1 and refusing.device.sent == [-1]
        assert not refusing.device.current.command_rad.any()  # flat, as opened
        assert Path(report["set_aside_to"]).name == "state.npz.corrupt"
    finally:
        refusing.close()


@pytest.mark.parametrize(
    ("write", "reason"),
    [
        (lambda p: p.write_bytes(b"not an npz"), "not a readable"),
        (lambda p: _saved(p, np.zeros((N + 2, N + 2))), "actuator, this one is"),
        (lambda p: _saved(p, np.zeros((N, N)), kind="sim-saxo"), "actuator.kind 'sim-saxo'"),
    ],
    ids=["corrupt", "other shape", "other kind"],
)
def test_an_unusable_state_file_is_reported_set_aside_and_the_node_starts_flat(
    tmp_path, write, reason
):
    path = tmp_path / "state.npz"
    write(path)
    kept = path.read_bytes()
    harness = Node(state_file=path)
    try:
        report = _restore_report(harness)
        assert report["outcome"] == "ignored" and reason in report["reason"]
        assert (tmp_path / "state.npz.corrupt").read_bytes() == kept
        assert harness.device.current.command_id == -1 and harness.device.sent == [-1]  # the open
        harness.send(1, np.full((N, N), 0.1))  # and it serves as usual
        harness.next_applied(command_id=1)
    finally:
        harness.close()


def test_commands_at_loop_rate_cost_no_write_until_the_interval(tmp_path):
    path = tmp_path / "state.npz"
    harness = Node(state_file=path, state_interval_s=3600.0)
    try:
        for command_id in range(1, 201):
            harness.send(command_id, np.full((N, N), command_id / 1000))
        harness.next_applied(command_id=200)
        state = harness.node.handlers()["status"](NoArgs())["state"]
        assert state["writes"] == 0 and not path.exists()
    finally:
        harness.close()
    saved = ActuatorState.decode(path.read_bytes())
    assert saved.command_id == 200 and (saved.command_rad == 0.2).all()
    assert harness.node._writer.writes == 1


def test_the_state_file_follows_the_applied_command_within_the_interval(tmp_path):
    path = tmp_path / "state.npz"
    harness = Node(state_file=path, state_interval_s=0.05)
    try:
        harness.send(3, np.full((N, N), 0.3))
        harness.next_applied(command_id=3)
        wait_until(
            lambda: path.exists() and ActuatorState.decode(path.read_bytes()).command_id == 3,
            5.0,
            "the state file to hold command 3",
        )
    finally:
        harness.close()


def test_restore_can_be_turned_off(tmp_path):
    path = tmp_path / "state.npz"
    _saved(path, np.full((N, N), 0.5))
    harness = Node(state_file=path, restore=False)
    try:
        assert _restore_report(harness) == {"outcome": "disabled"}
        assert harness.device.current.command_id == -1
    finally:
        harness.close()
