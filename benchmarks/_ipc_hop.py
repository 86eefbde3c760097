"""The machine's floor for the daemon's frame path: one bare hop between two processes.

``one_way_us(size_bytes, gap_s, n, transport)`` sends ``n`` messages of ``size_bytes``, one
every ``gap_s`` (as the camera and the worker do), to a receiver in a child process that
polls for them as the nodes do, over pyzmq ipc:// (``"zmq"``) or over a lane
(``"lane"``, ffloop.lane: what the daemon's frames and corrections take over ipc://); it
returns the median and p90 of send -> received (the monotonic clock is shared by the
processes of one host). No decoding, no checks, no step: what the transport and the waking of
threads cost here, to compare the daemon's stages with (a thread woken after a long sleep on
a shared VM starts late and cold).

    python benchmarks/_ipc_hop.py child ENDPOINT N [zmq|lane]   # the receiver (one_way_us)
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

_READY = b"ready"


def one_way_us(
    size_bytes: int, gap_s: float, n: int = 200, transport: str = "zmq"
) -> dict[str, float]:
    """Median and p90 of the one-way latency, microseconds."""
    with tempfile.TemporaryDirectory(prefix="ffb-hop-") as tmp:
        endpoint = f"ipc://{tmp}/hop"
        ctx = zmq.Context()
        pub: Any
        if transport == "lane":
            from ffloop.lane import LaneSender

            pub = _Accepting(LaneSender(f"{tmp}/hop.lane"))
        else:
            pub = ctx.socket(zmq.PUB)
            pub.setsockopt(zmq.LINGER, 0)
            pub.bind(endpoint)
        child = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "child", endpoint, str(n), transport],
            stdout=subprocess.PIPE,
        )
        try:
            payload = bytes(size_bytes)
            # slow joiner: probe until the child has subscribed and said so on stdout
            assert child.stdout is not None
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                pub.send_multipart([b"probe", b"0", b""])
                if child.poll() is not None:
                    raise RuntimeError("the ipc hop child exited early")
                line = _readline_nowait(child)
                if line == _READY:
                    break
                time.sleep(0.01)
            else:
                raise RuntimeError("the ipc hop child never subscribed")
            time.sleep(0.05)
            for _ in range(n):
                time.sleep(gap_s)
                pub.send_multipart([b"hop", str(time.monotonic_ns()).encode(), payload])
            out, _ = child.communicate(timeout=30.0)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            pub.close()
            ctx.term()
    return json.loads(out.decode().strip().splitlines()[-1])


class _Accepting:
    """A lane sender that takes the child's connection while it probes."""

    def __init__(self, sender: Any) -> None:
        self.sender = sender

    def send_multipart(self, parts: list[bytes]) -> None:
        self.sender.accept()
        self.sender.send_multipart(parts)

    def close(self) -> None:
        self.sender.close()


def _readline_nowait(proc: subprocess.Popen[bytes]) -> bytes | None:
    import select

    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 0.0)
    return proc.stdout.readline().strip() if ready else None


def _child(endpoint: str, n: int, transport: str) -> None:
    ctx = zmq.Context()
    sub: Any
    if transport == "lane":
        from ffloop.lane import LaneReceiver, lane_path

        path = lane_path(endpoint)
        assert path is not None
        sub = LaneReceiver(path)
        while not sub.reconnect():
            time.sleep(0.01)
    else:
        sub = ctx.socket(zmq.SUB)
        sub.connect(endpoint)
        sub.subscribe(b"")
    poller = zmq.Poller()
    poller.register(sub, zmq.POLLIN)
    announced = False
    latencies: list[int] = []
    while len(latencies) < n:
        if not poller.poll(5000):
            break
        topic, sent, _ = sub.recv_multipart(zmq.NOBLOCK)
        now = time.monotonic_ns()
        topic, sent = bytes(topic), bytes(sent)
        if topic == b"probe":
            if not announced:
                sys.stdout.buffer.write(_READY + b"\n")
                sys.stdout.flush()
                announced = True
            continue
        latencies.append(now - int(sent))
    a = np.asarray(latencies, dtype=float) / 1e3
    result = {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "n": a.size}
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    if len(sys.argv) in (4, 5) and sys.argv[1] == "child":
        _child(sys.argv[2], int(sys.argv[3]), sys.argv[4] if len(sys.argv) == 5 else "zmq")
    else:
        size, gap = 8192, 0.0005
        print(json.dumps({"one_way_us": one_way_us(size, gap)}))
