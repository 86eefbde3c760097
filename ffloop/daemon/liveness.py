"""Which nodes are alive: the control node asks each one for its status, periodically.

A node that has not answered for ``lost_s`` is *lost* (its process died, hung or is
unreachable); when it answers again it is *back*. A node whose ``uptime_s`` went down between
two answers *restarted* (systemd brought it back faster than ``lost_s``). Asking, rather than
listening for heartbeats, covers every node the same way (the camera node publishes nothing
periodic when frames stop) and sees a node that publishes but no longer serves commands.

The checks run in their own thread with their own sockets, so a dead node (a request that
times out) never holds up the command handlers or the telemetry relay.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import zmq

from ffloop import logs
from ffloop.client import Client, ClientTimeout, CommandError, ProtocolError

__all__ = ["NodeWatch", "Transition"]

Transition = Literal["first", "lost", "back", "restarted"]
# on_check(node, transition or None, status reply or None (no answer), the watch's client)
CheckCallback = Callable[[str, "Transition | None", "dict[str, Any] | None", Client], None]


@dataclass
class _Seen:
    alive: bool | None = None  # None: not heard from yet
    last_seen_ns: int = 0
    uptime_s: float | None = None
    silent_s: float = 0.0  # of the last outage, once back


class NodeWatch:
    """Check the nodes' command sockets every ``interval_s``.

    Parameters
    ----------
    ctx : zmq.Context
        Context of the watch's sockets.
    endpoints : mapping of str to str
        Each node's command endpoint.
    interval_s : float
        Time between two rounds of checks.
    lost_s : float
        A node that has not answered for this long is lost.
    timeout_s : float
        Timeout of one status request.
    on_check : callable
        Called in the watch thread after each check (see ``CheckCallback``).
    """

    def __init__(
        self,
        ctx: zmq.Context,
        endpoints: Mapping[str, str],
        *,
        interval_s: float,
        lost_s: float,
        timeout_s: float,
        on_check: CheckCallback,
    ) -> None:
        self._ctx = ctx
        self._endpoints = dict(endpoints)
        self._interval_s = interval_s
        self._lost_ns = round(lost_s * 1e9)
        self._timeout_s = min(timeout_s, lost_s)
        self._on_check = on_check
        self._seen = {name: _Seen() for name in self._endpoints}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_ns = time.monotonic_ns()
        self._log = logs.get_logger(node="control", component="node-watch")

    def start(self) -> None:
        self._started_ns = time.monotonic_ns()
        self._thread = threading.Thread(target=self._run, name="ffloop-node-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop checking; waits for a request in flight (at most ``timeout_s``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        clients: dict[str, Client] = {}
        try:
            while True:
                for name, endpoint in self._endpoints.items():
                    if self._stop.is_set():
                        return
                    client = clients.get(name)
                    if client is None:
                        client = clients[name] = Client(endpoint, self._timeout_s, ctx=self._ctx)
                    try:
                        self._check(name, client)
                    except Exception as exc:  # noqa: BLE001 - the watch must outlive any check
                        self._log.error("node check failed", target=name, error=repr(exc))
                        clients.pop(name).close()
                if self._stop.wait(self._interval_s):
                    return
        finally:
            for client in clients.values():
                client.close()

    def _check(self, name: str, client: Client) -> None:
        try:
            reply = client.call("status")
        except (ClientTimeout, ProtocolError, CommandError):
            reply = None
        # A node whose loop died answers, but its process is on its way out.
        if not isinstance(reply, dict) or reply.get("running") is False:
            reply = None
        self._on_check(name, self._note(name, reply), reply, client)

    def _note(self, name: str, reply: dict[str, Any] | None) -> Transition | None:
        now = time.monotonic_ns()
        with self._lock:
            seen = self._seen[name]
            if reply is None:
                since = seen.last_seen_ns or self._started_ns
                if seen.alive is not False and now - since > self._lost_ns:
                    seen.alive = False
                    return "lost"
                return None
            uptime = reply.get("uptime_s")
            uptime = float(uptime) if isinstance(uptime, (int, float)) else None
            previous, seen.uptime_s = seen.uptime_s, uptime
            if seen.alive is False:
                seen.silent_s = (now - (seen.last_seen_ns or self._started_ns)) / 1e9
            was, seen.alive, seen.last_seen_ns = seen.alive, True, now
            if was is None:
                return "first"
            if was is False:
                return "back"
            if uptime is not None and previous is not None and uptime < previous:
                return "restarted"
            return None

    def seen(self, name: str) -> None:
        """Record an answer the control node got itself (a ``status`` command)."""
        with self._lock:
            seen = self._seen.get(name)
            if seen is not None and seen.alive is not False:
                seen.last_seen_ns = time.monotonic_ns()

    def is_lost(self, name: str) -> bool:
        with self._lock:
            seen = self._seen.get(name)
            return seen is not None and seen.alive is False

    def silent_s(self, name: str) -> float:
        """How long ``name`` went without answering, in its last outage."""
        with self._lock:
            return round(self._seen[name].silent_s, 3)

    def last_seen_s(self, name: str) -> float | None:
        """Seconds since ``name`` last answered (None: never)."""
        with self._lock:
            seen = self._seen.get(name)
            if seen is None or not seen.last_seen_ns:
                return None
            return round((time.monotonic_ns() - seen.last_seen_ns) / 1e9, 3)
