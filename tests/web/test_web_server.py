"""The web view's HTTP side, fed by a synthetic telemetry publisher (HTTP over loopback)."""

from __future__ import annotations

import base64
import contextlib
import http.client
import json
import re
import socket
import threading

import numpy as np
import pytest
import zmq
from polling import wait_until
from web_helpers import (
    Publisher,
    amplitude_header,
    frame_header,
    get_json,
    metrics_header,
    request,
)

from ffloop import bus
from ffloop.command_server import CommandServer, Dispatcher
from ffloop.config import load_config
from ffloop.web import httpd
from ffloop.web.server import WebView, start_for_daemon


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
def live(ctx, tmp_path):
    """A started view on a test publisher: ``(view, publisher)``."""
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    view = WebView(publisher.endpoint, port=0, history=50, ctx=ctx)
    view.start()
    try:
        yield view, publisher
    finally:
        view.close()
        publisher.close()


def _publish_metrics(view: WebView, publisher: Publisher, iteration: int, strehl: float) -> None:
    publisher.join(view.state)
    publisher.send(bus.TOPIC_METRICS, metrics_header(iteration, strehl, loop="closed"))
    wait_until(lambda: view.state.iteration == iteration, 30.0, f"metrics of iteration {iteration}")


def test_the_page_and_its_assets_are_served_with_a_strict_policy(live):
    view, _ = live
    status, headers, body = request(view.url, "/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert "script-src 'self'" in headers["Content-Security-Policy"]
    page = body.decode()
    for element in ('id="frame-canvas"', 'id="correction-canvas"', 'id="strehl-line"'):
        assert element in page
    # FF-GS's map is on the page but hidden until its telemetry comes
    assert '<figure id="amplitude-figure" hidden data-optional>' in page
    links = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert links and all(link.startswith("/") and not link.startswith("//") for link in links)
    status, headers, body = request(view.url, "/app.js")
    assert status == 200 and headers["Content-Type"].startswith("text/javascript")
    assert b"EventSource" in body
    status, headers, _ = request(view.url, "/style.css")
    assert status == 200 and headers["Content-Type"].startswith("text/css")


def test_state_follows_the_telemetry(live):
    view, publisher = live
    assert get_json(view.url, "/api/state")["iteration"] is None
    _publish_metrics(view, publisher, 1, 0.3)
    _publish_metrics(view, publisher, 2, 0.7)
    state = get_json(view.url, "/api/state")
    assert state["loop"] == "closed" and state["iteration"] == 2
    assert state["strehl_estimate"] == 0.7 and state["frame_to_applied_us"] == 1502.0
    assert [p["iteration"] for p in state["history"]][-1] == 2
    newest = state["history"][-1]["n"]
    assert get_json(view.url, f"/api/state?since={newest}")["history"] == []


def test_images_come_back_as_published(live):
    view, publisher = live
    assert get_json(view.url, "/api/frame") == {"name": "frame", "available": False}
    frame = np.random.default_rng(1).normal(size=(32, 32))
    publisher.send_until(
        lambda: view.state.image("frame") is not None,
        bus.TOPIC_TELEMETRY_FRAME,
        frame_header(5, 0),
        frame,
    )
    correction = np.linspace(-1, 1, 40 * 40).reshape(40, 40)
    header = {"kind": "correction", "command_id": 9, "timestamp_ns": 1, "iteration": 4, "seq": 0}
    publisher.send_until(
        lambda: view.state.image("correction") is not None,
        bus.TOPIC_TELEMETRY_CORRECTION,
        header,
        correction,
    )
    got = get_json(view.url, "/api/frame")
    assert got["available"] and got["shape"] == [32, 32] and got["dtype"] == "<f4"
    pixels = np.frombuffer(base64.b64decode(got["data_b64"]), "<f4").reshape(32, 32)
    np.testing.assert_allclose(pixels, frame, rtol=1e-6)
    assert got["header"]["frame_number"] == 5
    got = get_json(view.url, "/api/correction")
    assert got["header"]["iteration"] == 4 and got["min"] == -1.0 and got["max"] == 1.0
    assert get_json(view.url, "/api/applied")["available"] is False
    assert get_json(view.url, "/api/amplitude")["available"] is False
    amplitude = np.linspace(0, 1, 24 * 24).reshape(24, 24)
    publisher.send_until(
        lambda: view.state.image("amplitude") is not None,
        bus.TOPIC_TELEMETRY_AMPLITUDE,
        amplitude_header(4),
        amplitude,
    )
    got = get_json(view.url, "/api/amplitude")
    assert got["header"]["iteration"] == 4 and got["min"] == 0.0 and got["max"] == 1.0


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS"])
def test_nothing_can_be_written(live, method):
    view, _ = live
    before = view.state.version
    status, headers, body = request(view.url, "/api/state", method, body=b'{"cmd": "start"}')
    assert status == 405 and headers["Allow"] == "GET, HEAD"
    assert "read-only" in json.loads(body)["error"]
    assert view.state.version == before


@pytest.mark.parametrize(
    ("path", "status"),
    [
        ("/nope", 404),
        ("/api/ctl", 404),
        ("/../etc/passwd", 404),
        ("/api/state?since=abc", 400),
        ("/api/state?since=1&since=2", 400),
        ("/api/state?cmd=stop", 400),
        ("/api/state?since", 400),
        ("/api/frame?x=1", 400),
        ("/?a=b", 400),
    ],
)
def test_bad_requests_get_a_json_error(live, path, status):
    view, _ = live
    got, headers, body = request(view.url, path)
    assert got == status and headers["Content-Type"] == "application/json"
    assert json.loads(body)["status"] == status


def test_other_hosts_are_refused_on_loopback(live):
    view, _ = live
    status, _, body = request(view.url, "/api/state", headers={"Host": "evil.example:80"})
    assert status == 403 and b"localhost" in body
    port = view.port
    for host in (f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}"):
        assert request(view.url, "/api/state", headers={"Host": host})[0] == 200


def test_head_answers_without_a_body(live):
    view, _ = live
    status, headers, body = request(view.url, "/api/state", "HEAD")
    assert status == 200 and headers["Content-Type"] == "application/json" and body == b""
    assert request(view.url, "/nope", "HEAD")[0] == 404


def _open_stream(view: WebView) -> tuple[http.client.HTTPConnection, http.client.HTTPResponse]:
    conn = http.client.HTTPConnection("127.0.0.1", view.port, timeout=5)
    conn.request("GET", "/api/events")
    return conn, conn.getresponse()


def _next_event(response: http.client.HTTPResponse) -> dict:
    data = None
    while True:
        line = response.readline()
        assert line, "the stream ended"
        if line.startswith(b"data: "):
            data = json.loads(line[6:])
        elif line == b"\n" and data is not None:
            return data


def test_the_event_stream_sends_the_history_once_then_news(live):
    view, publisher = live
    _publish_metrics(view, publisher, 1, 0.3)
    conn, response = _open_stream(view)
    try:
        assert response.status == 200
        assert response.headers["Content-Type"] == "text/event-stream"
        first = _next_event(response)
        assert first["reset"] is True and [p["iteration"] for p in first["history"]] == [1]
        _publish_metrics(view, publisher, 2, 0.5)
        news = _next_event(response)
        while news["iteration"] != 2:
            news = _next_event(response)
        assert news["reset"] is False and [p["iteration"] for p in news["history"]] == [2]
    finally:
        conn.close()


def test_event_streams_are_capped(live, monkeypatch):
    view, _ = live
    monkeypatch.setattr(httpd, "MAX_STREAMS", 2)
    opened = [_open_stream(view) for _ in range(2)]
    try:
        for _, response in opened:
            assert response.status == 200
            _next_event(response)
        status, _, body = request(view.url, "/api/events")
        assert status == 503 and b"at most 2" in body
    finally:
        for conn, _ in opened:
            conn.close()


def test_malformed_telemetry_is_counted_and_the_view_goes_on(live):
    view, publisher = live
    wait_until(
        lambda: (
            publisher.sock.send_multipart([b"telemetry.metrics", b"\xc1garbage"])
            or view.state.malformed
        ),
        5.0,
        "a malformed message counted",
    )
    _publish_metrics(view, publisher, 3, 0.9)
    assert get_json(view.url, "/api/state")["counters"]["malformed"] >= 1


def test_close_ends_open_streams_frees_the_port_and_joins_its_threads(ctx, tmp_path):
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    before = set(threading.enumerate())
    view = WebView(publisher.endpoint, port=0, ctx=ctx)
    view.start()
    conn, response = _open_stream(view)
    _next_event(response)
    view.close()
    try:
        assert response.read() == b""  # the stream ended
    finally:
        conn.close()
        publisher.close()
    assert set(threading.enumerate()) <= before
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", view.port), timeout=2).close()


def _trickle(sock: socket.socket, stop: threading.Event, every_s: float) -> None:
    """Send a request head one byte at a time, never finishing it (slowloris)."""
    sock.sendall(b"GET /api/state HTTP/1.1\r\nHost: localhost\r\n")
    with contextlib.suppress(OSError):
        while not stop.wait(every_s):
            sock.sendall(b"X")


def test_clients_trickling_headers_lock_nobody_out(ctx, tmp_path, monkeypatch):
    monkeypatch.setattr(httpd, "MAX_CONNECTIONS", 8)
    monkeypatch.setattr(httpd.Handler, "timeout", 60.0)  # per receive: never reached
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    view = WebView(publisher.endpoint, port=0, ctx=ctx)
    view.start()
    stop = threading.Event()
    slow = [socket.create_connection(("127.0.0.1", view.port), timeout=5) for _ in range(16)]
    threads = [threading.Thread(target=_trickle, args=(s, stop, 0.1)) for s in slow]
    try:
        for thread in threads:
            thread.start()
        wait_until(lambda: view.open_connections == 8, 10.0, "every connection taken")
        for _ in range(3):  # a newcomer is served each time, the oldest trickler makes room
            assert request(view.url, "/api/state")[0] == 200
        assert view.refused_connections == 0
        closing = threading.Thread(target=view.close)
        closing.start()
        closing.join(20.0)
        assert not closing.is_alive()  # nor do they hold the close
    finally:
        stop.set()
        for thread in threads:
            thread.join()
        view.close()
        publisher.close()
        for s in slow:
            s.close()


def test_a_request_head_has_a_deadline_however_it_trickles(live, monkeypatch):
    view, _ = live
    monkeypatch.setattr(httpd, "HEAD_DEADLINE_S", 1.0)
    monkeypatch.setattr(httpd.Handler, "timeout", 60.0)
    stop = threading.Event()
    sock = socket.create_connection(("127.0.0.1", view.port), timeout=30)
    thread = threading.Thread(target=_trickle, args=(sock, stop, 0.05))
    thread.start()
    try:
        wait_until(lambda: view.open_connections == 1, 10.0, "the connection served")
        sock.settimeout(30)
        assert sock.recv(100) == b""  # closed by the server, well before 60 s
        wait_until(lambda: view.open_connections == 0, 10.0, "the connection dropped")
    finally:
        stop.set()
        thread.join()
        sock.close()


def _raw(view: WebView, data: bytes) -> bytes:
    """Send raw bytes, read the answer until the server closes."""
    with socket.create_connection(("127.0.0.1", view.port), timeout=10) as sock:
        sock.sendall(data)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def _status_and_json(answer: bytes) -> tuple[int, dict]:
    head, _, body = answer.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    assert b"Content-Type: application/json" in head, head
    return status, json.loads(body)


def test_http_0_9_gets_an_immediate_answer(live, monkeypatch):
    view, _ = live
    monkeypatch.setattr(httpd, "HEAD_DEADLINE_S", 60.0)
    monkeypatch.setattr(httpd.Handler, "timeout", 60.0)
    with socket.create_connection(("127.0.0.1", view.port), timeout=5) as sock:
        sock.sendall(b"GET /\r\n")
        chunks = []
        while chunk := sock.recv(65536):  # a 5 s socket timeout fails the test
            chunks.append(chunk)
    status, body = _status_and_json(b"".join(chunks))
    assert status == 400 and "HTTP/0.9" in body["error"]


@pytest.mark.parametrize(
    "line",
    [b"\x16\x03\x01garbage here\r\n", b"GET / HTTP/9.9\r\n", b"GET / FOO/1.0\r\n"],
    ids=["binary", "version", "protocol"],
)
def test_a_garbage_request_line_gets_a_json_error(live, line):
    view, _ = live
    status, body = _status_and_json(_raw(view, line + b"Host: localhost\r\n\r\n"))
    assert status in (400, 505) and body["status"] == status


@pytest.mark.parametrize(
    "head",
    [
        b"GET /api/state HTTP/1.1\r\n\r\n",
        b"GET /api/state HTTP/1.0\r\n\r\n",
        b"GET /api/state HTTP/1.1\r\nHost: localhost\r\nHost: evil.com\r\n\r\n",
        b"GET /api/state HTTP/1.1\r\nHost: localhost\r\nHost: localhost\r\n\r\n",
        b"GET http://evil.com/api/state HTTP/1.1\r\nHost: localhost\r\n\r\n",
        b"GET http://evil.com/ HTTP/1.1\r\nHost: evil.com\r\n\r\n",
        b"GET ftp://localhost/ HTTP/1.1\r\nHost: localhost\r\n\r\n",
    ],
    ids=[
        "no-host",
        "no-host-1.0",
        "two-hosts",
        "same-host-twice",
        "absolute",
        "absolute-both",
        "scheme",
    ],
)
def test_requests_without_one_host_of_ours_get_400(live, head):
    view, _ = live
    status, body = _status_and_json(_raw(view, head))
    assert status == 400 and body["status"] == 400


def test_an_absolute_uri_naming_this_server_is_served(live):
    view, _ = live
    for host in ("localhost", "127.0.0.1", f"127.0.0.1:{view.port}", "[::1]"):
        head = f"GET http://{host}/api/state HTTP/1.1\r\nHost: localhost\r\n\r\n"
        status, body = _status_and_json(_raw(view, head.encode()))
        assert status == 200 and "loop" in body


def test_a_network_address_must_be_an_explicit_choice(ctx):
    with pytest.raises(ValueError, match="allow_remote"):
        WebView("inproc://x", host="0.0.0.0", ctx=ctx)
    with pytest.raises(ValueError, match="port"):
        WebView("inproc://x", port=70000, ctx=ctx)
    with pytest.raises(ValueError, match="endpoint"):
        WebView("http://x", ctx=ctx)


def test_the_config_section_validates_and_defaults_to_off():
    web = load_config(None).web
    assert not web.enabled and web.host == "127.0.0.1" and web.port == 8080
    with pytest.raises(ValueError, match="allow_remote"):
        load_config(None, ['web.host="0.0.0.0"'])
    with pytest.raises(ValueError, match=r"web\.host"):
        load_config(None, ['web.host="example.org"'])
    with pytest.raises(ValueError, match=r"web\.hsitory: unknown key"):
        load_config(None, ["web.hsitory=5"])
    assert load_config(None, ['web.host="0.0.0.0"', "web.allow_remote=true"]).web.allow_remote


def test_a_port_in_use_leaves_the_daemon_without_its_page(ctx, tmp_path):
    class Log:
        def __init__(self) -> None:
            self.errors: list[tuple[str, dict]] = []

        def error(self, event: str, **kw: object) -> None:
            self.errors.append((event, kw))

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        port = taken.getsockname()[1]
        cfg = load_config(None, ["web.enabled=true", f"web.port={port}"])
        log = Log()
        assert start_for_daemon(cfg, [f"ipc://{tmp_path}/tlm"], ctx, log) is None
        assert log.errors and "not started" in log.errors[0][0]
        assert start_for_daemon(load_config(None), [f"ipc://{tmp_path}/t"], ctx, log) is None
    finally:
        taken.close()


def test_healthz_and_metrics_follow_the_telemetry_and_the_nodes(ctx, tmp_path):
    alive = {"camera": True, "worker": True, "actuator": True}

    def status(args):
        nodes = {name: {"alive": up, "last_seen_s": 0.1} for name, up in alive.items()}
        return {"loop": "closed", "iteration": 3, "nodes": nodes}

    server = CommandServer(Dispatcher({"status": status}), f"ipc://{tmp_path}/cmd", ctx=ctx)
    server.start()
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    view = WebView(
        publisher.endpoint, port=0, ctx=ctx, heartbeat_s=0.5, status_endpoint=server.endpoint
    )
    view.start()
    try:
        status_code, _, body = request(view.url, "/healthz")
        assert status_code == 503 and json.loads(body)["ok"] is False
        heartbeat = {"kind": "event", "event": "state", "node": "worker", "loop": "closed"}

        def healthy():
            publisher.send(bus.TOPIC_EVENT, {**heartbeat, "iteration": 3})
            return request(view.url, "/healthz")[0] == 200

        wait_until(healthy, 10.0, "/healthz to say 200")
        status_code, headers, body = request(view.url, "/metrics")
        assert status_code == 200
        assert headers["Content-Type"] == "text/plain; version=0.0.4; charset=utf-8"
        assert 'ffloop_node_alive{node="worker"} 1' in body.decode().splitlines()
        alive["worker"] = False
        got = wait_until(
            lambda: (r := request(view.url, "/healthz"))[0] == 503 and json.loads(r[2]),
            10.0,
            "/healthz to say 503",
        )
        assert "the worker node is lost" in got["reasons"]
        assert got["nodes"]["worker"] is False
    finally:
        view.close()
        publisher.close()
        server.stop()


def test_the_pupil_is_served_for_the_correction_maps(ctx, tmp_path):
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    pupil = np.zeros((6, 6))
    pupil[1:5, 1:5] = 0.7
    with WebView(publisher.endpoint, port=0, ctx=ctx, pupil=pupil) as view:
        got = get_json(view.url, "/api/pupil")
        mask = np.frombuffer(base64.b64decode(got["data_b64"]), "<f4").reshape(got["shape"])
        np.testing.assert_array_equal(mask, pupil > 0)
    publisher.close()
