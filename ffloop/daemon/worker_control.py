"""The worker's control plane: its commands, and what the loop does on a fault.

Each is a transition of the loop's state (:class:`~ffloop.daemon.loop_state.LoopStateMachine`)
with what it entails on the worker: a partial stack dropped, F&F's and the watchdog's history
forgotten, a command sent back, the event published. Command handlers run on the node
server's thread: they check their arguments there (and build a new engine off the loop), then
post the change to the loop thread, which runs it between two frames (the mailbox). The fault
responses run on the loop thread.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from ffloop import params
from ffloop.commands import CommandFailed, Handler, NoArgs, ReferenceArgs, SetArgs
from ffloop.daemon.applied import Pending, refusal
from ffloop.daemon.loop_state import FramesBack, LoopState, Stalled
from ffloop.daemon.references import (
    SETTING_KEYS,
    ReferenceError,
    ReferenceState,
    load_reference,
    save_reference,
)
from ffloop.daemon.watchdog import Divergence
from ffloop.daemon.worker_status import loop_settings, worker_status
from ffloop.ff.engine import FFSettings
from ffloop.optics.modes import in_basis

if TYPE_CHECKING:
    from ffloop.daemon.worker import Worker

__all__ = ["LoopControl"]

# The loop parameters ``set`` and a reference hand to the engine's ``update``.
_ENGINE_SETTINGS = params.SETTABLE_ENGINE_SETTINGS

T = TypeVar("T")


class LoopControl:
    """Commands and fault responses of one worker."""

    def __init__(self, worker: Worker, open_on_refusal: bool = False) -> None:
        self.worker = worker
        self.open_on_refusal = open_on_refusal
        self._camera_restarts_seen = 0

    # -- fault responses (loop thread) ----------------------------------------------------------

    def open(self, reason: str) -> None:
        """Open the loop because of a fault (the caller says what it sends, if anything)."""
        w = self.worker
        if w.loop.open(reason):
            w.restart_stack()
            w.event("stopped", **w.state_fields(), reason=reason)

    def diverged(self, divergence: Divergence) -> None:
        """The watchdog fired: open the loop, send back the last good command."""
        w = self.worker
        w.counts.divergences += 1
        np.copyto(w.correction, w.watchdog.last_good_command())
        self.open("diverged")
        command_id = w.send_without_step()
        fields = divergence.fields()
        w.last_error = (
            f"diverged ({divergence.test}): Strehl estimate {divergence.strehl_estimate:.3f}, "
            f"best {divergence.best_strehl_estimate:.3f} at iteration {divergence.best_iteration}"
        )
        w.log.error(
            "loop diverged: opened, last good command sent back",
            restored_command_id=command_id,
            iteration=w.iteration,
            **fields,
        )
        w.event("diverged", **fields, restored_command_id=command_id, iteration=w.iteration)

    def actuator_failed(self, command_id: int, error: str | None) -> None:
        """The driver failed on a correction: open the loop, send nothing more."""
        w = self.worker
        what = f"command {command_id} failed in the actuator driver"
        reason = f"actuator_error: {error or what}"
        w.last_error = reason
        self.open(reason)  # already open: the reason only (the watchdog's restore failed too)
        w.log.error("actuator error: loop opened", command_id=command_id, error=error or what)
        w.event("actuator_error", command_id=command_id, error=error or what, loop="open")

    def refused(self, pending: Pending, header: Mapping[str, Any]) -> None:
        """The actuator node refused the pending correction (``header`` says why)."""
        w = self.worker
        w.counts.commands_refused += 1
        w.engine.resync()  # the corrector kept the last command: integrate from it
        reason, error = refusal(header)
        w.counts.commands_refused_by.count(
            reason, f"command {pending.command_id}" + (f": {error}" if error else "")
        )
        w.last_error = f"command {pending.command_id} refused: {reason}"
        if reason == "error":
            self.actuator_failed(pending.command_id, error)
        elif reason == "rejected" and self.open_on_refusal and w.loop.state is not LoopState.OPEN:
            self.open(f"actuator_refused: {reason}")

    def applied_timeout(self, pending: Pending) -> None:
        """No report of ``pending`` in time: given up (frames wait for a fresh applied state)."""
        w = self.worker
        w.counts.applied_timeouts += 1
        w.last_error = f"no applied report for command {pending.command_id}"
        w.log.warning("applied report timed out", command_id=pending.command_id)
        w.event("applied_timeout", command_id=pending.command_id)

    def hold_after_camera_restart(self, camera_restarts: int) -> None:
        """A restarted camera process (the receiver's count went up) does not close the loop:
        pause it until the user says.

        The corrector may have been restarted with it (one service) and the frames belong to
        another history; a restart never closes the loop by itself (docs/state.md)."""
        if camera_restarts == self._camera_restarts_seen:
            return
        self._camera_restarts_seen = camera_restarts
        w = self.worker
        if w.loop.camera_restarted():
            w.restart_stack()
            w.log.warning("camera process restarted: loop paused until resume or start")
            w.event("paused", **w.state_fields(), reason="camera_restarted")

    def watch_frames(self, now: int, last_frame_ns: int) -> None:
        """Pause on a camera stall; resume when frames come back."""
        w = self.worker
        change = w.loop.watch_frames(now, last_frame_ns)
        if isinstance(change, Stalled):
            w.restart_stack()
            w.counts.stalls += 1
            silent_s = change.silent_ns / 1e9
            w.last_error = f"no frame for {silent_s:.1f} s"
            w.log.warning(
                "camera stalled: loop paused",
                silent_s=round(silent_s, 3),
                last_frame_number=w.last_frame_number,
            )
            w.event(
                "stalled",
                **w.state_fields(),
                silent_s=silent_s,
                stall_timeout_s=w.loop.stall_timeout_ns / 1e9,
                last_frame_number=w.last_frame_number,
            )
        elif isinstance(change, FramesBack):
            # The corrector held still through the stall: no diversity links the next image
            # to the last one, so F&F starts afresh.
            stalled_s = change.stalled_ns / 1e9
            w.log.info("frames are back: loop resumed", stalled_s=stalled_s)
            w.closed_afresh("resumed", reason="frames_back", stalled_s=stalled_s)

    # -- commands (node server's thread) --------------------------------------------------------

    def handlers(self) -> dict[str, Handler]:
        """The worker's part of the command table, but ``shutdown`` (every node's)."""
        return {
            "status": self.status,
            "start": self.start,
            "stop": self.stop,
            "pause": self.pause,
            "resume": self.resume,
            "reset": self.reset,
            "set": self.set_parameters,
            "get": self.get,
            "save-reference": self.save_reference,
            "load-reference": self.load_reference,
        }

    def _call(self, fn: Callable[[], T]) -> T:
        result: T = self.worker.mailbox.call(fn, timeout_s=2.0)
        return result

    def status(self, args: NoArgs) -> dict[str, Any]:
        w = self.worker
        return {**w.common_status(), **worker_status(w).fields()}

    def get(self, args: NoArgs) -> dict[str, Any]:
        return loop_settings(self.worker)

    def _loop_fields(self) -> dict[str, Any]:
        w = self.worker
        return {
            "loop": w.loop.state.value,
            "iteration": w.iteration,
            "frame_number": w.last_frame_number,
        }

    def start(self, args: NoArgs) -> dict[str, Any]:
        def start() -> dict[str, Any]:
            # F&F starts afresh from what the corrector holds: earlier images and diversities
            # belong to another history.
            if self.worker.loop.start(time.monotonic_ns()):
                self.worker.closed_afresh("started")
            return self._loop_fields()

        return self._call(start)

    def stop(self, args: NoArgs) -> dict[str, Any]:
        def stop() -> dict[str, Any]:
            w = self.worker
            if w.loop.stop():
                w.restart_stack()
                w.event("stopped", **w.state_fields(), reason="user")
            return {**self._loop_fields(), "command_id": w.applied.command_id}

        return self._call(stop)

    def pause(self, args: NoArgs) -> dict[str, Any]:
        def pause() -> dict[str, Any]:
            w = self.worker
            if w.loop.pause():  # else a pause of the loop's own, held by the user now
                w.restart_stack()
            w.event("paused", **w.state_fields(), reason="user")
            return self._loop_fields()

        return self._call(pause)

    def resume(self, args: NoArgs) -> dict[str, Any]:
        def resume() -> dict[str, Any]:
            # The corrector held still meanwhile: no diversity links the next image to the
            # last one, so F&F restarts its history (the correction itself is kept).
            self.worker.loop.resume(time.monotonic_ns())
            self.worker.closed_afresh("resumed", reason="user")
            return self._loop_fields()

        return self._call(resume)

    def reset(self, args: NoArgs) -> dict[str, Any]:
        def reset() -> dict[str, Any]:
            w = self.worker
            w.engine.reset()
            w.watchdog.reset()
            w.restart_stack()
            w.iteration = 0
            w.timings.clear()
            w.strehl_estimate = float("nan")
            w.residual_estimate_rad = float("nan")
            w.correction[:] = 0.0
            command_id = w.send_without_step()
            w.event("reset", command_id=command_id, loop=w.loop.state.value)
            return {**self._loop_fields(), "command_id": command_id}

        return self._call(reset)

    def set_parameters(self, args: SetArgs) -> dict[str, Any]:
        w = self.worker
        changes = args.changes()
        foreign = sorted(set(changes) - set(params.owned_by("worker", changes)))
        if foreign:
            owners = ", ".join(
                f"{k} is set on the {params.PARAMETERS[k].owner} node" for k in foreign
            )
            raise CommandFailed(owners, "unsupported")
        engine_changes = {k: v for k, v in changes.items() if k in _ENGINE_SETTINGS}
        settings = self._validated_settings(engine_changes)
        new_engine = None
        geometry = w.geometry
        basis = changes.get("basis")
        if basis is not None and basis != geometry.basis:
            geometry = replace(geometry, basis=basis)
        rotation = changes.get("pupil_rotation_deg")
        if rotation is not None and rotation != geometry.pupil_rotation_deg:
            try:
                geometry = geometry.rotated(rotation)
            except ValueError as exc:
                raise CommandFailed(str(exc), "unsupported") from None
        algorithm = changes.get("algorithm", w.algorithm)
        if geometry is not w.geometry or algorithm != w.algorithm:
            # Built here, off the loop thread: only the swap happens at the frame boundary.
            new_engine = (geometry, w.engine_factory(algorithm, geometry, settings))

        def apply() -> dict[str, Any]:
            if new_engine is not None:
                w.geometry, w.engine = new_engine
                if algorithm != w.algorithm:  # another estimator on the same loop
                    w.algorithm = algorithm
                    w.engine.resync(w.correction)
                elif rotation is not None:
                    # The turned engine goes on from the command in its own modes: the old
                    # segments' edges are outside them and would pile up as the pupil turns.
                    e = w.engine
                    w.engine.resync(in_basis(e.basis, e.pupil, w.correction))
                w.engine.update(**engine_changes)  # settings changed since it was built
                w.watchdog.reset()  # another basis or pupil: estimates are not comparable
            elif engine_changes:
                w.engine.update(**engine_changes)
            if "n_stack" in changes and changes["n_stack"] != w.n_stack:
                w.restart_stack()
                w.n_stack = changes["n_stack"]
            w.event("set", **changes, effective_iteration=w.iteration + 1)
            return {
                "changed": changes,
                "effective_iteration": w.iteration + 1,
                "frame_number": w.last_frame_number,
            }

        return self._call(apply)

    def _validated_settings(self, changes: dict[str, Any]) -> FFSettings:
        trial = FFSettings(**{**self.worker.engine.settings.__dict__, **changes})
        try:
            trial.validate()
        except ValueError as exc:
            raise CommandFailed(str(exc), "invalid_args") from None
        return trial

    def save_reference(self, args: ReferenceArgs) -> dict[str, Any]:
        w = self.worker

        def snapshot() -> ReferenceState:
            if w.applied.command_id is None:
                raise CommandFailed("nothing has been reported applied yet", "invalid_state")
            return ReferenceState(
                command_rad=w.applied.command.copy(),
                settings={
                    key: value for key, value in loop_settings(w).items() if key in SETTING_KEYS
                },
                command_id=w.applied.command_id,
                n_pupil_px=w.command_shape[0],
                fov_px=w.frame_shape[0],
                sampling_px_per_lod=w.geometry.sampling_px_per_lod,
            )

        state = self._call(snapshot)
        try:
            path = save_reference(args.resolved_path, state)
        except ReferenceError as exc:
            raise CommandFailed(str(exc), "invalid_args") from None
        except OSError as exc:
            raise CommandFailed(f"cannot write {args.path}: {exc.strerror}") from None
        w.log.info("reference saved", path=str(path), command_id=state.command_id)
        return {"path": args.path, "command_id": state.command_id, "settings": state.settings}

    def load_reference(self, args: ReferenceArgs) -> dict[str, Any]:
        w = self.worker
        path: Path = args.resolved_path
        try:
            state = load_reference(path)
            state.check_geometry(
                w.command_shape[0], w.frame_shape[0], w.geometry.sampling_px_per_lod
            )
        except FileNotFoundError:
            raise CommandFailed(f"no reference {args.path!r}", "not_found") from None
        except ReferenceError as exc:
            raise CommandFailed(str(exc), "invalid_reference") from None
        if state.command_rad.shape != w.command_shape:
            raise CommandFailed(
                f"reference command is {list(state.command_rad.shape)}, the loop's is "
                f"{list(w.command_shape)}",
                "invalid_reference",
            )
        engine_changes = {k: state.settings[k] for k in _ENGINE_SETTINGS if k in state.settings}
        settings = self._validated_settings(engine_changes)
        basis = state.settings["basis"]
        geometry = replace(w.geometry, basis=basis)
        engine = (
            w.engine_factory(w.algorithm, geometry, settings) if basis != w.geometry.basis else None
        )

        def apply() -> dict[str, Any]:
            if engine is not None:
                w.geometry, w.engine = geometry, engine
            else:
                w.engine.update(**engine_changes)
                w.engine.reset()
            w.restart_stack()
            w.watchdog.reset()
            w.n_stack = state.settings["n_stack"]
            np.copyto(w.correction, state.command_rad)
            command_id = w.send_without_step()
            w.event("reference_loaded", path=args.path, command_id=command_id)
            return {
                **self._loop_fields(),
                "path": args.path,
                "command_id": command_id,
                "settings": state.settings,
            }

        w.log.info("reference loading", path=str(path))
        return self._call(apply)
