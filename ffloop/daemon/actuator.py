"""The actuator node: applies corrections through an actuator driver, publishes the truth.

It subscribes to ``correction`` from the worker (or, when the worker's endpoint is
``ipc://``, takes it from the worker's lane, :mod:`ffloop.lane`: one kernel hop) and
publishes on ``applied`` what the driver reports (``Applied.command_rad``: after clipping,
wrapping, quantisation), with the command id, the applied timestamp and the settle time. That
array, not the requested one, is the worker's next phase diversity.

Late joiners and reconnects: the publishing socket is an XPUB, which sees every subscription
(``XPUB_VERBOSE``); each new subscriber to ``applied`` gets the current state at once, and
the state is republished every ``heartbeat_s`` as well, so a worker that starts, restarts or
lost messages always learns what the actuator holds.

Restarts: with a ``state_file``, the node saves what the actuator holds (at most once every
``state_interval_s``, from a writer thread, and at stop) and, at start, re-applies the saved
command through the driver's checked ``apply`` (``ffloop.daemon.actuator_state``, ``docs/state.md``).

A correction is refused (and the current state republished with ``refused_command_id``) if it
is malformed, not newer than the last applied id, or refused by the driver; the worker then
stops waiting for it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zmq

from ffloop import bus
from ffloop.commands import CommandFailed, Handler, NoArgs
from ffloop.daemon.actuator_state import ActuatorState
from ffloop.daemon.node import Node
from ffloop.daemon.state import PeriodicWriter, read_state, set_aside
from ffloop.drivers.actuator import Actuator, Applied
from ffloop.drivers.errors import ActuatorError, CommandRejected
from ffloop.lane import RECONNECT_S, LaneReceiver, lane_path, polled

__all__ = ["ActuatorNode"]

POLL_MS = 250


class ActuatorNode(Node):
    """Apply corrections and publish what was applied.

    Parameters
    ----------
    ctx : zmq.Context
        Context of the node's sockets.
    actuator : ffloop.drivers.actuator.Actuator
        An opened actuator (its ``current`` state is known).
    publish : str
        Endpoint the node's XPUB socket binds (``applied`` and actuator events).
    corrections : str
        The worker's publishing endpoint, where ``correction`` comes from.
    hwm : int
        High-water marks of both sockets.
    heartbeat_s : float
        Period of the unsolicited republication of the current state.
    on_exit : {"hold", "flat"}
        What the actuator is left with when the node stops.
    state_file : Path, optional
        Where the applied command is saved (``.npz``) and restored from; None: neither.
    state_interval_s : float
        Least time between two writes of the state file.
    restore : bool
        Whether to re-apply the saved command at start.
    actuator_kind : str, optional
        ``actuator.kind`` of the configuration (a saved state of another kind is not restored);
        the driver's class name by default.
    **kwargs
        Passed to :class:`~ffloop.daemon.node.Node`.
    """

    name = "actuator"

    def __init__(
        self,
        ctx: zmq.Context,
        actuator: Actuator,
        *,
        publish: str,
        corrections: str,
        hwm: int = 1000,
        heartbeat_s: float = 1.0,
        on_exit: Literal["hold", "flat"] = "hold",
        state_file: Path | None = None,
        state_interval_s: float = 1.0,
        restore: bool = True,
        actuator_kind: str | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(ctx, **kwargs)
        if actuator.current is None:
            raise ValueError("the actuator must be opened before the node starts")
        self.actuator = actuator
        self._publish_endpoint = publish
        self._corrections_endpoint = corrections
        self._hwm = hwm
        self._heartbeat_ns = round(heartbeat_s * 1e9)
        self._next_heartbeat_ns = 0
        self.on_exit = on_exit
        self._xpub: zmq.Socket | None = None
        self._sub: zmq.Socket | LaneReceiver | None = None
        self._poller = zmq.Poller()
        # what each applied command's report is built from never changes: checked once
        self._encode_applied = bus.FrameEncoder(
            bus.TOPIC_APPLIED, bus.KIND_APPLIED, np.zeros(actuator.shape)
        )
        self._iteration = -1
        self.commands_applied = 0
        self.commands_refused = 0
        self.commands_clipped = 0
        self.malformed = 0
        self.warm_ups_received = 0
        self.errors = 0
        self.republished = 0
        self.last_error: str | None = None
        self.actuator_kind = actuator_kind or type(actuator).__name__
        self._state_file = state_file
        self._restore_enabled = restore
        self._writer: PeriodicWriter[Any] | None = None
        if state_file is not None:
            self._writer = PeriodicWriter(
                state_file,
                state_interval_s,
                snapshot=lambda: self.actuator.current,  # immutable: safe from the writer thread
                key=lambda applied: (applied.command_id, applied.timestamp_ns),
                encode=lambda applied: ActuatorState.from_applied(
                    applied, self.actuator_kind
                ).encode(),
                log=self.log,
            )
        # What the start-up restore did, for status: outcome, reason, command id.
        self.restore_report: dict[str, Any] = {"outcome": "none"}

    @property
    def current(self) -> Applied:
        """The actuator's last applied state."""
        current = self.actuator.current
        assert current is not None  # checked in __init__, and it never goes back to None
        return current

    # -- loop -------------------------------------------------------------------------------

    def _setup(self) -> None:
        xpub = bus.make_pub(
            self.ctx, self._publish_endpoint, self._hwm, subscriptions=True, every_subscription=True
        )
        try:
            lane = lane_path(self._corrections_endpoint)
            if lane is not None:
                self._sub = LaneReceiver(lane)  # the worker's lane: one hop, not three
            else:
                self._sub = bus.make_sub(
                    self.ctx, self._corrections_endpoint, bus.TOPIC_CORRECTION, self._hwm
                )
        except BaseException:
            xpub.close(linger=0)
            raise
        self._xpub = xpub
        self._poller.register(self._sub, zmq.POLLIN)
        self._poller.register(xpub, zmq.POLLIN)
        self._poller.register(self.mailbox.fileno(), zmq.POLLIN)
        if self._state_file is not None:
            if self._restore_enabled:
                self._restore(self._state_file)
            else:
                self.restore_report = {"outcome": "disabled"}
            assert self._writer is not None
            self._writer.start()

    def _restore(self, path: Path) -> None:
        """Re-apply the saved command, through the driver's checks, before anything else."""
        loaded = read_state(path, ActuatorState.decode)
        if loaded.missing:
            self.restore_report = {"outcome": "none", "reason": f"no state file {path}"}
            self.log.info("no actuator state to restore", path=str(path))
            return
        state = loaded.state
        problem = loaded.problem
        aside = loaded.set_aside_to
        if state is not None:
            problem = state.mismatch(
                self.actuator.shape, self.actuator_kind
            ) or self._beyond_limits(state.command_rad)
            if problem is None:
                try:
                    applied = self.actuator.apply(state.command_rad, state.command_id)
                except CommandRejected as exc:
                    problem = f"the driver refused the saved command: {exc}"
                except ActuatorError as exc:
                    self.errors += 1
                    self.last_error = str(exc)
                    problem = f"the actuator failed applying the saved command: {exc}"
                except Exception as exc:  # noqa: BLE001 - a saved state must never stop start-up
                    problem = f"the saved command could not be applied: {exc!r}"
                else:
                    self.restore_report = {
                        "outcome": "restored",
                        "command_id": applied.command_id,
                        "clipped": applied.clipped,
                        "saved_utc": state.saved_utc,
                    }
                    self.log.info(
                        "actuator state restored",
                        path=str(path),
                        command_id=applied.command_id,
                        clipped=applied.clipped,
                        saved_utc=state.saved_utc,
                    )
                    self._event("state_restored", **self.restore_report)
                    return
            aside = set_aside(path)  # keep it: the next write would overwrite it
        # open() left the flat on the device: nothing else is known to be safe to hold.
        self.restore_report = {
            "outcome": "ignored",
            "reason": problem,
            "set_aside_to": str(aside) if aside is not None else None,
            "command_id": self.current.command_id,
        }
        self.log.error(
            "actuator state ignored; the actuator stays flat",
            path=str(path),
            reason=problem,
            set_aside_to=self.restore_report["set_aside_to"],
        )
        self._event("state_ignored", reason=problem, command_id=self.current.command_id)

    def _beyond_limits(self, command_rad: np.ndarray) -> str | None:
        """Why a saved command is not one this actuator could have held, or None.

        What the device held was within its stroke, and got there in steps of at most
        ``max_step_rad`` from the flat it opens with only if the step limit allows it: a saved
        command beyond either is not what was applied (a corrupt or a foreign file). Clipping
        it would put on the device a command nobody computed, so it is refused whatever
        ``limit_policy`` says.
        """
        actuator = self.actuator
        peak = float(np.max(np.abs(command_rad), initial=0.0))
        if peak > actuator.stroke_rad:
            return (
                f"the saved command reaches {peak:.4g} rad, beyond the stroke "
                f"({actuator.stroke_rad:.4g} rad): not a command this actuator held"
            )
        flat = actuator.current  # the restore runs after open: the flat is applied
        assert flat is not None
        step = float(np.max(np.abs(command_rad - flat.command_rad), initial=0.0))
        if step > actuator.max_step_rad:
            return (
                f"the saved command is {step:.4g} rad from the flat, beyond max_step_rad "
                f"({actuator.max_step_rad:.4g} rad) in one step"
            )
        return None

    def _teardown(self) -> None:
        if self.on_exit == "flat":
            try:
                self._publish(self.actuator.flat(self._next_id()), "flat")
                self.log.info("actuator left flat")
            except ActuatorError as exc:
                self.log.error("flat on exit failed", error=str(exc))
        else:
            self.log.info("actuator holds the last command", command_id=self.current.command_id)
        self._event("actuator_stopped", on_exit=self.on_exit, command_id=self.current.command_id)
        if self._writer is not None:
            self._writer.close()  # after on_exit: the file says what the device is left with
        if self._sub is not None:
            self._sub.close(linger=0)
        if self._xpub is not None:
            self._xpub.close()

    def _pass(self) -> None:
        now = time.monotonic_ns()
        if now >= self._next_heartbeat_ns:
            self._publish(self.current, "republish")
            self._next_heartbeat_ns = now + self._heartbeat_ns
        wait_ms = max(0, min(POLL_MS, (self._next_heartbeat_ns - now) // 1_000_000))
        sub = self._sub
        if isinstance(sub, LaneReceiver) and not sub.reconnect(now):
            wait_ms = min(wait_ms, round(RECONNECT_S * 1000))
        events = dict(self._poller.poll(wait_ms))
        if self.mailbox.fileno() in events:
            self.mailbox.run_pending()
        if self._xpub in events:
            self._subscriptions()
        if polled(events, sub):
            self._corrections()
        self._summarise()

    def _subscriptions(self) -> None:
        assert self._xpub is not None
        applied = bus.TOPIC_APPLIED.encode()
        if any(
            subscribed and applied.startswith(prefix)
            for subscribed, prefix in bus.read_subscriptions(self._xpub)
        ):
            self._publish(self.current, "republish")

    def _corrections(self) -> None:
        assert self._sub is not None
        while True:
            try:
                message = bus.recv(self._sub, zmq.NOBLOCK)
            except zmq.Again:
                return
            except bus.MalformedMessage as exc:
                self.malformed += 1
                self.log.warning("malformed correction", reason=exc.reason, error=str(exc))
                continue
            self._apply(message, time.monotonic_ns())

    def _apply(self, message: bus.Message, received_ns: int) -> None:
        header = message.header
        if message.topic == bus.TOPIC_CORRECTION_WARM and header["kind"] == bus.KIND_WARM:
            self.warm_ups_received += 1  # it only kept this path warm
            return
        if message.topic != bus.TOPIC_CORRECTION or header["kind"] != bus.KIND_CORRECTION:
            self.malformed += 1
            return
        command_id: int = header["command_id"]  # an int: checked by bus.decode for the kind
        if len(message.arrays) != 1 or message.arrays[0].shape != self.actuator.shape:
            shapes = [list(a.shape) for a in message.arrays]
            self._refuse(
                command_id, "shape", f"expected one {self.actuator.shape} array, got {shapes}"
            )
            return
        if command_id <= self.current.command_id:
            self._refuse(
                command_id,
                "stale",
                f"command {command_id} is not newer than {self.current.command_id}",
            )
            return
        try:
            applied = self.actuator.apply(message.arrays[0], command_id)
        except CommandRejected as exc:
            self._refuse(command_id, "rejected", str(exc))
            return
        except ActuatorError as exc:
            self.errors += 1
            self.last_error = str(exc)
            self.log.error("actuator error", command_id=command_id, error=str(exc))
            self._refuse(command_id, "error", str(exc))
            return
        self._iteration = header["iteration"]
        self.commands_applied += 1
        if applied.clipped:
            self.commands_clipped += 1
        self._publish(applied, "correction", received_ns=received_ns)

    def _refuse(self, command_id: int, reason: str, error: str) -> None:
        self.commands_refused += 1
        self.log.warning("correction refused", command_id=command_id, reason=reason, error=error)
        self._event("command_refused", command_id=command_id, reason=reason, error=error)
        self._publish(
            self.current,
            "refused",
            refused_command_id=command_id,
            refused_reason=reason,
            refused_error=error,
        )

    def _publish(self, applied: Applied, reason: str, **extra: Any) -> None:
        if self._xpub is None:
            return
        header = {
            "kind": bus.KIND_APPLIED,
            "command_id": applied.command_id,
            "timestamp_ns": applied.timestamp_ns,
            "iteration": self._iteration if reason == "correction" else -1,
            "clipped": applied.clipped,
            "settle_time_s": self.actuator.settle_time_s,
            "reason": reason,
            **extra,
            "seq": self._next_seq(bus.TOPIC_APPLIED),
        }
        # Applied.command_rad is a new read-only array per command: safe to send by reference.
        if reason == "correction":
            self._xpub.send_multipart(self._encode_applied(header, applied.command_rad), copy=False)
        else:
            bus.send(self._xpub, bus.TOPIC_APPLIED, header, applied.command_rad)
        if reason == "republish":
            self.republished += 1

    def _event(self, event: str, **fields: Any) -> None:
        self._send_event(self._xpub, event, fields)

    def _next_id(self) -> int:
        return max(self.current.command_id, 0) + 1

    def summary_fields(self) -> dict[str, Any]:
        return {
            "commands_applied": self.commands_applied,
            "commands_refused": self.commands_refused,
            "commands_clipped": self.commands_clipped,
            "errors": self.errors,
            "command_id": self.current.command_id,
        }

    # -- commands ---------------------------------------------------------------------------

    def handlers(self) -> Mapping[str, Handler]:
        return {
            "status": self._status,
            "flat": self._flat,
            "get": self._get,
            "shutdown": self._shutdown,
        }

    def _status(self, args: NoArgs) -> dict[str, Any]:
        current = self.current
        command = current.command_rad
        return {
            **self.common_status(),
            "commands_applied": self.commands_applied,
            "commands_refused": self.commands_refused,
            "commands_clipped": self.commands_clipped,
            "malformed": self.malformed,
            "warm_ups_received": self.warm_ups_received,
            "errors": self.errors,
            "last_error": self.last_error,
            "command_id": current.command_id,
            "applied_timestamp_ns": current.timestamp_ns,
            "command_rms_rad": float(np.sqrt(np.mean(command**2))),
            "command_peak_rad": float(np.abs(command).max()),
            "settle_time_s": self.actuator.settle_time_s,
            "on_exit": self.on_exit,
            "state": self._state_status(),
            "lane": self._sub.status() if isinstance(self._sub, LaneReceiver) else None,
        }

    def _state_status(self) -> dict[str, Any] | None:
        writer = self._writer
        if writer is None:
            return None
        return {
            "file": str(writer.path),
            "restore": self.restore_report,
            "writes": writer.writes,
            "write_errors": writer.errors,
            "last_error": writer.last_error,
            "last_write_age_s": round((time.monotonic_ns() - writer.last_write_ns) / 1e9, 3)
            if writer.last_write_ns
            else None,
        }

    def _get(self, args: NoArgs) -> dict[str, Any]:
        a = self.actuator
        return {
            "shape": list(a.shape),
            "stroke_rad": a.stroke_rad,
            "max_step_rad": a.max_step_rad,
            "limit_policy": a.limit_policy,
            "settle_time_s": a.settle_time_s,
            "on_exit": self.on_exit,
        }

    def _flat(self, args: NoArgs) -> dict[str, Any]:
        return self.mailbox.call(self._apply_flat, timeout_s=2.0)

    def _apply_flat(self) -> dict[str, Any]:
        try:
            applied = self.actuator.flat(self._next_id())
        except ActuatorError as exc:
            raise CommandFailed(f"the actuator refused the flat: {exc}") from exc
        self._publish(applied, "flat")
        self._event("flat", command_id=applied.command_id)
        return {"command_id": applied.command_id}
