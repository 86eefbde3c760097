"""Python client for the ffloop command and telemetry sockets.

::

    with Client() as c:
        c.set(gain=0.3, n_stack=4)
        print(c.status())

    with TelemetrySubscriber(topics=["telemetry.metrics"]) as sub:
        for topic, header, arrays in sub:
            print(header["strehl_estimate"])
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import Any, Self

import msgpack
import numpy as np
import zmq

from ffloop import bus
from ffloop.auth import ClientKeys

__all__ = [
    "Client",
    "ClientError",
    "ClientTimeout",
    "CommandError",
    "ProtocolError",
    "TelemetrySubscriber",
]


def _plain(obj: Any) -> Any:
    # np.float32(0.3) and friends are not msgpack types; their Python values are.
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__} as a command argument")


def _check_timeout(timeout_s: float) -> None:
    if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s < float("inf")):
        raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s!r}")


def _key_hint(curve: ClientKeys | None) -> str:
    # ZeroMQ tells a client refused at the handshake nothing: say what to check.
    if curve is None:
        return ""
    return (
        "; is the daemon running? if so, it may not accept this key: check that this client's "
        "public key is in the daemon's allowed_clients_dir (then restart it) and that the "
        "server key is the daemon's public key"
    )


class ClientError(Exception):
    """Base class of client failures."""


class CommandError(ClientError):
    """The daemon refused the command (``ok: false``).

    Attributes
    ----------
    type : str
        Error type from the reply, e.g. ``invalid_args`` (see docs/protocol.md).
    message : str
        Human-readable explanation from the daemon.
    """

    def __init__(self, type: str, message: str) -> None:
        super().__init__(f"{type}: {message}")
        self.type = type
        self.message = message


class ClientTimeout(ClientError, TimeoutError):
    """No reply (or no telemetry) arrived in time."""


class ProtocolError(ClientError):
    """The daemon's reply does not have the documented shape."""


class Client:
    """Blocking command client on a REQ socket.

    Parameters
    ----------
    endpoint : str
        Command endpoint of the daemon.
    timeout_s : float
        Send and receive timeout of each attempt.
    retries : int
        Extra attempts after a timeout. Each attempt uses a fresh socket, since a REQ
        socket that timed out is stuck waiting for its reply. A retried command may run twice
        if only its reply was lost, so keep 0 for non-idempotent commands.
    ctx : zmq.Context, optional
        Defaults to the process-wide instance.
    curve : ClientKeys, optional
        Connect as a CurveZMQ client (``ffloop.auth.client_keys`` reads the key files). A
        daemon that does not accept the key, or that needs one when none is given, does not
        answer at all: the call times out.

    Notes
    -----
    One client per thread, like any ZeroMQ socket.
    """

    def __init__(
        self,
        endpoint: str = bus.DEFAULT_COMMAND_ENDPOINT,
        timeout_s: float = 2.0,
        *,
        retries: int = 0,
        ctx: zmq.Context | None = None,
        curve: ClientKeys | None = None,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        bus.check_endpoint(endpoint)
        _check_timeout(timeout_s)
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.retries = retries
        self.curve = curve
        ctx = ctx if ctx is not None else zmq.Context.instance()
        self._ctx = ctx if curve is None else curve.context(ctx)
        self._sock: zmq.Socket | None = None
        self._next_id = 1
        self.last_socket_error: str | None = None  # of a failed attempt, for diagnostics

    # -- commands ---------------------------------------------------------------------------

    def status(self) -> Any:
        """State, parameters and counters of the daemon."""
        return self.call("status")

    def start(self) -> Any:
        """Start the control loop."""
        return self.call("start")

    def stop(self) -> Any:
        """Stop the control loop."""
        return self.call("stop")

    def pause(self) -> Any:
        """Hold the current correction."""
        return self.call("pause")

    def resume(self) -> Any:
        """Resume updating the correction."""
        return self.call("resume")

    def reset(self) -> Any:
        """Clear the loop state."""
        return self.call("reset")

    def set(self, **params: Any) -> Any:
        """Change loop parameters: any of those ``ffloop.params`` declares settable."""
        return self.call("set", **params)

    def get(self) -> Any:
        """Current loop parameters."""
        return self.call("get")

    def flat(self) -> Any:
        """Apply a flat correction."""
        return self.call("flat")

    def save_reference(self, path: str) -> Any:
        """Save the reference to ``path``, relative to the daemon's reference directory."""
        return self.call("save-reference", path=path)

    def load_reference(self, path: str) -> Any:
        """Load the reference from ``path``, relative to the daemon's reference directory."""
        return self.call("load-reference", path=path)

    def shutdown(self) -> Any:
        """Stop the loop and make the daemon exit."""
        return self.call("shutdown")

    def call(self, cmd: str, /, **args: Any) -> Any:
        """Send one command and return its ``result``.

        Raises
        ------
        CommandError
            If the daemon replied ``ok: false``.
        ClientTimeout
            If no reply arrived within ``timeout_s`` on any attempt.
        ProtocolError
            If the reply is not a well-formed reply to this request.
        """
        request_id = self._next_id
        self._next_id += 1
        payload = msgpack.packb(
            {"cmd": cmd, "args": args, "id": request_id}, use_bin_type=True, default=_plain
        )
        for _ in range(self.retries + 1):
            sock = self._socket()
            try:
                sock.send(payload)
                raw = sock.recv()
            except zmq.Again:
                self._drop_socket()
                continue
            except zmq.ZMQError as exc:
                # A REQ socket whose peer went away mid-request can refuse the receive (EFSM)
                # rather than time out: that attempt failed, and a fresh socket is the cure.
                self._drop_socket()
                self.last_socket_error = f"{exc} (errno {exc.errno})"
                continue
            return self._result(raw, request_id)
        attempts = self.retries + 1
        raise ClientTimeout(
            f"no reply to {cmd!r} from {self.endpoint} within {self.timeout_s} s "
            f"({attempts} attempt{'s' if attempts > 1 else ''}){_key_hint(self.curve)}"
        )

    # -- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Close the socket; the client reconnects if used again."""
        self._drop_socket()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            self._sock = bus.make_req(self._ctx, self.endpoint, self.timeout_s)
        return self._sock

    def _drop_socket(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    @staticmethod
    def _result(raw: bytes, request_id: int) -> Any:
        try:
            reply = msgpack.unpackb(raw, raw=False, strict_map_key=False)
        except Exception as exc:  # msgpack raises many unrelated types on garbage
            raise ProtocolError(f"reply is not valid msgpack: {exc}") from exc
        if not isinstance(reply, dict) or type(reply.get("ok")) is not bool:
            raise ProtocolError(f"reply is not a map with a boolean 'ok': {reply!r:.200}")
        if "id" in reply and reply["id"] != request_id:
            raise ProtocolError(f"reply id {reply['id']!r} does not match request {request_id}")
        if reply["ok"]:
            if "result" not in reply:
                raise ProtocolError("ok reply without 'result'")
            return reply["result"]
        error = reply.get("error")
        if (
            not isinstance(error, dict)
            or not isinstance(error.get("type"), str)
            or not isinstance(error.get("message"), str)
        ):
            raise ProtocolError(f"error reply without type and message: {reply!r:.200}")
        raise CommandError(error["type"], error["message"])


class TelemetrySubscriber:
    """Subscribe to the daemon's telemetry and yield decoded messages.

    Parameters
    ----------
    endpoint : str
        Telemetry endpoint of the daemon.
    topics : str or iterable of str
        Topic prefixes, e.g. ``["telemetry.metrics"]``.
    timeout_s : float, optional
        If set, ``recv`` and iteration raise ``ClientTimeout`` when nothing arrives for this
        long; otherwise they wait indefinitely.
    rcvhwm : int
        Receive queue length before ZeroMQ drops messages.
    ctx : zmq.Context, optional
        Defaults to the process-wide instance.
    curve : ClientKeys, optional
        Subscribe as a CurveZMQ client, for a daemon with ``secure_telemetry``; a refused
        subscriber receives nothing.

    Notes
    -----
    Malformed messages are skipped and counted in ``malformed`` (by ``reason`` in
    ``malformed_by_reason``), so a newer daemon cannot crash an old viewer.
    """

    def __init__(
        self,
        endpoint: str = bus.DEFAULT_TELEMETRY_ENDPOINT,
        topics: str | Iterable[str] = ("telemetry.",),
        *,
        timeout_s: float | None = None,
        rcvhwm: int = 100,
        ctx: zmq.Context | None = None,
        curve: ClientKeys | None = None,
    ) -> None:
        if timeout_s is not None:
            _check_timeout(timeout_s)
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.curve = curve
        ctx = ctx if ctx is not None else zmq.Context.instance()
        if curve is not None:
            ctx = curve.context(ctx)
        self._sock = bus.make_sub(ctx, endpoint, topics, rcvhwm)
        self._poller = zmq.Poller()
        self._poller.register(self._sock, zmq.POLLIN)
        self.received = 0
        self.malformed = 0
        self.malformed_by_reason: dict[str, int] = {}

    def recv(self, timeout_s: float | None = None) -> bus.Message:
        """Next well-formed message.

        Parameters
        ----------
        timeout_s : float, optional
            Overrides the constructor's ``timeout_s`` for this call.

        Raises
        ------
        ClientTimeout
            If no well-formed message arrived in time.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if deadline is None:
                wait_ms = None
            else:
                wait_ms = max(0, round((deadline - time.monotonic()) * 1000))
            if not self._poller.poll(wait_ms):
                raise ClientTimeout(
                    f"no telemetry from {self.endpoint} within {timeout_s} s{_key_hint(self.curve)}"
                )
            try:
                message = bus.recv(self._sock, zmq.NOBLOCK)
            except zmq.Again:
                continue
            except bus.MalformedMessage as exc:
                self.malformed += 1
                by_reason = self.malformed_by_reason
                by_reason[exc.reason] = by_reason.get(exc.reason, 0) + 1
                continue
            self.received += 1
            return message

    def __iter__(self) -> Iterator[bus.Message]:
        while True:
            yield self.recv()

    def close(self) -> None:
        """Close the socket."""
        self._sock.close(linger=0)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
