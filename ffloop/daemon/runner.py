"""One daemon process: the nodes it runs, how they are linked, start-up, watchdog, shutdown.

``Daemon(cfg)`` runs every node in one process, linked over inproc://; ``Daemon(cfg,
nodes={"worker"})`` runs a subset, linked to the others over the ``[bus]`` endpoints (ipc://
or tcp://), so one configuration serves either layout. The public command and telemetry
sockets (``[control]``) are where clients connect in both.

Start-up goes actuator, worker, camera, control (frames flow once the worker is ready), tells systemd
``READY=1`` once every node of the process runs, and from then on pets the watchdog as long as
every node loop keeps going round. ``SIGTERM``, ``SIGINT`` or the ``shutdown`` command stop the
process in the reverse order: the public sockets close, the worker opens the loop, the
actuator keeps its last command (or goes flat, ``control.on_exit``), the camera stops, and the
logs are flushed.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Self

import zmq

from ffloop import auth, logs
from ffloop.bus import BusError
from ffloop.config import Config, ConfigError
from ffloop.config_sections import NodeEndpoints
from ffloop.daemon.actuator import ActuatorNode
from ffloop.daemon.camera import CameraNode
from ffloop.daemon.control import ControlNode
from ffloop.daemon.hardware import camera_rate_hz, check_layout, open_hardware
from ffloop.daemon.node import Node
from ffloop.daemon.state import FRESH_SUFFIX, set_aside, state_paths
from ffloop.daemon.watchdog import WatchdogSettings
from ffloop.daemon.worker import Worker
from ffloop.drivers.errors import DriverError
from ffloop.ff.binning import FrameBinner
from ffloop.sdnotify import Notifier

__all__ = [
    "NODE_NAMES",
    "STARTUP_ERRORS",
    "Daemon",
    "LayoutError",
    "ff_frame",
    "reference_dir",
    "resolve_endpoints",
]

NODE_NAMES = ("camera", "worker", "actuator", "control")
# The worker is up (engine warmed) before frames flow; ZeroMQ lets it connect before the
# camera node binds.
_START_ORDER = ("actuator", "worker", "camera", "control")
STATUS_INTERVAL_S = 5.0


# What a start-up can expectedly meet: an endpoint in use or not allowed, a device absent or
# busy, a file missing or unreadable (OSError covers the lanes' sockets and PermissionError).
STARTUP_ERRORS: tuple[type[BaseException], ...] = (
    BusError,
    OSError,
    DriverError,
    auth.KeyFileError,
    ConfigError,
)


class LayoutError(ValueError):
    """The requested set of nodes cannot run in one process with this configuration."""


def resolve_endpoints(
    cfg: Config, all_in_one: bool, token: str | None = None
) -> dict[str, NodeEndpoints]:
    """The node endpoints to use: private inproc names in one process, ``[bus]`` otherwise.

    Raises
    ------
    LayoutError
        If nodes run in separate processes but a ``[bus]`` endpoint is inproc://.
    """
    if all_in_one:
        token = token or uuid.uuid4().hex[:12]
        return {
            node: NodeEndpoints(
                publish=f"inproc://ffloop-{token}/{node}/publish",
                commands=f"inproc://ffloop-{token}/{node}/commands",
            )
            for node in ("camera", "worker", "actuator")
        }
    endpoints = {"camera": cfg.bus.camera, "worker": cfg.bus.worker, "actuator": cfg.bus.actuator}
    for node, pair in endpoints.items():
        for socket_name, endpoint in (("publish", pair.publish), ("commands", pair.commands)):
            if endpoint.startswith("inproc://"):
                raise LayoutError(
                    f"bus.{node}.{socket_name} is {endpoint}: inproc:// links threads of one "
                    "process only; give ipc:// or tcp:// endpoints to run nodes separately"
                )
    return endpoints


def reference_dir(cfg: Config) -> Path:
    """Where reference files go: ``control.reference_dir``, else systemd's state directory,
    else ``$XDG_STATE_HOME/ffloop/references``."""
    if cfg.control.reference_dir is not None:
        return Path(cfg.control.reference_dir).expanduser()
    state = os.environ.get("STATE_DIRECTORY")
    if state:
        return Path(state.split(":")[0]) / "references"
    xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(xdg) / "ffloop" / "references"


def ff_frame(cfg: Config) -> tuple[int | None, float | None]:
    """The F&F frame (``fov_px``, ``sampling_px_per_lod``) for ``ff_geometry``.

    A simulated camera's section gives it. A real camera's frames go to F&F as they come, so its
    section must give a square ``shape`` and the ``sampling_px_per_lod`` of delivered frames
    (the DTTS does); frames that need binning or cropping first are refused.

    Raises
    ------
    ConfigError
        If the F&F frame cannot be known from the configuration.
    """
    if cfg.simulated:
        return None, None
    if cfg.worker.framing is not None:
        return cfg.worker.framing.fov_px, cfg.worker.framing.sampling_px_per_lod
    cam = cfg.camera
    shape = getattr(cam, "shape", None)
    sampling = getattr(cam, "sampling_px_per_lod", None)
    if shape is None or len(shape) != 2 or shape[0] != shape[1] or sampling is None:
        raise ConfigError(
            f"camera.kind = {cam.kind!r}: the worker feeds F&F the camera's frames as they are, "
            "so the camera section must give a square 'shape' and 'sampling_px_per_lod', or "
            "[worker.framing] the F&F frame to bin and crop out of them"
        )
    return int(shape[0]), float(sampling)


def frame_binner(cfg: Config) -> FrameBinner | None:
    """The worker's binning of delivered frames to the F&F frame, or None if they are it.

    A camera that knows where its optical axis falls (sim-coolsnap with ``numerical_binning =
    "worker"``) is binned to its own F&F frame; any other camera needs ``[worker.framing]``,
    and its options must fix the frames' shape and sampling (``shape`` or ``roi``/``binning``,
    ``sampling_px_per_lod``: ``DriverOptions.delivered_frames``).
    """
    cam = cfg.camera
    frames = cam.delivered_frames()
    ff = cam.ff_frame()
    if frames is not None and frames.axis_yx_px is not None and ff is not None:
        assert frames.sampling_px_per_lod is not None  # a camera that knows its axis knows this
        fov_px, sampling = ff
        return FrameBinner(
            frames.shape, frames.sampling_px_per_lod, sampling, fov_px, frames.axis_yx_px
        )
    framing = cfg.worker.framing
    if framing is None:
        return None
    if frames is None:
        raise ConfigError(
            f"camera.kind = {cam.kind!r}: [worker.framing] needs the camera's "
            "frame shape ('shape' or 'roi')"
        )
    if frames.sampling_px_per_lod is None:
        raise ConfigError(
            f"camera.kind = {cam.kind!r}: [worker.framing] needs "
            "camera.sampling_px_per_lod of the delivered frames"
        )
    ax, ay = framing.axis_xy_px
    try:
        return FrameBinner(
            frames.shape,
            frames.sampling_px_per_lod,
            framing.sampling_px_per_lod,
            framing.fov_px,
            (ay, ax),
        )
    except ValueError as exc:
        raise ConfigError(f"worker.framing: {exc}") from None


class Daemon:
    """The nodes of one process.

    Parameters
    ----------
    cfg : Config
        The whole configuration.
    nodes : iterable of str, optional
        Names from ``NODE_NAMES``; all of them (one process, inproc links) by default.
    ctx : zmq.Context, optional
        A new context by default, made at ``start`` and terminated by ``close``.
    notifier : Notifier, optional
        sd_notify; ``Notifier()`` (from the environment) by default.
    fresh : bool
        Start from the configuration file: the state files of this process's nodes (saved
        settings, saved command) are moved aside to ``<name>.fresh``, not restored.
    """

    def __init__(
        self,
        cfg: Config,
        nodes: Iterable[str] | None = None,
        *,
        ctx: zmq.Context | None = None,
        notifier: Notifier | None = None,
        fresh: bool = False,
    ) -> None:
        selected = frozenset(NODE_NAMES if nodes is None else nodes)
        unknown = sorted(selected - set(NODE_NAMES))
        if unknown or not selected:
            raise LayoutError(
                f"no such node(s): {', '.join(unknown) or '(none given)'}; "
                f"known: {', '.join(NODE_NAMES)}"
            )
        try:
            check_layout(cfg, selected)
        except ValueError as exc:
            raise LayoutError(str(exc)) from None
        if "worker" in selected:
            ff_frame(cfg)  # a configuration error, before anything opens
            frame_binner(cfg)
        self.cfg = cfg
        self.selected = selected
        self._server_keys = auth.server_keys(cfg.control.auth) if "control" in selected else None
        self._authenticator: auth.Authenticator | None = None
        self.all_in_one = selected == frozenset(NODE_NAMES)
        self.endpoints = resolve_endpoints(cfg, self.all_in_one)
        self._own_ctx = ctx is None
        self._ctx = ctx
        self.notifier = notifier if notifier is not None else Notifier()
        self.log = logs.get_logger(node="daemon")
        self.nodes: dict[str, Node] = {}
        self._stop = threading.Event()
        self._failed: list[str] = []
        self._hardware_cm: Any = None
        self.hardware: Any = None
        self.web: Any = None  # the live page (ffloop.web.WebView), with the control node
        self._closed = False
        self._started = False
        self.fresh = fresh

    @property
    def ctx(self) -> zmq.Context:
        """The ZeroMQ context of the nodes (made on first use, terminated by ``close``)."""
        if self._ctx is None:
            self._ctx = zmq.Context()
        return self._ctx

    # -- lifetime ---------------------------------------------------------------------------

    def start(self) -> None:
        """Open the drivers and start the nodes; on any failure, log it, undo and raise.

        An expected failure (:data:`STARTUP_ERRORS`: an endpoint in use, a device absent, a
        file it may not read) is one log line with the reason; anything else also gets its
        traceback.
        """
        try:
            self._start()
        except BaseException as exc:
            reason = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, STARTUP_ERRORS):
                self.log.error("daemon failed to start", error=str(exc) or reason)
            elif isinstance(exc, Exception):
                self.log.exception("daemon failed to start", error=reason)
            self.close()
            raise
        self._started = True
        self.notifier.ready()
        self.notifier.status(f"running {', '.join(self._order())}")
        self.log.info(
            "daemon ready",
            nodes=list(self._order()),
            all_in_one=self.all_in_one,
            commands=self.cfg.control.commands if "control" in self.selected else None,
            telemetry=self.cfg.control.telemetry if "control" in self.selected else None,
        )

    def _order(self) -> list[str]:
        return [name for name in _START_ORDER if name in self.selected]

    def _start(self) -> None:
        cfg = self.cfg
        refs = reference_dir(cfg)
        if self.selected & {"worker", "control"}:
            refs.mkdir(parents=True, exist_ok=True)
        if self.fresh:
            self._set_state_aside(refs)
        self._hardware_cm = open_hardware(
            cfg, camera="camera" in self.selected, actuator="actuator" in self.selected
        )
        self.hardware = self._hardware_cm.__enter__()
        if "control" in self.selected:
            self._start_authentication()
        common: dict[str, Any] = {
            "on_failure": self._node_failed,
            "on_shutdown": self.request_stop,
            "summary_interval_s": cfg.control.summary_interval_s,
        }
        for name in self._order():
            node = self._make_node(name, refs, common)
            self.nodes[name] = node
            node.start()
        if "control" in self.selected and cfg.web.enabled:
            from ffloop.ff.configure import ff_geometry
            from ffloop.web import start_for_daemon

            # The nodes' own publishers, which the control node relays to the public socket.
            publishers = [self.endpoints[node].publish for node in ("worker", "camera", "actuator")]
            control = self.nodes["control"].server
            try:
                pupil = ff_geometry(cfg, *ff_frame(cfg)).pupil  # the worker's, wherever it runs
            except ConfigError:
                pupil = None  # the worker's own process says why
            self.web = start_for_daemon(
                cfg,
                publishers,
                self.ctx,
                self.log,
                commands=control.endpoint if control is not None else None,
                pupil=pupil,
            )

    def _set_state_aside(self, refs: Path) -> None:
        """``--fresh``: keep the state files of this process's nodes, unread, beside."""
        settings, command = state_paths(self.cfg.control.state_file, refs)
        owned = [
            p
            for node, p in (("control", settings), ("actuator", command))
            if node in self.selected and p.exists()
        ]
        kept = [str(set_aside(p, FRESH_SUFFIX)) for p in owned]
        self.log.info(
            "fresh start: the configuration file's values apply, saved state kept aside",
            kept_aside=kept,
        )

    def _start_authentication(self) -> None:
        control = self.cfg.control
        if self._server_keys is not None:
            assert control.auth is not None
            # Before any CURVE socket binds: without a ZAP handler libzmq admits every client.
            self._authenticator = auth.Authenticator(self.ctx, control.auth.allowed_clients_dir)
            self._authenticator.start()
            if not self._authenticator.allowed:
                self.log.warning(
                    "no client keys in control.auth.allowed_clients_dir: nobody can connect",
                    allowed_clients_dir=control.auth.allowed_clients_dir,
                )
            self.log.info(
                "CurveZMQ authentication on",
                allowed_clients=self._authenticator.allowed,
                secure_telemetry=control.auth.secure_telemetry,
            )
        elif not auth.is_loopback_endpoint(control.commands):
            self.log.warning(
                "command socket open to the network without authentication",
                commands=control.commands,
            )
        secured = control.auth is not None and control.auth.secure_telemetry
        if not secured and not auth.is_loopback_endpoint(control.telemetry):
            self.log.warning("telemetry readable from the network", telemetry=control.telemetry)

    def _make_node(self, name: str, refs: Path, common: dict[str, Any]) -> Node:
        cfg, ep, hw = self.cfg, self.endpoints, self.hardware
        if name == "actuator":
            return ActuatorNode(
                self.ctx,
                hw.actuator,
                publish=ep["actuator"].publish,
                corrections=ep["worker"].publish,
                hwm=cfg.bus.hwm,
                heartbeat_s=cfg.bus.heartbeat_s,
                on_exit=cfg.control.on_exit,
                state_file=state_paths(cfg.control.state_file, refs)[1],
                state_interval_s=cfg.control.state_interval_s,
                restore=cfg.control.restore_state,
                actuator_kind=cfg.actuator.kind,
                commands_endpoint=ep["actuator"].commands,
                **common,
            )
        if name == "camera":
            return CameraNode(
                self.ctx,
                hw.camera,
                publish=ep["camera"].publish,
                camera_name=cfg.bus.camera_name,
                frame_rate_hz=camera_rate_hz(cfg, hw.camera),
                hwm=cfg.bus.hwm,
                send_buffers=cfg.bus.send_buffers,
                bench=hw.bench,
                bench_interval_s=cfg.control.bench_interval_s,
                commands_endpoint=ep["camera"].commands,
                **common,
            )
        if name == "worker":
            from ffloop.ff.configure import engine_factory, ff_geometry, ff_settings

            w = cfg.worker
            fov_px, sampling = ff_frame(cfg)
            return Worker(
                self.ctx,
                ff_geometry(cfg, fov_px, sampling),
                ff_settings(cfg),
                binner=frame_binner(cfg),
                frames=ep["camera"].publish,
                applied=ep["actuator"].publish,
                publish=ep["worker"].publish,
                camera_name=cfg.bus.camera_name,
                n_stack=cfg.ff.n_stack,
                ring_capacity=w.ring_capacity,
                overflow=w.overflow,
                hwm=cfg.bus.hwm,
                applied_timeout_s=w.applied_timeout_s,
                heartbeat_s=cfg.bus.heartbeat_s,
                telemetry_frame_interval_s=w.telemetry_frame_interval_s,
                telemetry_correction_interval_s=w.telemetry_correction_interval_s,
                autostart=cfg.control.autostart,
                stall_timeout_s=w.stall_timeout_s,
                open_on_refusal=w.open_on_refusal,
                watchdog=WatchdogSettings(**w.watchdog.model_dump()),
                algorithm=cfg.ff.algorithm,
                engine_factory=engine_factory(cfg),  # every engine with its [ff.gs]
                commands_endpoint=ep["worker"].commands,
                reference_dir=refs,
                **common,
            )
        keys = self._server_keys
        secure_telemetry = cfg.control.auth is not None and cfg.control.auth.secure_telemetry
        return ControlNode(
            self.ctx,
            cfg,
            nodes=ep,
            telemetry=cfg.control.telemetry,
            telemetry_hwm=cfg.control.telemetry_hwm,
            telemetry_curve=keys if secure_telemetry else None,
            commands_curve=keys,
            node_timeout_s=cfg.bus.node_timeout_s,
            state_file=state_paths(cfg.control.state_file, refs)[0],
            restore=cfg.control.restore_state,
            node_check_interval_s=cfg.control.node_check_interval_s,
            node_lost_s=cfg.control.node_lost_s,
            commands_endpoint=cfg.control.commands,
            reference_dir=refs,
            **common,
        )

    def request_stop(self) -> None:
        """Ask the process to stop (signal handlers, the ``shutdown`` command); returns at once."""
        self._stop.set()

    def _node_failed(self, node: Node, exc: BaseException) -> None:
        self._failed.append(node.name)
        self._stop.set()

    def wait(self) -> int:
        """Serve until asked to stop, petting the watchdog while every node loop runs.

        Returns
        -------
        int
            The exit status: 0 after a requested stop, 1 if a node failed.
        """
        watchdog = self.notifier.watchdog_interval_s()
        # Ping at least twice per watchdog interval; wake at least every second otherwise.
        tick = 1.0 if watchdog is None else min(1.0, watchdog / 4)
        stale_s = 5.0 if watchdog is None else max(watchdog / 2, 1.0)
        next_status = time.monotonic() + STATUS_INTERVAL_S
        while not self._stop.wait(tick):
            stuck = [
                name
                for name, node in self.nodes.items()
                if not node.running or node.alive_age_s() > stale_s
            ]
            if not stuck:
                self.notifier.pet()
            elif watchdog is not None:
                self.log.warning("node loop not going round: watchdog not petted", nodes=stuck)
            if time.monotonic() >= next_status:
                next_status += STATUS_INTERVAL_S
                self.notifier.status(self._status_line())
        return 1 if self._failed else 0

    def _status_line(self) -> str:
        worker = self.nodes.get("worker")
        if isinstance(worker, Worker):
            return (
                f"loop {worker.loop.state.value}, iteration {worker.iteration}, "
                f"Strehl estimate {worker.strehl_estimate:.3f}, "
                f"{worker.frames_received} frames, {worker.frames_dropped} dropped"
            )
        return f"running {', '.join(self._order())}"

    def close(self) -> None:
        """Stop the nodes (public sockets first, camera last), close drivers and the context."""
        if self._closed:
            return
        self._closed = True
        self.notifier.stopping()
        if self.web is not None:
            try:
                self.web.close()
            except Exception:
                self.log.exception("the web view did not stop cleanly")
        for name in reversed(self._order()):
            node = self.nodes.get(name)
            if node is not None:
                try:
                    node.stop()
                except Exception:
                    self.log.exception("node did not stop cleanly", stopping=name)
        if self._hardware_cm is not None:
            try:
                self._hardware_cm.__exit__(None, None, None)
            except Exception:
                self.log.exception("closing the drivers failed")
        if self._authenticator is not None:
            self._authenticator.stop()
        if self._own_ctx and self._ctx is not None:
            self._ctx.destroy(linger=0)
        if self._started:
            self.log.info("daemon stopped", failed=self._failed or None)
        else:
            self.log.info("start-up undone: drivers closed, nodes stopped")
        with contextlib.suppress(ValueError, OSError):
            sys.stdout.flush()

    def run(self) -> int:
        """``start``, ``wait``, ``close``; returns the exit status."""
        self.start()
        try:
            return self.wait()
        finally:
            self.close()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
