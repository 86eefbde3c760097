"""The wire side of the command table: the dispatcher and the command server.

A request is a msgpack map ``{"cmd": str, "args": {...}, "id": int | str}`` (``args`` and
``id`` optional). Every reply is a msgpack map, either ``{"ok": true, "result": ...}`` or
``{"ok": false, "error": {"type": str, "message": str}}``, with ``id`` echoed when the request
carried a valid one. :class:`Dispatcher` validates a request against ``ffloop.commands``'s
table and calls the daemon's handler; :class:`CommandServer` serves it on a ZeroMQ socket.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import msgpack
import numpy as np
import structlog
import zmq
from pydantic import BaseModel, ValidationError
from zmq.utils.monitor import recv_monitor_message

from ffloop import bus
from ffloop.auth import AuthFailureLog, ServerKeys
from ffloop.commands import (
    COMMANDS,
    PATH_COMMANDS,
    CommandArgs,
    CommandFailed,
    CommandSpec,
    Handler,
)

__all__ = [
    "DEFAULT_MAX_REQUEST_BYTES",
    "ERROR_TYPES",
    "MAX_WIRE_REQUEST_BYTES",
    "CommandServer",
    "Dispatcher",
    "error_reply",
]

DEFAULT_MAX_REQUEST_BYTES = 64 * 1024
# What the command socket lets ZeroMQ take in (MAXMSGSIZE): above the request limit, so that
# a request too large is received, answered `oversize`, counted and logged. ZeroMQ drops a
# larger one by disconnecting the peer, which it does not report.
MAX_WIRE_REQUEST_BYTES = 128 * 1024 * 1024
# Refused garbage (malformed, oversize) is logged at most this often, with the count since.
GARBAGE_LOG_INTERVAL_S = 10.0
MAX_ID_CHARS = 256
MAX_MESSAGE_CHARS = 1000

# Error types produced by the dispatcher and server; handlers may add their own through
# CommandFailed (counted under "failed").
ERROR_TYPES = (
    "malformed",
    "oversize",
    "unknown_command",
    "invalid_args",
    "unsupported",
    "failed",
    "handler_error",
    "internal",
)

_READ_ONLY = frozenset({"status", "get"})
_REFUSAL_EVENTS = (
    zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)
_REQUEST_KEYS = frozenset({"cmd", "args", "id"})
_GARBAGE = ("malformed", "oversize")


def error_reply(error_type: str, message: str, request_id: Any = None) -> bytes:
    """Encode an error reply; ``request_id`` is echoed unless it is ``None``."""
    reply: dict[str, Any] = {
        "ok": False,
        "error": {"type": error_type, "message": message[:MAX_MESSAGE_CHARS]},
    }
    if request_id is not None:
        reply["id"] = request_id
    return msgpack.packb(reply, use_bin_type=True)


class _Rejected(Exception):
    def __init__(self, error_type: str, message: str) -> None:
        super().__init__(message)
        self.error_type = error_type
        self.message = message


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, BaseModel):
        return obj.model_dump(mode="json")
    raise TypeError(f"cannot serialise {type(obj).__name__}")


class Dispatcher:
    """Validate requests against the command table and call the daemon's handlers.

    Parameters
    ----------
    handlers : mapping of str to callable
        Command name (a key of ``COMMANDS``) to ``handler(args) -> result``, where ``args`` is
        the validated model instance and ``result`` is msgpack-serialisable (numpy scalars
        and arrays, paths and pydantic models are converted). A known command without a
        handler replies with error type ``unsupported``. A handler refuses a command by
        raising ``CommandFailed``; any other exception becomes ``handler_error``.
    reference_dir : path-like, optional
        Directory that ``save-reference``/``load-reference`` paths must stay inside; required
        if either has a handler.
    max_request_bytes : int
        Larger requests are refused with error type ``oversize``.
    log : structlog logger, optional
        Where commands and refusals are logged.
    quiet : bool
        Log accepted commands at debug level only (a daemon node whose commands all come
        through the control node, which logs them). ``status`` and ``get`` are always logged
        at debug level: they change nothing and clients poll them.

    Notes
    -----
    ``dispatch`` never raises (except ``BaseException`` from a handler, e.g. ``SystemExit``)
    and always returns a well-formed reply. ``counters`` counts requests by outcome, with one
    key per entry of ``ERROR_TYPES`` plus ``ok``.
    """

    def __init__(
        self,
        handlers: Mapping[str, Handler],
        *,
        reference_dir: str | os.PathLike[str] | None = None,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        log: Any = None,
        quiet: bool = False,
    ) -> None:
        unknown = sorted(set(handlers) - set(COMMANDS))
        if unknown:
            raise ValueError(
                f"no such command(s): {', '.join(unknown)}; known: {', '.join(COMMANDS)}"
            )
        for name, handler in handlers.items():
            if not callable(handler):
                raise TypeError(f"handler for {name!r} is not callable")
        if reference_dir is None and set(PATH_COMMANDS) & set(handlers):
            raise ValueError("reference_dir is required for save-reference/load-reference")
        self._handlers = dict(handlers)
        self._context = {
            "reference_dir": None if reference_dir is None else Path(reference_dir).resolve()
        }
        self.max_request_bytes = max_request_bytes
        self._log = log if log is not None else structlog.get_logger(component="commands")
        self._quiet = quiet
        # Keys are fixed up front so a snapshot from another thread never sees the dict resize.
        self._counts = dict.fromkeys(("ok", *ERROR_TYPES), 0)
        self._garbage_logged = dict.fromkeys(_GARBAGE, 0)  # counts at the last log line
        self._garbage_log_at = dict.fromkeys(_GARBAGE, 0.0)

    @property
    def counters(self) -> dict[str, int]:
        """Requests handled, by outcome."""
        return dict(self._counts)

    def dispatch(self, raw: bytes | bytearray | memoryview) -> bytes:
        """Handle one encoded request and return the encoded reply.

        Parameters
        ----------
        raw : bytes-like
            The msgpack request.

        Returns
        -------
        bytes
            The msgpack reply, always of the documented shape.
        """
        try:
            return self._dispatch(raw)
        except Exception:  # noqa: BLE001 - last line of defence: a reply must always go out
            self._counts["internal"] += 1
            self._log.exception("command dispatcher failed")
            return error_reply("internal", "internal error in the command dispatcher")

    def _dispatch(self, raw: bytes | bytearray | memoryview) -> bytes:
        size = memoryview(raw).nbytes
        if size > self.max_request_bytes:
            return self._refuse(
                None, "-", "oversize", f"request is {size} bytes, at most {self.max_request_bytes}"
            )
        request_id: Any = None
        cmd = "-"
        try:
            request = self._decode(raw)
            request_id = self._request_id(request)
            cmd, spec = self._lookup(request)
            handler = self._handlers.get(cmd)
            if handler is None:
                raise _Rejected("unsupported", f"{cmd} is not supported by this daemon")
            args = self._validate(spec, request.get("args", {}))
        except _Rejected as rejected:
            return self._refuse(request_id, cmd, rejected.error_type, rejected.message)

        try:
            result = handler(args)
        except CommandFailed as exc:
            self._counts["failed"] += 1
            self._log.warning("command failed", cmd=cmd, error_type=exc.type, error=exc.message)
            return error_reply(exc.type, f"{cmd}: {exc.message}", request_id)
        except Exception as exc:  # noqa: BLE001 - any handler bug becomes an error reply
            self._counts["handler_error"] += 1
            self._log.exception("command handler raised", cmd=cmd)
            return error_reply("handler_error", f"{cmd}: {type(exc).__name__}: {exc}", request_id)

        reply: dict[str, Any] = {"ok": True, "result": result}
        if request_id is not None:
            reply["id"] = request_id
        try:
            encoded = msgpack.packb(reply, use_bin_type=True, default=_plain)
        except (TypeError, ValueError, OverflowError) as exc:
            self._counts["handler_error"] += 1
            self._log.error("command result not serialisable", cmd=cmd, error=str(exc))
            return error_reply(
                "handler_error", f"{cmd}: result is not serialisable: {exc}", request_id
            )
        self._counts["ok"] += 1
        if self._quiet or cmd in _READ_ONLY:
            self._log.debug("command", cmd=cmd)
        else:
            self._log.info("command", cmd=cmd)
        return encoded

    def _refuse(self, request_id: Any, cmd: str, error_type: str, message: str) -> bytes:
        self._counts[error_type] += 1
        if error_type in _GARBAGE:
            self._log_garbage(error_type, message)
        else:
            self._log.warning(
                "command refused", cmd=cmd, error_type=error_type, error=message[:200]
            )
        return error_reply(error_type, message, request_id)

    def _log_garbage(self, error_type: str, message: str) -> None:
        """One line per kind of garbage at most every GARBAGE_LOG_INTERVAL_S: a noisy peer
        must not flood the log, and must not go unseen either."""
        now = time.monotonic()
        if now < self._garbage_log_at[error_type]:
            return
        self._garbage_log_at[error_type] = now + GARBAGE_LOG_INTERVAL_S
        total = self._counts[error_type]
        self._log.warning(
            "requests refused",
            error_type=error_type,
            count=total - self._garbage_logged[error_type],
            total=total,
            last=message[:200],
        )
        self._garbage_logged[error_type] = total

    @staticmethod
    def _decode(raw: bytes | bytearray | memoryview) -> dict[str, Any]:
        try:
            request = msgpack.unpackb(
                raw, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=bus.unique_map
            )
        except Exception as exc:  # noqa: BLE001 - msgpack raises many unrelated types
            raise _Rejected("malformed", f"cannot decode request as msgpack: {exc}") from None
        if not isinstance(request, dict):
            raise _Rejected("malformed", f"request must be a map, got {type(request).__name__}")
        return request

    @staticmethod
    def _request_id(request: dict[str, Any]) -> Any:
        if "id" not in request:
            return None
        request_id = request["id"]
        if request_id is None:
            return None
        if type(request_id) is int and -(2**63) <= request_id < 2**64:
            return request_id
        if type(request_id) is str and len(request_id) <= MAX_ID_CHARS:
            return request_id
        raise _Rejected(
            "malformed", f"'id' must be an integer or a string of at most {MAX_ID_CHARS} chars"
        )

    @staticmethod
    def _lookup(request: dict[str, Any]) -> tuple[str, CommandSpec]:
        extra = set(request) - _REQUEST_KEYS
        if extra:
            names = ", ".join(sorted(_short(k, 30) for k in extra))
            raise _Rejected(
                "malformed", f"unexpected request field(s) {names}; allowed: cmd, args, id"
            )
        cmd = request.get("cmd")
        if not isinstance(cmd, str):
            raise _Rejected("malformed", "request needs 'cmd', a string")
        spec = COMMANDS.get(cmd)
        if spec is None:
            raise _Rejected(
                "unknown_command",
                f"unknown command {_short(cmd, 40)}; known: {', '.join(COMMANDS)}",
            )
        return cmd, spec

    def _validate(self, spec: CommandSpec, args: Any) -> CommandArgs:
        if not isinstance(args, dict):
            raise _Rejected(
                "malformed", f"{spec.name}: 'args' must be a map, got {type(args).__name__}"
            )
        if not all(isinstance(key, str) for key in args):
            raise _Rejected("malformed", f"{spec.name}: argument names must be strings")
        try:
            return spec.args.model_validate(args, context=self._context)
        except ValidationError as exc:
            raise _Rejected("invalid_args", _describe(spec, exc)) from None


def _describe(spec: CommandSpec, exc: ValidationError) -> str:
    fields = spec.args.model_fields
    problems = []
    for error in exc.errors(include_url=False):
        loc = ".".join(str(part) for part in error["loc"])
        if error["type"] == "extra_forbidden":
            if not fields:
                problems.append(f"takes no arguments, got {_short(loc, 40)}")
            else:
                problems.append(
                    f"unexpected argument {_short(loc, 40)}; allowed: {', '.join(fields)}"
                )
        elif loc in fields:
            allowed = fields[loc].description
            problems.append(
                f"{loc}: {error['msg']} (got {_short(error.get('input'))}; allowed: {allowed})"
            )
        else:
            problems.append(error["msg"])
    return f"{spec.name}: " + "; ".join(problems)


class CommandServer:
    """Serve a ``Dispatcher`` on a ROUTER socket in a background thread.

    Clients use REQ sockets (or DEALER sockets sending an empty delimiter before the body).

    Parameters
    ----------
    dispatcher : Dispatcher
        Handles each request. Handlers run on the server thread and should return quickly.
    endpoint : str
        Where to bind, ``tcp://127.0.0.1:7600`` by default; a tcp port of 0 or ``*`` picks a
        free one (see ``endpoint`` after ``start``).
    ctx : zmq.Context, optional
        Defaults to the process-wide instance.
    max_msg_size : int
        ``MAXMSGSIZE`` of the socket: tcp/ipc peers sending more are disconnected by ZeroMQ
        (their client times out). It is far above the dispatcher's own limit, so that a
        request over that limit arrives and gets an ``oversize`` error, counted and logged.
    poll_interval_s : float
        How often the loop checks for ``stop``.
    curve : ServerKeys, optional
        Make the socket a CurveZMQ server with these keys; an ``ffloop.auth.Authenticator``
        must run on ``ctx`` (it holds the allow-list of client keys).

    Notes
    -----
    A handler may call ``request_stop`` (e.g. for ``shutdown``): its reply is still sent.
    Peers refused at the handshake (unknown key, no key, wrong server key, not ZMTP) never
    reach the dispatcher; a socket monitor counts them in ``auth_failures`` and
    ``handshake_failures`` and logs them, at most every 10 s.
    """

    def __init__(
        self,
        dispatcher: Dispatcher,
        endpoint: str = bus.DEFAULT_COMMAND_ENDPOINT,
        *,
        ctx: zmq.Context | None = None,
        max_msg_size: int = MAX_WIRE_REQUEST_BYTES,
        poll_interval_s: float = 0.05,
        log: Any = None,
        curve: ServerKeys | None = None,
    ) -> None:
        self.dispatcher = dispatcher
        self._curve = curve
        self._requested_endpoint = endpoint
        self._ctx = ctx if ctx is not None else zmq.Context.instance()
        self._max_msg_size = max_msg_size
        self._poll_ms = max(1, round(poll_interval_s * 1000))
        self._log = log if log is not None else structlog.get_logger(component="command-server")
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._start_error: BaseException | None = None
        self._endpoint: str | None = None
        self._counts = {"requests": 0, "multipart": 0, "send_failed": 0}
        self._refusals = AuthFailureLog(self._log, endpoint)

    @property
    def endpoint(self) -> str:
        """The bound endpoint (with the actual port); available after ``start``."""
        if self._endpoint is None:
            raise RuntimeError("server is not started")
        return self._endpoint

    @property
    def counters(self) -> dict[str, int]:
        """Server counters (requests, multipart garbage, failed sends, handshake refusals) and
        dispatcher counters."""
        return {
            **self._counts,
            "auth_failures": self._refusals.auth_failures,
            "handshake_failures": self._refusals.handshake_failures,
            **self.dispatcher.counters,
        }

    @property
    def running(self) -> bool:
        """Whether the server thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, timeout_s: float = 5.0) -> str:
        """Bind and start serving.

        Returns
        -------
        str
            The bound endpoint.

        Raises
        ------
        BusError
            If the endpoint cannot be bound.
        """
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._thread = threading.Thread(target=self._run, name="ffloop-commands", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self._stop.set()
            raise TimeoutError(f"command server did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join()
            raise self._start_error
        self._log.info("command server listening", endpoint=self._endpoint)
        return self.endpoint

    def request_stop(self) -> None:
        """Ask the loop to exit after the current request; safe from a handler."""
        self._stop.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop and wait for the thread to close its socket."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                raise TimeoutError(f"command server did not stop within {timeout_s} s")

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the server thread exits; returns whether it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            ctx = self._ctx if self._curve is None else self._curve.context(self._ctx)
            sock = bus.make_router(ctx, self._requested_endpoint, max_msg_size=self._max_msg_size)
        except BaseException as exc:  # noqa: BLE001 - re-raised by start() on the caller
            self._start_error = exc
            self._ready.set()
            return
        monitor = sock.get_monitor_socket(_REFUSAL_EVENTS)
        try:
            self._endpoint = self._refusals.endpoint = bus.last_endpoint(sock)
            self._ready.set()
            poller = zmq.Poller()
            poller.register(sock, zmq.POLLIN)
            poller.register(monitor, zmq.POLLIN)
            while not self._stop.is_set():
                events = dict(poller.poll(self._poll_ms))
                if sock in events:
                    self._serve_one(sock)
                if monitor in events:
                    self._refusals.event(recv_monitor_message(monitor)["event"])
        finally:
            sock.disable_monitor()
            monitor.close(linger=0)
            sock.close(linger=0)
            self._log.info("command server stopped")

    def _serve_one(self, sock: zmq.Socket) -> None:
        frames = sock.recv_multipart(copy=False)
        self._counts["requests"] += 1
        # ROUTER framing: [peer identity, (routing...), empty delimiter, body]. REQ clients
        # always send the delimiter; a DEALER that omits it is answered without one.
        envelope_end = next(
            (i for i, frame in enumerate(frames[1:], 1) if len(frame.buffer) == 0), 0
        )
        envelope = [frame.bytes for frame in frames[: envelope_end + 1]]
        body = frames[envelope_end + 1 :]
        if len(body) != 1:
            self._counts["multipart"] += 1
            reply = error_reply("malformed", f"request must be one part, got {len(body)}")
        else:
            reply = self.dispatcher.dispatch(body[0].buffer)
        try:
            sock.send_multipart([*envelope, reply], flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            self._counts["send_failed"] += 1
