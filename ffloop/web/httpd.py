"""The web view's HTTP side: a bounded threading HTTP server, its read-only routes, request
heads under a deadline, and the JSON, image and event-stream payloads (``docs/web.md``).

:class:`Server` serves what a :class:`~ffloop.web.server.WebView` holds; nothing here talks to
the loop.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import re
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from ffloop.web import health, page
from ffloop.web.state import IMAGE_TOPICS, LiveState

if TYPE_CHECKING:
    from ffloop.web.server import WebView

MAX_CONNECTIONS = 32  # open HTTP connections; more are closed at once
MAX_STREAMS = 8  # of them, event streams
STREAM_INTERVAL_S = 0.1  # least time between two event-stream messages to one client
KEEPALIVE_S = 5.0  # a comment line on an idle stream, to notice clients that went away
SOCKET_TIMEOUT_S = 10.0  # a client that stops reading is dropped after this long
HEAD_DEADLINE_S = 5.0  # to send the whole request line and headers, however slowly
NICE = 10  # added to the view's threads' nice value: the loop's threads come first
_STATIC = {
    "/": (page.INDEX_HTML, "text/html; charset=utf-8"),
    "/index.html": (page.INDEX_HTML, "text/html; charset=utf-8"),
    "/app.js": (page.APP_JS, "text/javascript; charset=utf-8"),
    "/style.css": (page.STYLE_CSS, "text/css; charset=utf-8"),
    "/favicon.svg": (page.FAVICON_SVG, "image/svg+xml"),
}
_IMAGES = {f"/api/{name}": name for name in IMAGE_TOPICS.values()}
_NO_QUERY = frozenset({*_STATIC, *_IMAGES, "/api/events", "/api/pupil", "/healthz", "/metrics"})
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


def host_name(authority: str) -> str:
    """The host of a ``Host`` header or URI authority, lower case, without port or brackets."""
    host = authority.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rpartition(":")[0] if ":" in host else host


def lower_priority() -> None:
    """Raise the calling thread's nice value by ``NICE`` (Linux threads have their own), so
    that a busy page never takes CPU time from the loop."""
    with contextlib.suppress(OSError, AttributeError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + NICE, 19))


class Server(ThreadingHTTPServer):
    """Threading HTTP server that joins its request threads on close and caps connections."""

    daemon_threads = False
    block_on_close = True

    def __init__(self, address: tuple[str, int], view: WebView) -> None:
        host = address[0].strip("[]")
        if ":" in host:
            self.address_family = socket.AF_INET6
        self.view = view
        # Open connections, and when each started if it is still sending its request head.
        self.open_requests: dict[socket.socket, float | None] = {}
        self.streams = 0
        self.refused = 0
        self.evicted = 0
        self._count_lock = threading.Lock()
        super().__init__((host, address[1]), Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        victim = None
        with self._count_lock:
            full = len(self.open_requests) >= MAX_CONNECTIONS
            if full:
                # Room for the newcomer at the expense of the slowest sender of a head.
                slow = [(t, r) for r, t in self.open_requests.items() if t is not None]
                if slow:
                    victim = min(slow, key=lambda pair: pair[0])[1]
                    self.open_requests.pop(victim)
                    self.evicted += 1
                    full = False
                else:
                    self.refused += 1
            if not full:
                self.open_requests[request] = time.monotonic()
        if victim is not None:
            with contextlib.suppress(OSError):
                victim.shutdown(socket.SHUT_RDWR)  # its thread sees the end and finishes
        if full:
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        lower_priority()
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._count_lock:
                self.open_requests.pop(request, None)

    def head_received(self, request: Any) -> None:
        """The connection sent its whole request head: no longer a candidate for eviction."""
        with self._count_lock:
            if request in self.open_requests:
                self.open_requests[request] = None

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


class HeadDeadline(io.RawIOBase):
    """A socket's reads, each allowed only what is left of one deadline (until lifted), so that
    a client sending its head one byte at a time cannot hold a connection for long."""

    def __init__(self, sock: socket.socket, deadline_s: float) -> None:
        super().__init__()
        self._sock = sock
        self.deadline: float | None = time.monotonic() + deadline_s

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        if self.deadline is not None:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("the request head took too long")
            self._sock.settimeout(min(left, SOCKET_TIMEOUT_S))
        return self._sock.recv_into(buffer)

    def lift(self) -> None:
        self.deadline = None
        self._sock.settimeout(SOCKET_TIMEOUT_S)


class Handler(BaseHTTPRequestHandler):
    server: Server
    server_version = "ffloop-web"
    sys_version = ""
    protocol_version = "HTTP/1.0"  # one request per connection: no idle keep-alive threads
    timeout = SOCKET_TIMEOUT_S
    raw_requestline: bytes  # set by the standard library before parse_request

    def log_message(self, format: str, *args: Any) -> None:
        """Requests are not logged: a page polls, and the log is for the loop."""

    def setup(self) -> None:
        super().setup()
        self.rfile.close()
        self._head = HeadDeadline(self.connection, HEAD_DEADLINE_S)
        self.rfile = io.BufferedReader(self._head)

    def parse_request(self) -> bool:
        words = self.raw_requestline.decode("iso-8859-1").split()
        if len(words) == 2:
            # HTTP/0.9 has no headers to wait for and no status line: answer (as 1.0) and close.
            self.close_connection = True
            self.command, self.request_version = words[0], "HTTP/1.0"
            self.requestline = " ".join(words)
            self.send_error(HTTPStatus.BAD_REQUEST, "HTTP/0.9 is not served: use HTTP/1.0 or 1.1")
            return False
        if not super().parse_request():
            return False
        self._head.lift()
        self.server.head_received(self.request)
        return True

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """Errors found by the standard library's parsing, as JSON like ours."""
        if self.request_version == "HTTP/0.9":
            self.request_version = "HTTP/1.0"  # a status line, whatever the client sent
        self.close_connection = True
        status = HTTPStatus(code)
        self._error(status, message or status.phrase)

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
        hosts = self.headers.get_all("Host") or []
        if len(hosts) != 1:
            self._error(
                HTTPStatus.BAD_REQUEST, f"a request needs one Host header, got {len(hosts)}"
            )
            return
        parts = urlsplit(self.path)
        if not self.path.startswith("/"):
            # The absolute form: its authority is the host asked for (RFC 9112, 3.2.2).
            authority = parts.netloc if parts.scheme == "http" else ""
            if (
                not authority
                or not view.host_allowed(authority)
                or (not view.loopback_only and host_name(authority) != host_name(hosts[0]))
            ):
                self._error(HTTPStatus.BAD_REQUEST, "an absolute URI must name this server")
                return
        if not view.host_allowed(hosts[0]):
            self._error(HTTPStatus.FORBIDDEN, "this server answers to localhost only")
            return
        path, query = parts.path or "/", parts.query
        if query and path in _NO_QUERY:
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
        elif path == "/api/pupil":
            self._json(_pupil_payload(view.pupil), head)
        elif path == "/healthz":
            report = health.health(view.state.snapshot(since=0), view.asks_status)
            ok = HTTPStatus.OK if report["ok"] else HTTPStatus.SERVICE_UNAVAILABLE
            self._json(report, head, ok)
        elif path == "/metrics":
            snapshot = view.state.snapshot(since=view.state.points)
            text = health.exposition(snapshot, view.state.status_numbers(), view.asks_status)
            self._send(HTTPStatus.OK, text.encode(), health.METRICS_CONTENT_TYPE, head)
        elif path == "/api/events":
            self._stream(head)
        else:
            self._error(HTTPStatus.NOT_FOUND, f"no such page: {path[:100]}")

    def _since(self, query: str) -> int | bool | None:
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
        runs = 0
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
            if snapshot["worker_runs"] != runs:  # a new worker: its history only, from scratch
                snapshot = state.snapshot()
            # The first message, and the first after a worker restart, carry the whole history.
            snapshot["reset"] = snapshot["worker_runs"] != runs
            runs = snapshot["worker_runs"]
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


def _pupil_payload(pupil: np.ndarray | None) -> dict[str, Any]:
    if pupil is None:
        return {"name": "pupil", "available": False}
    return {
        "name": "pupil",
        "available": True,
        "shape": list(pupil.shape),
        "dtype": "<f4",
        "data_b64": base64.b64encode(pupil.astype("<f4").tobytes()).decode("ascii"),
    }
