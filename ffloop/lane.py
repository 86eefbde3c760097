"""Lanes: the two per-frame streams between processes of one host, in one kernel hop.

A message over ZeroMQ's ipc:// wakes three threads: the sender's I/O thread, the receiver's
I/O thread, then the receiving thread; after the idle between commands each wake-up is slow.
A lane is a Unix ``SOCK_SEQPACKET`` connection written and read by the nodes' own threads:
one wake-up (the figures are in ``docs/performance.md``, fifth pass).
Frames (camera node -> worker) and corrections (worker -> actuator node) take a lane when
their ZeroMQ endpoint is ``ipc://PATH``: the lane listens at ``PATH.lane``. Every other
message, and every subscriber that is not the node at the other end, stays on ZeroMQ.

The sender (:class:`LaneSender`, the publishing node) listens and sends each message to every
connected peer without blocking: a peer whose queue is full loses that message (counted in
``dropped``), as at a ZeroMQ high-water mark. The receiver (:class:`LaneReceiver`) connects,
and connects again after the sender went away, at most every ``RECONNECT_S``. Both offer the
part of ``zmq.Socket`` the nodes use (``send_multipart``; ``recv_multipart``, ``EVENTS``,
``fileno`` for a ``zmq.Poller``), so :func:`ffloop.bus.recv` and the frame receiver take them
as they are.

Wire format: a message is one or more packets. Each starts with ``b"L"``, the version, the
flags (``FIRST``, ``LAST``) and, in a ``FIRST`` packet, the part count and each part's length
(uint32, little-endian); the parts' bytes follow, split at ``CHUNK_BYTES``. A receiver drops
an incomplete message (``incomplete``) and refuses a malformed one as
:class:`ffloop.bus.MalformedMessage` (reason ``lane``), having consumed it.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import stat
import struct
import time
from collections.abc import Mapping, Sequence
from typing import Any

import zmq

from ffloop.bus import MAX_ARRAYS, MalformedMessage

__all__ = [
    "CHUNK_BYTES",
    "LANE_SUFFIX",
    "MAX_MESSAGE_BYTES",
    "RECONNECT_S",
    "LaneError",
    "LaneReceiver",
    "LaneSender",
    "lane_path",
    "polled",
]

LANE_SUFFIX = ".lane"
VERSION = 1
FIRST = 1
LAST = 2
MAX_PARTS = MAX_ARRAYS + 2  # topic, header, arrays
CHUNK_BYTES = 64 * 1024  # the parts' bytes per packet: well under any socket's send buffer
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
RECONNECT_S = 0.1  # ZeroMQ's default reconnect interval
TEND_S = 0.05  # how often a sender's tend() takes new receivers and drops gone ones
SEND_BUFFER_BYTES = 4 * 1024 * 1024  # asked for; the kernel caps it at net.core.wmem_max * 2

_PRELUDE = struct.Struct("<cBBB")  # b"L", version, flags, part count (FIRST only)
_LENGTHS = [struct.Struct(f"<{n}I") for n in range(MAX_PARTS + 1)]
_MAGIC = b"L"
# the prelude of a one-packet message (every frame and correction), by part count
_WHOLE = [_PRELUDE.pack(_MAGIC, VERSION, FIRST | LAST, n) for n in range(MAX_PARTS + 1)]


class LaneError(OSError):
    """A lane cannot be set up (path too long, in use by a live sender, not a socket)."""


def lane_path(endpoint: str) -> str | None:
    """The lane beside a ZeroMQ endpoint: ``ipc://PATH`` -> ``PATH.lane``; ``None`` otherwise
    (tcp:// may cross hosts, inproc:// is a hop without a transport already)."""
    if not endpoint.startswith("ipc://"):
        return None
    path = endpoint[len("ipc://") :]
    if path.startswith("@"):
        return None  # Linux's abstract namespace: no file to put a lane beside
    return path + LANE_SUFFIX


def polled(events: Mapping[Any, int], sock: Any) -> bool:
    """Whether ``sock`` is among a ``zmq.Poller``'s ``events``, which name a ZeroMQ socket
    itself and anything else (a lane) by its file descriptor."""
    if sock is None:
        return False
    if isinstance(sock, zmq.Socket):
        return sock in events
    fd = sock.fileno()
    return fd >= 0 and fd in events


def _address_check(path: str) -> None:
    if len(os.fsencode(path)) > 107:
        raise LaneError(
            errno.ENAMETOOLONG,
            f"lane path {path!r} is longer than a Unix socket allows (107 bytes)",
        )


class LaneSender:
    """Listen at ``path`` and send each message to every connected receiver, never blocking.

    Call :meth:`tend` often (it does its work at most every ``TEND_S``): it accepts new
    receivers and closes the connections of those that went away before a send found out.
    :meth:`accept` alone takes new receivers at once, when :meth:`fileno` is readable.
    """

    def __init__(self, path: str) -> None:
        _address_check(path)
        self.path = path
        self._peers: list[socket.socket] = []
        self.sent = 0  # messages handed to at least one receiver
        self.dropped = 0  # (message, receiver) pairs lost to a full queue
        self.peers_lost = 0
        self._tended_ns = 0
        self._remove_stale(path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            listener.bind(path)
            listener.listen(16)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            raise LaneError(exc.errno, f"cannot listen at lane {path!r}: {exc.strerror}") from exc
        self._listener: socket.socket | None = listener
        self._inode = os.stat(path).st_ino

    @staticmethod
    def _remove_stale(path: str) -> None:
        try:
            mode = os.stat(path).st_mode
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(mode):
            raise LaneError(errno.EEXIST, f"lane path {path!r} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(path)
        except OSError:
            os.unlink(path)  # nobody listens: left by a process that died
            return
        finally:
            probe.close()
        raise LaneError(errno.EADDRINUSE, f"lane {path!r} is in use by another running node")

    @property
    def peers(self) -> int:
        """Receivers connected (after :meth:`accept`)."""
        return len(self._peers)

    def status(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "peers": self.peers,
            "sent": self.sent,
            "dropped": self.dropped,
            "peers_lost": self.peers_lost,
        }

    def fileno(self) -> int:
        """The listening socket: readable when a receiver waits to be accepted."""
        return -1 if self._listener is None else self._listener.fileno()

    def accept(self) -> int:
        """Take every receiver waiting to connect; returns how many."""
        taken = 0
        while self._listener is not None:
            try:
                peer, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # e.g. ECONNABORTED: that receiver gave up; the next may not
            peer.setblocking(False)
            with contextlib.suppress(OSError):
                peer.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            self._peers.append(peer)
            taken += 1
        return taken

    def tend(self, now_ns: int) -> bool:
        """Accept and prune, if the last time is ``TEND_S`` old; whether ``peers`` changed."""
        if now_ns - self._tended_ns < TEND_S * 1e9:
            return False
        self._tended_ns = now_ns
        return bool(self.accept() + self.prune())

    def prune(self) -> int:
        """Close the connections whose receiver has gone; returns how many.

        Receivers never write, so a connection that reads as ready has hung up."""
        if not self._peers:
            return 0
        poller = select.poll()
        for peer in self._peers:
            poller.register(peer, select.POLLIN | select.POLLHUP | select.POLLERR)
        gone = {fd for fd, _ in poller.poll(0)}
        if not gone:
            return 0
        kept = []
        for peer in self._peers:
            if peer.fileno() in gone:
                peer.close()
                self.peers_lost += 1
            else:
                kept.append(peer)
        self._peers = kept
        return len(gone)

    def send_multipart(
        self, parts: Sequence[Any], flags: int = 0, copy: bool = True, track: bool = False
    ) -> None:
        """Send one message of ``parts`` (bytes-like) to every receiver. ``flags``, ``copy`` and
        ``track`` are accepted for ``zmq.Socket``'s signature: the kernel has copied the parts
        when this returns, and it never blocks."""
        if not self._peers:
            return
        views = [memoryview(part).cast("B") for part in parts]
        if not 1 <= len(views) <= MAX_PARTS:
            raise ValueError(f"a lane message has 1 to {MAX_PARTS} parts, not {len(views)}")
        lengths = [view.nbytes for view in views]
        total = sum(lengths)
        if total > MAX_MESSAGE_BYTES:
            raise ValueError(f"a lane message is at most {MAX_MESSAGE_BYTES} bytes, not {total}")
        head = _LENGTHS[len(views)].pack(*lengths)
        if total <= CHUNK_BYTES:
            packets = [[_WHOLE[len(views)], head, *views]]
        else:
            packets = self._split(views, head, total)
        delivered = False
        for peer in list(self._peers):
            delivered |= self._send_to(peer, packets)
        if delivered:
            self.sent += 1

    @staticmethod
    def _split(views: list[memoryview], head: bytes, total: int) -> list[list[Any]]:
        data = memoryview(b"".join(views))
        packets: list[list[Any]] = []
        for start in range(0, total, CHUNK_BYTES):
            flags = (FIRST if start == 0 else 0) | (LAST if start + CHUNK_BYTES >= total else 0)
            prelude = _PRELUDE.pack(_MAGIC, VERSION, flags, len(views) if start == 0 else 0)
            chunk = data[start : start + CHUNK_BYTES]
            packets.append([prelude, head, chunk] if start == 0 else [prelude, chunk])
        return packets

    def _send_to(self, peer: socket.socket, packets: list[list[Any]]) -> bool:
        for packet in packets:
            try:
                peer.sendmsg(packet)
            except (BlockingIOError, InterruptedError):
                self.dropped += 1  # the rest is not sent: the receiver drops what came
                return False
            except OSError:
                # gone (EPIPE, ECONNRESET) or broken: that receiver goes, never the sender's
                # loop; it connects again if it is still there
                self._peers.remove(peer)
                peer.close()
                self.peers_lost += 1
                return False
        return True

    def close(self) -> None:
        # The listener first: a receiver that hears its connection end reconnects at once,
        # and must not reach a listener about to close (a second disconnect, counted).
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            with contextlib.suppress(OSError):
                if os.stat(self.path).st_ino == self._inode:
                    os.unlink(self.path)  # ours, not a successor's
        for peer in self._peers:
            peer.close()
        self._peers = []


class LaneReceiver:
    """Connect to a :class:`LaneSender` at ``path`` and receive its messages.

    The parts :meth:`recv_multipart` returns are views of one buffer, valid until the next
    call: copy what is kept (the frame receiver copies into its ring, the actuator its command).
    While not connected it receives nothing; :meth:`reconnect` tries again, at most every
    ``RECONNECT_S``.
    """

    def __init__(self, path: str, max_message_bytes: int = MAX_MESSAGE_BYTES) -> None:
        _address_check(path)
        self.path = path
        self.max_message_bytes = max_message_bytes
        self._sock: socket.socket | None = None
        self._buf = bytearray(2 * CHUNK_BYTES + 64)
        self._view = memoryview(self._buf)
        self._peeked = bytearray(1)
        self._next_try_ns = 0
        self.connects = 0
        self.disconnects = 0
        self.incomplete = 0  # messages cut short by the sender's full queue, or a sender gone
        # the message being put together: bytes taken so far, where data starts, part lengths
        self._pos = 0
        self._data_start = 0
        self._lengths: tuple[int, ...] = ()
        self._skipping = False  # inside a message too large to keep
        self.reconnect()

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def status(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "connected": self.connected,
            "connects": self.connects,
            "disconnects": self.disconnects,
            "incomplete": self.incomplete,
        }

    def fileno(self) -> int:
        """The connection (-1 while there is none: a poller ignores it)."""
        return -1 if self._sock is None else self._sock.fileno()

    def reconnect(self, now_ns: int | None = None) -> bool:
        """Connect if not connected and the last try is ``RECONNECT_S`` old; whether connected."""
        if self._sock is not None:
            return True
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        if now_ns < self._next_try_ns:
            return False
        self._next_try_ns = now_ns + round(RECONNECT_S * 1e9)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(self.path)
        except OSError:
            sock.close()  # no sender yet (or gone): try again later
            return False
        sock.setblocking(False)
        self._sock = sock
        self.connects += 1
        return True

    def close(self, linger: int | None = None) -> None:
        """Close the connection (``linger`` is accepted for ``zmq.Socket``'s signature)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._reset()

    def getsockopt(self, option: int) -> int:
        """``zmq.EVENTS``: ``zmq.POLLIN`` when a packet waits (the one option the nodes ask)."""
        if option != zmq.EVENTS:
            raise ValueError(f"a lane has no socket option {option}")
        sock = self._sock
        if sock is None:
            return 0
        try:
            sock.recv_into(self._peeked, 1, socket.MSG_PEEK)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            return zmq.POLLIN  # the receive will find the error and disconnect
        return zmq.POLLIN  # a packet, or the end of the connection: both for recv to take

    def recv_multipart(
        self, flags: int = 0, copy: bool = False, track: bool = False
    ) -> list[memoryview]:
        """The next whole message's parts; ``zmq.Again`` when none is waiting or while
        disconnected. It never waits, whatever ``flags`` says (poll :meth:`fileno` first):
        the nodes only receive what their poller found."""
        while True:
            sock = self._sock
            if sock is None:
                raise zmq.Again()  # not connected (Again takes no message: it drops one)
            if len(self._buf) - self._pos < CHUNK_BYTES + 64:
                self._grow(self._pos + CHUNK_BYTES + 64)
            try:
                n, _, msg_flags, _ = sock.recvmsg_into([self._view[self._pos :]])
            except (BlockingIOError, InterruptedError):
                raise zmq.Again() from None  # nothing on the lane
            except OSError:
                n, msg_flags = 0, 0
            if n == 0:
                self._disconnected()
                raise zmq.Again()  # the lane's sender went away
            message = self._take_packet(n, msg_flags)
            if message is not None:
                return message

    def _take_packet(self, n: int, msg_flags: int) -> list[memoryview] | None:
        """Add the packet just read at ``_pos``; the message when it is complete."""
        pos = self._pos
        view = self._view
        if n < _PRELUDE.size or msg_flags & socket.MSG_TRUNC or view[pos : pos + 1] != _MAGIC:
            self._reset()
            raise MalformedMessage("lane", f"a {n}-byte lane packet that is not one (truncated?)")
        _, version, packet_flags, n_parts = _PRELUDE.unpack_from(view, pos)
        if version != VERSION:
            self._reset()
            raise MalformedMessage("lane", f"lane version {version}, expected {VERSION}")
        if packet_flags & FIRST:
            if pos:
                self.incomplete += 1  # the last message never finished: the sender dropped it
                view[:n] = bytes(view[pos : pos + n])
                self._reset()
            return self._first(n, packet_flags, n_parts)
        if pos == 0 and not self._skipping:
            return None  # the rest of a message whose start was lost
        if self._skipping:
            if packet_flags & LAST:
                self._reset()
            return None
        data = n - _PRELUDE.size
        view[pos : pos + data] = bytes(view[pos + _PRELUDE.size : pos + n])
        self._pos = pos + data
        return self._complete() if packet_flags & LAST else None

    def _first(self, n: int, packet_flags: int, n_parts: int) -> list[memoryview] | None:
        self._skipping = False
        head_end = _PRELUDE.size + 4 * n_parts
        if not 1 <= n_parts <= MAX_PARTS or n < head_end:
            raise MalformedMessage("lane", f"a lane message of {n_parts} parts in {n} bytes")
        lengths = _LENGTHS[n_parts].unpack_from(self._view, _PRELUDE.size)
        total = sum(lengths)
        if total > self.max_message_bytes:
            self._skipping = not packet_flags & LAST
            raise MalformedMessage(
                "lane", f"a {total}-byte lane message, at most {self.max_message_bytes}"
            )
        self._lengths = lengths
        self._data_start = head_end
        self._pos = n
        if head_end + total + CHUNK_BYTES + 64 > len(self._buf):
            self._grow(head_end + total + CHUNK_BYTES + 64)
        return self._complete() if packet_flags & LAST else None

    def _complete(self) -> list[memoryview]:
        start, lengths = self._data_start, self._lengths
        if self._pos - start != sum(lengths):
            got = self._pos - start
            self._reset()
            raise MalformedMessage(
                "lane", f"lane message of {got} bytes, its parts say {sum(lengths)}"
            )
        parts = []
        view = self._view
        for length in lengths:
            parts.append(view[start : start + length])
            start += length
        self._pos = 0
        return parts

    def _grow(self, size: int) -> None:
        # A new buffer, not a resize: parts handed out may still be views of the old one.
        new = bytearray(size)
        new[: self._pos] = self._view[: self._pos]
        self._buf, self._view = new, memoryview(new)

    def _reset(self) -> None:
        self._pos = 0
        self._data_start = 0
        self._lengths = ()
        self._skipping = False

    def _disconnected(self) -> None:
        if self._pos:
            self.incomplete += 1
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self.disconnects += 1
        self._reset()
        self._next_try_ns = 0  # the sender may be back already (a restart): try at once
