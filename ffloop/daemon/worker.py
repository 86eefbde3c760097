"""The F&F worker: frames in, corrections out, telemetry on the side.

One thread, the loop:

* it drains ``frames.<camera>`` off its SUB socket (or the camera node's lane,
  :mod:`ffloop.lane`, when the endpoint is ipc://) whenever it is readable, each
  frame straight into a slot of a preallocated :class:`~ffloop.ringbuffer.RingBuffer`
  (:mod:`ffloop.daemon.receiver`; ``worker.overflow`` policy; every frame lost is counted);
  frames that arrive during a step wait in the socket's queue. No second thread: in CPython it
  would only contend with the step for the interpreter;
* it takes frames from the ring, passes each through the settling gate
  (:mod:`ffloop.daemon.gate`), sums ``n_stack`` usable ones, runs the F&F step with the last
  *applied* command (the array the actuator node published with the id the frames carry), and
  publishes the next correction. It then waits for the actuator node to report that correction
  applied (or refused) before it uses another frame, so every step's diversity is a reported
  truth, never an assumption.

Commands that change the loop run in the loop thread between two frames (the mailbox), so a
change never lands inside a step. Metrics go out per iteration once the correction is applied,
with the stage latencies; frames and corrections go out decimated; state changes as events.
The loop's own state is ``open`` (no corrections), ``closed`` or ``paused`` (closed, holding).

Faults: frames that must not drive a step are refused by the receiver and counted by reason;
a refused step (the engine found no usable flux) holds the last command. No frame for
``stall_timeout_s`` with the loop closed pauses it (``paused_reason = camera_stalled``) until
frames come back, unless they come from a restarted camera process: that holds the loop
(``camera_restarted``) until a ``resume`` or ``start``, as any restart does; the divergence watchdog (:mod:`ffloop.daemon.watchdog`) and a driver error
on the actuator open it (``opened_reason``), the former after sending back the last good
command. Counts are reported by the loop thread, rate-limited (:class:`ReasonCounts`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from ffloop import bus
from ffloop.commands import CommandFailed, Handler, NoArgs, ReferenceArgs, SetArgs
from ffloop.daemon.frame_checks import ReasonCounts
from ffloop.daemon.gate import Verdict, classify
from ffloop.daemon.node import Node
from ffloop.daemon.receiver import FrameReceiver, readable
from ffloop.daemon.references import (
    SETTING_KEYS,
    ReferenceError,
    ReferenceState,
    load_reference,
    save_reference,
)
from ffloop.daemon.watchdog import Divergence, DivergenceWatchdog, WatchdogSettings
from ffloop.ff.binning import FrameBinner
from ffloop.ff.engine import FFGeometry, FFSettings
from ffloop.ff.engines import Engine, build_engine
from ffloop.ff.residual import reconstructed_rms
from ffloop.ff.target import with_target
from ffloop.lane import LaneReceiver, LaneSender, lane_path, polled
from ffloop.optics.modes import in_basis
from ffloop.ringbuffer import RingBuffer

__all__ = ["LoopState", "Worker"]

FRAME_WAIT_S = 0.1  # longest wait for a frame: bounds how late a command lands without frames
# Frames that cannot be used are taken in batches at most this far apart (much less than the
# stall timeout; fewer than half the ring's capacity).
FRAME_BATCH_MS = 10
BATCH_LEAD_MS = 2  # a batch is taken this long before the first usable frame can come
_CORRECTION = bus.TOPIC_CORRECTION.encode()  # the prefix the actuator node subscribes to
LATENCY_HISTORY = 4096
RATE_HISTORY = 256
_ENGINE_SETTINGS = ("gain", "leak", "epsilon", "filter", "global_tip_tilt")
STEP_REJECT_REASONS = ("no_flux", "low_flux", "invalid")
# refused_reason of an ``applied`` message (the actuator node's); "error" is a driver failure.
REFUSED_REASONS = ("stale", "shape", "rejected", "error", "unknown")


class LoopState(Enum):
    """State of the control loop."""

    OPEN = "open"
    CLOSED = "closed"
    PAUSED = "paused"


@dataclass
class _Pending:
    command_id: int
    iteration: int
    frame_host_ns: int
    frame_taken_ns: int  # the loop took the step's last frame from the ring
    step_done_ns: int
    sent_ns: int
    step_us: float
    stack_us: float
    strehl_estimate: float
    residual_estimate_rad: float
    cutoff_px: float
    first_frame_number: int
    last_frame_number: int
    deadline_ns: int
    applied_command_id: int = -1  # the step's diversity: the command its frames were exposed under
    metrics: bool = True  # False for a reset or a loaded reference: no step behind it


class Worker(Node):
    """Receive frames, run F&F, publish corrections and telemetry.

    Parameters
    ----------
    ctx : zmq.Context
        Context of the worker's sockets.
    geometry : FFGeometry
        What F&F knows of the optics (from ``ffloop.ff.configure.ff_geometry``).
    settings : FFSettings
        Initial loop parameters.
    frames : str
        The camera node's publishing endpoint.
    applied : str
        The actuator node's publishing endpoint.
    publish : str
        Endpoint the worker's PUB socket binds (``correction`` and telemetry).
    camera_name : str
        Frames are taken from ``frames.<camera_name>``.
    n_stack : int
        Frames summed per step.
    basis, n_zernike : str, int
        Kept in ``geometry``; ``set basis`` rebuilds the engine.
    ring_capacity : int
        Frames the ring holds before the overflow policy applies.
    overflow : str
        ``drop_oldest``, ``drop_newest`` or ``reject``.
    hwm : int
        High-water marks of the frame, applied and publishing sockets.
    applied_timeout_s : float
        How long to wait for the actuator to report a correction before giving it up.
    heartbeat_s : float
        Period of the ``state`` event.
    telemetry_frame_interval_s, telemetry_correction_interval_s : float
        Least time between two decimated frames / corrections on telemetry (0: every one).
    autostart : bool
        Start with the loop closed instead of open.
    stall_timeout_s : float
        No frame for this long with the loop closed pauses it until frames come back (0: never).
    open_on_refusal : bool
        Open the loop when the actuator refuses a correction (a limit under the ``refuse``
        policy); a driver error always opens it.
    watchdog : WatchdogSettings, optional
        The divergence watchdog (default: ``WatchdogSettings()``).
    algorithm : str
        The engine (``ff.algorithm``, a key of :data:`ffloop.ff.engines.ENGINES`).
    engine : Engine, optional
        An engine to use instead of building one (tests).
    **kwargs
        Passed to :class:`~ffloop.daemon.node.Node`.
    """

    name = "worker"

    def __init__(
        self,
        ctx: zmq.Context,
        geometry: FFGeometry,
        settings: FFSettings,
        *,
        frames: str,
        applied: str,
        publish: str,
        camera_name: str = "cam0",
        n_stack: int = 1,
        ring_capacity: int = 64,
        overflow: str = "drop_oldest",
        hwm: int = 1000,
        applied_timeout_s: float = 1.0,
        heartbeat_s: float = 1.0,
        telemetry_frame_interval_s: float = 0.2,
        telemetry_correction_interval_s: float = 0.2,
        autostart: bool = False,
        stall_timeout_s: float = 2.0,
        open_on_refusal: bool = False,
        watchdog: WatchdogSettings | None = None,
        algorithm: str = "ff",
        engine: Engine | None = None,
        binner: FrameBinner | None = None,
        target_rad: np.ndarray | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(ctx, **kwargs)
        self.geometry = geometry
        self.algorithm = algorithm
        self.target_rad = target_rad  # ff.target_*: every engine built holds it
        self.engine = engine if engine is not None else self._build(geometry, settings)
        self.n_stack = int(n_stack)
        self.topic = bus.frames_topic(camera_name)
        self._frames_endpoint = frames
        self._applied_endpoint = applied
        self._publish_endpoint = publish
        self._hwm = hwm
        self._applied_timeout_ns = round(applied_timeout_s * 1e9)
        self._heartbeat_ns = round(heartbeat_s * 1e9)
        self._frame_interval_ns = round(telemetry_frame_interval_s * 1e9)
        self._correction_interval_ns = round(telemetry_correction_interval_s * 1e9)

        fov, n = self.engine.fov_px, self.engine.n_pupil_px
        self.frame_shape = (fov, fov)
        self.command_shape = (n, n)
        self._stack = np.zeros(self.frame_shape)
        self._applied = np.zeros(self.command_shape)
        self._correction = np.zeros(self.command_shape)
        # The last correction sent and its id: what the watchdog sends back to give the
        # device a state again. A device reproduces a correction, not its own reproduction
        # (SAXO's fit of a fit differs from the fit), so the applied array sent back would
        # not put back the state the best image was exposed under.
        self._sent = np.zeros(self.command_shape)
        self._sent_id: int | None = None
        # the command's header is built here from the same sources every time: checked once
        self._encode_correction = bus.FrameEncoder(
            bus.TOPIC_CORRECTION, bus.KIND_CORRECTION, self._correction
        )
        self._encode_telemetry_correction = bus.FrameEncoder(
            bus.TOPIC_TELEMETRY_CORRECTION, bus.KIND_CORRECTION, self._correction
        )
        self._encode_telemetry_amplitude = bus.FrameEncoder(
            bus.TOPIC_TELEMETRY_AMPLITUDE, bus.KIND_AMPLITUDE, self._correction
        )
        pupil = np.asarray(self.engine.pupil, dtype=float)
        self._pupil_weight = pupil / pupil.sum()
        self._telemetry_frame: np.ndarray | None = None

        # Native frames (e.g. the CoolSnap at 9.6 px per lambda/D) are binned to the F&F frame
        # as they are stacked; the ring holds them as they come.
        self.binner = binner
        self._binned = np.zeros(self.frame_shape)
        ring_shape = binner.native_shape if binner is not None else self.frame_shape
        self.receiver = FrameReceiver(self.topic, ring_shape, ring_capacity, overflow, self.log)
        self._pub: zmq.Socket | None = None
        # corrections and warm-ups also go down this lane to the actuator node (ipc:// only)
        self._lane: LaneSender | None = None
        self._applied_sub: zmq.Socket | None = None
        self._poller = zmq.Poller()  # applied reports and commands
        self._frames_poller = zmq.Poller()  # the same and frames

        # Closed from the start if asked: the first step waits for frames and the actuator.
        self.state = LoopState.CLOSED if autostart else LoopState.OPEN
        self.paused_reason: str | None = None  # "user", "camera_stalled", "camera_restarted"
        self.opened_reason: str | None = None  # why the loop last opened
        self._stall_timeout_ns = round(stall_timeout_s * 1e9)
        self._closed_ns = 0  # when the loop last closed: a stall is timed from here at most
        self._stalled_ns = 0
        self._open_on_refusal = open_on_refusal
        self.watchdog = DivergenceWatchdog(watchdog or WatchdogSettings(), self.command_shape)
        self.iteration = 0
        self.applied_command_id: int | None = None  # None: nothing heard from the actuator yet
        self._usable_from_ns = 0
        self._applied_fresh = False
        # Prefixes subscribed to on the publish socket. A correction sent before the actuator
        # node's subscription has reached this socket is dropped by ZeroMQ, unseen: a node
        # started after the actuator's is connected to up to its reconnect interval later.
        self._subscribed: set[bytes] = set()
        self.heard_by_actuator = False
        self._zmq_hears_corrections = False  # some ZeroMQ subscriber covers ``correction``
        self._last_id = 0
        self._pending: _Pending | None = None
        self._stacked = 0
        self._stack_first_frame = -1
        self._stack_first_ns = 0
        self._next_state_ns = 0
        self._last_telemetry_frame_ns = 0
        self._last_telemetry_correction_ns = 0
        self._last_telemetry_applied_ns = 0
        self._telemetry_correction_id = -1  # the last correction published on telemetry
        self._applied_header: Mapping[str, Any] | None = None  # of the last applied message

        # Counters (read by status from the command server thread; plain ints).
        self.frames_used = 0
        self._frames_skipped = 0  # exposed while a command settled: by design (and receiver's)
        self.frames_skipped_ahead = 0  # exposed under a command not yet reported applied
        self.frames_unused = 0  # loop open or paused, or a stack restarted
        self.steps_rejected = 0  # engine refused the image: the command is held
        self.steps_rejected_by = ReasonCounts(STEP_REJECT_REASONS)
        self.commands_sent = 0
        self.warm_ups_sent = 0
        # always the same message: encoded once
        self._warm_up_message = bus.encode(bus.TOPIC_CORRECTION_WARM, {"kind": bus.KIND_WARM})
        self.last_sent_ns = 0  # monotonic time the last command was handed to ZeroMQ
        self._primed_for: int | None = None  # the applied command the step was primed after
        self.commands_confirmed = 0
        self.commands_refused = 0
        self.commands_refused_by = ReasonCounts(REFUSED_REASONS)
        self.clipped = ReasonCounts(("clipped",))  # corrections the actuator had to limit
        self.applied_timeouts = 0
        self.stalls = 0
        self.divergences = 0
        self._frame_number_resets_seen = 0
        self._camera_restarts_seen = 0
        self.last_frame_number = -1
        self.last_error: str | None = None
        self.strehl_estimate = float("nan")
        self.residual_estimate_rad = float("nan")
        self._latencies_us = np.full(LATENCY_HISTORY, np.nan)
        self._latency_count = 0
        self._iteration_times = np.full(RATE_HISTORY, np.nan)
        self._last_latencies: dict[str, float] = {}

    # ===========================================================================================
    # Loop thread

    def _warm_up(self) -> None:
        """One step on the reference PSF, then forget it, and the residual it would report: the
        first real step then costs what every step costs (compiled kernels loaded, pages
        touched), instead of stalling the loop while frames pile up."""
        engine = self.engine
        image = np.asarray(engine.a2, dtype=float) * 1e4
        try:
            engine.step(image, self._applied)
        except ValueError as exc:
            self.log.warning("engine warm-up step refused", error=str(exc))
        engine.reset()
        self._residual_rms(engine.settings)

    def _setup(self) -> None:
        self._warm_up()
        self._closed_ns = time.monotonic_ns()
        self._pub = bus.make_pub(self.ctx, self._publish_endpoint, self._hwm, subscriptions=True)
        try:
            lane = lane_path(self._publish_endpoint)
            self._lane = None if lane is None else LaneSender(lane)
            self._applied_sub = bus.make_sub(
                self.ctx, self._applied_endpoint, bus.TOPIC_APPLIED, self._hwm
            )
        except BaseException:
            if self._lane is not None:
                self._lane.close()
            self._pub.close(linger=0)
            raise
        try:
            frames_lane = lane_path(self._frames_endpoint)
            frames: zmq.Socket | LaneReceiver
            if frames_lane is not None:
                frames = LaneReceiver(frames_lane)
            else:
                frames = bus.make_sub(self.ctx, self._frames_endpoint, self.topic, self._hwm)
        except BaseException:
            self._applied_sub.close(linger=0)
            if self._lane is not None:
                self._lane.close()
            self._pub.close(linger=0)
            raise
        for poller in (self._poller, self._frames_poller):
            poller.register(self._applied_sub, zmq.POLLIN)
            poller.register(self._pub, zmq.POLLIN)
            poller.register(self.mailbox.fileno(), zmq.POLLIN)
            if self._lane is not None:
                poller.register(self._lane, zmq.POLLIN)  # a receiver connecting
        self._frames_poller.register(frames, zmq.POLLIN)
        self.receiver.attach(frames)

    def _teardown(self) -> None:
        if self.state is not LoopState.OPEN:
            self.state = LoopState.OPEN
            self.opened_reason = "shutdown"
            self._event("stopped", reason="shutdown")
        self._stopping.set()
        self.receiver.close()
        if self._applied_sub is not None:
            self._applied_sub.close(linger=0)
        if self._lane is not None:
            self._lane.close()
        if self._pub is not None:
            self._event("worker_stopped", iteration=self.iteration)
            self._pub.close()

    def _pass(self) -> None:
        self.mailbox.run_pending()
        now = time.monotonic_ns()
        if now >= self._next_state_ns:
            self._event(
                "state",
                **self._state_fields(),
                paused_reason=self.paused_reason,
                opened_reason=self.opened_reason,
            )
            self._next_state_ns = now + self._heartbeat_ns
        self._summarise()
        self._report_faults()
        self._tend_lanes(now)
        self._watch_frames(now)
        self._drain_applied()
        if self._pending is not None:
            self._await_applied()
            return
        self._take_frames()
        if self._pending is None:
            self._wait_for_frames()

    def _take_frames(self) -> None:
        """Drain the frame socket into the ring and handle the frames, each as soon as it is
        in the ring, until none is left or a step sent a command. A backlog the loop is working
        through is not dropped; the ring's overflow policy applies to frames that come while
        the loop waits for an applied report."""
        receiver = self.receiver
        while not self._stopping.is_set():
            ring = receiver.ring
            room = None if ring is None else ring.capacity - len(ring)
            receiver.drain(room, self._unusable_before_ns(), until_queued=1)
            self._hold_after_camera_restart()  # before its frames can drive a step
            ring = receiver.ring
            if ring is None or not len(ring):
                return
            while len(ring) and self._pending is None:
                slot = ring.get(0.0)
                try:
                    self._on_frame(slot)
                finally:
                    ring.release()
            if self._pending is not None:
                return

    def _wait_for_frames(self) -> None:
        """Wait for the next frame that can be used, an applied report or a command.

        Frames that cannot drive a step (the loop is not closed, or the last command is still
        settling, so that every frame exposed until then is skipped by design) are left to
        queue in the socket and are taken together, at most ``FRAME_BATCH_MS`` later, when the
        command has settled, or before half the ring's worth has come, instead of waking the
        loop for each one."""
        now = time.monotonic_ns()
        ring = self.receiver.ring
        period_ns = self.receiver.frame_period_ns
        usable = self.state is LoopState.CLOSED and self._actuator_ready
        if ring is None or period_ns <= 0:
            wait_ms = 0
        else:
            wait_ms = min(FRAME_BATCH_MS, ring.capacity * period_ns // 2_000_000)
            if usable:
                # awake early enough to work through the batch before the first usable frame
                wait_ms = min(wait_ms, (self._usable_from_ns - now) // 1_000_000 - BATCH_LEAD_MS)
        if wait_ms > 0:
            self._poll(self._poller, wait_ms)
            return
        if usable and period_ns > 0 and now < self._usable_from_ns + self.n_stack * period_ns:
            self._send_warm_up()
        if (
            usable
            and self._primed_for != self.applied_command_id
            and self.receiver.last_exposure_start_ns + period_ns >= self._usable_from_ns
        ):
            # The next frame may drive the step, which last ran a command ago: run it on
            # copies first, so that it finds its code and data in cache (docs/performance.md).
            self._primed_for = self.applied_command_id
            self.engine.prime(self._applied)
        # the frame may complete a step: handle it at once, not after another pass
        self._poll(self._frames_poller, round(FRAME_WAIT_S * 1000), take_frames=True)

    def _poll(self, poller: zmq.Poller, timeout_ms: int, take_frames: bool = False) -> None:
        """Wait on ``poller``; take what came (frames into the ring, and handled if asked)."""
        events = dict(poller.poll(timeout_ms))
        if self.mailbox.fileno() in events:
            self.mailbox.run_pending()
        if self._applied_sub in events:
            self._drain_applied()
        if self._pub in events:
            self._read_subscriptions()
        if polled(events, self._lane):
            self._lane_accept()
        if polled(events, self.receiver.socket):
            if take_frames and self._pending is None:
                self._take_frames()
            else:
                self.receiver.drain(None, self._unusable_before_ns())

    def _on_frame(self, slot: Any) -> None:
        self.last_frame_number = slot.frame_number
        now = time.monotonic_ns()
        if (
            self._frame_interval_ns == 0
            or now - self._last_telemetry_frame_ns >= self._frame_interval_ns
        ):
            self._last_telemetry_frame_ns = now
            self._publish_frame(slot)
        if self.state is not LoopState.CLOSED or not self._actuator_ready:
            self.frames_unused += 1
            return
        exposure_start_ns = slot.timestamp_ns - round(slot.exposure_s * 1e9)
        assert self.applied_command_id is not None  # _applied_fresh implies it
        verdict = classify(
            slot.command_id, exposure_start_ns, self.applied_command_id, self._usable_from_ns
        )
        if verdict is Verdict.AHEAD:
            # The actuator applied something we have not heard of yet: read it, then retry.
            self._drain_applied()
            verdict = classify(
                slot.command_id, exposure_start_ns, self.applied_command_id, self._usable_from_ns
            )
        if verdict is Verdict.SETTLING:
            self._frames_skipped += 1
            return
        if verdict is Verdict.AHEAD:
            self.frames_skipped_ahead += 1
            self._restart_stack()
            return
        data = slot.data
        if self.binner is not None:
            data = self.binner.bin_into(data, self._binned)
        if self._stacked == 0:
            np.copyto(self._stack, data, casting="safe")
            self._stack_first_frame = slot.frame_number
            self._stack_first_ns = now
        else:
            np.add(self._stack, data, out=self._stack, casting="safe")
        self._stacked += 1
        self.frames_used += 1
        if self._stacked >= self.n_stack:
            self._step(slot.frame_number, slot.timestamp_ns, now)

    def _restart_stack(self) -> None:
        self.frames_unused += self._stacked
        self.frames_used -= self._stacked
        self._stacked = 0

    def _step(self, last_frame_number: int, frame_host_ns: int, stack_done_ns: int) -> None:
        engine = self.engine
        t0 = time.perf_counter_ns()
        try:
            command = engine.step(self._stack, self._applied)
        except ValueError as exc:
            # An unusable image (no flux, too noisy): hold the last command.
            self.steps_rejected += 1
            self.steps_rejected_by.count(_step_reason(str(exc)), str(exc))
            self.last_error = f"step rejected: {exc}"
            self._stacked = 0
            return
        step_ns = time.perf_counter_ns() - t0
        step_done_ns = time.monotonic_ns()
        self.iteration += 1
        self._stacked = 0
        np.copyto(self._correction, command)
        strehl = float(engine.last_strehl)
        residual = self._residual_rms(engine.settings)
        self.strehl_estimate = strehl
        self.residual_estimate_rad = residual
        divergence = self.watchdog.observe(self.iteration, strehl, residual, self._producer())
        if divergence is not None:
            self._diverged(divergence)
            return
        command_id = self._send_command(self.iteration)
        sent_ns = self.last_sent_ns
        self._pending = _Pending(
            command_id=command_id,
            iteration=self.iteration,
            frame_host_ns=frame_host_ns,
            frame_taken_ns=stack_done_ns,
            step_done_ns=step_done_ns,
            sent_ns=sent_ns,
            step_us=step_ns / 1e3,
            stack_us=(stack_done_ns - self._stack_first_ns) / 1e3,
            strehl_estimate=strehl,
            residual_estimate_rad=residual,
            cutoff_px=float(getattr(engine, "last_cutoff_px", float("nan"))),
            first_frame_number=self._stack_first_frame,
            last_frame_number=last_frame_number,
            deadline_ns=sent_ns + self._applied_timeout_ns,
            applied_command_id=self.applied_command_id
            if self.applied_command_id is not None
            else -1,
        )
        self._iteration_times[self.iteration % RATE_HISTORY] = sent_ns / 1e9

    # -- faults -------------------------------------------------------------------------------

    def _open(self, reason: str) -> None:
        """Open the loop because of a fault (the caller says what it sends, if anything)."""
        self._restart_stack()
        self.state = LoopState.OPEN
        self.paused_reason = None
        self.opened_reason = reason
        self._event("stopped", **self._state_fields(), reason=reason)

    def _diverged(self, divergence: Divergence) -> None:
        """The watchdog fired: open the loop, send back the last good command."""
        self.divergences += 1
        np.copyto(self._correction, self.watchdog.last_good_command())
        self._open("diverged")
        command_id = self._send_command(self.iteration)
        self._await(command_id)
        fields = divergence.fields()
        self.last_error = (
            f"diverged ({divergence.test}): Strehl estimate {divergence.strehl_estimate:.3f}, "
            f"best {divergence.best_strehl_estimate:.3f} at iteration {divergence.best_iteration}"
        )
        self.log.error(
            "loop diverged: opened, last good command sent back",
            restored_command_id=command_id,
            iteration=self.iteration,
            **fields,
        )
        self._event("diverged", **fields, restored_command_id=command_id, iteration=self.iteration)

    def _actuator_failed(self, command_id: int, error: str | None) -> None:
        """The driver failed on a correction: open the loop, send nothing more."""
        what = f"command {command_id} failed in the actuator driver"
        reason = f"actuator_error: {error or what}"
        self.last_error = reason
        if self.state is LoopState.OPEN:
            self.opened_reason = reason  # e.g. the watchdog's restore command failed too
        else:
            self._open(reason)
        self.log.error("actuator error: loop opened", command_id=command_id, error=error or what)
        self._event("actuator_error", command_id=command_id, error=error or what, loop="open")

    def _hold_after_camera_restart(self) -> None:
        """A restarted camera process does not close the loop: pause it until the user says.

        The corrector may have been restarted with it (one service) and the frames belong to
        another history; a restart never closes the loop by itself (docs/state.md)."""
        restarts = self.receiver.camera_restarts
        if restarts == self._camera_restarts_seen:
            return
        self._camera_restarts_seen = restarts
        if self.state is LoopState.OPEN or self.paused_reason == "user":
            return
        self._restart_stack()
        self.state = LoopState.PAUSED
        self.paused_reason = "camera_restarted"
        self.log.warning("camera process restarted: loop paused until resume or start")
        self._event("paused", **self._state_fields(), reason="camera_restarted")

    def _watch_frames(self, now: int) -> None:
        """Pause on a camera stall; resume when frames come back (not after a user pause, nor
        from a restarted camera)."""
        self._hold_after_camera_restart()
        last_frame_ns = self.receiver.last_frame_ns
        if self._stall_timeout_ns <= 0 or last_frame_ns == 0:
            return  # off, or no frame yet (status says ``waiting_for: frames``)
        if self.state is LoopState.CLOSED:
            silent_ns = now - max(last_frame_ns, self._closed_ns)
            if silent_ns >= self._stall_timeout_ns:
                self._restart_stack()
                self.state = LoopState.PAUSED
                self.paused_reason = "camera_stalled"
                self._stalled_ns = now
                self.stalls += 1
                self.last_error = f"no frame for {silent_ns / 1e9:.1f} s"
                self.log.warning(
                    "camera stalled: loop paused",
                    silent_s=round(silent_ns / 1e9, 3),
                    last_frame_number=self.last_frame_number,
                )
                self._event(
                    "stalled",
                    **self._state_fields(),
                    silent_s=silent_ns / 1e9,
                    stall_timeout_s=self._stall_timeout_ns / 1e9,
                    last_frame_number=self.last_frame_number,
                )
        elif (
            self.state is LoopState.PAUSED
            and self.paused_reason == "camera_stalled"
            and last_frame_ns > self._stalled_ns
        ):
            # The corrector held still through the stall: no diversity links the next image
            # to the last one, so F&F starts afresh.
            self._close_afresh()
            self.log.info("frames are back: loop resumed", stalled_s=(now - self._stalled_ns) / 1e9)
            self._event(
                "resumed",
                **self._state_fields(),
                reason="frames_back",
                stalled_s=(now - self._stalled_ns) / 1e9,
            )
            self._republish_applied()

    def _close_afresh(self) -> None:
        self.engine.reset()
        self.watchdog.reset()
        self._stacked = 0
        self.state = LoopState.CLOSED
        self.paused_reason = None
        self.opened_reason = None
        self._closed_ns = time.monotonic_ns()

    def _report_faults(self) -> None:
        """Rate-limited log lines and events for what was refused (counted on any thread)."""
        self.receiver.rejected.report(self._report_frames)
        self.steps_rejected_by.report(self._report_steps)
        self.commands_refused_by.report(self._report_refused)
        self.clipped.report(self._report_clipped)
        resets = self.receiver.frame_number_resets
        if resets != self._frame_number_resets_seen:
            self._frame_number_resets_seen = resets
            self.log.info("camera frame numbers started again", resets=resets)
            self._event("frame_numbers_restarted", resets=resets)

    def _report_frames(self, reason: str, new: int, total: int, first: bool, detail: str) -> None:
        self.log.warning("frames rejected", reason=reason, count=new, total=total, last=detail)
        self._event(
            "frames_rejected", reason=reason, count=new, total=total, first=first, detail=detail
        )

    def _report_steps(self, reason: str, new: int, total: int, first: bool, detail: str) -> None:
        self.log.warning("steps rejected", reason=reason, count=new, total=total, last=detail)
        self._event(
            "steps_rejected", reason=reason, count=new, total=total, first=first, detail=detail
        )

    def _report_refused(self, reason: str, new: int, total: int, first: bool, detail: str) -> None:
        self.log.warning("corrections refused", reason=reason, count=new, total=total, last=detail)
        self._event(
            "corrections_refused", reason=reason, count=new, total=total, first=first, detail=detail
        )

    def _report_clipped(self, reason: str, new: int, total: int, first: bool, detail: str) -> None:
        self.log.warning("corrections clipped by the actuator limits", count=new, total=total)
        self._event("corrections_clipped", count=new, total=total, first=first, detail=detail)

    def _residual_rms(self, settings: FFSettings) -> float:
        return float(
            reconstructed_rms(
                self._applied.reshape(-1),
                self._correction.reshape(-1),
                1.0 - settings.leak,
                settings.gain,
                self._pupil_weight.reshape(-1),
            )
        )

    def _producer(self) -> np.ndarray:
        """What to send to put this step's diversity back on the device: the correction it
        answers, else (an applied state the worker did not command: a restore at start, a
        flat) the applied command itself."""
        return self._sent if self.applied_command_id == self._sent_id else self._applied

    def _send_command(self, iteration: int) -> int:
        """Publish ``self._correction`` as the next command; returns its id."""
        command_id = self._next_id()
        np.copyto(self._sent, self._correction)
        self._sent_id = command_id
        now = time.monotonic_ns()
        header = {
            "kind": bus.KIND_CORRECTION,
            "command_id": command_id,
            "timestamp_ns": now,
            "iteration": iteration,
        }
        assert self._pub is not None
        parts = self._encode_correction(header, self._correction)
        # sent: handed over, to be delivered perhaps before this thread runs again
        self.last_sent_ns = time.monotonic_ns()
        self._send_down_corrections_path(parts)
        self.commands_sent += 1
        if (
            self._correction_interval_ns == 0
            or now - self._last_telemetry_correction_ns >= self._correction_interval_ns
        ):
            self._last_telemetry_correction_ns = now
            self._telemetry_correction_id = command_id
            telemetry = {
                "kind": bus.KIND_CORRECTION,
                "command_id": command_id,
                "timestamp_ns": now,
                "iteration": iteration,
                "seq": self._next_seq(bus.TOPIC_TELEMETRY_CORRECTION),
            }
            self._pub.send_multipart(
                self._encode_telemetry_correction(telemetry, self._correction), copy=True
            )
            self._publish_amplitude(command_id, now, iteration)
        return command_id

    def _publish_amplitude(self, command_id: int, now: int, iteration: int) -> None:
        """The engine's pupil amplitude estimate after the step that made ``command_id``, on
        ``telemetry.amplitude``, if the engine keeps one (FF-GS; ``ctl set algorithm`` can
        swap engines, so asked each time)."""
        amplitude = getattr(self.engine, "amplitude_estimate", None)
        if amplitude is None:
            return
        assert self._pub is not None
        header = {
            "kind": bus.KIND_AMPLITUDE,
            "command_id": command_id,
            "timestamp_ns": now,
            "iteration": iteration,
            "seq": self._next_seq(bus.TOPIC_TELEMETRY_AMPLITUDE),
        }
        # Copied by ZeroMQ: the next step rewrites the estimate.
        self._pub.send_multipart(self._encode_telemetry_amplitude(header, amplitude), copy=True)

    def _send_down_corrections_path(self, parts: list[Any]) -> None:
        """To the actuator node's lane first, then to ZeroMQ's subscribers if there are any:
        with the actuator on the lane there are usually none, and pyzmq would copy the 13 kB
        correction only for ZeroMQ to drop it."""
        assert self._pub is not None
        lane = self._lane
        if lane is not None:
            peers = lane.peers
            lane.send_multipart(parts)
            if lane.peers != peers:
                self._update_heard()
        if self._zmq_hears_corrections:
            # Copied by ZeroMQ: the correction's buffer is rewritten by the next step.
            self._pub.send_multipart(parts, copy=True)

    def _tend_lanes(self, now: int) -> None:
        frames = self.receiver.socket
        if isinstance(frames, LaneReceiver) and not frames.connected:
            frames.reconnect(now)
        if self._lane is not None and self._lane.tend(now):
            self._update_heard()

    def _lane_accept(self) -> None:
        assert self._lane is not None
        if self._lane.accept():
            self._update_heard()

    def _read_subscriptions(self) -> None:
        assert self._pub is not None
        for subscribed, prefix in bus.read_subscriptions(self._pub):
            if subscribed:
                self._subscribed.add(prefix)
            else:
                self._subscribed.discard(prefix)
        self._update_heard()

    def _update_heard(self) -> None:
        lane = self._lane
        self._zmq_hears_corrections = any(_CORRECTION.startswith(p) for p in self._subscribed)
        self.heard_by_actuator = (lane is not None and lane.peers > 0) or (
            self._zmq_hears_corrections
        )

    def _send_warm_up(self) -> None:
        """Tell the actuator node a correction is due, once per frame until it comes.

        A path that last ran a command ago (25 ms with SAXO settling) runs cold: sending, the
        transport (ZeroMQ's I/O threads, or the lane), the actuator's wake-up and decoding. A
        message along it per frame keeps it warm (docs/performance.md, fourth pass)."""
        self._send_down_corrections_path(self._warm_up_message)
        self.warm_ups_sent += 1

    def _next_id(self) -> int:
        self._last_id = max(self._last_id, self.applied_command_id or 0) + 1
        return self._last_id

    # -- applied ------------------------------------------------------------------------------

    def _drain_applied(self) -> None:
        sock = self._applied_sub
        assert sock is not None
        while readable(sock):
            self._receive_applied(sock)

    def _await_applied(self) -> None:
        pending = self._pending
        assert pending is not None
        now = time.monotonic_ns()
        if now >= pending.deadline_ns:
            self.applied_timeouts += 1
            self._pending = None
            # What the actuator holds is unknown until it reports again (heartbeat).
            self._applied_fresh = False
            self.last_error = f"no applied report for command {pending.command_id}"
            self.log.warning("applied report timed out", command_id=pending.command_id)
            self._event("applied_timeout", command_id=pending.command_id)
            return
        wait_ms = max(1, min(round(FRAME_WAIT_S * 1000), (pending.deadline_ns - now) // 1_000_000))
        self._poll(self._frames_poller, wait_ms)  # frames go on into the ring meanwhile

    def _receive_applied(self, sock: zmq.Socket) -> None:
        try:
            message = bus.recv_into(sock, self._applied, zmq.NOBLOCK)
        except zmq.Again:
            return
        except bus.MalformedMessage as exc:
            self.log.warning("malformed applied message", reason=exc.reason, error=str(exc))
            return
        header = message.header
        if header["kind"] != bus.KIND_APPLIED:
            return
        self._applied_header = header
        self._publish_applied(header)
        command_id = header["command_id"]
        applied_ns = header["timestamp_ns"]
        self.applied_command_id = command_id
        self._usable_from_ns = applied_ns + round(header.get("settle_time_s", 0.0) * 1e9)
        self._applied_fresh = True
        pending = self._pending
        if pending is None:
            return
        if command_id == pending.command_id:
            self.commands_confirmed += 1
            self._pending = None
            clipped = bool(header.get("clipped", False))
            if clipped:
                self.clipped.count("clipped", f"command {command_id}")
                self.engine.resync()  # integrate from what the limits let through: no wind-up
            if pending.metrics:
                self._publish_metrics(pending, applied_ns, header.get("received_ns"), clipped)
        elif header.get("refused_command_id") == pending.command_id:
            self.commands_refused += 1
            self._pending = None
            self.engine.resync()  # the corrector kept the last command: integrate from it
            reason = header.get("refused_reason")
            if reason not in REFUSED_REASONS:
                reason = "unknown"
            error = header.get("refused_error")
            error = error if isinstance(error, str) else None
            self.commands_refused_by.count(
                reason, f"command {pending.command_id}" + (f": {error}" if error else "")
            )
            self.last_error = f"command {pending.command_id} refused: {reason}"
            if reason == "error":
                self._actuator_failed(pending.command_id, error)
            elif (
                reason == "rejected" and self._open_on_refusal and self.state is not LoopState.OPEN
            ):
                self._open(f"actuator_refused: {reason}")

    # -- telemetry ----------------------------------------------------------------------------

    def _publish_metrics(
        self, pending: _Pending, applied_ns: int, received_ns: Any, clipped: bool
    ) -> None:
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
        self._last_latencies = latencies
        s = self.engine.settings
        header = {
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
            "frames_received": self.frames_received,
            "frames_dropped": self.frames_dropped,
            "frames_skipped": self.frames_skipped,
            "frames_rejected": self.receiver.rejected.total,
            "clipped": clipped,
            "commands_clipped": self.clipped.total,
            "loop": self.state.value,
            "gain": s.gain,
            "leak": s.leak,
            "n_stack": self.n_stack,
            "timestamp_ns": applied_ns,
            "seq": self._next_seq(bus.TOPIC_METRICS),
        }
        assert self._pub is not None
        bus.send(self._pub, bus.TOPIC_METRICS, header)

    def _publish_applied(self, header: Mapping[str, Any], force: bool = False) -> None:
        """Republish an ``applied`` message on ``telemetry.applied``, decimated like the
        corrections (``telemetry_correction_interval_s``), but always when it answers the last
        correction published on telemetry: a recording then holds each recorded correction's
        outcome, the real diversity of the next step (clipping and quantisation included).
        ``force``: whatever the interval (the loop closes: the first step's diversity)."""
        now = time.monotonic_ns()
        interval = self._correction_interval_ns
        if (
            not force
            and interval != 0
            and now - self._last_telemetry_applied_ns < interval
            and header["command_id"] != self._telemetry_correction_id
        ):
            return
        self._last_telemetry_applied_ns = now
        out = {k: v for k, v in header.items() if k not in ("v", "arrays", "seq")}
        out["seq"] = self._next_seq(bus.TOPIC_TELEMETRY_APPLIED)
        assert self._pub is not None
        # Copied by ZeroMQ: self._applied is overwritten by the next applied message.
        self._pub.send_multipart(
            bus.encode(bus.TOPIC_TELEMETRY_APPLIED, out, self._applied), copy=True
        )

    def _republish_applied(self) -> None:
        """The applied state the next step starts from, on telemetry (the loop just closed): a
        recording begun shortly before then has its first diversity too."""
        if self._applied_header is not None and self._pub is not None:
            self._publish_applied(
                {**self._applied_header, "iteration": -1, "reason": "republish"}, force=True
            )

    def _publish_frame(self, slot: Any) -> None:
        if self._telemetry_frame is None:
            self._telemetry_frame = np.empty_like(slot.data)
        np.copyto(self._telemetry_frame, slot.data)
        header = {
            "kind": bus.KIND_FRAME,
            "frame_number": slot.frame_number,
            "timestamp_ns": slot.timestamp_ns,
            "exposure_s": slot.exposure_s,
            "saturated": slot.saturated,
            "command_id": slot.command_id,
            "iteration": self.iteration,
            "seq": self._next_seq(bus.TOPIC_TELEMETRY_FRAME),
        }
        assert self._pub is not None
        self._pub.send_multipart(
            bus.encode(bus.TOPIC_TELEMETRY_FRAME, header, self._telemetry_frame), copy=True
        )

    def _event(self, event: str, **fields: Any) -> None:
        if self._pub is not None:
            header = {
                "kind": bus.KIND_EVENT,
                "event": event,
                "node": self.name,
                "timestamp_ns": time.monotonic_ns(),
                **fields,
                "seq": self._next_seq(bus.TOPIC_EVENT),
            }
            bus.send(self._pub, bus.TOPIC_EVENT, header)

    def _state_fields(self) -> dict[str, Any]:
        return {
            "loop": self.state.value,
            "iteration": self.iteration,
            "command_id": self.applied_command_id if self.applied_command_id is not None else -1,
        }

    # -- counters -----------------------------------------------------------------------------

    @property
    def _actuator_ready(self) -> bool:
        """What the actuator holds is known, and a correction sent now reaches it."""
        return self._applied_fresh and self.heard_by_actuator

    @property
    def ring(self) -> RingBuffer | None:
        """The frame ring (``None`` until the first frame sized it)."""
        return self.receiver.ring

    @property
    def frames_skipped(self) -> int:
        """Frames exposed while a command was applied or settling: skipped by design, at
        receipt (``_unusable_before_ns``) or by the settling gate."""
        return self._frames_skipped + self.receiver.skipped

    def _unusable_before_ns(self) -> int:
        """Frames exposed before this cannot drive a step, whatever comes: the loop is closed
        and waits for a command it sent (frames older than the send show an older command) or
        for one to settle (the gate would skip them)."""
        if self.state is not LoopState.CLOSED:
            return 0
        if self._pending is not None:
            return self._pending.sent_ns
        return self._usable_from_ns if self._applied_fresh else 0

    @property
    def frames_received(self) -> int:
        """Frames accepted: queued in the ring, or skipped at receipt by design."""
        return self.receiver.received

    @property
    def frames_dropped(self) -> int:
        """Frames lost before the loop saw them: gaps upstream plus ring overflow/refusal."""
        return self.receiver.dropped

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

    def summary_fields(self) -> dict[str, Any]:
        return {
            "loop": self.state.value,
            "iteration": self.iteration,
            "frames_received": self.frames_received,
            "frames_dropped": self.frames_dropped,
            "frames_skipped": self.frames_skipped,
            "frames_used": self.frames_used,
            "frames_rejected": self.receiver.rejected.total,
            "steps_rejected": self.steps_rejected,
            "commands_clipped": self.clipped.total,
            "strehl_estimate": round(self.strehl_estimate, 4),
            "iteration_rate_hz": round(self.iteration_rate_hz(), 2),
            "frame_to_applied_median_us": round(self.latency_stats_us().get("median", 0.0), 1),
        }

    # ===========================================================================================
    # Commands (handlers run on the node server's thread; changes go through the mailbox)

    def handlers(self) -> Mapping[str, Handler]:
        return {
            "status": self._status,
            "start": self._start,
            "stop": self._stop,
            "pause": self._pause,
            "resume": self._resume,
            "reset": self._reset,
            "set": self._set,
            "get": self._get,
            "save-reference": self._save_reference,
            "load-reference": self._load_reference,
            "shutdown": self._shutdown,
        }

    def _call(self, fn: Any) -> Any:
        return self.mailbox.call(fn, timeout_s=2.0)

    def _status(self, args: NoArgs) -> dict[str, Any]:
        ring = self.ring
        return {
            **self.common_status(),
            "loop": self.state.value,
            "paused_reason": self.paused_reason if self.state is LoopState.PAUSED else None,
            "opened_reason": self.opened_reason if self.state is LoopState.OPEN else None,
            "iteration": self.iteration,
            "strehl_estimate": self.strehl_estimate,
            "residual_estimate_rad": self.residual_estimate_rad,
            "frames_received": self.frames_received,
            "frames_dropped": self.frames_dropped,
            "frames_lost_upstream": self.receiver.lost_upstream,
            "frames_skipped": self.frames_skipped,
            "frames_skipped_ahead": self.frames_skipped_ahead,
            "frames_unused": self.frames_unused,
            "frames_used": self.frames_used,
            "frames_malformed": self.receiver.malformed,
            "frames_malformed_by_reason": dict(self.receiver.malformed_by_reason),
            "frames_rejected": self.receiver.rejected.total,
            "frames_rejected_by_reason": dict(self.receiver.rejected.by_reason),
            "frame_number_resets": self.receiver.frame_number_resets,
            "camera_restarts": self.receiver.camera_restarts,
            "last_frame_number": self.last_frame_number,
            "last_frame_age_s": self._last_frame_age_s(),
            "steps_rejected": self.steps_rejected,
            "steps_rejected_by_reason": dict(self.steps_rejected_by.by_reason),
            "commands_sent": self.commands_sent,
            "warm_ups_sent": self.warm_ups_sent,
            "commands_confirmed": self.commands_confirmed,
            "commands_refused": self.commands_refused,
            "commands_refused_by_reason": dict(self.commands_refused_by.by_reason),
            "commands_clipped": self.clipped.total,
            "applied_timeouts": self.applied_timeouts,
            "stalls": self.stalls,
            "divergences": self.divergences,
            "stall_timeout_s": self._stall_timeout_ns / 1e9,
            "watchdog": asdict(self.watchdog.settings),
            "applied_command_id": self.applied_command_id,
            "waiting_for": self._waiting_for(),
            "lanes": self._lanes_status(),
            "ring": None
            if ring is None
            else {**ring.counters, "capacity": ring.capacity, "policy": ring.policy.value},
            "iteration_rate_hz": self.iteration_rate_hz(),
            "latency_us": {
                "last": self._last_latencies,
                "frame_to_applied": self.latency_stats_us(),
            },
            "settings": self._settings(),
            "last_error": self.last_error or self.receiver.last_error,
        }

    def _lanes_status(self) -> dict[str, Any]:
        frames = self.receiver.socket
        return {
            "frames": frames.status() if isinstance(frames, LaneReceiver) else None,
            "corrections": None if self._lane is None else self._lane.status(),
        }

    def _last_frame_age_s(self) -> float | None:
        last = self.receiver.last_frame_ns
        return None if last == 0 else (time.monotonic_ns() - last) / 1e9

    def _waiting_for(self) -> str | None:
        if self.state is LoopState.PAUSED:
            # a stall ends with the frames; a hold only with the user's resume (or start)
            return "frames" if self.paused_reason == "camera_stalled" else "resume"
        if self.state is not LoopState.CLOSED:
            return None
        if self.ring is None:
            return "frames"
        if not self._actuator_ready:
            return "actuator"
        if self._pending is not None:
            return "applied"
        return None

    def _settings(self) -> dict[str, Any]:
        s = self.engine.settings
        return {
            "gain": s.gain,
            "leak": s.leak,
            "epsilon": s.epsilon,
            "filter": s.filter,
            "basis": self.geometry.basis,
            "pupil_rotation_deg": self.geometry.pupil_rotation_deg,
            "algorithm": self.algorithm,
            "global_tip_tilt": s.global_tip_tilt,
            "n_stack": self.n_stack,
            "snr_threshold": s.snr_threshold,
            "filter_width_px": s.filter_width_px,
            "noise_sigma": s.noise_sigma,
        }

    def _get(self, args: NoArgs) -> dict[str, Any]:
        return self._settings()

    def _loop_fields(self) -> dict[str, Any]:
        return {
            "loop": self.state.value,
            "iteration": self.iteration,
            "frame_number": self.last_frame_number,
        }

    def _start(self, args: NoArgs) -> dict[str, Any]:
        def start() -> dict[str, Any]:
            if self.state is not LoopState.CLOSED:
                # F&F starts afresh from what the corrector holds: earlier images and
                # diversities belong to another history.
                self._close_afresh()
                self._event("started", **self._state_fields())
                self._republish_applied()
            return self._loop_fields()

        return self._call(start)

    def _stop(self, args: NoArgs) -> dict[str, Any]:
        def stop() -> dict[str, Any]:
            if self.state is not LoopState.OPEN:
                self._restart_stack()
                self.state = LoopState.OPEN
                self.paused_reason = None
                self.opened_reason = "user"
                self._event("stopped", **self._state_fields(), reason="user")
            return {**self._loop_fields(), "command_id": self.applied_command_id}

        return self._call(stop)

    def _pause(self, args: NoArgs) -> dict[str, Any]:
        def pause() -> dict[str, Any]:
            if self.state is LoopState.PAUSED and self.paused_reason != "user":
                self.paused_reason = "user"  # held by the user now: no resuming by itself
                self._event("paused", **self._state_fields(), reason="user")
                return self._loop_fields()
            if self.state is not LoopState.CLOSED:
                raise CommandFailed(f"the loop is {self.state.value}, not closed", "invalid_state")
            self._restart_stack()
            self.state = LoopState.PAUSED
            self.paused_reason = "user"
            self._event("paused", **self._state_fields(), reason="user")
            return self._loop_fields()

        return self._call(pause)

    def _resume(self, args: NoArgs) -> dict[str, Any]:
        def resume() -> dict[str, Any]:
            if self.state is not LoopState.PAUSED:
                raise CommandFailed(f"the loop is {self.state.value}, not paused", "invalid_state")
            # The corrector held still meanwhile: no diversity links the next image to the
            # last one, so F&F restarts its history (the correction itself is kept).
            self._close_afresh()
            self._event("resumed", **self._state_fields(), reason="user")
            self._republish_applied()
            return self._loop_fields()

        return self._call(resume)

    def _reset(self, args: NoArgs) -> dict[str, Any]:
        def reset() -> dict[str, Any]:
            self.engine.reset()
            self.watchdog.reset()
            self._restart_stack()
            self.iteration = 0
            self._latencies_us[:] = np.nan
            self._latency_count = 0
            self._iteration_times[:] = np.nan
            self.strehl_estimate = float("nan")
            self.residual_estimate_rad = float("nan")
            self._correction[:] = 0.0
            command_id = self._send_command(self.iteration)
            self._await(command_id)
            self._event("reset", command_id=command_id, loop=self.state.value)
            return {**self._loop_fields(), "command_id": command_id}

        return self._call(reset)

    def _await(self, command_id: int) -> None:
        """Wait for ``command_id`` to be reported before the next step (no metrics for it)."""
        now = time.monotonic_ns()
        self._pending = _Pending(
            command_id=command_id,
            iteration=self.iteration,
            frame_host_ns=now,
            frame_taken_ns=now,
            step_done_ns=now,
            sent_ns=now,
            step_us=0.0,
            stack_us=0.0,
            strehl_estimate=float("nan"),
            residual_estimate_rad=float("nan"),
            cutoff_px=float("nan"),
            first_frame_number=-1,
            last_frame_number=-1,
            deadline_ns=now + self._applied_timeout_ns,
            metrics=False,
        )

    def _build(
        self, geometry: FFGeometry, settings: FFSettings, algorithm: str | None = None
    ) -> Engine:
        engine = build_engine(algorithm or self.algorithm, geometry, settings)
        return with_target(engine, self.target_rad)

    def _set(self, args: SetArgs) -> dict[str, Any]:
        changes = args.changes()
        if "frame_rate_hz" in changes:
            raise CommandFailed("frame_rate_hz is set on the camera node", "unsupported")
        engine_changes = {k: v for k, v in changes.items() if k in _ENGINE_SETTINGS}
        settings = self._validated_settings(engine_changes)
        new_engine = None
        geometry = self.geometry
        basis = changes.get("basis")
        if basis is not None and basis != geometry.basis:
            geometry = replace(geometry, basis=basis)
        rotation = changes.get("pupil_rotation_deg")
        if rotation is not None and rotation != geometry.pupil_rotation_deg:
            try:
                geometry = geometry.rotated(rotation)
            except ValueError as exc:
                raise CommandFailed(str(exc), "unsupported") from None
        algorithm = changes.get("algorithm", self.algorithm)
        if geometry is not self.geometry or algorithm != self.algorithm:
            # Built here, off the loop thread: only the swap happens at the frame boundary.
            new_engine = (geometry, self._build(geometry, settings, algorithm))

        def apply() -> dict[str, Any]:
            if new_engine is not None:
                self.geometry, self.engine = new_engine
                if algorithm != self.algorithm:  # another estimator on the same loop
                    self.algorithm = algorithm
                    self.engine.resync(self._correction)
                elif rotation is not None:
                    # The turned engine goes on from the command in its own modes: the old
                    # segments' edges are outside them and would pile up as the pupil turns.
                    e = self.engine
                    self.engine.resync(in_basis(e.basis, e.pupil, self._correction))
                self.engine.update(**engine_changes)  # settings changed since it was built
                self.watchdog.reset()  # another basis or pupil: estimates are not comparable
            elif engine_changes:
                self.engine.update(**engine_changes)
            if "n_stack" in changes and changes["n_stack"] != self.n_stack:
                self._restart_stack()
                self.n_stack = changes["n_stack"]
            self._event("set", **changes, effective_iteration=self.iteration + 1)
            return {
                "changed": changes,
                "effective_iteration": self.iteration + 1,
                "frame_number": self.last_frame_number,
            }

        return self._call(apply)

    def _validated_settings(self, changes: dict[str, Any]) -> FFSettings:
        trial = FFSettings(**{**self.engine.settings.__dict__, **changes})
        try:
            trial.validate()
        except ValueError as exc:
            raise CommandFailed(str(exc), "invalid_args") from None
        return trial

    def _save_reference(self, args: ReferenceArgs) -> dict[str, Any]:
        def snapshot() -> ReferenceState:
            if self.applied_command_id is None:
                raise CommandFailed("nothing has been reported applied yet", "invalid_state")
            return ReferenceState(
                command_rad=self._applied.copy(),
                settings={
                    key: value for key, value in self._settings().items() if key in SETTING_KEYS
                },
                command_id=self.applied_command_id,
                n_pupil_px=self.command_shape[0],
                fov_px=self.frame_shape[0],
                sampling_px_per_lod=self.geometry.sampling_px_per_lod,
            )

        state = self._call(snapshot)
        try:
            path = save_reference(args.resolved_path, state)
        except ReferenceError as exc:
            raise CommandFailed(str(exc), "invalid_args") from None
        except OSError as exc:
            raise CommandFailed(f"cannot write {args.path}: {exc.strerror}") from None
        self.log.info("reference saved", path=str(path), command_id=state.command_id)
        return {"path": args.path, "command_id": state.command_id, "settings": state.settings}

    def _load_reference(self, args: ReferenceArgs) -> dict[str, Any]:
        path: Path = args.resolved_path
        try:
            state = load_reference(path)
            state.check_geometry(
                self.command_shape[0], self.frame_shape[0], self.geometry.sampling_px_per_lod
            )
        except FileNotFoundError:
            raise CommandFailed(f"no reference {args.path!r}", "not_found") from None
        except ReferenceError as exc:
            raise CommandFailed(str(exc), "invalid_reference") from None
        if state.command_rad.shape != self.command_shape:
            raise CommandFailed(
                f"reference command is {list(state.command_rad.shape)}, the loop's is "
                f"{list(self.command_shape)}",
                "invalid_reference",
            )
        engine_changes = {k: state.settings[k] for k in _ENGINE_SETTINGS if k in state.settings}
        settings = self._validated_settings(engine_changes)
        basis = state.settings["basis"]
        geometry = replace(self.geometry, basis=basis)
        engine = self._build(geometry, settings) if basis != self.geometry.basis else None

        def apply() -> dict[str, Any]:
            if engine is not None:
                self.geometry, self.engine = geometry, engine
            else:
                self.engine.update(**engine_changes)
                self.engine.reset()
            self._restart_stack()
            self.watchdog.reset()
            self.n_stack = state.settings["n_stack"]
            np.copyto(self._correction, state.command_rad)
            command_id = self._send_command(self.iteration)
            self._await(command_id)
            self._event("reference_loaded", path=args.path, command_id=command_id)
            return {
                **self._loop_fields(),
                "path": args.path,
                "command_id": command_id,
                "settings": state.settings,
            }

        self.log.info("reference loading", path=str(path))
        return self._call(apply)


def _step_reason(error: str) -> str:
    """The counted reason of an engine refusal (its ValueError's message)."""
    if "no positive flux" in error:
        return "no_flux"
    if "flux too low" in error:
        return "low_flux"
    return "invalid"
