"""What the bus carries: the protocol version, the topics, the message kinds and the header
fields each kind must carry, the limits a message is held to, and the errors a receiver
counts. Plain data, no sockets; ``docs/protocol.md`` describes the same for other languages.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_COMMAND_ENDPOINT",
    "DEFAULT_TELEMETRY_ENDPOINT",
    "HEADER_FIELDS",
    "INT_MAX",
    "INT_MIN",
    "KIND_AMPLITUDE",
    "KIND_APPLIED",
    "KIND_BENCH",
    "KIND_CORRECTION",
    "KIND_EVENT",
    "KIND_FRAME",
    "KIND_METRICS",
    "KIND_WARM",
    "LOOP_STATE_AFTER_EVENT",
    "MALFORMED_REASONS",
    "MAX_ARRAYS",
    "MAX_HEADER_BYTES",
    "MAX_NDIM",
    "MAX_TOPIC_BYTES",
    "PROTOCOL_VERSION",
    "TOPIC_APPLIED",
    "TOPIC_BENCH",
    "TOPIC_CORRECTION",
    "TOPIC_CORRECTION_WARM",
    "TOPIC_EVENT",
    "TOPIC_METRICS",
    "TOPIC_TELEMETRY_AMPLITUDE",
    "TOPIC_TELEMETRY_APPLIED",
    "TOPIC_TELEMETRY_CORRECTION",
    "TOPIC_TELEMETRY_FRAME",
    "BusError",
    "MalformedMessage",
    "Message",
    "frames_topic",
]

PROTOCOL_VERSION = 1

DEFAULT_COMMAND_ENDPOINT = "tcp://127.0.0.1:7600"
DEFAULT_TELEMETRY_ENDPOINT = "tcp://127.0.0.1:7601"

TOPIC_CORRECTION = "correction"
# Under the correction prefix, so that it takes the corrections' path: see KIND_WARM.
TOPIC_CORRECTION_WARM = "correction.warm"
TOPIC_APPLIED = "applied"
TOPIC_METRICS = "telemetry.metrics"
TOPIC_TELEMETRY_FRAME = "telemetry.frame"
TOPIC_EVENT = "telemetry.event"
TOPIC_TELEMETRY_CORRECTION = "telemetry.correction"
TOPIC_TELEMETRY_APPLIED = "telemetry.applied"
TOPIC_TELEMETRY_AMPLITUDE = "telemetry.amplitude"
TOPIC_BENCH = "telemetry.bench"

KIND_FRAME = "frame"
KIND_CORRECTION = "correction"
KIND_APPLIED = "applied"
KIND_METRICS = "metrics"
KIND_EVENT = "event"
KIND_BENCH = "bench"
KIND_AMPLITUDE = "amplitude"  # an engine's pupil amplitude estimate (FF-GS)
# "A correction is due": sent ahead of one so that its path runs warm; applies nothing.
KIND_WARM = "warm"

# The loop state each telemetry.event leaves behind (the worker sends these for faults too:
# a divergence or an actuator error is a `stopped`, a camera stall a `paused`).
LOOP_STATE_AFTER_EVENT = {
    "started": "closed",
    "resumed": "closed",
    "stopped": "open",
    "paused": "paused",
    "shutdown": "shut down",
}

MAX_ARRAYS = 8
MAX_NDIM = 8
MAX_HEADER_BYTES = 64 * 1024
MAX_TOPIC_BYTES = 128

_MULTI_BYTE_CODES = ("u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8", "c8", "c16")
ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"|b1", "|u1", "|i1"} | {order + code for order in "<>" for code in _MULTI_BYTE_CODES}
)


# Field name -> accepted type tag, per message kind. A known kind must carry these fields;
# extra fields are allowed so that a newer sender stays readable. Extend here for new kinds.
HEADER_FIELDS: Mapping[str, Mapping[str, str]] = {
    KIND_FRAME: {
        "frame_number": "int",
        "timestamp_ns": "int",
        "exposure_s": "float",
        "saturated": "bool",
        "command_id": "int",
    },
    KIND_CORRECTION: {"command_id": "int", "timestamp_ns": "int", "iteration": "int"},
    KIND_APPLIED: {"command_id": "int", "timestamp_ns": "int", "iteration": "int"},
    KIND_AMPLITUDE: {"command_id": "int", "timestamp_ns": "int", "iteration": "int"},
    KIND_METRICS: {
        "iteration": "int",
        "strehl_estimate": "float",
        "residual_estimate_rad": "float",
        "latencies_us": "map",
        "frames_received": "int",
        "frames_dropped": "int",
    },
    KIND_EVENT: {"event": "str"},
    KIND_WARM: {},
    KIND_BENCH: {"command_id": "int", "timestamp_ns": "int", "true_strehl": "float"},
}


# An "int" field is a signed 64-bit integer on the wire: what every receiver stores it in (the
# ring's metadata, numpy, C). msgpack also carries 2**63 to 2**64-1 and Python ints are
# unbounded, so the range is checked, not only the type.
INT_MIN = -(2**63)
INT_MAX = 2**63 - 1
_TOPIC_RE = re.compile(r"[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*")


class BusError(Exception):
    """Base class for bus failures (socket setup, incoming messages)."""


# The reasons a receiver counts a message it drops by (MalformedMessage.reason), in the order
# of docs/protocol.md 2.3; "wrong_topic" is a well-formed message on a topic that only matched
# the subscription's prefix (frames.cam01 at a subscriber of frames.cam0).
MALFORMED_REASONS = (
    "parts",
    "topic",
    "header",
    "version",
    "kind",
    "field",
    "dtype",
    "shape",
    "size",
    "mismatch",
    "wrong_topic",
)


class MalformedMessage(BusError):
    """An incoming message violates the wire format.

    Parameters
    ----------
    reason : str
        Short machine-readable cause, one of ``parts``, ``topic``, ``header``, ``version``,
        ``kind``, ``field``, ``dtype``, ``shape``, ``size``, ``mismatch``. Suitable as a counter
        key.
    message : str
        Human-readable explanation.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class Message(NamedTuple):
    """A decoded bus message.

    Attributes
    ----------
    topic : str
        Dotted topic.
    header : dict
        The msgpack header, including ``v``, ``kind`` and ``arrays``.
    arrays : tuple of numpy.ndarray
        Read-only views over the received buffers (no copy); copy them to keep them past the
        next receive if the caller reuses frames.
    """

    topic: str
    header: dict[str, Any]
    arrays: tuple[np.ndarray, ...]


def frames_topic(camera: str) -> str:
    """Topic on which camera ``camera`` publishes frames, e.g. ``frames.cam0``."""
    topic = f"frames.{camera}"
    _check_topic(topic)
    return topic


def _check_topic(topic: str) -> None:
    if not isinstance(topic, str):
        raise TypeError(f"topic must be str or bytes, got {type(topic).__name__}")
    if len(topic) > MAX_TOPIC_BYTES or not _TOPIC_RE.fullmatch(topic):
        raise ValueError(
            f"topic {topic!r} must be a dotted name of [A-Za-z0-9_-] words, "
            f"at most {MAX_TOPIC_BYTES} characters"
        )
