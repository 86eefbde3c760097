"""The daemon's live web page: a telemetry subscriber and a small read-only HTTP server.

:class:`WebView` subscribes to telemetry on its own thread, folds what it receives into a :class:`~ffloop.web.state.LiveState`, and serves it with the standard
library's threading HTTP server (``docs/web.md``)::

    GET /                 the page (and /app.js, /style.css)
    GET /api/state        loop, iteration, Strehl, counters, history (?since=N: newer points)
    GET /api/frame        the latest telemetry.frame (also /api/correction, /api/applied)
    GET /api/events       Server-Sent Events: one "state" message per change, at most 10 per s

Nothing here can change the loop: there is no write endpoint, and the command socket stays
the only way to drive it. Bad requests get a JSON error (400, 403, 404, 405, 503); every
failure stays inside this component so that the daemon never stops because of a viewer.
Memory is bounded: the latest image per stream, ``history`` metrics points, a bounded receive
queue, a bounded number of connections.
"""

from __future__ import annotations

import base64
import contextlib
import ipaddress
import json
import re
import socket
import sys
import threading
import time
from collections.abc import Iterable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import TracebackType
from typing import Any, Self
from urllib.parse import parse_qs, urlsplit

import zmq

from ffloop import bus, logs
from ffloop.web import page
from ffloop.web.state import IMAGE_TOPICS, LiveState

__all__ = [
    "MAX_CONNECTIONS",
    "MAX_STREAMS",
    "STREAM_INTERVAL_S",
    "WebView",
    "is_loopback",
    "start_for_daemon",
]

MAX_CONNECTIONS = 32  # open HTTP connections; more are closed at once
MAX_STREAMS = 8  # of them, event streams
STREAM_INTERVAL_S = 0.1  # least time between two event-stream messages to one client
KEEPALIVE_S = 5.0  # a comment line on an idle stream, to notice clients that went away
SOCKET_TIMEOUT_S = 10.0  # a client that stops reading is dropped after this long
RCVHWM = 100  # telemetry queued for the view before ZeroMQ drops (counted as missed)
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_POLL_MS = 100
_DRAIN = 1000  # messages folded per wake-up, so that stop is seen under a flood
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_STATIC = {
    "/": (page.INDEX_HTML, "text/html; charset=utf-8"),
    "/index.html": (page.INDEX_HTML, "text/html; charset=utf-8"),
    "/app.js": (page.APP_JS, "text/javascript; charset=utf-8"),
    "/style.css": (page.STYLE_CSS, "text/css; charset=utf-8"),
    "/favicon.svg": (page.FAVICON_SVG, "image/svg+xml"),
}
_IMAGES = {f"/api/{name}": name for name in IMAGE_TOPICS.values()}
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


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
        self.state = LiveState(history)
        self.log = logs.get_logger(node="web")
        self._ctx = ctx if ctx is not None else zmq.Context.instance()
        self._stop = threading.Event()
        self._sock: zmq.Socket | None = None
        self._httpd: _Server | None = None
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
            self._httpd = _Server((self.host, self.port), self)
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

    def _receive(self) -> None:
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

    def host_allowed(self, host_header: str | None) -> bool:
        """Whether a request's ``Host`` is one of ours (against DNS rebinding, on loopback)."""
        if not self.loopback_only or host_header is None:
            return True
        host = host_header.strip().lower()
        if host.startswith("["):
            host = host[1 : host.find("]")] if "]" in host else host
        else:
            host = host.rpartition(":")[0] if ":" in host else host
        return host in _LOOPBACK_NAMES or host == self.host.strip("[]").lower()


class _Server(ThreadingHTTPServer):
    """Threading HTTP server that joins its request threads on close and caps connections."""

    daemon_threads = False
    block_on_close = True

    def __init__(self, address: tuple[str, int], view: WebView) -> None:
        host = address[0].strip("[]")
        if ":" in host:
            self.address_family = socket.AF_INET6
        self.view = view
        self.open_requests: set[socket.socket] = set()
        self.streams = 0
        self.refused = 0
        self._count_lock = threading.Lock()
        super().__init__((host, address[1]), _Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._count_lock:
            full = len(self.open_requests) >= MAX_CONNECTIONS
            if full:
                self.refused += 1
            else:
                self.open_requests.add(request)
        if full:
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._count_lock:
                self.open_requests.discard(request)

    def abort_requests(self) -> None:
        """Cut every open connection, so that closing never waits for an idle client (a
        browser's pre-opened connection) to time out."""
        with self._count_lock:
            requests = list(self.open_requests)
        for request in requests:
            with contextlib.suppress(OSError):
                request.shutdown(socket.SHUT_RDWR)

    def open_stream(self) -> bool:
        with self._count_lock:
            if self.streams >= MAX_STREAMS:
                return False
            self.streams += 1
            return True

    def close_stream(self) -> None:
        with self._count_lock:
            self.streams -= 1

    def handle_error(self, request: Any, client_address: Any) -> None:
        # socketserver would print a traceback to stderr; a viewer's failure is a log line.
        error = repr(sys.exc_info()[1])
        self.view.log.warning("web request failed", client=str(client_address), error=error)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "ffloop-web"
    sys_version = ""
    protocol_version = "HTTP/1.0"  # one request per connection: no idle keep-alive threads
    timeout = SOCKET_TIMEOUT_S

    def log_message(self, format: str, *args: Any) -> None:
        """Requests are not logged: a page polls, and the log is for the loop."""

    def do_GET(self) -> None:
        self._route(head=False)

    def do_HEAD(self) -> None:
        self._route(head=True)

    def _refuse_method(self) -> None:
        self._error(HTTPStatus.METHOD_NOT_ALLOWED, "read-only: only GET and HEAD", allow=True)

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _refuse_method

    # -- routing ----------------------------------------------------------------------------

    def _route(self, head: bool) -> None:
        view = self.server.view
        if not view.host_allowed(self.headers.get("Host")):
            self._error(HTTPStatus.FORBIDDEN, "this server answers to localhost only")
            return
        parts = urlsplit(self.path)
        path, query = parts.path, parts.query
        if query and (path in _STATIC or path in _IMAGES or path == "/api/events"):
            self._error(HTTPStatus.BAD_REQUEST, f"{path} takes no query")
            return
        if path in _STATIC:
            text, content_type = _STATIC[path]
            self._send(HTTPStatus.OK, text.encode(), content_type, head)
        elif path == "/api/state":
            since = self._since(query)
            if since is not False:
                self._json(view.state.snapshot(since), head)
        elif path in _IMAGES:
            self._json(_image_payload(view.state, _IMAGES[path]), head)
        elif path == "/api/events":
            self._stream(head)
        else:
            self._error(HTTPStatus.NOT_FOUND, f"no such page: {path[:100]}")

    def _since(self, query: str) -> int | None | bool:
        """The ``since`` argument of /api/state (None: absent); False after a 400 was sent."""
        if not query:
            return None
        try:
            args = parse_qs(query, keep_blank_values=True, strict_parsing=True, max_num_fields=4)
        except ValueError:
            args = {"": []}
        unknown = sorted(set(args) - {"since"})
        values = args.get("since", [])
        if unknown or len(values) != 1 or not re.fullmatch(r"-?\d{1,18}", values[0]):
            self._error(HTTPStatus.BAD_REQUEST, "/api/state takes at most since=N (an integer)")
            return False
        return int(values[0])

    # -- responses --------------------------------------------------------------------------

    def _headers(self, status: HTTPStatus, content_type: str, length: int | None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Content-Security-Policy", _CSP)

    def _send(self, status: HTTPStatus, body: bytes, content_type: str, head: bool) -> None:
        self._headers(status, content_type, len(body))
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _json(self, payload: Any, head: bool, status: HTTPStatus = HTTPStatus.OK) -> None:
        body = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
        self._send(status, body, "application/json", head)

    def _error(self, status: HTTPStatus, message: str, allow: bool = False) -> None:
        body = json.dumps({"error": message, "status": int(status)}).encode()
        self._headers(status, "application/json", len(body))
        if allow:
            self.send_header("Allow", "GET, HEAD")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _stream(self, head: bool) -> None:
        server = self.server
        if not server.open_stream():
            self._error(HTTPStatus.SERVICE_UNAVAILABLE, f"at most {MAX_STREAMS} event streams")
            return
        try:
            self._headers(HTTPStatus.OK, "text/event-stream", None)
            self.end_headers()
            if not head:
                with contextlib.suppress(OSError):  # the client went away
                    self._events(server.view)
        finally:
            server.close_stream()

    def _events(self, view: WebView) -> None:
        state = view.state
        self.wfile.write(b"retry: 1000\n\n")
        since: int | None = None
        version = -1
        sent_s = 0.0
        while not view.stopping:
            wait_s = STREAM_INTERVAL_S - (time.monotonic() - sent_s)
            if wait_s > 0 and view.wait_stop(wait_s):
                return
            newer = state.wait_newer(version, KEEPALIVE_S)
            if view.stopping:
                return
            if newer == version:
                self.wfile.write(b": keepalive\n\n")
                continue
            snapshot = state.snapshot(since)
            snapshot["reset"] = since is None  # the first message carries the whole history
            version = snapshot["version"]
            since = snapshot["counters"]["metrics_points"]
            data = json.dumps(snapshot, allow_nan=False, separators=(",", ":"))
            self.wfile.write(f"event: state\nid: {version}\ndata: {data}\n\n".encode())
            sent_s = time.monotonic()


def _image_payload(state: LiveState, name: str) -> dict[str, Any]:
    image = state.image(name)
    if image is None:
        return {"name": name, "available": False}
    return {
        **image.describe(),
        "available": True,
        "dtype": "<f4",
        "data_b64": base64.b64encode(image.data.astype("<f4").tobytes()).decode("ascii"),
    }


def start_for_daemon(
    cfg: Any, endpoints: Iterable[str], ctx: zmq.Context, log: Any
) -> WebView | None:
    """The daemon's web view as ``cfg.web`` asks, started; None if disabled or if it cannot
    start (logged: the loop runs without its page rather than not at all).

    ``endpoints`` are the nodes' publish endpoints, which the control node relays to the
    public telemetry: the view reads them directly, so that it needs no CurveZMQ key when
    ``[control.auth]`` secures the public socket.
    """
    web = cfg.web
    if not web.enabled:
        return None
    try:
        view = WebView(
            endpoints,
            host=web.host,
            port=web.port,
            history=web.history,
            allow_remote=web.allow_remote,
            ctx=ctx,
        )
        view.start()
    except (OSError, ValueError, bus.BusError) as exc:
        log.error("web view not started; the loop runs without it", error=str(exc))
        return None
    return view
