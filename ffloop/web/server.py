"""The daemon's live web page: the view that subscribes to telemetry and serves it.

:class:`WebView` subscribes to telemetry on its own thread, folds what it receives into a
:class:`~ffloop.web.state.LiveState`, and serves it with the bounded threading HTTP server of
:mod:`ffloop.web.httpd` (``docs/web.md``)::

    GET /                 the page (and /app.js, /style.css)
    GET /api/state        loop, iteration, Strehl, counters, history (?since=N: newer points)
    GET /api/frame        the latest telemetry.frame (also /api/correction, /applied, /amplitude)
    GET /api/events       Server-Sent Events: one "state" message per change, at most 10 per s
    GET /api/pupil        the pupil the correction maps are drawn inside
    GET /healthz          200 when telemetry is fresh and the nodes alive, 503 and why
    GET /metrics          the numbers in Prometheus text format

Nothing here can change the loop: there is no write endpoint, and the command socket stays
the only way to drive it. Bad requests get a JSON error (400, 403, 404, 405, 503); every
failure stays inside this component so that the daemon never stops because of a viewer.
Memory is bounded: the latest image per stream, ``history`` metrics points, a bounded receive
queue, a bounded number of connections. A connection has ``HEAD_DEADLINE_S`` in all to send its
request head, and when all are taken the oldest one still sending its head makes room, so that
clients trickling headers cannot lock others out; the view's threads run at a lower CPU
priority than the loop's.
"""

from __future__ import annotations

import ipaddress
import threading
from collections.abc import Iterable
from types import TracebackType
from typing import Any, Self

import numpy as np
import zmq

from ffloop import bus, logs
from ffloop.client import Client, ClientError
from ffloop.web.httpd import Server, host_name, lower_priority
from ffloop.web.state import LiveState

__all__ = [
    "WebView",
    "is_loopback",
    "start_for_daemon",
]

STATUS_INTERVAL_S = 1.0  # between two status requests to the control node (nodes' liveness)
STATUS_TIMEOUT_S = 2.0
STALE_HEARTBEATS = 3  # worker heartbeats missed before what the page shows is stale
RCVHWM = 100  # telemetry queued for the view before ZeroMQ drops (counted as missed)
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_POLL_MS = 100
_DRAIN = 1000  # messages folded per wake-up, so that stop is seen under a flood
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP addresses."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class WebView:
    """Subscribe to telemetry and serve the live page.

    Parameters
    ----------
    endpoints : str or iterable of str
        Publishers of ``telemetry.*`` to connect to: the daemon's public telemetry socket, or
        (as the daemon does) the nodes' own publish endpoints that the control node relays.
    host : str
        Address to bind, loopback by default. Anyone who can reach it sees the loop's
        telemetry (never more: the view is read-only); a non-loopback address needs
        ``allow_remote``.
    port : int
        TCP port; 0 picks a free one (see :attr:`url`).
    history : int
        Metrics points kept for the plots.
    allow_remote : bool
        Permit a non-loopback ``host``.
    ctx : zmq.Context, optional
        The daemon's context (needed for inproc:// endpoints); the process-wide one by
        default.
    heartbeat_s : float
        The worker's heartbeat period: telemetry silent for ``STALE_HEARTBEATS`` of them is
        stale.
    status_endpoint : str, optional
        The daemon's command endpoint, asked for ``status`` every ``STATUS_INTERVAL_S`` on a
        thread of its own (the nodes' liveness, ``restored_settings``); None: not asked.
    pupil : numpy.ndarray, optional
        The F&F pupil (command-map shape): the page draws the correction maps inside it.
    """

    def __init__(
        self,
        endpoints: str | Iterable[str],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        history: int = 600,
        allow_remote: bool = False,
        ctx: zmq.Context | None = None,
        heartbeat_s: float = 1.0,
        status_endpoint: str | None = None,
        pupil: np.ndarray | None = None,
    ) -> None:
        if not is_loopback(host) and not allow_remote:
            raise ValueError(
                f"web host {host!r} is not a loopback address: set allow_remote to serve "
                "the telemetry to other machines"
            )
        if not 0 <= port <= 65535:
            raise ValueError(f"web port must be 0 to 65535, got {port}")
        self.endpoints = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        if not self.endpoints:
            raise ValueError("the web view needs at least one telemetry endpoint")
        for endpoint in self.endpoints:
            bus.check_endpoint(endpoint)
        self.host = host
        self.port = port
        self.loopback_only = is_loopback(host)
        self.state = LiveState(history, stale_after_s=STALE_HEARTBEATS * heartbeat_s)
        if status_endpoint is not None:
            bus.check_endpoint(status_endpoint)
        self.status_endpoint = status_endpoint
        self.pupil = None if pupil is None else (np.asarray(pupil) > 0).astype(np.float32)
        self.log = logs.get_logger(node="web")
        self._ctx = ctx if ctx is not None else zmq.Context.instance()
        self._stop = threading.Event()
        self._sock: zmq.Socket | None = None
        self._httpd: Server | None = None
        self._threads: list[threading.Thread] = []
        self._error_logged = False
        self.url = ""

    # -- lifetime ---------------------------------------------------------------------------

    def start(self) -> None:
        """Connect to telemetry, bind the HTTP port, start both threads.

        Raises
        ------
        OSError
            If the port cannot be bound (in use, no such address).
        ValueError, ffloop.bus.BusError
            If the telemetry endpoint cannot be connected to.
        """
        self._sock = bus.make_sub(
            self._ctx, self.endpoints[0], "telemetry.", RCVHWM, max_msg_size=MAX_MESSAGE_BYTES
        )
        try:
            for endpoint in self.endpoints[1:]:
                bus.attach(self._sock, endpoint, bind=False)
            self._httpd = Server((self.host, self.port), self)
        except BaseException:
            self._sock.close(linger=0)
            self._sock = None
            raise
        address = self._httpd.server_address
        bound_host, self.port = str(address[0]), int(address[1])
        shown = f"[{bound_host}]" if ":" in bound_host else bound_host
        self.url = f"http://{shown}:{self.port}/"
        self._threads = [
            threading.Thread(target=self._receive, name="ffloop-web-telemetry", daemon=True),
            *(
                [threading.Thread(target=self._poll_status, name="ffloop-web-status", daemon=True)]
                if self.status_endpoint is not None
                else []
            ),
            threading.Thread(
                target=self._httpd.serve_forever,
                kwargs={"poll_interval": 0.1},
                name="ffloop-web-http",
                daemon=True,
            ),
        ]
        for thread in self._threads:
            thread.start()
        self.log.info("web view serving", url=self.url, telemetry=self.endpoints)

    def close(self) -> None:
        """Stop serving (open event streams end), stop the subscriber, close the sockets."""
        self._stop.set()
        self.state.close()
        if self._httpd is not None:
            if self._threads:
                self._httpd.shutdown()
            self._httpd.abort_requests()
            self._httpd.server_close()  # joins the request threads
            self._httpd = None
        for thread in self._threads:
            thread.join()
        self._threads = []
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def open_connections(self) -> int:
        """HTTP connections being served."""
        return len(self._httpd.open_requests) if self._httpd is not None else 0

    @property
    def refused_connections(self) -> int:
        """Connections closed at once because ``MAX_CONNECTIONS`` were open."""
        return self._httpd.refused if self._httpd is not None else 0

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def wait_stop(self, timeout_s: float) -> bool:
        return self._stop.wait(timeout_s)

    # -- the subscriber thread --------------------------------------------------------------

    @property
    def asks_status(self) -> bool:
        """Whether the view follows the nodes' liveness through the control node."""
        return self.status_endpoint is not None

    def _poll_status(self) -> None:
        lower_priority()
        assert self.status_endpoint is not None
        with Client(self.status_endpoint, STATUS_TIMEOUT_S, ctx=self._ctx) as client:
            while not self._stop.is_set():
                try:
                    reply = client.call("status")
                except ClientError as exc:  # a control node that does not answer is news
                    self.state.update_status(None, str(exc))
                else:
                    self.state.update_status(reply if isinstance(reply, dict) else None)
                self._stop.wait(STATUS_INTERVAL_S)

    def _receive(self) -> None:
        lower_priority()
        sock = self._sock
        assert sock is not None
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if poller.poll(_POLL_MS):
                    self._drain(sock)
        except zmq.ZMQError as exc:
            if not self._stop.is_set():
                self.log.error("web view lost its telemetry socket", error=str(exc))

    def _drain(self, sock: zmq.Socket) -> None:
        for _ in range(_DRAIN):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            try:
                message = bus.decode(frames)
            except bus.MalformedMessage:
                self.state.count_malformed()
                continue
            try:
                self.state.update(message)
            except Exception:  # a viewer bug must not end the view, let alone the daemon
                self.state.count_error()
                if not self._error_logged:
                    self._error_logged = True
                    self.log.exception("web view could not fold a message", topic=message.topic)

    # -- requests (HTTP threads) ------------------------------------------------------------

    def host_allowed(self, host_header: str) -> bool:
        """Whether a request's ``Host`` is one of ours (against DNS rebinding, on loopback)."""
        if not self.loopback_only:
            return True
        host = host_name(host_header)
        return host in _LOOPBACK_NAMES or host == self.host.strip("[]").lower()


def start_for_daemon(
    cfg: Any,
    endpoints: Iterable[str],
    ctx: zmq.Context,
    log: Any,
    *,
    commands: str | None = None,
    pupil: np.ndarray | None = None,
) -> WebView | None:
    """The daemon's web view as ``cfg.web`` asks, started; None if disabled or if it cannot
    start (logged: the loop runs without its page rather than not at all).

    ``endpoints`` are the nodes' publish endpoints, which the control node relays to the
    public telemetry: the view reads them directly, so that it needs no CurveZMQ key when
    ``[control.auth]`` secures the public socket. ``commands`` is the control node's bound
    command endpoint, asked for the nodes' liveness, unless ``[control.auth]`` secures it
    (the view holds no client key). ``pupil`` is the F&F pupil, if this process knows it.
    """
    web = cfg.web
    if not web.enabled:
        return None
    status_endpoint = commands if cfg.control.auth is None else None
    if commands is not None and status_endpoint is None:
        log.warning("web view without the nodes' liveness: the command socket needs a key")
    try:
        view = WebView(
            endpoints,
            host=web.host,
            port=web.port,
            history=web.history,
            allow_remote=web.allow_remote,
            ctx=ctx,
            heartbeat_s=cfg.bus.heartbeat_s,
            status_endpoint=status_endpoint,
            pupil=pupil,
        )
        view.start()
    except (OSError, ValueError, bus.BusError) as exc:
        log.error("web view not started; the loop runs without it", error=str(exc))
        return None
    return view
