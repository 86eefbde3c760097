"""The path of the worker's corrections to the actuator node: its lane, then ZeroMQ.

A correction goes down the lane (:mod:`ffloop.lane`, ipc:// endpoints) to the actuator node
first, then to the ZeroMQ subscribers of ``correction`` if there are any: with the actuator on
the lane there are usually none, and pyzmq would copy the correction only for ZeroMQ to drop
it. A correction sent before the actuator node's subscription has reached the publishing
socket is dropped by ZeroMQ, unseen (a node started after the actuator's is connected to up
to its reconnect interval later), so the path tracks whether anyone hears it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zmq

from ffloop import bus
from ffloop.lane import LaneSender

__all__ = ["CorrectionPath"]

_CORRECTION = bus.TOPIC_CORRECTION.encode()  # the prefix the actuator node subscribes to


class CorrectionPath:
    """Send corrections and warm-ups; know whether the actuator node hears them.

    ``correction`` is the buffer of the corrections it will send (its shape and dtype are
    checked once).

    ``attach`` hands it the publishing socket (an XPUB that reports subscriptions, shared
    with telemetry) and the lane, if any, from the loop thread that owns them.
    """

    def __init__(self, correction: np.ndarray) -> None:
        # the command's header is built from the same sources every time: checked once
        self._encode = bus.FrameEncoder(bus.TOPIC_CORRECTION, bus.KIND_CORRECTION, correction)
        self.pub: zmq.Socket | None = None
        self.lane: LaneSender | None = None
        # Prefixes subscribed to on the publishing socket.
        self.subscribed: set[bytes] = set()
        self.heard_by_actuator = False
        self._zmq_hears_corrections = False  # some ZeroMQ subscriber covers ``correction``
        # always the same message: encoded once
        self._warm_up_message = bus.encode(bus.TOPIC_CORRECTION_WARM, {"kind": bus.KIND_WARM})

    def attach(self, pub: zmq.Socket, lane: LaneSender | None) -> None:
        self.pub = pub
        self.lane = lane

    def send_correction(
        self, correction: np.ndarray, command_id: int, iteration: int, now_ns: int
    ) -> int:
        """Send ``correction`` as command ``command_id``, stamped ``now_ns``; returns when it
        was handed over (to be delivered perhaps before this thread runs again)."""
        header = {
            "kind": bus.KIND_CORRECTION,
            "command_id": command_id,
            "timestamp_ns": now_ns,
            "iteration": iteration,
        }
        parts = self._encode(header, correction)
        sent_ns = time.monotonic_ns()
        self.send(parts)
        return sent_ns

    def send(self, parts: list[Any]) -> None:
        """An encoded correction (or warm-up) down the lane, then to ZeroMQ if heard there."""
        lane = self.lane
        if lane is not None:
            peers = lane.peers
            lane.send_multipart(parts)
            if lane.peers != peers:
                self._update_heard()
        if self._zmq_hears_corrections:
            assert self.pub is not None
            # Copied by ZeroMQ: the correction's buffer is rewritten by the next step.
            self.pub.send_multipart(parts, copy=True)

    def send_warm_up(self) -> None:
        """Tell the actuator node a correction is due, once per frame until it comes.

        A path that last ran a command ago (25 ms with SAXO settling) runs cold: sending, the
        transport (ZeroMQ's I/O threads, or the lane), the actuator's wake-up and decoding. A
        message along it per frame keeps it warm (docs/performance.md, fourth pass)."""
        self.send(self._warm_up_message)

    def tend(self, now_ns: int) -> None:
        """Let new lane receivers in and gone ones out."""
        if self.lane is not None and self.lane.tend(now_ns):
            self._update_heard()

    def accept(self) -> None:
        """A lane receiver is connecting (the lane polled readable)."""
        assert self.lane is not None
        if self.lane.accept():
            self._update_heard()

    def read_subscriptions(self) -> None:
        """Take the (un)subscriptions the publishing socket reports (it polled readable)."""
        assert self.pub is not None
        for subscribed, prefix in bus.read_subscriptions(self.pub):
            if subscribed:
                self.subscribed.add(prefix)
            else:
                self.subscribed.discard(prefix)
        self._update_heard()

    def _update_heard(self) -> None:
        lane = self.lane
        self._zmq_hears_corrections = any(_CORRECTION.startswith(p) for p in self.subscribed)
        self.heard_by_actuator = (lane is not None and lane.peers > 0) or (
            self._zmq_hears_corrections
        )

    def status(self) -> dict[str, Any] | None:
        """The lane's counters (``None`` without a lane)."""
        return None if self.lane is None else self.lane.status()

    def close(self) -> None:
        """Close the lane (the publishing socket is its owner's)."""
        if self.lane is not None:
            self.lane.close()
