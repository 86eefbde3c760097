"""``ffloop ctl``: send one command to a running daemon and print the reply.

::

    ffloop ctl status --json
    ffloop ctl set gain=0.3 n_stack=2
    ffloop ctl save-reference night1/ref.fits
    ffloop ctl --endpoint tcp://bench-pc:7600 stop
    ffloop ctl --key keys/alice.key_secret --server-key keys/server.key status

Arguments are ``NAME=VALUE`` with TOML values (``0.3``, ``2``, ``true``, ``"ptt"`` or bare
``ptt``); ``save-reference`` and ``load-reference`` also take the path alone. Exit status: 0 on
``ok``, 1 if the daemon refused the command, 3 if it did not answer in time, 2 for usage errors.
"""

from __future__ import annotations

import json
import math
import sys
from typing import TYPE_CHECKING, Any, TextIO

from ffloop.config import parse_value

if TYPE_CHECKING:
    from ffloop.auth import ClientKeys

__all__ = ["EXIT_NO_REPLY", "EXIT_REFUSED", "format_result", "parse_args", "run_ctl"]

EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_NO_REPLY = 3
_PATH_COMMANDS = ("save-reference", "load-reference")


class UsageError(ValueError):
    """The command line does not make a request."""


def parse_args(cmd: str, items: list[str]) -> dict[str, Any]:
    """Turn ``NAME=VALUE`` items (or a bare path for the reference commands) into ``args``."""
    args: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            if cmd in _PATH_COMMANDS and "path" not in args:
                args["path"] = item
                continue
            raise UsageError(f"expected NAME=VALUE, got {item!r}")
        name = name.strip()
        if not name:
            raise UsageError(f"missing argument name in {item!r}")
        if name in args:
            raise UsageError(f"argument {name!r} given twice")
        # A path stays a string even if it looks like a number.
        args[name] = value if name == "path" else parse_value(value.strip())
    return args


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


def format_result(result: Any, indent: int = 0) -> str:
    """A readable, stable rendering of a reply's ``result`` (nested maps indented)."""
    pad = "  " * indent
    if not isinstance(result, dict):
        return pad + json.dumps(_plain(result))
    lines = []
    for key, value in result.items():
        if isinstance(value, dict) and value:
            lines.append(f"{pad}{key}:")
            lines.append(format_result(value, indent + 1))
        else:
            text = value if isinstance(value, str) else json.dumps(_plain(value))
            lines.append(f"{pad}{key}: {text}")
    return "\n".join(lines)


def run_ctl(
    endpoint: str,
    cmd: str,
    items: list[str],
    *,
    as_json: bool = False,
    timeout_s: float = 5.0,
    curve: ClientKeys | None = None,
    out: TextIO | None = None,
    err: TextIO | None = None,
) -> int:
    """Send ``cmd`` with ``items`` to ``endpoint`` (as a CurveZMQ client if ``curve``), print
    the result; returns the exit status."""
    from ffloop.client import Client, ClientError, ClientTimeout, CommandError

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        args = parse_args(cmd, items)
    except UsageError as exc:
        print(f"ffloop ctl: {exc}", file=err)
        return EXIT_USAGE
    try:
        with Client(endpoint, timeout_s=timeout_s, curve=curve) as client:
            result = client.call(cmd, **args)
    except CommandError as exc:
        if as_json:
            print(
                json.dumps({"ok": False, "error": {"type": exc.type, "message": exc.message}}),
                file=out,
            )
        print(f"ffloop ctl: {cmd} refused ({exc.type}): {exc.message}", file=err)
        return EXIT_REFUSED
    except ClientTimeout:
        if curve is None:
            hint = (
                "is the daemon running? is the endpoint right? a daemon with [control.auth] "
                "answers only clients with keys: --key and --server-key"
            )
        else:
            hint = (
                "is the daemon running? is the endpoint right? does the daemon accept this key "
                "(its public key in allowed_clients_dir) and is --server-key the daemon's?"
            )
        print(f"ffloop ctl: no reply from {endpoint} within {timeout_s} s ({hint})", file=err)
        return EXIT_NO_REPLY
    except (ClientError, ValueError) as exc:
        print(f"ffloop ctl: {exc}", file=err)
        return EXIT_USAGE
    if as_json:
        print(json.dumps(_plain(result)), file=out)
    else:
        print(format_result(result), file=out)
    return 0
