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
  *applied* command (the array the actuator node published with the id the frames carry,
  :mod:`ffloop.daemon.applied`), and publishes the next correction
  (:mod:`ffloop.daemon.corrections`). It then waits for the actuator node to report that
  correction applied (or refused) before it uses another frame, so every step's diversity is
  a reported truth, never an assumption.

Commands that change the loop run in the loop thread between two frames (the mailbox), so a
change never lands inside a step. Metrics go out per iteration once the correction is applied,
with the stage latencies; frames and corrections decimated, state changes as events
(:mod:`~ffloop.daemon.worker_telemetry`). The loop's states are
:mod:`~ffloop.daemon.loop_state`; its counters and status, :mod:`~ffloop.daemon.worker_status`.

Faults: frames that must not drive a step are refused by the receiver and counted by reason;
a refused step (the engine found no usable flux) holds the last command. A camera stall or
restart pauses the loop; the divergence watchdog (:mod:`ffloop.daemon.watchdog`) and a driver
error on the actuator open it (:mod:`ffloop.daemon.worker_control`, with the commands). Counts
are reported by the loop thread, rate-limited (:class:`~ffloop.daemon.frame_checks.ReasonCounts`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import zmq

from ffloop import bus
from ffloop.commands import Handler
from ffloop.daemon.applied import AppliedTracker, Outcome, Pending
from ffloop.daemon.corrections import CorrectionPath
from ffloop.daemon.gate import Verdict, classify
from ffloop.daemon.loop_state import LoopState, LoopStateMachine
from ffloop.daemon.node import Node
from ffloop.daemon.pacing import batch_wait_ms, warm_up_due
from ffloop.daemon.receiver import FrameReceiver, readable
from ffloop.daemon.watchdog import DivergenceWatchdog, WatchdogSettings
from ffloop.daemon.worker_control import LoopControl
from ffloop.daemon.worker_status import (
    LoopTimings,
    WorkerCounts,
    metrics,
    step_reject_reason,
    summary_fields,
)
from ffloop.daemon.worker_telemetry import FaultReports, WorkerTelemetry
from ffloop.ff.binning import FrameBinner
from ffloop.ff.engine import FFGeometry, FFSettings
from ffloop.ff.engines import Engine, build_engine
from ffloop.ff.residual import reconstructed_rms
from ffloop.lane import LaneReceiver, LaneSender, lane_path, polled
from ffloop.ringbuffer import RingBuffer

__all__ = ["LoopState", "Worker"]

FRAME_WAIT_S = 0.1  # longest wait for a frame: bounds how late a command lands without frames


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
    engine_factory : callable, optional
        Builds every engine the loop needs, ``(algorithm, geometry, settings) -> Engine``
        (``ffloop.ff.configure.engine_factory``: with the configuration's engine settings);
        default :func:`~ffloop.ff.engines.build_engine`.
    binner : FrameBinner, optional
        Bins native frames to the F&F frame as they are stacked (``None``: they are it).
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
        engine_factory: Callable[[str, FFGeometry, FFSettings], Engine] = build_engine,
        binner: FrameBinner | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(ctx, **kwargs)
        self.geometry = geometry
        self.algorithm = algorithm
        self.engine_factory = engine_factory
        self.engine = (
            engine if engine is not None else engine_factory(algorithm, geometry, settings)
        )
        self.n_stack = int(n_stack)
        self.topic = bus.frames_topic(camera_name)
        self.frames_endpoint = frames
        self.applied_endpoint = applied
        self.publish_endpoint = publish
        self._hwm = hwm
        self._applied_timeout_ns = round(applied_timeout_s * 1e9)
        self._heartbeat_ns = round(heartbeat_s * 1e9)

        fov, n = self.engine.fov_px, self.engine.n_pupil_px
        self.frame_shape = (fov, fov)
        self.command_shape = (n, n)
        self._stack = np.zeros(self.frame_shape)
        self.correction = np.zeros(self.command_shape)
        pupil = np.asarray(self.engine.pupil, dtype=float)
        self._pupil_weight = pupil / pupil.sum()

        # Native frames (e.g. the CoolSnap at 9.6 px per lambda/D) are binned to the F&F frame
        # as they are stacked; the ring holds them as they come.
        self.binner = binner
        self._binned = np.zeros(self.frame_shape)
        ring_shape = binner.native_shape if binner is not None else self.frame_shape
        self.receiver = FrameReceiver(self.topic, ring_shape, ring_capacity, overflow, self.log)
        self.applied = AppliedTracker(self.command_shape)
        self.corrections = CorrectionPath(self.correction)
        self.telemetry = WorkerTelemetry(
            self._next_seq,
            self.correction,
            round(telemetry_frame_interval_s * 1e9),
            round(telemetry_correction_interval_s * 1e9),
        )
        self._pub: zmq.Socket | None = None  # corrections, telemetry and events
        self._applied_sub: zmq.Socket | None = None
        self._poller = zmq.Poller()  # applied reports and commands
        self._frames_poller = zmq.Poller()  # the same and frames

        # Closed from the start if asked: the first step waits for frames and the actuator.
        self.loop = LoopStateMachine(autostart, round(stall_timeout_s * 1e9))
        self.control = LoopControl(self, open_on_refusal)
        self.watchdog = DivergenceWatchdog(watchdog or WatchdogSettings(), self.command_shape)
        self.iteration = 0
        self._stacked = 0
        self._stack_first_frame = -1
        self._stack_first_ns = 0
        self._next_state_ns = 0
        self.last_sent_ns = 0  # monotonic time the last command was handed to ZeroMQ
        self._primed_for: int | None = None  # the applied command the step was primed after

        # Read by status from the command server thread (plain values).
        self.counts = WorkerCounts()
        self.timings = LoopTimings()
        self.last_frame_number = -1
        self.last_error: str | None = None
        self.strehl_estimate = float("nan")
        self.residual_estimate_rad = float("nan")
        self._fault_reports = FaultReports(self.log, self.event, self.receiver, self.counts)

    # ===========================================================================================
    # Loop thread

    def _warm_up(self) -> None:
        """One step on the reference PSF, then forget it, and the residual it would report: the
        first real step then costs what every step costs (compiled kernels loaded, pages
        touched), instead of stalling the loop while frames pile up."""
        engine = self.engine
        image = np.asarray(engine.a2, dtype=float) * 1e4
        try:
            engine.step(image, self.applied.command)
        except ValueError as exc:
            self.log.warning("engine warm-up step refused", error=str(exc))
        engine.reset()
        self._residual_rms(engine.settings)

    def _setup(self) -> None:
        self._warm_up()
        self.loop.closed_ns = time.monotonic_ns()
        with contextlib.ExitStack() as undo:  # what is open if a later one fails
            pub = bus.make_pub(self.ctx, self.publish_endpoint, self._hwm, subscriptions=True)
            undo.callback(pub.close, linger=0)
            path = lane_path(self.publish_endpoint)
            lane = None if path is None else LaneSender(path)
            if lane is not None:
                undo.callback(lane.close)
            applied = bus.make_sub(self.ctx, self.applied_endpoint, bus.TOPIC_APPLIED, self._hwm)
            undo.callback(applied.close, linger=0)
            path = lane_path(self.frames_endpoint)
            frames: zmq.Socket | LaneReceiver
            if path is not None:
                frames = LaneReceiver(path)
            else:
                frames = bus.make_sub(self.ctx, self.frames_endpoint, self.topic, self._hwm)
            undo.pop_all()
        self._pub, self._applied_sub = pub, applied
        self.corrections.attach(pub, lane)
        self.telemetry.attach(pub)
        for poller in (self._poller, self._frames_poller):
            poller.register(applied, zmq.POLLIN)
            poller.register(pub, zmq.POLLIN)
            poller.register(self.mailbox.fileno(), zmq.POLLIN)
            if lane is not None:
                poller.register(lane, zmq.POLLIN)  # a receiver connecting
        self._frames_poller.register(frames, zmq.POLLIN)
        self.receiver.attach(frames)

    def _teardown(self) -> None:
        if self.loop.open("shutdown"):
            self.event("stopped", reason="shutdown")
        self._stopping.set()
        self.receiver.close()
        if self._applied_sub is not None:
            self._applied_sub.close(linger=0)
        self.corrections.close()
        if self._pub is not None:
            self.event("worker_stopped", iteration=self.iteration)
            self._pub.close()

    def _pass(self) -> None:
        self.mailbox.run_pending()
        now = time.monotonic_ns()
        if now >= self._next_state_ns:
            loop = self.loop
            self.event(
                "state",
                **self.state_fields(),
                paused_reason=loop.paused_reason,
                opened_reason=loop.opened_reason,
            )
            self._next_state_ns = now + self._heartbeat_ns
        self._summarise()
        self._fault_reports.report()
        frames = self.receiver.socket
        if isinstance(frames, LaneReceiver) and not frames.connected:
            frames.reconnect(now)
        self.corrections.tend(now)
        self.control.hold_after_camera_restart(self.receiver.camera_restarts)
        self.control.watch_frames(now, self.receiver.last_frame_ns)
        self._drain_applied()
        if self.applied.pending is not None:
            self._await_applied()
            return
        self._take_frames()
        if self.applied.pending is None:
            self._wait_for_frames()

    def _take_frames(self) -> None:
        """Drain the frame socket into the ring and handle the frames, each as soon as it is
        in the ring, until none is left or a step sent a command. A backlog the loop is working
        through is not dropped; the ring's overflow policy applies to frames that come while
        the loop waits for an applied report."""
        receiver = self.receiver
        applied = self.applied
        while not self._stopping.is_set():
            ring = receiver.ring
            room = None if ring is None else ring.capacity - len(ring)
            receiver.drain(room, self._unusable_before_ns(), until_queued=1)
            # before its frames can drive a step
            self.control.hold_after_camera_restart(receiver.camera_restarts)
            ring = receiver.ring
            if ring is None or not len(ring):
                return
            while len(ring) and applied.pending is None:
                slot = ring.get(0.0)
                try:
                    self._on_frame(slot)
                finally:
                    ring.release()
            if applied.pending is not None:
                return

    def _wait_for_frames(self) -> None:
        """Wait for the next frame that can be used, an applied report or a command; frames
        that cannot drive a step are left to queue and taken in batches (:mod:`pacing`)."""
        now = time.monotonic_ns()
        ring = self.receiver.ring
        period_ns = self.receiver.frame_period_ns
        usable_from_ns = self.applied.usable_from_ns
        usable = self.loop.state is LoopState.CLOSED and self.actuator_ready
        capacity = None if ring is None else ring.capacity
        wait_ms = batch_wait_ms(now, capacity, period_ns, usable, usable_from_ns)
        if wait_ms > 0:
            self._poll(self._poller, wait_ms)
            return
        if usable and warm_up_due(now, period_ns, usable_from_ns, self.n_stack):
            # counted before it leaves, so the actuator's count never runs ahead of this one
            self.counts.warm_ups_sent += 1
            self.corrections.send_warm_up()
        applied_id = self.applied.command_id
        if (
            usable
            and self._primed_for != applied_id
            and self.receiver.last_exposure_start_ns + period_ns >= usable_from_ns
        ):
            # The next frame may drive the step, which last ran a command ago: run it on
            # copies first, so that it finds its code and data in cache (docs/performance.md).
            self._primed_for = applied_id
            self.engine.prime(self.applied.command)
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
            self.corrections.read_subscriptions()
        if polled(events, self.corrections.lane):
            self.corrections.accept()
        if polled(events, self.receiver.socket):
            if take_frames and self.applied.pending is None:
                self._take_frames()
            else:
                self.receiver.drain(None, self._unusable_before_ns())

    def _on_frame(self, slot: Any) -> None:
        self.last_frame_number = slot.frame_number
        now = time.monotonic_ns()
        self.telemetry.frame(slot, self.iteration, now)
        counts = self.counts
        if self.loop.state is not LoopState.CLOSED or not self.actuator_ready:
            counts.frames_unused += 1
            return
        exposure_start_ns = slot.timestamp_ns - round(slot.exposure_s * 1e9)
        applied = self.applied
        assert applied.command_id is not None  # a fresh applied state implies it
        verdict = classify(
            slot.command_id, exposure_start_ns, applied.command_id, applied.usable_from_ns
        )
        if verdict is Verdict.AHEAD:
            # The actuator applied something we have not heard of yet: read it, then retry.
            self._drain_applied()
            verdict = classify(
                slot.command_id, exposure_start_ns, applied.command_id, applied.usable_from_ns
            )
        if verdict is Verdict.SETTLING:
            counts.frames_skipped_settling += 1
            return
        if verdict is Verdict.AHEAD:
            counts.frames_skipped_ahead += 1
            self.restart_stack()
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
        counts.frames_used += 1
        if self._stacked >= self.n_stack:
            self._step(slot.frame_number, slot.timestamp_ns, now)

    def _step(self, last_frame_number: int, frame_host_ns: int, stack_done_ns: int) -> None:
        engine = self.engine
        t0 = time.perf_counter_ns()
        try:
            command = engine.step(self._stack, self.applied.command)
        except ValueError as exc:
            # An unusable image (no flux, too noisy): hold the last command.
            self.counts.steps_rejected += 1
            self.counts.steps_rejected_by.count(step_reject_reason(str(exc)), str(exc))
            self.last_error = f"step rejected: {exc}"
            self._stacked = 0
            return
        step_ns = time.perf_counter_ns() - t0
        step_done_ns = time.monotonic_ns()
        self.iteration += 1
        self._stacked = 0
        np.copyto(self.correction, command)
        strehl = float(engine.last_strehl)
        residual = self._residual_rms(engine.settings)
        self.strehl_estimate = strehl
        self.residual_estimate_rad = residual
        applied = self.applied
        divergence = self.watchdog.observe(self.iteration, strehl, residual, applied.producer())
        if divergence is not None:
            self.control.diverged(divergence)
            return
        command_id = self._send_command(self.iteration)
        sent_ns = self.last_sent_ns
        applied.pending = Pending(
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
            applied_command_id=applied.command_id if applied.command_id is not None else -1,
        )
        self.timings.step_sent(self.iteration, sent_ns)

    # -- what the control plane (worker_control) does on the loop thread ----------------------

    def restart_stack(self) -> None:
        """Drop the partial stack: its frames count as unused."""
        self.counts.frames_unused += self._stacked
        self.counts.frames_used -= self._stacked
        self._stacked = 0

    def closed_afresh(self, event: str, **fields: Any) -> None:
        """The loop just closed afresh: forget F&F's and the watchdog's history, which belong
        to another one, say so, and republish the applied state the next step starts from."""
        self.engine.reset()
        self.watchdog.reset()
        self._stacked = 0
        self.event(event, **self.state_fields(), **fields)
        self.telemetry.republish_applied(self.applied)

    def send_without_step(self) -> int:
        """Send ``correction`` (a reset, a reference, a restore) and wait for its report before
        the next step; no metrics for it. Returns its id."""
        command_id = self._send_command(self.iteration)
        self.applied.pending = Pending.without_step(
            command_id, self.iteration, time.monotonic_ns(), self._applied_timeout_ns
        )
        return command_id

    def _residual_rms(self, settings: FFSettings) -> float:
        return float(
            reconstructed_rms(
                self.applied.command.reshape(-1),
                self.correction.reshape(-1),
                1.0 - settings.leak,
                settings.gain,
                self._pupil_weight.reshape(-1),
            )
        )

    # -- corrections and applied reports ------------------------------------------------------

    def _send_command(self, iteration: int) -> int:
        """Publish ``self.correction`` as the next command; returns its id."""
        command_id = self.applied.record_sent(self.correction)
        now = time.monotonic_ns()
        self.last_sent_ns = self.corrections.send_correction(
            self.correction, command_id, iteration, now
        )
        self.counts.commands_sent += 1
        self.telemetry.correction(command_id, now, iteration, self.correction, self.engine)
        return command_id

    def _drain_applied(self) -> None:
        sock = self._applied_sub
        assert sock is not None
        while readable(sock):
            self._receive_applied(sock)

    def _await_applied(self) -> None:
        now = time.monotonic_ns()
        pending = self.applied.pending
        assert pending is not None
        if self.applied.timed_out(now) is not None:
            self.control.applied_timeout(pending)
            return
        wait_ms = max(1, min(round(FRAME_WAIT_S * 1000), (pending.deadline_ns - now) // 1_000_000))
        self._poll(self._frames_poller, wait_ms)  # frames go on into the ring meanwhile

    def _receive_applied(self, sock: zmq.Socket) -> None:
        applied = self.applied
        header = applied.receive(sock, self.log)
        if header is None:
            return
        self.telemetry.applied(header, applied.command)
        outcome = applied.on_applied(header)
        if outcome is None:
            return
        pending = applied.settled
        assert pending is not None
        counts = self.counts
        if outcome is Outcome.CONFIRMED:
            counts.commands_confirmed += 1
            clipped = bool(header.get("clipped", False))
            if clipped:
                counts.clipped.count("clipped", f"command {pending.command_id}")
                self.engine.resync()  # integrate from what the limits let through: no wind-up
            if pending.metrics:
                applied_ns = header["timestamp_ns"]
                latencies = self.timings.applied(pending, applied_ns, header.get("received_ns"))
                self.telemetry.metrics(metrics(self, pending, latencies, applied_ns, clipped))
            return
        self.control.refused(pending, header)

    # -- telemetry ----------------------------------------------------------------------------

    def event(self, event: str, **fields: Any) -> None:
        """Publish a telemetry event (loop thread)."""
        self._send_event(self._pub, event, fields)

    def state_fields(self) -> dict[str, Any]:
        """The loop's state, for events."""
        command_id = self.applied.command_id
        return {
            "loop": self.loop.state.value,
            "iteration": self.iteration,
            "command_id": command_id if command_id is not None else -1,
        }

    # -- counters -----------------------------------------------------------------------------

    @property
    def actuator_ready(self) -> bool:
        """What the actuator holds is known, and a correction sent now reaches it."""
        return self.applied.fresh and self.corrections.heard_by_actuator

    @property
    def ring(self) -> RingBuffer | None:
        """The frame ring (``None`` until the first frame sized it)."""
        return self.receiver.ring

    @property
    def frames_skipped(self) -> int:
        """Frames exposed while a command was applied or settling: skipped by design, at
        receipt (``_unusable_before_ns``) or by the settling gate."""
        return self.counts.frames_skipped_settling + self.receiver.skipped

    def _unusable_before_ns(self) -> int:
        return self.applied.unusable_before_ns(self.loop.state is LoopState.CLOSED)

    @property
    def frames_received(self) -> int:
        """Frames accepted: queued in the ring, or skipped at receipt by design."""
        return self.receiver.received

    @property
    def frames_dropped(self) -> int:
        """Frames lost before the loop saw them: gaps upstream plus ring overflow/refusal."""
        return self.receiver.dropped

    def summary_fields(self) -> dict[str, Any]:
        return summary_fields(self)

    def handlers(self) -> Mapping[str, Handler]:
        # Handlers run on the node server's thread; changes go through the mailbox.
        return {**self.control.handlers(), "shutdown": self._shutdown}
