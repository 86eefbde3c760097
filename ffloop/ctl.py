"""``ffloop ctl``: send one command to a running daemon and print the reply.

::

    ffloop ctl status                  # a summary; --all or --json for everything
    ffloop ctl set gain=0.3 n_stack=2
    ffloop ctl save-reference night1/ref.fits
    ffloop ctl --endpoint tcp://bench-pc:7600 stop
    ffloop ctl --key keys/alice.key_secret --server-key keys/server.key status

Arguments are ``NAME=VALUE`` with TOML values (``0.3``, ``2``, ``true``, ``"ptt"`` or bare
``ptt``); ``save-reference`` and ``load-reference`` also take the path alone. Exit statuses:
``ffloop.exitcodes``.
"""

from __future__ import annotations

import json
import math
import sys
from typing import TYPE_CHECKING, Any, TextIO

from ffloop.commands import PATH_COMMANDS
from ffloop.config import parse_value
from ffloop.exitcodes import EXIT_FAILED, EXIT_NO_DAEMON, EXIT_USAGE

if TYPE_CHECKING:
    from ffloop.auth import ClientKeys

__all__ = [
    "EXIT_NO_REPLY",
    "EXIT_REFUSED",
    "format_result",
    "parse_args",
    "run_ctl",
    "status_summary",
]

EXIT_REFUSED = EXIT_FAILED
EXIT_NO_REPLY = EXIT_NO_DAEMON


class UsageError(ValueError):
    """The command line does not make a request."""


def parse_args(cmd: str, items: list[str]) -> dict[str, Any]:
    """Turn ``NAME=VALUE`` items (or a bare path for the reference commands) into ``args``."""
    args: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            if cmd in PATH_COMMANDS and "path" not in args:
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


def _number(value: Any, spec: str) -> str:
    return format(value, spec) if isinstance(value, int | float) and math.isfinite(value) else "-"


def status_summary(status: dict[str, Any]) -> str:
    """The few lines of ``status`` an operator reads first (``--all`` prints everything)."""
    loop = f"loop: {status.get('loop', 'unknown')}, iteration {status.get('iteration', '-')}"
    why = status.get("paused_reason") or status.get("opened_reason")
    lines = [loop + (f" ({why})" if why else "")]
    strehl = f"Strehl estimate: {_number(status.get('strehl_estimate'), '.3f')}"
    if "true_strehl" in status:
        strehl += f" (bench truth {_number(status.get('true_strehl'), '.3f')})"
    lines.append(strehl + f", {_number(status.get('iteration_rate_hz'), '.1f')} iterations/s")
    lines.append(
        f"frames: {status.get('frames_received', '-')} received, "
        f"{status.get('frames_dropped', '-')} dropped, "
        f"{status.get('frames_skipped', '-')} skipped while the corrector settled, "
        f"{status.get('frames_rejected', '-')} rejected"
    )
    nodes = status.get("nodes") or {}
    states = [
        f"{name} {'up' if node.get('alive', True) and not node.get('failure') else 'DOWN'}"
        for name, node in nodes.items()
        if isinstance(node, dict)
    ]
    lines.append("nodes: " + (", ".join(states) or "-"))
    if status.get("waiting_for"):
        lines.append(f"waiting for: {status['waiting_for']}")
    restored = status.get("restored_settings") or []
    if restored:
        lines.append(
            f"restored settings: {', '.join(restored)} (from the state file, not the "
            "configuration file; 'ffloop run --fresh' starts from the file)"
        )
    errors = [
        f"{name}: {node.get('failure') or node.get('error') or node.get('last_error')}"
        for name, node in nodes.items()
        if isinstance(node, dict)
        and (node.get("failure") or node.get("error") or node.get("last_error"))
    ]
    lines.append("last error: " + ("; ".join(errors) if errors else "none"))
    return "\n".join(lines)


def _error(message: str, kind: str, as_json: bool, out: TextIO, err: TextIO) -> None:
    """An error on stderr, and as the reply's JSON shape on stdout under ``--json``."""
    if as_json:
        print(json.dumps({"ok": False, "error": {"type": kind, "message": message}}), file=out)
    print(f"ffloop ctl: {message}", file=err)


def run_ctl(
    endpoint: str,
    cmd: str,
    items: list[str],
    *,
    as_json: bool = False,
    show_all: bool = False,
    timeout_s: float = 5.0,
    curve: ClientKeys | None = None,
    out: TextIO | None = None,
    err: TextIO | None = None,
) -> int:
    """Send ``cmd`` with ``items`` to ``endpoint`` (as a CurveZMQ client if ``curve``), print
    the result; returns the exit status. ``status`` prints a summary unless ``as_json`` or
    ``show_all``."""
    from ffloop.client import Client, ClientError, ClientTimeout, CommandError

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        args = parse_args(cmd, items)
    except UsageError as exc:
        _error(str(exc), "usage", as_json, out, err)
        return EXIT_USAGE
    try:
        with Client(endpoint, timeout_s=timeout_s, curve=curve) as client:
            result = client.call(cmd, **args)
    except CommandError as exc:
        _error(f"{cmd} refused ({exc.type}): {exc.message}", exc.type, as_json, out, err)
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
        message = f"no reply from {endpoint} within {timeout_s} s ({hint})"
        _error(message, "no_reply", as_json, out, err)
        return EXIT_NO_REPLY
    except (ClientError, ValueError) as exc:
        _error(str(exc), "usage", as_json, out, err)
        return EXIT_USAGE
    if as_json:
        print(json.dumps(_plain(result)), file=out)
    elif cmd == "status" and not show_all and isinstance(result, dict):
        print(status_summary(result), file=out)
    else:
        print(format_result(result), file=out)
    return 0
