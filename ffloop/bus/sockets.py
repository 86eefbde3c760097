"""ZeroMQ sockets as the bus uses them: created with the protocol's options, attached to a
checked endpoint, closed if attaching fails; sending and receiving whole messages through
:mod:`ffloop.bus.codec`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import zmq

from ffloop.bus.codec import decode, encode
from ffloop.bus.schema import BusError, MalformedMessage, Message

if TYPE_CHECKING:
    from ffloop.lane import LaneReceiver

__all__ = [
    "attach",
    "check_endpoint",
    "last_endpoint",
    "make_pub",
    "make_req",
    "make_router",
    "make_sub",
    "read_subscriptions",
    "recv",
    "recv_into",
    "recv_latest",
    "send",
]


# Publishers are bounded so that closing a context never hangs, but get a moment to flush
# a last message (a shutdown event); everything else drops unsent messages at once.
DEFAULT_PUB_LINGER_MS = 100
DEFAULT_LINGER_MS = 0

_PREFIX_RE = re.compile(r"[A-Za-z0-9_.-]*")
_ENDPOINT_RE = re.compile(r"(inproc|ipc|tcp)://(.+)")
_TCP_ADDRESS_RE = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^:\[\]]+):(\d{1,5}|\*)")


def send(
    sock: zmq.Socket,
    topic: str | bytes,
    header: Mapping[str, Any],
    *arrays: np.ndarray,
    flags: int = 0,
    track: bool = False,
) -> zmq.MessageTracker | None:
    """Encode and send one message with ``copy=False``.

    Parts smaller than ``zmq.COPY_THRESHOLD`` are still copied by pyzmq; larger ones are handed
    to ZeroMQ by reference. If the caller will overwrite an array soon (a ring slot), pass
    ``track=True`` and wait on the returned tracker, or copy first.

    Returns
    -------
    zmq.MessageTracker or None
        The tracker when ``track`` is true.
    """
    frames = encode(topic, header, *arrays)
    tracker = sock.send_multipart(frames, flags=flags, copy=False, track=track)
    return tracker if track else None


def recv(sock: zmq.Socket | LaneReceiver, flags: int = 0) -> Message:
    """Receive and decode one message (zero-copy).

    Raises
    ------
    zmq.Again
        If nothing arrives within the socket's ``RCVTIMEO`` or with ``zmq.NOBLOCK``.
    MalformedMessage
        If the message violates the wire format (it has been consumed).
    """
    return decode(sock.recv_multipart(flags=flags, copy=False))


def recv_into(sock: zmq.Socket, out: np.ndarray, flags: int = 0) -> Message:
    """Receive a one-array message and copy its buffer into ``out``.

    Parameters
    ----------
    sock : zmq.Socket
        Socket to receive from.
    out : numpy.ndarray
        Preallocated, writeable, C-contiguous destination. The message's array must have
        exactly ``out.dtype`` and ``out.shape``.
    flags : int
        ``zmq.NOBLOCK`` or 0.

    Returns
    -------
    Message
        With ``arrays == (out,)``.

    Raises
    ------
    MalformedMessage
        If the message is malformed, or (``reason == "mismatch"``) does not carry exactly one
        array of ``out``'s dtype and shape; ``out`` is then left untouched.
    """
    if not (out.flags.c_contiguous and out.flags.writeable):
        raise ValueError("out must be a writeable C-contiguous array")
    message = recv(sock, flags)
    if len(message.arrays) != 1:
        raise MalformedMessage("mismatch", f"expected exactly one array, got {len(message.arrays)}")
    (received,) = message.arrays
    if received.dtype != out.dtype or received.shape != out.shape:
        raise MalformedMessage(
            "mismatch",
            f"received {received.dtype.str} {list(received.shape)}, "
            f"expected {out.dtype.str} {list(out.shape)}",
        )
    np.copyto(out, received, casting="no")
    return Message(message.topic, message.header, (out,))


def recv_latest(sock: zmq.Socket, flags: int = 0) -> tuple[Message, int]:
    """Receive the newest queued message, discarding older ones.

    Blocks (subject to ``RCVTIMEO`` and ``flags``) for the first message, then drains
    whatever else is queued without blocking and decodes only the last. Use on a socket
    subscribed to a single topic: messages of every topic are drained.

    Returns
    -------
    message : Message
        The newest message.
    discarded : int
        How many older messages were dropped, for the caller's counters.

    Raises
    ------
    zmq.Again
        If no message arrives.
    MalformedMessage
        If the newest message is malformed.
    """
    frames = sock.recv_multipart(flags=flags, copy=False)
    discarded = 0
    while True:
        try:
            newer = sock.recv_multipart(flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            break
        frames = newer
        discarded += 1
    return decode(frames), discarded


def check_endpoint(endpoint: str) -> None:
    """Raise ``ValueError`` unless ``endpoint`` is a supported ``inproc``/``ipc``/``tcp`` one."""
    match = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if match is None:
        raise ValueError(
            f"endpoint {endpoint!r} must start with inproc://, ipc:// or tcp:// and name an address"
        )
    if match.group(1) == "tcp" and not _TCP_ADDRESS_RE.fullmatch(match.group(2)):
        raise ValueError(f"tcp endpoint {endpoint!r} must be tcp://HOST:PORT (PORT may be * or 0)")


def attach(sock: zmq.Socket, endpoint: str, *, bind: bool) -> str:
    """Bind or connect ``sock`` to an ``inproc://``, ``ipc://`` or ``tcp://`` endpoint.

    Parameters
    ----------
    sock : zmq.Socket
        Socket to attach.
    endpoint : str
        For binding, a tcp port of ``*`` or ``0`` picks a free port.
    bind : bool
        Bind (servers, publishers) or connect (clients, subscribers).

    Returns
    -------
    str
        The endpoint actually used (with the chosen port after a wildcard bind).

    Raises
    ------
    ValueError
        If the endpoint is not of a supported form.
    BusError
        If ZeroMQ refuses (address in use, no such interface...).
    """
    check_endpoint(endpoint)
    try:
        if bind:
            sock.bind(endpoint)
        else:
            sock.connect(endpoint)
    except zmq.ZMQError as exc:
        verb = "bind" if bind else "connect"
        raise BusError(f"cannot {verb} {endpoint}: {exc.strerror}") from exc
    return last_endpoint(sock)


def last_endpoint(sock: zmq.Socket) -> str:
    """The endpoint ``sock`` was last bound or connected to, as a string."""
    value = sock.getsockopt(zmq.LAST_ENDPOINT)
    return value.decode() if isinstance(value, bytes) else str(value)


def _new_socket(ctx: zmq.Context, kind: int, linger_ms: int) -> zmq.Socket:
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, linger_ms)
    return sock


def _attach_or_close(sock: zmq.Socket, endpoint: str, bind: bool) -> zmq.Socket:
    try:
        attach(sock, endpoint, bind=bind)
    except BaseException:
        sock.close(linger=0)
        raise
    return sock


def make_pub(
    ctx: zmq.Context,
    endpoint: str,
    sndhwm: int,
    *,
    bind: bool = True,
    linger_ms: int = DEFAULT_PUB_LINGER_MS,
    subscriptions: bool = False,
    every_subscription: bool = False,
) -> zmq.Socket:
    """Create a PUB socket, or an XPUB one that tells who subscribes.

    Parameters
    ----------
    ctx : zmq.Context
        Context owning the socket.
    endpoint : str
        Where to bind (default) or connect.
    sndhwm : int
        Messages queued per subscriber before ZeroMQ drops new ones. ZeroMQ does not report
        these drops: subscribers detect them from ``frame_number``/``iteration`` gaps.
    bind : bool
        Bind (the usual case for a publisher) or connect.
    linger_ms : int
        How long ``close`` may wait to flush queued messages.
    subscriptions : bool
        An XPUB: the first subscription to each prefix and the last unsubscription from it
        arrive as messages, which the caller must read (:func:`read_subscriptions`).
    every_subscription : bool
        With ``subscriptions``: every subscriber's subscription arrives (``XPUB_VERBOSE``),
        to greet each new one.
    """
    if sndhwm < 1:
        raise ValueError(f"sndhwm must be >= 1, got {sndhwm}")
    sock = _new_socket(ctx, zmq.XPUB if subscriptions else zmq.PUB, linger_ms)
    sock.setsockopt(zmq.SNDHWM, sndhwm)
    if subscriptions and every_subscription:
        sock.setsockopt(zmq.XPUB_VERBOSE, 1)
    return _attach_or_close(sock, endpoint, bind)


def read_subscriptions(xpub: zmq.Socket) -> list[tuple[bool, bytes]]:
    """The (un)subscriptions waiting on an XPUB socket, never waiting: ``(True, prefix)`` for a
    subscription, ``(False, prefix)`` for an unsubscription."""
    changes: list[tuple[bool, bytes]] = []
    while True:
        try:
            message = xpub.recv(zmq.NOBLOCK)
        except zmq.Again:
            return changes
        if message[:1] in (b"\x00", b"\x01"):
            changes.append((message[:1] == b"\x01", message[1:]))


def make_sub(
    ctx: zmq.Context,
    endpoint: str,
    topics: str | Iterable[str],
    rcvhwm: int,
    conflate: bool = False,
    *,
    bind: bool = False,
    linger_ms: int = DEFAULT_LINGER_MS,
    max_msg_size: int | None = None,
    timeout_s: float | None = None,
) -> zmq.Socket:
    """Create a SUB socket subscribed to topic prefixes.

    Parameters
    ----------
    ctx : zmq.Context
        Context owning the socket.
    endpoint : str
        Where to connect (default) or bind.
    topics : str or iterable of str
        Topic prefixes; ZeroMQ matches bytes, so ``frames.cam0`` also matches
        ``frames.cam01``: compare ``Message.topic`` for an exact match. ``""`` means all.
    rcvhwm : int
        Messages queued before ZeroMQ drops new ones.
    conflate : bool
        Keep only the newest message. ZeroMQ's own ``CONFLATE`` option keeps a single *part*
        and so breaks multipart messages; instead the queue is cut to one message and the
        caller should read with ``recv_latest``, which drains and counts what it skips.
    bind : bool
        Bind instead of connecting.
    linger_ms : int
        ``LINGER`` option.
    max_msg_size : int, optional
        ``MAXMSGSIZE``: a peer sending a larger part is disconnected by ZeroMQ.
    timeout_s : float, optional
        ``RCVTIMEO``; ``recv`` then raises ``zmq.Again`` after this long.
    """
    if rcvhwm < 1:
        raise ValueError(f"rcvhwm must be >= 1, got {rcvhwm}")
    prefixes = [topics] if isinstance(topics, str) else list(topics)
    if not prefixes:
        raise ValueError('topics must name at least one prefix ("" subscribes to everything)')
    for prefix in prefixes:
        if not isinstance(prefix, str) or not _PREFIX_RE.fullmatch(prefix):
            raise ValueError(f"topic prefix {prefix!r} must be made of [A-Za-z0-9_.-]")
    sock = _new_socket(ctx, zmq.SUB, linger_ms)
    sock.setsockopt(zmq.RCVHWM, 1 if conflate else rcvhwm)
    if max_msg_size is not None:
        sock.setsockopt(zmq.MAXMSGSIZE, max_msg_size)
    if timeout_s is not None:
        sock.setsockopt(zmq.RCVTIMEO, _timeout_ms(timeout_s))
    for prefix in prefixes:
        sock.setsockopt(zmq.SUBSCRIBE, prefix.encode("ascii"))
    return _attach_or_close(sock, endpoint, bind)


def make_router(
    ctx: zmq.Context,
    endpoint: str,
    *,
    max_msg_size: int,
    bind: bool = True,
    linger_ms: int = DEFAULT_LINGER_MS,
) -> zmq.Socket:
    """Create a ROUTER socket for a request/reply server.

    A ROUTER rather than a REP: it has no send/receive state machine that a vanished or
    misbehaving client could leave stuck. ``ROUTER_MANDATORY`` is set, so that a reply ZeroMQ
    cannot queue (the peer is gone, or its queue is full: a client pipelining requests without
    reading the replies) raises in a non-blocking send, where the server counts it, instead of
    vanishing.

    Parameters
    ----------
    ctx : zmq.Context
        Context owning the socket.
    endpoint : str
        Where to bind (default) or connect.
    max_msg_size : int
        ``MAXMSGSIZE``: a tcp/ipc peer sending a larger part is disconnected by ZeroMQ
        before the server sees it. inproc peers are not covered, so check sizes as well.
    bind : bool
        Bind or connect.
    linger_ms : int
        ``LINGER`` option.
    """
    if max_msg_size < 1:
        raise ValueError(f"max_msg_size must be >= 1, got {max_msg_size}")
    sock = _new_socket(ctx, zmq.ROUTER, linger_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, max_msg_size)
    sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    return _attach_or_close(sock, endpoint, bind)


def make_req(
    ctx: zmq.Context,
    endpoint: str,
    timeout_s: float,
    *,
    max_msg_size: int | None = None,
    linger_ms: int = DEFAULT_LINGER_MS,
) -> zmq.Socket:
    """Create a connected REQ socket whose send and receive time out after ``timeout_s``."""
    sock = _new_socket(ctx, zmq.REQ, linger_ms)
    sock.setsockopt(zmq.SNDTIMEO, _timeout_ms(timeout_s))
    sock.setsockopt(zmq.RCVTIMEO, _timeout_ms(timeout_s))
    if max_msg_size is not None:
        sock.setsockopt(zmq.MAXMSGSIZE, max_msg_size)
    return _attach_or_close(sock, endpoint, False)


def _timeout_ms(timeout_s: float) -> int:
    if not (timeout_s > 0 and math.isfinite(timeout_s)):
        raise ValueError(f"timeout must be a positive number of seconds, got {timeout_s!r}")
    return max(1, round(timeout_s * 1000))
