"""Lanes (ffloop.lane): Unix seqpacket links for the per-frame streams, and their failures."""

from __future__ import annotations

import os
import shutil
import socket
import struct
import tempfile
import time

import numpy as np
import pytest
import zmq

from ffloop import bus, lane
from ffloop.lane import LaneError, LaneReceiver, LaneSender, lane_path, polled

FRAME_HEADER = {
    "kind": "frame",
    "frame_number": 7,
    "timestamp_ns": 1_700_000_000,
    "exposure_s": 0.002,
    "saturated": False,
    "command_id": 3,
    "host_ns": 1_700_000_000,
}


@pytest.fixture
def path():
    # short: a Unix socket's path is at most 107 bytes, and pytest's tmp_path can be longer
    directory = tempfile.mkdtemp(prefix="ffl-")
    yield os.path.join(directory, "x.lane")
    shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture
def pair(path):
    sender = LaneSender(path)
    receiver = LaneReceiver(path)
    assert receiver.connected and sender.accept() == 1
    yield sender, receiver
    receiver.close()
    sender.close()


def recv_within(receiver: LaneReceiver, timeout_s: float = 2.0) -> list[memoryview]:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return receiver.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.001)


def raw_pair(path: str) -> tuple[socket.socket, LaneReceiver]:
    """A receiver connected to a bare socket the test writes packets to by hand."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path)
    listener.listen(1)
    receiver = LaneReceiver(path)
    peer, _ = listener.accept()
    listener.close()
    return peer, receiver


def packet(flags: int, lengths: tuple[int, ...] = (), data: bytes = b"", version: int = 1):
    prelude = struct.pack("<cBBB", b"L", version, flags, len(lengths))
    return prelude + struct.pack(f"<{len(lengths)}I", *lengths) + data


def test_the_lane_of_an_ipc_endpoint_is_beside_it_and_other_transports_have_none():
    assert lane_path("ipc:///run/ffloop/camera.pub") == "/run/ffloop/camera.pub.lane"
    assert lane_path("tcp://127.0.0.1:7610") is None
    assert lane_path("inproc://camera") is None
    assert lane_path("ipc://@abstract") is None


def test_a_frame_message_arrives_whole_and_decodes(pair):
    sender, receiver = pair
    frame = np.arange(32 * 32, dtype=np.uint16).reshape(32, 32)
    sender.send_multipart(bus.encode("frames.cam0", dict(FRAME_HEADER), frame))
    message = bus.decode(recv_within(receiver))
    assert message.topic == "frames.cam0" and message.header["frame_number"] == 7
    np.testing.assert_array_equal(message.arrays[0], frame)
    assert sender.sent == 1 and sender.dropped == 0


def test_a_message_larger_than_a_packet_arrives_whole_in_order(pair):
    sender, receiver = pair
    rng = np.random.default_rng(1)
    big = rng.random((300, 300))  # 720 kB: twelve packets
    parts = [b"frames.cam0", b"", b"x" * 5, big.tobytes(), b"tail"]
    sender.send_multipart(parts)
    sender.send_multipart([b"after"])
    got = recv_within(receiver)
    assert [bytes(p) for p in got] == parts
    assert [bytes(p) for p in recv_within(receiver)] == [b"after"]
    assert receiver.incomplete == 0


def test_nothing_waiting_is_zmq_again_and_no_event(pair):
    _, receiver = pair
    assert receiver.getsockopt(zmq.EVENTS) == 0
    with pytest.raises(zmq.Again):
        receiver.recv_multipart(zmq.NOBLOCK)
    with pytest.raises(ValueError, match="no socket option"):
        receiver.getsockopt(zmq.RCVHWM)


def test_a_zmq_poller_wakes_for_a_lane_and_polled_finds_it(pair):
    sender, receiver = pair
    poller = zmq.Poller()
    poller.register(receiver, zmq.POLLIN)
    assert dict(poller.poll(10)) == {}
    sender.send_multipart([b"a"])
    events = dict(poller.poll(1000))
    assert polled(events, receiver)
    assert receiver.getsockopt(zmq.EVENTS) == zmq.POLLIN
    assert not polled(events, None)


def test_a_receiver_started_before_its_sender_connects_when_it_appears(path):
    receiver = LaneReceiver(path)
    assert not receiver.connected and receiver.fileno() == -1
    poller = zmq.Poller()
    poller.register(receiver, zmq.POLLIN)
    assert poller.poll(10) == []  # a poller ignores it while it is not connected
    with pytest.raises(zmq.Again):
        receiver.recv_multipart(zmq.NOBLOCK)
    sender = LaneSender(path)
    try:
        now = time.monotonic_ns()
        assert not receiver.reconnect(now)  # tried at construction: not again so soon
        assert receiver.reconnect(now + round(lane.RECONNECT_S * 1e9) + 1)
        assert sender.accept() == 1 and sender.peers == 1
    finally:
        receiver.close()
        sender.close()


def test_a_restarted_sender_is_connected_to_again_at_once(path):
    sender = LaneSender(path)
    receiver = LaneReceiver(path)
    sender.accept()
    sender.close()
    assert not os.path.exists(path)  # it removes its own socket file
    with pytest.raises(zmq.Again):
        receiver.recv_multipart(zmq.NOBLOCK)  # the end of the connection
    assert not receiver.connected and receiver.disconnects == 1
    successor = LaneSender(path)
    try:
        assert receiver.reconnect()  # no wait after a disconnect: a restart is back already
        successor.accept()
        successor.send_multipart([b"again"])
        assert bytes(recv_within(receiver)[0]) == b"again"
    finally:
        receiver.close()
        successor.close()


def test_a_closing_sender_takes_no_receiver_after_its_own_have_heard_it_go(path):
    sender = LaneSender(path)
    receiver = LaneReceiver(path)
    sender.accept()
    reconnected = []

    class HeardAtOnce:
        """The connection, whose receiver hears its end and reconnects as soon as it closes:
        a worker's loop thread can, while the camera's thread is still in close()."""

        def __init__(self, peer: socket.socket) -> None:
            self.peer = peer

        def close(self) -> None:
            self.peer.close()
            with pytest.raises(zmq.Again):
                receiver.recv_multipart(zmq.NOBLOCK)
            reconnected.append(receiver.reconnect())

    sender._peers = [HeardAtOnce(peer) for peer in sender._peers]
    try:
        sender.close()
        # Connecting to a listener about to close would count a second disconnect.
        assert reconnected == [False]
        assert receiver.connects == 1 and receiver.disconnects == 1
    finally:
        receiver.close()


def test_a_full_receiver_loses_whole_messages_counted_and_the_sender_never_blocks(pair):
    sender, receiver = pair
    payload = bytes(60_000)
    started = time.monotonic()
    for number in range(2000):  # 120 MB: far beyond any socket buffer
        sender.send_multipart([number.to_bytes(4, "little"), payload])
    assert time.monotonic() - started < 30.0
    assert sender.dropped > 0
    received = []
    while True:
        try:
            parts = receiver.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            break
        assert len(parts) == 2 and parts[1].nbytes == len(payload)
        received.append(int.from_bytes(parts[0], "little"))
    assert received == sorted(received) and received[0] == 0
    assert len(received) + sender.dropped == 2000


def test_a_message_cut_short_is_dropped_and_the_next_one_taken(path):
    peer, receiver = raw_pair(path)
    try:
        peer.send(packet(lane.FIRST, (3, 3), b"abc"))  # its LAST never comes
        peer.send(packet(lane.FIRST | lane.LAST, (2,), b"ok"))
        assert [bytes(p) for p in recv_within(receiver)] == [b"ok"]
        assert receiver.incomplete == 1
        peer.send(packet(lane.LAST, (), b"stray"))  # the rest of a message never started
        peer.send(packet(lane.FIRST | lane.LAST, (1,), b"z"))
        assert [bytes(p) for p in recv_within(receiver)] == [b"z"]
    finally:
        peer.close()
        receiver.close()


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        (b"Xyz\x00", "not one"),
        (b"L", "not one"),
        (packet(lane.FIRST | lane.LAST, (1,), b"a", version=9), "version 9"),
        (packet(lane.FIRST | lane.LAST, (), b""), "0 parts"),
        (packet(lane.FIRST | lane.LAST, (5,), b"abc"), "its parts say 5"),
        (packet(lane.FIRST | lane.LAST, (1,) * 11, b"a" * 11), "11 parts"),
    ],
)
def test_a_malformed_packet_is_refused_as_malformed_and_the_lane_goes_on(path, raw, match):
    peer, receiver = raw_pair(path)
    try:
        peer.send(raw)
        with pytest.raises(bus.MalformedMessage, match=match) as caught:
            recv_within(receiver)
        assert caught.value.reason == "lane"
        peer.send(packet(lane.FIRST | lane.LAST, (2,), b"ok"))
        assert [bytes(p) for p in recv_within(receiver)] == [b"ok"]
    finally:
        peer.close()
        receiver.close()


def test_a_message_over_the_receivers_limit_is_refused_and_skipped(path):
    peer, receiver = raw_pair(path)
    receiver.max_message_bytes = 100
    try:
        peer.send(packet(lane.FIRST, (150,), b"a" * 75))
        with pytest.raises(bus.MalformedMessage, match="150-byte"):
            recv_within(receiver)
        peer.send(packet(lane.LAST, (), b"a" * 75))  # its rest: skipped, not an error
        peer.send(packet(lane.FIRST | lane.LAST, (2,), b"ok"))
        assert [bytes(p) for p in recv_within(receiver)] == [b"ok"]
    finally:
        peer.close()
        receiver.close()


def test_a_gone_receiver_is_pruned_or_dropped_at_the_next_send(pair, path):
    sender, receiver = pair
    receiver.close()
    assert sender.prune() == 1 and sender.peers == 0 and sender.peers_lost == 1
    second = LaneReceiver(path)
    sender.accept()
    second.close()
    sender.send_multipart([b"to nobody"])  # EPIPE or ECONNRESET: the peer goes, no error
    assert sender.peers == 0 and sender.peers_lost == 2 and sender.sent == 0


def test_a_stale_socket_file_is_replaced_and_a_live_sender_is_not(path):
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    stale.bind(path)
    stale.close()  # the file stays, as after a crash
    sender = LaneSender(path)
    try:
        with pytest.raises(LaneError, match="in use by another running node"):
            LaneSender(path)
    finally:
        sender.close()


def test_a_path_that_is_no_socket_or_too_long_is_a_clear_error(path):
    with open(path, "w") as f:
        f.write("not a socket")
    with pytest.raises(LaneError, match="not a socket"):
        LaneSender(path)
    too_long = "/tmp/" + "x" * 120
    with pytest.raises(LaneError, match="longer than a Unix socket allows"):
        LaneSender(too_long)
    with pytest.raises(LaneError, match="longer than a Unix socket allows"):
        LaneReceiver(too_long)


def test_closing_leaves_a_successors_socket_file_alone(path):
    sender = LaneSender(path)
    os.unlink(path)
    successor = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    successor.bind(path)
    try:
        sender.close()
        assert os.path.exists(path)
    finally:
        successor.close()


def test_a_sender_refuses_what_is_no_lane_message(pair):
    sender, _ = pair
    with pytest.raises(ValueError, match="1 to 10 parts"):
        sender.send_multipart([])
    with pytest.raises(ValueError, match="1 to 10 parts"):
        sender.send_multipart([b"a"] * 11)


def test_tend_takes_new_receivers_and_drops_gone_ones_at_most_every_tend_s(path):
    sender = LaneSender(path)
    try:
        receiver = LaneReceiver(path)
        now = time.monotonic_ns()
        assert sender.tend(now) and sender.peers == 1
        receiver.close()
        assert not sender.tend(now + 1)  # too soon: nothing looked at
        assert sender.peers == 1
        assert sender.tend(now + round(lane.TEND_S * 1e9)) and sender.peers == 0
        assert not sender.tend(now + round(2 * lane.TEND_S * 1e9))  # nothing changed
    finally:
        sender.close()
