"""Helpers of the web view tests (imported by name: no package here)."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from ffloop import bus


def request(
    url: str,
    path: str,
    method: str = "GET",
    headers: dict[str, str] | None = None,
    body: bytes | None = None,
) -> tuple[int, dict[str, str], bytes]:
    """One HTTP request (errors are answers too): status, headers, body."""
    host_port = url.removeprefix("http://").rstrip("/")
    host, _, port = host_port.rpartition(":")
    conn = http.client.HTTPConnection(host.strip("[]"), int(port), timeout=5)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        response = conn.getresponse()
        return response.status, dict(response.getheaders()), response.read()
    finally:
        conn.close()


def get_json(url: str, path: str) -> Any:
    status, _, body = request(url, path)
    assert status == 200, (status, body)
    return json.loads(body)


def metrics_header(iteration: int, strehl: float, **extra: Any) -> dict[str, Any]:
    return {
        "kind": bus.KIND_METRICS,
        "iteration": iteration,
        "strehl_estimate": strehl,
        "residual_estimate_rad": 0.5,
        "latencies_us": {"step": 300.0, "frame_to_applied": 1500.0 + iteration},
        "frames_received": 10 * iteration,
        "frames_dropped": 1,
        "seq": iteration - 1,
        **extra,
    }


def frame_header(frame_number: int, seq: int) -> dict[str, Any]:
    return {
        "kind": bus.KIND_FRAME,
        "frame_number": frame_number,
        "timestamp_ns": 1,
        "exposure_s": 1e-3,
        "saturated": False,
        "command_id": 3,
        "seq": seq,
    }


def amplitude_header(iteration: int, seq: int = 0) -> dict[str, Any]:
    """Of FF-GS's ``telemetry.amplitude``."""
    return {
        "kind": bus.KIND_AMPLITUDE,
        "command_id": iteration,
        "timestamp_ns": 1,
        "iteration": iteration,
        "seq": seq,
    }


def message(topic: str, header: dict[str, Any], *arrays: np.ndarray) -> bus.Message:
    """A message as a subscriber decodes it (through the real wire format)."""
    frames = bus.encode(topic, header, *arrays)
    return bus.decode([bytes(f) for f in frames])


class Publisher:
    """A PUB socket standing in for the daemon's telemetry."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        self.sock = bus.make_pub(ctx, endpoint, 1000)
        self.endpoint = bus.last_endpoint(self.sock)
        self.joined = False

    def join(self, state: Any) -> None:
        """Repeat a bare worker heartbeat (no iteration, no loop: it changes nothing shown)
        until the view's ``state`` has it. From then on messages arrive in order, once each:
        send each once, since the view folds a repeated one in twice."""
        if not self.joined:
            heartbeat = {"kind": "event", "event": "state", "node": "worker"}
            self.send_until(lambda: state.worker_message_s, bus.TOPIC_EVENT, heartbeat)
            self.joined = True

    def send(self, topic: str, header: dict[str, Any], *arrays: np.ndarray) -> None:
        bus.send(self.sock, topic, header, *arrays)

    def send_until(
        self, seen: Callable[[], Any], topic: str, header: dict[str, Any], *arrays: np.ndarray
    ) -> None:
        """Repeat one message until ``seen()`` (the subscription takes a moment to arrive)."""
        deadline = time.monotonic() + 5.0
        pause = threading.Event()
        while not seen():
            if time.monotonic() > deadline:
                raise AssertionError(f"the view never received {topic}")
            self.send(topic, header, *arrays)
            pause.wait(0.02)

    def close(self) -> None:
        self.sock.close(linger=0)


CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)


class ChromiumMissing(RuntimeError):
    """Headless Chromium, its driver or selenium is not installed."""


def chromium(profile_dir: Path, log_path: Path, window: tuple[int, int] = (1200, 1000)) -> Any:
    """A headless Chromium driven by selenium, through the system's chromedriver (Selenium
    Manager downloads nothing)."""
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        raise ChromiumMissing(
            f"headless Chromium is not installed ({CHROMIUM}, {CHROMEDRIVER}): "
            "apt-get install chromium chromium-driver"
        )
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise ChromiumMissing("selenium is not installed: pip install -e '.[test]'") from None
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*CHROMIUM_FLAGS, f"--window-size={window[0]},{window[1]}"):
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile_dir}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=CHROMEDRIVER, log_output=str(log_path))
    return webdriver.Chrome(service=service, options=options)


# ``ffloop run`` processes as under systemd (tests/daemon/daemon_processes.py), with quick node
# checks and heartbeats so that losses show within seconds, and the page on.
PROCESS_LAYOUT = {"hardware": ["camera", "actuator"], "worker": ["worker"], "control": ["control"]}


def process_settings(port: int) -> tuple[str, ...]:
    return (
        "control.node_check_interval_s=0.2",
        "control.node_lost_s=1.0",
        "bus.node_timeout_s=0.5",
        "bus.heartbeat_s=0.5",
        "web.enabled=true",
        f"web.port={port}",
    )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
