"""The worker's counters, timings and status, as data, and what it reports of them.

:class:`WorkerStatus` is the one declaration of the fields the worker sends in ``status``
(docs/protocol.md, section 5.5, documents them; a test holds the two together).
:class:`WorkerCounts` are the counters the loop thread keeps (plain ints, read by ``status``
from the command server's thread), :class:`LoopTimings` the recent latencies and step times.
The functions at the end read a worker's public state into its status, its summary log line
and its per-iteration metrics.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from ffloop import bus, params
from ffloop.daemon.applied import REFUSED_REASONS, Pending
from ffloop.daemon.frame_checks import ReasonCounts
from ffloop.lane import LaneReceiver

if TYPE_CHECKING:
    from ffloop.daemon.worker import Worker

__all__ = [
    "LATENCY_HISTORY",
    "RATE_HISTORY",
    "STEP_REJECT_REASONS",
    "LoopTimings",
    "WorkerCounts",
    "WorkerStatus",
    "loop_settings",
    "metrics",
    "step_reject_reason",
    "summary_fields",
    "worker_status",
]

LATENCY_HISTORY = 4096
RATE_HISTORY = 256
STEP_REJECT_REASONS = ("no_flux", "low_flux", "invalid")


def step_reject_reason(error: str) -> str:
    """The counted reason of an engine refusal (its ValueError's message)."""
    if "no positive flux" in error:
        return "no_flux"
    if "flux too low" in error:
        return "low_flux"
    return "invalid"


@dataclass
class WorkerCounts:
    """What the loop thread counts."""

    frames_used: int = 0
    frames_skipped_settling: int = 0  # by the settling gate (the receiver counts its own)
    frames_skipped_ahead: int = 0  # exposed under a command not yet reported applied
    frames_unused: int = 0  # loop open or paused, or a stack restarted
    steps_rejected: int = 0  # engine refused the image: the command is held
    commands_sent: int = 0
    warm_ups_sent: int = 0
    commands_confirmed: int = 0
    commands_refused: int = 0
    applied_timeouts: int = 0
    stalls: int = 0
    divergences: int = 0
    steps_rejected_by: ReasonCounts = field(
        default_factory=lambda: ReasonCounts(STEP_REJECT_REASONS)
    )
    commands_refused_by: ReasonCounts = field(default_factory=lambda: ReasonCounts(REFUSED_REASONS))
    clipped: ReasonCounts = field(  # corrections the actuator had to limit
        default_factory=lambda: ReasonCounts(("clipped",))
    )


class LoopTimings:
    """The last ``LATENCY_HISTORY`` frame-to-applied latencies and the send times of the last
    ``RATE_HISTORY`` steps (preallocated rings), and the stages of the last iteration."""

    def __init__(self) -> None:
        self._latencies_us = np.full(LATENCY_HISTORY, np.nan)
        self._latency_count = 0
        self._iteration_times = np.full(RATE_HISTORY, np.nan)
        self.last: dict[str, float] = {}

    def clear(self) -> None:
        self._latencies_us[:] = np.nan
        self._latency_count = 0
        self._iteration_times[:] = np.nan

    def step_sent(self, iteration: int, sent_ns: int) -> None:
        self._iteration_times[iteration % RATE_HISTORY] = sent_ns / 1e9

    def applied(self, pending: Pending, applied_ns: int, received_ns: Any) -> dict[str, float]:
        """Record the latencies of ``pending``, applied at ``applied_ns`` (and received by the
        actuator node at ``received_ns``, if it says); returns its stages, in us."""
        frame_to_applied_us = (applied_ns - pending.frame_host_ns) / 1e3
        self._latencies_us[self._latency_count % LATENCY_HISTORY] = frame_to_applied_us
        self._latency_count += 1
        latencies = {
            "frame_to_worker": (pending.frame_taken_ns - pending.frame_host_ns) / 1e3,
            "stack": pending.stack_us,
            "step": pending.step_us,
            "step_to_sent": (pending.sent_ns - pending.step_done_ns) / 1e3,
            "worker_to_applied": (applied_ns - pending.sent_ns) / 1e3,
            "frame_to_applied": frame_to_applied_us,
        }
        if isinstance(received_ns, int):  # the actuator node says when the command reached it
            latencies["worker_to_actuator"] = (received_ns - pending.sent_ns) / 1e3
            latencies["actuator_apply"] = (applied_ns - received_ns) / 1e3
        self.last = latencies
        return latencies

    def iteration_rate_hz(self) -> float:
        times = self._iteration_times[np.isfinite(self._iteration_times)]
        if times.size < 2:
            return 0.0
        span = float(times.max() - times.min())
        return (times.size - 1) / span if span > 0 else 0.0

    def latency_stats_us(self) -> dict[str, float]:
        values = self._latencies_us[np.isfinite(self._latencies_us)]
        if values.size == 0:
            return {}
        p50, p90, p99 = np.percentile(values, [50, 90, 99])
        return {"median": float(p50), "p90": float(p90), "p99": float(p99), "n": int(values.size)}


@dataclass(frozen=True)
class WorkerStatus:
    """The worker's ``status`` fields (beside the ones every node sends)."""

    loop: str
    paused_reason: str | None
    opened_reason: str | None
    iteration: int
    strehl_estimate: float
    residual_estimate_rad: float
    frames_received: int
    frames_dropped: int
    frames_lost_upstream: int
    frames_skipped: int
    frames_skipped_ahead: int
    frames_unused: int
    frames_used: int
    frames_malformed: int
    frames_malformed_by_reason: dict[str, int]
    frames_rejected: int
    frames_rejected_by_reason: dict[str, int]
    frame_number_resets: int
    camera_restarts: int
    last_frame_number: int
    last_frame_age_s: float | None
    steps_rejected: int
    steps_rejected_by_reason: dict[str, int]
    commands_sent: int
    warm_ups_sent: int
    commands_confirmed: int
    commands_refused: int
    commands_refused_by_reason: dict[str, int]
    commands_clipped: int
    applied_timeouts: int
    stalls: int
    divergences: int
    stall_timeout_s: float
    watchdog: dict[str, Any]
    applied_command_id: int | None
    waiting_for: str | None
    lanes: dict[str, Any]
    ring: dict[str, Any] | None
    iteration_rate_hz: float
    latency_us: dict[str, Any]
    settings: dict[str, Any]
    last_error: str | None

    def fields(self) -> dict[str, Any]:
        """The fields by name, in order (the values themselves, not copies)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def worker_status(w: Worker) -> WorkerStatus:
    """The status of worker ``w``, read from the command server's thread."""
    receiver, counts, ring = w.receiver, w.counts, w.ring
    frames = receiver.socket
    loop = w.loop.status()
    last_frame_ns = receiver.last_frame_ns
    return WorkerStatus(
        loop=loop["loop"],
        paused_reason=loop["paused_reason"],
        opened_reason=loop["opened_reason"],
        iteration=w.iteration,
        strehl_estimate=w.strehl_estimate,
        residual_estimate_rad=w.residual_estimate_rad,
        frames_received=w.frames_received,
        frames_dropped=w.frames_dropped,
        frames_lost_upstream=receiver.lost_upstream,
        frames_skipped=w.frames_skipped,
        frames_skipped_ahead=counts.frames_skipped_ahead,
        frames_unused=counts.frames_unused,
        frames_used=counts.frames_used,
        frames_malformed=receiver.malformed,
        frames_malformed_by_reason=dict(receiver.malformed_by_reason),
        frames_rejected=receiver.rejected.total,
        frames_rejected_by_reason=dict(receiver.rejected.by_reason),
        frame_number_resets=receiver.frame_number_resets,
        camera_restarts=receiver.camera_restarts,
        last_frame_number=w.last_frame_number,
        last_frame_age_s=None
        if last_frame_ns == 0
        else (time.monotonic_ns() - last_frame_ns) / 1e9,
        steps_rejected=counts.steps_rejected,
        steps_rejected_by_reason=dict(counts.steps_rejected_by.by_reason),
        commands_sent=counts.commands_sent,
        warm_ups_sent=counts.warm_ups_sent,
        commands_confirmed=counts.commands_confirmed,
        commands_refused=counts.commands_refused,
        commands_refused_by_reason=dict(counts.commands_refused_by.by_reason),
        commands_clipped=counts.clipped.total,
        applied_timeouts=counts.applied_timeouts,
        stalls=counts.stalls,
        divergences=counts.divergences,
        stall_timeout_s=w.loop.stall_timeout_ns / 1e9,
        watchdog=asdict(w.watchdog.settings),
        applied_command_id=w.applied.command_id,
        waiting_for=w.loop.waiting_for(
            ring is not None, w.actuator_ready, w.applied.pending is not None
        ),
        lanes={
            "frames": frames.status() if isinstance(frames, LaneReceiver) else None,
            "corrections": w.corrections.status(),
        },
        ring=None
        if ring is None
        else {**ring.counters, "capacity": ring.capacity, "policy": ring.policy.value},
        iteration_rate_hz=w.timings.iteration_rate_hz(),
        latency_us={
            "last": w.timings.last,
            "frame_to_applied": w.timings.latency_stats_us(),
        },
        settings=loop_settings(w),
        last_error=w.last_error or receiver.last_error,
    )


def loop_settings(w: Worker) -> dict[str, Any]:
    """The loop parameters worker ``w`` owns (``ffloop.params``), as it runs them (``get``,
    status ``settings``): the engine's settings, and what the worker itself holds."""
    s = w.engine.settings
    held = {
        "basis": w.geometry.basis,
        "pupil_rotation_deg": w.geometry.pupil_rotation_deg,
        "algorithm": w.algorithm,
        "n_stack": w.n_stack,
    }
    return {
        p.name: getattr(s, p.name) if p.engine else held[p.name]
        for p in params.PARAMETERS.values()
        if p.owner == "worker"
    }


def summary_fields(w: Worker) -> dict[str, Any]:
    """Cumulative counters and gauges of worker ``w`` for its periodic log line."""
    counts, timings = w.counts, w.timings
    return {
        "loop": w.loop.state.value,
        "iteration": w.iteration,
        "frames_received": w.frames_received,
        "frames_dropped": w.frames_dropped,
        "frames_skipped": w.frames_skipped,
        "frames_used": counts.frames_used,
        "frames_rejected": w.receiver.rejected.total,
        "steps_rejected": counts.steps_rejected,
        "commands_clipped": counts.clipped.total,
        "strehl_estimate": round(w.strehl_estimate, 4),
        "iteration_rate_hz": round(timings.iteration_rate_hz(), 2),
        "frame_to_applied_median_us": round(timings.latency_stats_us().get("median", 0.0), 1),
    }


def metrics(
    w: Worker, pending: Pending, latencies: dict[str, float], applied_ns: int, clipped: bool
) -> dict[str, Any]:
    """The ``metrics`` header of the step that made ``pending``, applied at ``applied_ns``
    (``seq`` is the publisher's to add)."""
    s = w.engine.settings
    return {
        "kind": bus.KIND_METRICS,
        "iteration": pending.iteration,
        "command_id": pending.command_id,
        "applied_command_id": pending.applied_command_id,
        "strehl_estimate": pending.strehl_estimate,
        "residual_estimate_rad": pending.residual_estimate_rad,
        "cutoff_px": pending.cutoff_px,
        "latencies_us": latencies,
        "first_frame_number": pending.first_frame_number,
        "last_frame_number": pending.last_frame_number,
        "frames_received": w.frames_received,
        "frames_dropped": w.frames_dropped,
        "frames_skipped": w.frames_skipped,
        "frames_rejected": w.receiver.rejected.total,
        "clipped": clipped,
        "commands_clipped": w.counts.clipped.total,
        "loop": w.loop.state.value,
        "gain": s.gain,
        "leak": s.leak,
        "n_stack": w.n_stack,
        "timestamp_ns": applied_ns,
    }
