"""The control node: the public command socket and the public telemetry socket.

Clients talk to this node only. Each public command is validated against the closed table
(``ffloop.commands``) and routed to the node that owns the state, over that node's command
socket, with the same table and reply shape: loop commands to the worker, each parameter of a
``set`` to the node that owns it (``ffloop.params``), ``flat`` to the actuator node (after
opening the loop). ``status``
gathers all three; a node that does not answer is reported as such and the others still are.

The telemetry socket republishes, verbatim, every ``telemetry.*`` message the nodes publish,
plus the control node's own events. It is a PUB socket with a high-water mark: a slow or
stuck subscriber loses messages (ZeroMQ drops them for that subscriber only, without telling
anyone; metrics carry ``iteration`` so gaps show) and never slows the loop.

Process death (``ffloop.daemon.liveness``): the node asks every node for its status each
``node_check_interval_s``; one silent for ``node_lost_s`` is reported (event ``node_lost``,
``nodes.<name>.alive`` false) and skipped by ``status`` until it answers again (``node_back``).
Restarts (``ffloop.daemon.control_state``): run-time ``set`` changes and ``load-reference`` are saved to
the control state file and sent to the worker and camera nodes at start and whenever one of
them is back or restarted (a new process has the configured values).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import zmq

from ffloop import bus, params
from ffloop.auth import ServerKeys
from ffloop.client import Client, ClientTimeout, CommandError, ProtocolError
from ffloop.commands import CommandFailed, Handler, NoArgs, ReferenceArgs, SetArgs
from ffloop.config import Config
from ffloop.daemon.control_state import RuntimeStore, baseline
from ffloop.daemon.liveness import NodeWatch, Transition
from ffloop.daemon.node import Node

__all__ = ["STATUS_FIELDS", "ControlNode"]

POLL_MS = 250
# Also the order a `set` visits them in: a rate the camera cannot do is the likelier refusal,
# and asked first nothing has changed yet.
NODES = ("camera", "worker", "actuator")

# Top-level fields of the status reply (docs/protocol.md, section 5).
STATUS_FIELDS = (
    "loop",
    "iteration",
    "strehl_estimate",
    "residual_estimate_rad",
    "frames_received",
    "frames_dropped",
    "frames_skipped",
    "frames_unused",
    "frames_rejected",
    "paused_reason",
    "opened_reason",
    "commands_applied",
    "commands_refused",
    "command_id",
    "iteration_rate_hz",
    "frame_rate_hz",
    "frames_missed",
    "waiting_for",
    "settings",
    "latency_us",
)


_FROM_WORKER = (
    "iteration",
    "strehl_estimate",
    "residual_estimate_rad",
    "frames_received",
    "frames_dropped",
    "frames_skipped",
    "frames_unused",
    "frames_rejected",
    "paused_reason",
    "opened_reason",
)


class NodeUnavailable(Exception):
    """A node did not answer (or answered garbage)."""


class ControlNode(Node):
    """Serve the public command table and relay telemetry.

    Parameters
    ----------
    ctx : zmq.Context
        Context of the node's sockets (the same as the other nodes' for inproc).
    cfg : Config
        The configuration, returned by ``get`` with the live values.
    nodes : mapping of str to NodeEndpoints-like
        For each of ``camera``, ``worker``, ``actuator``: ``.publish`` and ``.commands``.
    telemetry : str
        Endpoint the public telemetry PUB socket binds.
    telemetry_hwm : int
        Its send high-water mark (per subscriber).
    node_timeout_s : float
        Timeout of each request to a node.
    state_file : Path, optional
        The control state file (run-time settings, last reference); None: nothing is saved.
    restore : bool
        Whether to take the saved settings from ``state_file`` at start and re-send them.
    node_check_interval_s : float or None
        Time between two rounds of node checks; None: no checks.
    node_lost_s : float
        A node that has not answered for this long is reported lost.
    telemetry_curve : ffloop.auth.ServerKeys, optional
        Make the telemetry socket a CurveZMQ server (``control.auth.secure_telemetry``).
    **kwargs
        Passed to :class:`~ffloop.daemon.node.Node`; ``commands_endpoint`` is the public
        command socket.
    """

    name = "control"
    quiet_commands = False

    def __init__(
        self,
        ctx: zmq.Context,
        cfg: Config,
        *,
        nodes: Mapping[str, Any],
        telemetry: str,
        telemetry_hwm: int = 1000,
        telemetry_curve: ServerKeys | None = None,
        node_timeout_s: float = 2.0,
        state_file: Path | None = None,
        restore: bool = True,
        node_check_interval_s: float | None = 0.5,
        node_lost_s: float = 3.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(ctx, **kwargs)
        self.cfg = cfg
        self._nodes = dict(nodes)
        self._telemetry_endpoint = telemetry
        self._telemetry_hwm = telemetry_hwm
        self._telemetry_curve = telemetry_curve
        self._node_timeout_s = node_timeout_s
        self._clients: dict[str, Client] = {}
        self._sub: zmq.Socket | None = None
        self._pub: zmq.Socket | None = None
        self._poller = zmq.Poller()
        self.forwarded = 0
        self.node_errors = dict.fromkeys(NODES, 0)
        self.store = RuntimeStore(state_file, baseline(cfg), self.log) if state_file else None
        self._restore = restore
        # Nodes that have not had the saved settings yet, and why they need them.
        self._resend_due: dict[str, str] = {}
        self.watch: NodeWatch | None = None
        if node_check_interval_s is not None:
            self.watch = NodeWatch(
                ctx,
                {name: self._nodes[name].commands for name in NODES},
                interval_s=node_check_interval_s,
                lost_s=node_lost_s,
                timeout_s=node_timeout_s,
                on_check=self._on_check,
            )

    def start(self, timeout_s: float = 120.0) -> None:
        """Load the saved settings, start the relay and the command server, then the node
        checks (which re-send the settings to each node as it answers)."""
        if self.store is not None:
            if self._restore:
                report = self.store.load()
                if report["outcome"] == "ignored":
                    self.publish_event("state_ignored", reason=report["reason"])  # after setup
            else:
                self.store.report = {"outcome": "disabled"}
        super().start(timeout_s)
        if self.watch is not None:
            self.watch.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.watch is not None:
            self.watch.stop()
        super().stop(timeout_s)

    # -- node checks (the watch thread) -------------------------------------------------------

    def _on_check(
        self, node: str, change: Transition | None, reply: dict[str, Any] | None, client: Client
    ) -> None:
        assert self.watch is not None
        if change == "lost":
            last = self.watch.last_seen_s(node)
            self.log.error("node lost", target=node, last_seen_s=last)
            self.publish_event("node_lost", target=node, last_seen_s=last)
        elif change in ("back", "restarted"):
            silent = self.watch.silent_s(node) if change == "back" else 0.0
            self.log.warning(f"node {change}", target=node, silent_s=silent)
            self.publish_event(f"node_{change}", target=node, silent_s=silent)
        if change in ("first", "back", "restarted"):
            # A new process has the configured values, not the run-time ones.
            self._resend_due[node] = "start" if change == "first" else f"node_{change}"
        cause = self._resend_due.get(node)
        if reply is not None and cause is not None and self._resend(node, reply, client, cause):
            del self._resend_due[node]

    def _resend(self, node: str, reply: dict[str, Any], client: Client, cause: str) -> bool:
        """Send ``node`` the saved settings it lacks; False to try again at the next check."""
        store = self.store
        if store is None:
            return True
        with store.lock:  # no user `set` in between
            live = reply.get("settings") if node == "worker" else reply
            live = live if isinstance(live, dict) else {}
            changes = {k: v for k, v in store.settings_for(node).items() if live.get(k) != v}
            if not changes:
                return True
            try:
                client.call("set", **changes)
            except CommandError as exc:
                self.log.error("saved settings refused", target=node, error=exc.message)
                self.publish_event(
                    "state_ignored", target=node, settings=changes, reason=exc.message
                )
                return True
            except (ClientTimeout, ProtocolError) as exc:
                self.log.warning("saved settings not delivered", target=node, error=str(exc))
                return False
            reference = store.reference() if node == "worker" else None
        self.log.info("saved settings restored", target=node, settings=changes, cause=cause)
        self.publish_event(
            "state_restored", target=node, settings=changes, reference=reference, cause=cause
        )
        return True

    # -- relay loop -------------------------------------------------------------------------

    def _setup(self) -> None:
        curve = self._telemetry_curve
        pub_ctx = self.ctx if curve is None else curve.context(self.ctx)
        self._pub = bus.make_pub(pub_ctx, self._telemetry_endpoint, self._telemetry_hwm)
        try:
            self._sub = bus.make_sub(
                self.ctx, self._nodes["worker"].publish, "telemetry.", self._telemetry_hwm
            )
            for name in ("camera", "actuator"):
                bus.attach(self._sub, self._nodes[name].publish, bind=False)
        except BaseException:
            if self._sub is not None:
                self._sub.close(linger=0)
            self._pub.close(linger=0)
            raise
        self._poller.register(self._sub, zmq.POLLIN)
        self._poller.register(self.mailbox.fileno(), zmq.POLLIN)

    def _teardown(self) -> None:
        for client in self._clients.values():
            client.close()
        if self._sub is not None:
            self._sub.close(linger=0)
        if self._pub is not None:
            self._pub.close()

    def _pass(self) -> None:
        events = dict(self._poller.poll(POLL_MS))
        if self.mailbox.fileno() in events:
            self.mailbox.run_pending()
        if self._sub in events:
            self._forward()
        self._summarise()

    def _forward(self) -> None:
        sub, pub = self._sub, self._pub
        assert sub is not None and pub is not None
        while True:
            try:
                frames = sub.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            # Verbatim and by reference; a PUB socket drops at its high-water mark, never blocks.
            pub.send_multipart(frames, copy=False)
            self.forwarded += 1

    def publish_event(self, event: str, **fields: Any) -> None:
        """Publish a control event on telemetry (from any thread)."""

        def send() -> None:
            self._send_event(self._pub, event, fields)

        self.mailbox.post(send)

    def summary_fields(self) -> dict[str, Any]:
        counters = self.server.counters if self.server is not None else {}
        return {
            "telemetry_forwarded": self.forwarded,
            "requests": counters.get("requests", 0),
            **{f"{name}_unreachable": n for name, n in self.node_errors.items()},
        }

    # -- talking to nodes -------------------------------------------------------------------

    def _ask(self, node: str, cmd: str, **args: Any) -> Any:
        """Send ``cmd`` to ``node``; node refusals come back as ``CommandFailed``."""
        client = self._clients.get(node)
        if client is None:
            client = Client(self._nodes[node].commands, self._node_timeout_s, ctx=self.ctx)
            self._clients[node] = client
        try:
            return client.call(cmd, **args)
        except CommandError as exc:
            # The node's message already names the command; ours adds it again.
            raise CommandFailed(exc.message.removeprefix(f"{cmd}: "), exc.type) from None
        except (ClientTimeout, ProtocolError) as exc:
            self.node_errors[node] += 1
            raise NodeUnavailable(f"the {node} node did not answer {cmd!r}: {exc}") from None

    def _route(self, node: str, cmd: str, **args: Any) -> Any:
        try:
            return self._ask(node, cmd, **args)
        except NodeUnavailable as exc:
            raise CommandFailed(str(exc), "node_unavailable") from None

    # -- commands ---------------------------------------------------------------------------

    def handlers(self) -> Mapping[str, Handler]:
        def to_worker(cmd: str) -> Callable[[Any], Any]:
            return lambda args: self._route("worker", cmd)

        return {
            "status": self._status,
            "start": to_worker("start"),
            "stop": to_worker("stop"),
            "pause": to_worker("pause"),
            "resume": to_worker("resume"),
            "reset": to_worker("reset"),
            "set": self._set,
            "get": self._get,
            "flat": self._flat,
            "save-reference": self._reference("save-reference"),
            "load-reference": self._reference("load-reference"),
            "shutdown": self._shutdown_all,
        }

    def _reference(self, cmd: str) -> Callable[[ReferenceArgs], Any]:
        # The worker validates the path again against its own reference directory.
        if cmd != "load-reference":
            return lambda args: self._route("worker", cmd, path=args.path)

        def load(args: ReferenceArgs) -> Any:
            with self._recording():
                result = self._route("worker", cmd, path=args.path)
                settings = result.get("settings") if isinstance(result, dict) else None
                error = self._record(settings if isinstance(settings, dict) else {}, args.path)
            return {**result, **self._saved([error])} if isinstance(result, dict) else result

        return load

    def _status(self, args: NoArgs) -> dict[str, Any]:
        nodes: dict[str, dict[str, Any]] = {}
        watch = self.watch
        for name in NODES:
            if watch is not None and watch.is_lost(name):
                # Known dead: answer at once; the watch says when it is back.
                nodes[name] = {"node": name, "error": f"the {name} node is lost", "alive": False}
            else:
                try:
                    nodes[name] = {**self._ask(name, "status"), "alive": True}
                    if watch is not None:
                        watch.seen(name)
                except (NodeUnavailable, CommandFailed) as exc:
                    nodes[name] = {"node": name, "error": str(exc), "alive": False}
            nodes[name]["last_seen_s"] = watch.last_seen_s(name) if watch is not None else None
        worker, camera, actuator = nodes["worker"], nodes["camera"], nodes["actuator"]
        status: dict[str, Any] = {
            "loop": worker.get("loop", "unknown"),
            **{key: worker.get(key) for key in _FROM_WORKER},
            "commands_applied": actuator.get("commands_applied"),
            "commands_refused": actuator.get("commands_refused"),
            "command_id": actuator.get("command_id"),
            "iteration_rate_hz": worker.get("iteration_rate_hz"),
            "frame_rate_hz": camera.get("frame_rate_hz"),
            "frames_missed": camera.get("frames_missed"),
            "waiting_for": worker.get("waiting_for"),
            "settings": worker.get("settings"),
            "latency_us": worker.get("latency_us"),
            # Parameters whose value came from the state file, not the configuration file.
            "restored_settings": self.store.restored_settings() if self.store else [],
        }
        if "true_strehl" in camera:
            status["true_strehl"] = camera["true_strehl"]
            status["rms_nm"] = camera.get("rms_nm")
            status["bench_age_s"] = camera.get("bench_age_s")
        status["nodes"] = nodes
        status["control"] = {
            **self.common_status(),
            "telemetry_forwarded": self.forwarded,
            "requests": self.server.counters if self.server else {},
            "state": self.store.status() if self.store is not None else None,
        }
        return _finite(status)

    def _set(self, args: SetArgs) -> dict[str, Any]:
        changes = args.changes()
        result: dict[str, Any] = {"changed": changes}
        with self._recording():
            saved = []
            for node, owned in params.by_owner(changes, NODES).items():
                reply = self._route(node, "set", **owned)
                saved.append(self._record(owned))
                if node == "worker":  # the loop's: when the change takes effect
                    result["effective_iteration"] = reply["effective_iteration"]
                    result["frame_number"] = reply["frame_number"]
                else:
                    result[node] = reply
        return {**result, **self._saved(saved)}

    def _saved(self, records: list[str | None]) -> dict[str, Any]:
        """The reply's word on the state file: a change applied but not saved is lost at the
        next restart, and the client must hear it (``saved``: null without a state file)."""
        if self.store is None:
            return {"saved": None}
        errors = [error for error in records if error is not None]
        if errors:
            return {"saved": False, "save_error": errors[-1]}
        return {"saved": True}

    def _recording(self) -> Any:
        """Hold the store while a change is routed and recorded (see ``RuntimeStore``)."""
        return self.store.lock if self.store is not None else contextlib.nullcontext()

    def _record(self, settings: dict[str, Any], reference: str | None = None) -> str | None:
        """Save the changes; why they could not be written, or None."""
        if self.store is None:
            return None
        return self.store.record(settings, reference)

    def _get(self, args: NoArgs) -> dict[str, Any]:
        config = self.cfg.model_dump(mode="json")
        live: dict[str, dict[str, Any]] = {}
        for p in params.settable():
            if p.owner not in live:
                live[p.owner] = self._route(p.owner, "get")
            if p.name in live[p.owner]:
                config[p.section][p.name] = live[p.owner][p.name]
        return config

    def _flat(self, args: NoArgs) -> dict[str, Any]:
        # Open the loop first, or the next correction would undo the flat.
        result: dict[str, Any] = {}
        try:
            result["loop"] = self._ask("worker", "stop")["loop"]
        except NodeUnavailable as exc:
            result["worker_error"] = str(exc)  # the flat must still go out
        result["command_id"] = self._route("actuator", "flat")["command_id"]
        return result

    def _shutdown_all(self, args: NoArgs) -> dict[str, Any]:
        self.log.info("shutdown requested")
        stopped = {}
        for name in NODES:
            try:
                self._ask(name, "shutdown")
                stopped[name] = True
            except (NodeUnavailable, CommandFailed) as exc:
                stopped[name] = False
                self.log.warning("node did not take shutdown", node=name, error=str(exc))
        self.publish_event("shutdown")
        if self._on_shutdown is not None:
            self._on_shutdown()
        return {"stopping": True, "nodes": stopped}


def _finite(value: Any) -> Any:
    """NaN and infinities as ``None`` (a status must print as strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
