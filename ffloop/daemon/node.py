"""What every daemon node shares: a loop thread, a mailbox and a node command server.

A node owns its sockets and its driver from its loop thread (one socket per thread). The
control node reaches it through a ROUTER socket that serves the node's part of the command
table (``handlers``); handlers that change state post to the mailbox, which the loop runs
between frames. A loop that raises stops the node and reports the failure to the process
(``on_failure``), which then exits non-zero so that systemd restarts it.
"""

from __future__ import annotations

import abc
import contextlib
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import zmq

from ffloop import bus, logs
from ffloop.auth import ServerKeys
from ffloop.command_server import CommandServer, Dispatcher
from ffloop.commands import CommandFailed, Handler, NoArgs
from ffloop.daemon.mailbox import Mailbox

__all__ = ["Node"]

FailureCallback = Callable[["Node", BaseException], None]


class Node(abc.ABC):
    """Base of the camera, worker, actuator and control nodes.

    Parameters
    ----------
    ctx : zmq.Context
        Context of every socket of the node (inproc links need one context per process).
    commands_endpoint : str, optional
        Where the node command server binds; ``None``: no server (tests, the control node).
    reference_dir : path, optional
        For nodes that serve ``save-reference``/``load-reference``.
    on_failure : callable, optional
        ``on_failure(node, exc)`` when the loop raises.
    on_shutdown : callable, optional
        Called by the ``shutdown`` command: stop the process this node runs in.
    summary_interval_s : float
        Seconds between two summary lines in the log.
    commands_curve : ffloop.auth.ServerKeys, optional
        Make the command server a CurveZMQ server (the control node with ``[control.auth]``).
    """

    name: ClassVar[str]
    # Commands reach the nodes through the control node, which logs them.
    quiet_commands: ClassVar[bool] = True

    def __init__(
        self,
        ctx: zmq.Context,
        *,
        commands_endpoint: str | None = None,
        reference_dir: Path | None = None,
        on_failure: FailureCallback | None = None,
        on_shutdown: Callable[[], None] | None = None,
        summary_interval_s: float = 5.0,
        commands_curve: ServerKeys | None = None,
    ) -> None:
        self.ctx = ctx
        self.log = logs.get_logger(node=self.name)
        self.mailbox = Mailbox(self.log)
        self._commands_endpoint = commands_endpoint
        self._commands_curve = commands_curve
        self._reference_dir = reference_dir
        self._on_failure = on_failure
        self._on_shutdown = on_shutdown
        self._stopping = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._setup_error: BaseException | None = None
        self.server: CommandServer | None = None
        self.failure: BaseException | None = None
        self.alive_ns = 0
        self.started_ns = time.monotonic_ns()
        self._summary = logs.PeriodicSummary(self.log, summary_interval_s)
        self._summary_previous: dict[str, Any] = {}
        self._seq: dict[str, int] = {}  # per-topic message counters of what this node publishes

    # -- lifetime ---------------------------------------------------------------------------

    def start(self, timeout_s: float = 120.0) -> None:
        """Run the loop thread, wait until its sockets are set up, then serve commands.

        The set-up includes the worker's warm-up step, which compiles the engine's kernels on
        a fresh installation (no numba cache yet): tens of seconds on a loaded machine.

        Raises
        ------
        Exception
            Whatever the set-up raised (a driver that does not open, an endpoint in use).
        """
        if self._thread is not None:
            raise RuntimeError(f"{self.name} node already started")
        self._thread = threading.Thread(target=self._main, name=f"ffloop-{self.name}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self._stopping.set()
            raise TimeoutError(f"{self.name} node did not start within {timeout_s} s")
        if self._setup_error is not None:
            self._thread.join()
            raise self._setup_error
        if self._commands_endpoint is not None:
            dispatcher = Dispatcher(
                self.handlers(),
                reference_dir=self._reference_dir,
                log=self.log,
                quiet=self.quiet_commands,
            )
            self.server = CommandServer(
                dispatcher,
                self._commands_endpoint,
                ctx=self.ctx,
                log=self.log,
                curve=self._commands_curve,
            )
            try:
                self.server.start()
            except BaseException:
                self.stop()
                raise
        self.log.info("node started")

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop serving, let the loop finish its pass and tear down, wait for it."""
        if self.server is not None and self.server.running:
            self.server.stop()
        self._stopping.set()
        thread = self._thread
        if thread is not None and thread.is_alive():
            with contextlib.suppress(CommandFailed):  # the mailbox may be closed already
                self.mailbox.post(lambda: None)  # wake a loop waiting in a poller
            thread.join(timeout_s)
            if thread.is_alive():
                self.log.error("node loop did not stop", timeout_s=timeout_s)
        self.mailbox.close()

    @property
    def stopping(self) -> bool:
        """Whether ``stop`` was called."""
        return self._stopping.is_set()

    @property
    def running(self) -> bool:
        """Whether the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def alive_age_s(self) -> float:
        """Seconds since the loop last went round (``inf`` before it started)."""
        if not self.alive_ns:
            return float("inf")
        return (time.monotonic_ns() - self.alive_ns) / 1e9

    # -- the loop ---------------------------------------------------------------------------

    def _main(self) -> None:
        try:
            self._setup()
        except BaseException as exc:  # noqa: BLE001 - re-raised by start() on the caller
            self._setup_error = exc
            self._ready.set()
            return
        self.alive_ns = time.monotonic_ns()
        self._ready.set()
        try:
            while not self._stopping.is_set():
                self.alive_ns = time.monotonic_ns()
                self._pass()
        except BaseException as exc:
            self.failure = exc
            self.log.exception("node loop failed")
            if self._on_failure is not None:
                self._on_failure(self, exc)
        finally:
            try:
                self._teardown()
            except Exception:
                self.log.exception("node teardown failed")
            self.log.info("node stopped")

    @abc.abstractmethod
    def _setup(self) -> None:
        """Open the node's sockets and driver, in the loop thread."""

    @abc.abstractmethod
    def _pass(self) -> None:
        """One bounded pass of the loop (waits at most a fraction of a second)."""

    @abc.abstractmethod
    def _teardown(self) -> None:
        """Close what ``_setup`` opened, in the loop thread."""

    def _next_seq(self, topic: str) -> int:
        """The next ``seq`` of ``topic`` (0, 1, 2, ...): one counter per topic and node, so that a
        subscriber tells the messages it missed from those never published (decimation, frames
        the loop lost). Call from the thread that owns the publishing socket."""
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return seq

    def _send_event(self, sock: zmq.Socket | None, event: str, fields: Mapping[str, Any]) -> None:
        """Publish a ``telemetry.event`` of this node on ``sock`` (None: not set up, nothing
        sent). Call from the thread that owns ``sock``."""
        if sock is None:
            return
        header = {
            "kind": bus.KIND_EVENT,
            "event": event,
            "node": self.name,
            "timestamp_ns": time.monotonic_ns(),
            **fields,
            "seq": self._next_seq(bus.TOPIC_EVENT),
        }
        bus.send(sock, bus.TOPIC_EVENT, header)

    def _summarise(self) -> None:
        """Log one summary line per interval: counters with their change, never per frame."""
        if not self._summary.due():
            return
        fields = self.summary_fields()
        for key, value in fields.items():
            self._summary.set(key, value)
            previous = self._summary_previous.get(key)
            if isinstance(value, int) and isinstance(previous, int) and value != previous:
                self._summary.set(f"{key}_delta", value - previous)
        self._summary_previous = fields
        self._summary.emit()

    def summary_fields(self) -> dict[str, Any]:
        """Cumulative counters and gauges for the summary line."""
        return {}

    # -- commands ---------------------------------------------------------------------------

    @abc.abstractmethod
    def handlers(self) -> Mapping[str, Handler]:
        """The node's part of the command table (see ``ffloop.commands.COMMANDS``)."""

    def common_status(self) -> dict[str, Any]:
        """Fields every node reports in ``status``."""
        status: dict[str, Any] = {
            "node": self.name,
            "running": self.running,
            "loop_age_s": round(self.alive_age_s(), 3),
            "uptime_s": round((time.monotonic_ns() - self.started_ns) / 1e9, 3),
            # its command socket's: garbage, oversize and failed replies are seen here too
            "requests": {} if self.server is None else self.server.counters,
        }
        if self.failure is not None:
            status["failure"] = f"{type(self.failure).__name__}: {self.failure}"
        return status

    def _shutdown(self, args: NoArgs) -> dict[str, Any]:
        self.log.info("shutdown requested")
        if self._on_shutdown is not None:
            self._on_shutdown()
        return {"node": self.name, "stopping": True}
