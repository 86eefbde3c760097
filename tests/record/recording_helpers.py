"""Helpers for the recorder tests. Recordings made without a daemon: synthetic telemetry, and a closed loop on the bench.

``record_closed_loop`` runs :class:`ffloop.simulate.ClosedLoop` and writes what it did, in the
wire format, through the recording writer: every frame (with the id of the command on the
corrector while it was exposed and the iteration whose step used it), every correction and
applied command, and per-iteration metrics with the bench's true Strehl.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ffloop import bus
from ffloop.config import Config
from ffloop.record.recorder import ConfigSnapshot, RecordingWriter
from ffloop.record.recording import Recording
from ffloop.simulate import ClosedLoop

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
MITHIC = CONFIGS / "mithic-sim.toml"
T0_NS = 1_700_000_000_000_000_000


def wire(topic: str, header: dict[str, Any], *arrays: np.ndarray) -> bus.Message:
    """A message as a subscriber would decode it."""
    return bus.decode(bus.encode(topic, header, *arrays))


def frame_header(n: int, command_id: int = -1, **extra: Any) -> dict[str, Any]:
    return {
        "kind": "frame",
        "frame_number": n,
        "timestamp_ns": T0_NS + n * 1000,
        "exposure_s": 0.01,
        "saturated": False,
        "command_id": command_id,
        **extra,
    }


def metrics_header(iteration: int, **extra: Any) -> dict[str, Any]:
    return {
        "kind": "metrics",
        "iteration": iteration,
        "strehl_estimate": 0.5 + 0.01 * iteration,
        "residual_estimate_rad": 0.3,
        "latencies_us": {"ff": 150.0 + iteration, "camera": 20.0},
        "frames_received": iteration + 1,
        "frames_dropped": 0,
        **extra,
    }


def record_closed_loop(
    cfg: Config,
    iterations: int,
    out_dir: Path,
    config_text: str,
    settings_at: dict[int, dict[str, Any]] | None = None,
    **writer_args: Any,
) -> list[Path]:
    """Run the closed loop on the simulated bench and record it as the daemon publishes it.

    A ``started`` event, then per step: its frames (tagged with the id of the command on the
    corrector while exposed), the correction and the applied command (same id), and metrics
    (iteration from 1, the bench's true Strehl, and as the daemon sends them the step's
    ``command_id`` and first and last frame numbers). ``settings_at`` maps an iteration to
    engine settings changed from it on, announced by a ``set`` event as the daemon does.
    Returns the files written.
    """
    loop = ClosedLoop(cfg)
    bench = loop.bench
    exposed: list[np.ndarray] = []
    requested: list[tuple[np.ndarray, np.ndarray]] = []
    expose, apply = bench.expose, bench.apply

    def recording_expose(out=None):
        frame = expose(out)
        exposed.append(frame.copy())
        return frame

    def recording_apply(command):
        applied = apply(command)
        requested.append((np.array(command, dtype=float), np.array(applied, dtype=float)))
        return applied

    bench.expose, bench.apply = recording_expose, recording_apply
    clock = iter(range(T0_NS, T0_NS + 10**12, 1_000_000))
    frame_number = 0
    command_id = 0
    config = ConfigSnapshot(config_text, "toml", "test")
    with RecordingWriter(out_dir, config=config, background=False, **writer_args) as writer:
        flat = np.ascontiguousarray(loop.applied, dtype=float)
        writer.add(
            wire(
                "telemetry.applied",
                {"kind": "applied", "command_id": 0, "timestamp_ns": next(clock), "iteration": 0},
                flat,
            ),
            next(clock),
        )
        writer.add(wire("telemetry.event", {"kind": "event", "event": "started"}), next(clock))
        for k in range(1, iterations + 1):
            exposed.clear()
            requested.clear()
            if k in (settings_at or {}):
                loop.engine.update(**settings_at[k])
                writer.add(
                    wire(
                        "telemetry.event",
                        {
                            "kind": "event",
                            "event": "set",
                            "effective_iteration": k,
                            **settings_at[k],
                        },
                    ),
                    next(clock),
                )
            loop.step()
            first = frame_number
            for frame in exposed:
                writer.add(
                    wire("telemetry.frame", frame_header(frame_number, command_id), frame),
                    next(clock),
                )
                frame_number += 1
            for command, applied in requested:
                command_id += 1
                head = {"command_id": command_id, "timestamp_ns": next(clock), "iteration": k}
                writer.add(
                    wire("telemetry.correction", {"kind": "correction", **head}, command),
                    next(clock),
                )
                writer.add(
                    wire("telemetry.applied", {"kind": "applied", **head}, applied), next(clock)
                )
            writer.add(
                wire(
                    "telemetry.metrics",
                    metrics_header(
                        k,
                        strehl_estimate=loop.engine.last_strehl,
                        frames_received=frame_number,
                        true_strehl=bench.true_strehl(),
                        command_id=command_id,
                        first_frame_number=first,
                        last_frame_number=frame_number - 1,
                    ),
                ),
                next(clock),
            )
        return writer.close()


def rewrite(
    src: Path, out_dir: Path, edit: Callable[[str, dict[str, Any]], dict[str, Any] | None]
) -> None:
    """Copy a recording message by message, in arrival order, through ``edit`` (which returns
    the header to keep, changed or not, or ``None`` to leave the message out; it may change
    the message's arrays, which it gets as ``header["arrays"]``)."""
    rec = Recording.open(src)
    messages = []
    for topic, stream in rec.streams.items():
        for row, header in enumerate(stream.headers()):
            arrays = [np.ascontiguousarray(a[row]) for a in stream.arrays]
            recv = int(stream.columns["recv_time_ns"][row])
            messages.append((recv, topic, {"kind": stream.kind, **header}, arrays))
    config = ConfigSnapshot(rec.config_text or "", "toml", "rewrite")
    with RecordingWriter(out_dir, config=config, background=False) as writer:
        for recv, topic, header, arrays in sorted(messages, key=lambda m: m[0]):
            kept = edit(topic, {**header, "arrays": arrays})
            if kept is not None:
                arrays = kept.pop("arrays")
                writer.add(wire(topic, kept, *arrays), recv)
