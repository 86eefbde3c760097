"""CurveZMQ keys and authentication of the daemon's public sockets.

The daemon's command socket (and, if asked, its telemetry socket) can be a CurveZMQ server:
traffic is encrypted and only clients whose public key is in the allow-list directory get a
connection. ZeroMQ tells a refused client nothing (its requests just time out); the server
counts and logs the refusals.

Key files are pyzmq's certificate files (``zmq.auth``): ``NAME.key`` holds the public key and
is safe to copy; ``NAME.key_secret`` holds both keys and must stay private (mode 0600).

::

    ffloop keygen server --dir keys          # on the bench PC
    ffloop keygen alice --dir keys           # for each client; copy alice.key to keys/clients/
    ffloop ctl status --key keys/alice.key_secret --server-key keys/server.key
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import stat
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from ffloop.endpoints import is_loopback_endpoint

if TYPE_CHECKING:
    from ffloop.config_sections import ControlAuthConfig

__all__ = [
    "CLIENT_KEY_ENV",
    "SERVER_KEY_ENV",
    "Authenticator",
    "ClientKeys",
    "KeyFileError",
    "ServerKeys",
    "add_client_key_args",
    "client_keys",
    "client_keys_from_args",
    "is_loopback_endpoint",
    "keygen",
    "load_public_key",
    "load_secret_key",
    "server_keys",
]

CLIENT_KEY_ENV = "FFLOOP_CLIENT_KEY"
SERVER_KEY_ENV = "FFLOOP_SERVER_KEY"
PUBLIC_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"
ZAP_ENDPOINT = "inproc://zeromq.zap.01"  # RFC 27: where libzmq looks for the ZAP handler
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class KeyFileError(ValueError):
    """A key file is missing, unreadable, of the wrong kind or readable by other users."""


# -- key files -------------------------------------------------------------------------------


def keygen(name: str, directory: str | os.PathLike[str] = ".") -> tuple[Path, Path]:
    """Make a CurveZMQ key pair ``DIR/NAME.key`` (public) and ``DIR/NAME.key_secret`` (0600).

    Raises
    ------
    ValueError
        If ``name`` is not a plain file name.
    FileExistsError
        If either file exists: keys are never overwritten.
    """
    if not _NAME_RE.fullmatch(name):
        raise ValueError(
            f"key name {name!r} must be 1-64 characters of [A-Za-z0-9_.-], not starting with "
            "'.', '_' or '-'"
        )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    public, secret = directory / f"{name}{PUBLIC_SUFFIX}", directory / f"{name}{SECRET_SUFFIX}"
    for path in (public, secret):
        if path.exists():
            raise FileExistsError(f"{path} exists; keys are never overwritten")
    # Written in a private directory, then linked into place: the secret is never readable by
    # others, and os.link fails instead of replacing a file that appeared meanwhile.
    with tempfile.TemporaryDirectory(dir=directory, prefix=".keygen-") as tmp:
        tmp_public, tmp_secret = (Path(p) for p in zmq.auth.create_certificates(tmp, name))
        os.chmod(tmp_secret, 0o600)
        os.chmod(tmp_public, 0o644)
        os.link(tmp_secret, secret)
        try:
            os.link(tmp_public, public)
        except BaseException:
            secret.unlink()
            raise
    return public, secret


def load_public_key(path: str | os.PathLike[str]) -> bytes:
    """The Z85 public key of a ``.key`` (or ``.key_secret``) file."""
    public, _ = _load(path)
    return public


def load_secret_key(path: str | os.PathLike[str]) -> tuple[bytes, bytes]:
    """The Z85 ``(public, secret)`` keys of a ``.key_secret`` file.

    Raises
    ------
    KeyFileError
        If the file holds no secret key, or other users may read or change it (as ssh refuses).
    """
    path = Path(path).expanduser()
    public, secret = _load(path)
    if secret is None:
        raise KeyFileError(f"{path} holds a public key only; give the {SECRET_SUFFIX} file")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"{path} is open to other users (mode {mode:04o}); run: chmod 600 {path}"
        )
    return public, secret


def _load(path: str | os.PathLike[str]) -> tuple[bytes, bytes | None]:
    path = Path(path).expanduser()
    if not path.is_file():
        raise KeyFileError(f"key file {path} not found")
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"{path} is not a ZeroMQ key file ({exc})") from None
    for key in (public, secret):
        if key is not None and len(key) != 40:
            raise KeyFileError(f"{path}: a Z85 CurveZMQ key has 40 characters, got {len(key)}")
    return public, secret


def _shadow(ctx: zmq.Context, options: Mapping[int, Any]) -> zmq.Context:
    # A second Python handle on the same libzmq context (so inproc names and the ZAP handler
    # are shared) whose default options every socket it makes gets before bind or connect,
    # as CURVE options must be; the ffloop.bus socket factories then need no security knobs.
    shadow: zmq.Context = zmq.Context.shadow(ctx)
    for option, value in options.items():
        shadow.setsockopt(option, value)
    return shadow


@dataclass(frozen=True, repr=False)
class ServerKeys:
    """The key pair of a CurveZMQ server (the daemon)."""

    public: bytes
    secret: bytes

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ServerKeys:
        """Read ``NAME.key_secret``."""
        return cls(*load_secret_key(path))

    def context(self, ctx: zmq.Context) -> zmq.Context:
        """A handle on ``ctx`` whose new sockets are CURVE servers with these keys.

        Raises
        ------
        RuntimeError
            If no ZAP handler (``Authenticator``) runs on ``ctx``: without one libzmq lets in
            every client that knows the server's public key.
        """
        require_zap_handler(ctx)
        return _shadow(
            ctx,
            {
                zmq.CURVE_SERVER: 1,
                zmq.CURVE_SECRETKEY: self.secret,
                zmq.CURVE_PUBLICKEY: self.public,
            },
        )


@dataclass(frozen=True, repr=False)
class ClientKeys:
    """A client's key pair and the server's public key."""

    public: bytes
    secret: bytes
    server_public: bytes

    @classmethod
    def load(cls, key: str | os.PathLike[str], server_key: str | os.PathLike[str]) -> ClientKeys:
        """Read the client's ``NAME.key_secret`` and the server's ``.key``."""
        public, secret = load_secret_key(key)
        return cls(public, secret, load_public_key(server_key))

    def context(self, ctx: zmq.Context) -> zmq.Context:
        """A handle on ``ctx`` whose new sockets are CURVE clients of that server."""
        return _shadow(
            ctx,
            {
                zmq.CURVE_SERVERKEY: self.server_public,
                zmq.CURVE_PUBLICKEY: self.public,
                zmq.CURVE_SECRETKEY: self.secret,
            },
        )


def require_zap_handler(ctx: zmq.Context) -> None:
    """Raise ``RuntimeError`` unless a ZAP handler is bound on ``ctx``."""
    probe = ctx.socket(zmq.REP)
    probe.setsockopt(zmq.LINGER, 0)
    try:
        probe.bind(ZAP_ENDPOINT)
    except zmq.ZMQError:
        probe.close()
        return  # the address is taken: a handler is there
    # Unbound before the close: a closed socket gives its inproc address back only when
    # libzmq's reaper gets to it, and a check soon after would find it taken, by nobody.
    probe.unbind(ZAP_ENDPOINT)
    probe.close()
    raise RuntimeError(
        "no ZAP handler runs on this ZeroMQ context: start an ffloop.auth.Authenticator "
        "first, or every client knowing the server's public key gets in"
    )


def server_keys(section: ControlAuthConfig | None) -> ServerKeys | None:
    """The daemon's keys from ``[control.auth]`` (``None`` without it), with the allow-list
    directory checked.

    Raises
    ------
    ConfigError
        Naming the key whose file or directory cannot be used.
    """
    from ffloop.config import ConfigError

    if section is None:
        return None
    try:
        keys = ServerKeys.load(section.server_secret_key)
    except KeyFileError as exc:
        raise ConfigError(f"control.auth.server_secret_key: {exc}") from None
    if not Path(section.allowed_clients_dir).expanduser().is_dir():
        raise ConfigError(
            f"control.auth.allowed_clients_dir: {section.allowed_clients_dir} is not a "
            "directory (of client public .key files)"
        )
    return keys


# -- the allow-list --------------------------------------------------------------------------


class Authenticator:
    """The ZAP handler of a context: CURVE clients in ``allowed_clients_dir`` only.

    One per context; start it before any CURVE server socket binds, stop it before the
    context is terminated. The directory is read at ``start``: restart after adding a key.

    Parameters
    ----------
    ctx : zmq.Context
        The context of the server sockets.
    allowed_clients_dir : path
        Directory of client public key files (``*.key``), the allow-list.
    """

    def __init__(self, ctx: zmq.Context, allowed_clients_dir: str | os.PathLike[str]) -> None:
        self.allowed_clients_dir = Path(allowed_clients_dir).expanduser()
        if not self.allowed_clients_dir.is_dir():
            raise KeyFileError(f"allowed clients directory {self.allowed_clients_dir} not found")
        self._ctx = ctx
        self._thread: ThreadAuthenticator | None = None
        self.allowed = 0

    def start(self) -> None:
        """Load the allow-list and start answering ZAP requests."""
        if self._thread is not None:
            raise RuntimeError("authenticator already started")
        self.allowed = len(zmq.auth.load_certificates(self.allowed_clients_dir))
        thread = ThreadAuthenticator(self._ctx, log=logging.getLogger("zmq.auth"))
        thread.start()
        thread.configure_curve(domain="*", location=str(self.allowed_clients_dir))
        self._thread = thread

    def stop(self) -> None:
        """Stop the ZAP handler (idempotent)."""
        if self._thread is not None:
            self._thread.stop()
            self._thread = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class AuthFailureLog:
    """Count handshake refusals of one socket and log them at most every ``interval_s``."""

    def __init__(self, log: Any, endpoint: str, interval_s: float = 10.0) -> None:
        self._log = log
        self.endpoint = endpoint
        self._interval_s = interval_s
        self._next_log = 0.0
        self.auth_failures = 0
        self.handshake_failures = 0

    def event(self, event: int) -> None:
        """Record one socket monitor event."""
        if event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            self.auth_failures += 1
        elif event in (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
            self.handshake_failures += 1
        else:
            return
        now = time.monotonic()
        if now >= self._next_log:
            self._next_log = now + self._interval_s
            self._log.warning(
                "client refused at handshake (unknown key, no key or wrong server key)",
                endpoint=self.endpoint,
                auth_failures=self.auth_failures,
                handshake_failures=self.handshake_failures,
            )


# -- client options --------------------------------------------------------------------------


def client_keys(
    key: str | os.PathLike[str] | None = None,
    server_key: str | os.PathLike[str] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> ClientKeys | None:
    """Client keys from arguments, else ``FFLOOP_CLIENT_KEY``/``FFLOOP_SERVER_KEY``; ``None``
    when neither is given.

    Raises
    ------
    KeyFileError
        If only one of the two is given, or a file cannot be used.
    """
    env = os.environ if env is None else env
    key = key or env.get(CLIENT_KEY_ENV) or None
    server_key = server_key or env.get(SERVER_KEY_ENV) or None
    if key is None and server_key is None:
        return None
    if key is None or server_key is None:
        raise KeyFileError(
            "CurveZMQ needs both the client's secret key (--key or $FFLOOP_CLIENT_KEY) and the "
            "server's public key (--server-key or $FFLOOP_SERVER_KEY)"
        )
    return ClientKeys.load(key, server_key)


def add_client_key_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--key`` and ``--server-key`` to a client subcommand."""
    parser.add_argument(
        "--key",
        default=None,
        metavar="FILE",
        help=f"this client's CurveZMQ secret key file, NAME{SECRET_SUFFIX} "
        f"(default ${CLIENT_KEY_ENV}); needed when the daemon has [control.auth]",
    )
    parser.add_argument(
        "--server-key",
        default=None,
        metavar="FILE",
        help=f"the daemon's public key file, NAME{PUBLIC_SUFFIX} (default ${SERVER_KEY_ENV})",
    )


def client_keys_from_args(args: argparse.Namespace) -> ClientKeys | None:
    """The keys named by ``add_client_key_args`` options or the environment."""
    return client_keys(args.key, args.server_key)
