"""What the web view knows of the loop, folded one telemetry message at a time.

:class:`LiveState` is pure bookkeeping (no sockets, no threads of its own): the latest image of
each image stream, the loop's state and counters, a bounded history of the metrics, how old the
worker's telemetry is, the nodes' liveness from the control node's status, and the worker's
restarts (which clear what the dead worker showed). It is
locked, so that the subscriber thread can update it while HTTP threads read snapshots, and it
wakes readers waiting for news (:meth:`LiveState.wait_newer`).
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from ffloop import bus
from ffloop.record.segment import SequenceTracker, sequence_field, tracker_key

__all__ = ["IMAGE_TOPICS", "MAX_IMAGE_PX", "NODES", "Image", "LiveState", "shrink"]

# Image streams shown, by the name of their endpoint (/api/<name>).
IMAGE_TOPICS = {
    bus.TOPIC_TELEMETRY_FRAME: "frame",
    bus.TOPIC_TELEMETRY_CORRECTION: "correction",
    bus.TOPIC_TELEMETRY_APPLIED: "applied",
    bus.TOPIC_TELEMETRY_AMPLITUDE: "amplitude",  # FF-GS only: the page shows it once it comes
}
NODES = ("camera", "worker", "actuator")  # as ``ctl status`` reports them under ``nodes``
# Larger images are block-averaged down for the page: a 512 px F&F frame would be 1 MB a fetch.
MAX_IMAGE_PX = 256
_ENVELOPE = frozenset({"v", "kind", "arrays"})
_EVENT_SKIP = _ENVELOPE | {"event", "node", "seq", "timestamp_ns"}
_N_EVENTS = 20
_MAX_EVENT_FIELDS = 8
_MAX_TEXT = 80
# Header fields of an image kept for the page (the rest is on the bus for whoever wants it).
_IMAGE_FIELDS = ("frame_number", "iteration", "command_id", "timestamp_ns", "reason", "clipped")
_SETTINGS = ("gain", "leak", "n_stack", "cutoff_px")
# Telemetry published by the worker: its silence is what makes the page stale (the camera's
# bench messages keep coming when the worker is dead).
_WORKER_TOPICS = frozenset({bus.TOPIC_METRICS, *IMAGE_TOPICS})
# What a snapshot says before the first metrics message.
_NO_METRICS: dict[str, Any] = {
    "strehl_estimate": None,
    "residual_estimate_rad": None,
    "latencies_us": {},
    "frame_to_applied_us": None,
    "frames_received": None,
    "frames_dropped": None,
    "frames_skipped": None,
    "command_id": None,
    **dict.fromkeys(_SETTINGS),
}


def _num(value: Any) -> float | None:
    """A JSON-safe number: finite floats and ints, else None (JSON has no NaN)."""
    if type(value) in (int, float) and math.isfinite(value):
        return value
    return None


def _int(value: Any) -> int | None:
    return value if type(value) is int else None


def _scalar(value: Any) -> Any:
    if isinstance(value, str):
        return value[:_MAX_TEXT]
    if type(value) is bool or value is None:
        return value
    return _num(value)


def shrink(array: np.ndarray, max_px: int = MAX_IMAGE_PX) -> np.ndarray:
    """``array`` as float32, block-averaged by the least integer factor that brings both sides
    to at most ``max_px`` (edge rows and columns that do not fill a block are cut)."""
    image = np.asarray(array, dtype=np.float32)
    factor = -(-max(image.shape) // max_px)
    if factor <= 1:
        return image.copy()
    rows, cols = image.shape[0] // factor, image.shape[1] // factor
    blocks = image[: rows * factor, : cols * factor].reshape(rows, factor, cols, factor)
    return blocks.mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


@dataclass(frozen=True)
class Image:
    """The latest image of one stream, owned (a copy, never a view of a received buffer).

    Attributes
    ----------
    name : str
        ``frame``, ``correction``, ``applied`` or ``amplitude``.
    seq : int
        How many images of this stream the view has received (changes with every image).
    data : numpy.ndarray
        float32 ``(rows, cols)``, possibly shrunk (:func:`shrink`).
    source_shape : tuple of int
        The shape as published.
    header : dict
        A few header fields (frame number, iteration, command id, ...).
    received_s : float
        Arrival time at the view (Unix epoch).
    stats : dict
        ``min`` and ``max`` of the finite pixels (None if there are none), ``non_finite``.
    """

    name: str
    seq: int
    data: np.ndarray
    source_shape: tuple[int, ...]
    header: dict[str, Any]
    received_s: float
    stats: dict[str, Any]

    @classmethod
    def make(
        cls, name: str, seq: int, array: np.ndarray, header: dict[str, Any], received_s: float
    ) -> Image:
        """Copy (and shrink) ``array`` and work out its finite range once."""
        data = shrink(array)
        finite = data[np.isfinite(data)]
        stats = {
            "min": float(finite.min()) if finite.size else None,
            "max": float(finite.max()) if finite.size else None,
            "non_finite": int(data.size - finite.size),
        }
        return cls(name, seq, data, tuple(array.shape), header, received_s, stats)

    def describe(self) -> dict[str, Any]:
        """JSON-safe description: everything but the pixels."""
        return {
            "name": self.name,
            "seq": self.seq,
            "shape": list(self.data.shape),
            "source_shape": list(self.source_shape),
            **self.stats,
            "header": self.header,
            "received_s": self.received_s,
        }


class LiveState:
    """The loop as the page shows it.

    Parameters
    ----------
    history : int
        Metrics points kept (one per iteration received); older ones are forgotten.
    stale_after_s : float
        Silence of the worker after which what the page shows is stale and the loop state
        unknown (derived from the worker's heartbeat by the view).
    """

    def __init__(self, history: int = 600, stale_after_s: float = 3.0) -> None:
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be > 0, got {stale_after_s}")
        self._lock = threading.Condition()
        self.stale_after_s = stale_after_s
        self.version = 0  # +1 per change, for readers waiting for news
        self.closed = False
        self.loop = "unknown"
        self.iteration: int | None = None
        self.metrics: dict[str, Any] = {}
        self.true_strehl: float | None = None
        self.history: deque[dict[str, Any]] = deque(maxlen=history)
        self._points = 0
        self.worker_runs = 1  # +1 per worker restart seen; the page clears its plots on a change
        self.events: deque[dict[str, Any]] = deque(maxlen=_N_EVENTS)
        self.images: dict[str, Image] = {}
        self._image_seq = dict.fromkeys(IMAGE_TOPICS.values(), 0)
        self.messages: dict[str, int] = {}
        self.malformed = 0
        self.unsupported = 0  # image messages the page cannot show (not one 2-D real array)
        self.errors = 0  # messages whose folding failed; never expected, never fatal
        self.last_message_s: float | None = None
        self.worker_message_s: float | None = None
        self._trackers: dict[str | tuple[str, str], SequenceTracker] = {}
        self.status: dict[str, Any] | None = None  # the latest ``ctl status``, trimmed
        self.status_s: float | None = None
        self.status_error: str | None = None
        self._worker_uptime_s: float | None = None
        self._last_iteration: dict[str, int] = {}
        self._seen_alive: set[str] = set()
        self._lost: set[str] = set()

    # -- writing (the subscriber thread) --------------------------------------------------

    def update(self, message: bus.Message, now_s: float | None = None) -> None:
        """Fold one well-formed message in."""
        now = time.time() if now_s is None else now_s
        topic, header = message.topic, message.header
        image = None
        if topic in IMAGE_TOPICS:
            image = self._image(IMAGE_TOPICS[topic], message, now)  # copy outside the lock
        with self._lock:
            self.messages[topic] = self.messages.get(topic, 0) + 1
            self.last_message_s = now
            kind = header["kind"]
            if topic in _WORKER_TOPICS or (
                kind == bus.KIND_EVENT and header.get("node") == "worker"
            ):
                self.worker_message_s = now
            self._track(topic, header)
            if kind == bus.KIND_METRICS and topic == bus.TOPIC_METRICS:
                self._fold_metrics(header, now)
            elif kind == bus.KIND_EVENT:
                self._fold_event(header, now)
            elif kind == bus.KIND_BENCH:
                self.true_strehl = _num(header["true_strehl"])
            if image is not None:
                self.images[image.name] = image
            self._changed()

    def update_status(
        self, status: dict[str, Any] | None, error: str | None = None, now_s: float | None = None
    ) -> None:
        """Fold one ``status`` reply in (None and ``error``: the control node did not answer).

        Nodes that went from alive to not (or back) become events, as ``node_lost`` and
        ``node_back``; a worker whose ``uptime_s`` went down restarted.
        """
        now = time.time() if now_s is None else now_s
        with self._lock:
            self.status_s = now
            self.status_error = error[: _MAX_TEXT * 2] if error else None
            if status is None:
                self._changed()
                return
            self.status = _trim_status(status)
            for name, node in self.status["nodes"].items():
                # Lost means gone after being seen (not yet up at start-up is not news), by
                # this view or by the control node (``last_seen_s``): its checks run more
                # often than the view asks, and a node can come up and die between two of
                # the view's requests.
                if node["alive"]:
                    self._seen_alive.add(name)
                    if name in self._lost:
                        self._lost.discard(name)
                        self._add_event(now, "node_back", "control", {"target": name})
                elif name not in self._lost and (
                    name in self._seen_alive or node["last_seen_s"] is not None
                ):
                    self._lost.add(name)
                    fields = {"target": name, "last_seen_s": node["last_seen_s"]}
                    self._add_event(now, "node_lost", "control", fields)
            uptime = self.status["nodes"].get("worker", {}).get("uptime_s")
            if uptime is not None:
                restarted = self._worker_uptime_s is not None and uptime < self._worker_uptime_s
                if restarted:
                    self._worker_restarted(now, "uptime_s went down")
                self._worker_uptime_s = uptime
            self._changed()

    def count_malformed(self) -> None:
        with self._lock:
            self.malformed += 1

    def count_error(self) -> None:
        with self._lock:
            self.errors += 1

    def close(self) -> None:
        """Wake every waiting reader for good."""
        with self._lock:
            self.closed = True
            self._changed()

    def _changed(self) -> None:
        self.version += 1
        self._lock.notify_all()

    def _track(self, topic: str, header: dict[str, Any]) -> None:
        counter = sequence_field(header["kind"], header)
        # Decimated streams are followed by ``seq`` only: their other counters jump by design.
        if counter is None or not (counter == "seq" or header["kind"] == bus.KIND_METRICS):
            return
        value = header.get(counter)
        if type(value) is not int:
            return
        key = tracker_key(topic, counter, header)
        tracker = self._trackers.get(key)
        if tracker is None or tracker.counter != counter:
            tracker = self._trackers[key] = SequenceTracker(topic, counter)
        tracker.observe(value, time.time_ns())

    def _worker_restarted(self, now: float, why: str) -> None:
        """A new worker process: what the dead one showed is no longer the loop's."""
        self.worker_runs += 1
        self.history.clear()
        self.metrics = {}
        self.images = {}
        self.iteration = None
        self._last_iteration.clear()
        self._worker_uptime_s = None  # one restart, however many signs of it follow
        self.loop = "unknown"
        self._add_event(now, "worker_restarted", "web", {"reason": why})

    def _see_iteration(self, series: str, iteration: Any, now: float) -> None:
        """Follow ``iteration`` per series (metrics, heartbeats: they need not agree with each
        other); one that goes back is a new worker process."""
        if type(iteration) is not int:
            return
        last = self._last_iteration.get(series)
        if last is not None and iteration < last:
            self._worker_restarted(now, "iteration went back")
        self._last_iteration[series] = iteration
        self.iteration = iteration

    def _fold_metrics(self, h: dict[str, Any], now: float) -> None:
        latencies = {str(k): v for k, v in h["latencies_us"].items() if _num(v) is not None}
        if type(h.get("true_strehl")) in (int, float):
            self.true_strehl = _num(h["true_strehl"])
        self._see_iteration("metrics", h["iteration"], now)
        if isinstance(h.get("loop"), str):
            self.loop = h["loop"][:_MAX_TEXT]
        self.metrics = {
            "strehl_estimate": _num(h["strehl_estimate"]),
            "residual_estimate_rad": _num(h["residual_estimate_rad"]),
            "latencies_us": latencies,
            "frame_to_applied_us": latencies.get("frame_to_applied"),
            "frames_received": h["frames_received"],
            "frames_dropped": h["frames_dropped"],
            "frames_skipped": _int(h.get("frames_skipped")),
            "command_id": _int(h.get("command_id")),
            **{name: _num(h.get(name)) for name in _SETTINGS},
        }
        self._points += 1
        self.history.append(
            {
                "n": self._points,
                "t_s": now,
                "iteration": self.iteration,
                "strehl_estimate": self.metrics["strehl_estimate"],
                "true_strehl": self.true_strehl,
                "frame_to_applied_us": self.metrics["frame_to_applied_us"],
            }
        )

    def _fold_event(self, h: dict[str, Any], now: float) -> None:
        event = h["event"][:_MAX_TEXT]
        if event == "state":
            self._see_iteration("heartbeat", h.get("iteration"), now)
        if event == "state" and isinstance(h.get("loop"), str):
            self.loop = h["loop"][:_MAX_TEXT]  # the worker's heartbeat says it outright
        else:
            self.loop = bus.LOOP_STATE_AFTER_EVENT.get(event, self.loop)
        if event == "state":
            return  # a heartbeat, not news worth a line
        fields = {
            str(k): _scalar(v)
            for k, v in list(h.items())
            if k not in _EVENT_SKIP and (type(v) in (str, int, float, bool) or v is None)
        }
        node = h.get("node")
        self._add_event(now, event, node[:_MAX_TEXT] if isinstance(node, str) else None, fields)

    def _add_event(self, now: float, event: str, node: str | None, fields: dict[str, Any]) -> None:
        self.events.append(
            {
                "t_s": now,
                "event": event,
                "node": node,
                "fields": dict(list(fields.items())[:_MAX_EVENT_FIELDS]),
            }
        )

    def _image(self, name: str, message: bus.Message, now: float) -> Image | None:
        arrays = message.arrays
        if (
            len(arrays) != 1
            or arrays[0].ndim != 2
            or arrays[0].size == 0
            or arrays[0].dtype.kind not in "biuf"
        ):
            with self._lock:
                self.unsupported += 1
            return None
        with self._lock:
            self._image_seq[name] += 1
            seq = self._image_seq[name]
        header = {k: _scalar(message.header[k]) for k in _IMAGE_FIELDS if k in message.header}
        return Image.make(name, seq, arrays[0], header, now)

    # -- reading (HTTP threads) -----------------------------------------------------------

    @property
    def points(self) -> int:
        """Metrics points received so far (the ``n`` of the newest history point)."""
        return self._points

    def image(self, name: str) -> Image | None:
        with self._lock:
            return self.images.get(name)

    def wait_newer(self, version: int, timeout_s: float) -> int:
        """Block until :attr:`version` differs from ``version`` (or the timeout); return it."""
        with self._lock:
            self._lock.wait_for(lambda: self.version != version or self.closed, timeout_s)
            return self.version

    def snapshot(self, since: int | None = None, now_s: float | None = None) -> dict[str, Any]:
        """Everything but the pixels, JSON-safe.

        Parameters
        ----------
        since : int, optional
            Only the history points with ``n`` greater than this (default: all kept).
        """
        now = time.time() if now_s is None else now_s
        with self._lock:
            history = [p for p in self.history if since is None or p["n"] > since]
            images = {name: image.describe() for name, image in self.images.items()}
            age = None if self.worker_message_s is None else max(now - self.worker_message_s, 0.0)
            stale = age is None or age > self.stale_after_s
            status = self.status or {}
            return {
                "now_s": now,
                "version": self.version,
                "loop": "unknown" if stale else self.loop,
                "loop_reported": self.loop,
                "stale": stale,
                "telemetry_age_s": age,
                "stale_after_s": self.stale_after_s,
                "worker_runs": self.worker_runs,
                "iteration": self.iteration,
                "true_strehl": self.true_strehl,
                **_NO_METRICS,
                **self.metrics,
                "last_message_s": self.last_message_s,
                "worker_message_s": self.worker_message_s,
                "nodes": status.get("nodes"),
                "restored_settings": status.get("restored_settings"),
                "status_age_s": None if self.status_s is None else max(now - self.status_s, 0.0),
                "status_error": self.status_error,
                "counters": {
                    "messages": dict(self.messages),
                    "metrics_points": self._points,
                    "missed": sum(t.missing for t in self._trackers.values()),
                    "malformed": self.malformed,
                    "unsupported": self.unsupported,
                    "errors": self.errors,
                },
                "images": images,
                "events": list(self.events),
                "history": history,
                "history_capacity": self.history.maxlen,
            }

    def status_numbers(self) -> dict[str, float]:
        """The numeric top-level fields of the latest status (for ``/metrics``)."""
        with self._lock:
            return dict(self.status["numbers"]) if self.status is not None else {}


def _trim_status(status: dict[str, Any]) -> dict[str, Any]:
    """What the page keeps of a ``status`` reply: the nodes' liveness, the restored settings,
    and the numeric top-level fields, all JSON-safe and bounded."""
    nodes = status.get("nodes")
    nodes = nodes if isinstance(nodes, dict) else {}
    trimmed: dict[str, dict[str, Any]] = {}
    for name in NODES:
        node = nodes.get(name)
        node = node if isinstance(node, dict) else {}
        trimmed[name] = {
            "alive": node.get("alive") is True,
            "last_seen_s": _num(node.get("last_seen_s")),
            "uptime_s": _num(node.get("uptime_s")),
        }
    restored = status.get("restored_settings")
    if isinstance(restored, list):
        restored = [str(name)[:_MAX_TEXT] for name in restored[: _MAX_EVENT_FIELDS * 4]]
    else:
        restored = None
    numbers = {
        str(k): float(v)
        for k, v in status.items()
        if type(v) in (int, float) and math.isfinite(v) and re.fullmatch(r"[a-z_][a-z0-9_]*", k)
    }
    return {"nodes": trimmed, "restored_settings": restored, "numbers": numbers}
