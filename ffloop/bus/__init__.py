"""The ffloop ZeroMQ bus: wire format and socket helpers.

Every message is multipart::

    [topic, header, buffer_0, buffer_1, ...]

``topic`` is an ASCII dotted name (``frames.cam0``, ``correction``, ``telemetry.metrics``) so
that ZeroMQ's prefix subscription works. ``header`` is a msgpack map with at least ``v`` (the
protocol version), ``kind`` and ``arrays``: one ``{"dtype": str, "shape": [int, ...]}`` entry per
buffer part, in order. Each buffer part is the raw C-ordered bytes of one array. Nothing that
comes off a socket is ever evaluated or unpickled: dtypes come from a fixed allow-list and
header values are plain msgpack types.

See ``docs/protocol.md`` for the full description, written for clients in other languages.

Three jobs, one module each: :mod:`~ffloop.bus.schema` (what a message may carry),
:mod:`~ffloop.bus.codec` (a message to frames and back) and :mod:`~ffloop.bus.sockets`
(sockets set up as the protocol wants, sending and receiving). This package re-exports their
names because ``ffloop.bus`` is the protocol's Python implementation that ``docs/protocol.md``
points clients to, used as one namespace (``bus.send(sock, bus.TOPIC_METRICS, ...)``).
"""

from __future__ import annotations

from ffloop.bus import codec, schema, sockets
from ffloop.bus.codec import *  # noqa: F403
from ffloop.bus.schema import *  # noqa: F403
from ffloop.bus.sockets import *  # noqa: F403

__all__ = [*schema.__all__, *codec.__all__, *sockets.__all__]
