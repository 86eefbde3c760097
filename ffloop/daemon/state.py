"""State files: what the daemon restores after a restart (``kill -9`` included).

Two files, one writer each, so no two processes ever write one file:

``<state_file>.npz`` (actuator node)
    ``command_rad`` (float64, ``(N, N)``, the last applied command) and ``meta``, a JSON string
    (0-d unicode array: loads with ``allow_pickle=False``) with the command id, shape, actuator
    kind and times. Written by a background thread at most once every ``state_interval_s``,
    and at stop. Its content: :mod:`ffloop.daemon.actuator_state`.
``<state_file>.json`` (control node)
    The parameters changed at run time with ``set`` (and by ``load-reference``), the last
    loaded reference name, and the configured values they override (``baseline``). Written
    after each such command. Its content: :mod:`ffloop.daemon.control_state`.

This module holds what both share: where the files are, reading one without ever failing
start-up, setting a bad one aside, and the periodic writer. Every write is atomic
(:func:`ffloop.atomicfile.write_atomic`): a reader sees the old file or the new one, never half
of one. A file that cannot be used (unreadable, invalid, for another actuator, refused by the
driver) is reported, moved aside to ``<name>.corrupt`` and ignored; start-up goes on. See
``docs/state.md``.
"""

from __future__ import annotations

import datetime as dt
import os
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

from pydantic import BaseModel, ValidationError

from ffloop.atomicfile import write_atomic

__all__ = [
    "CORRUPT_SUFFIX",
    "FRESH_SUFFIX",
    "MAX_STATE_BYTES",
    "VERSION",
    "Loaded",
    "PeriodicWriter",
    "StateFileError",
    "read_state",
    "refuse_constant",
    "set_aside",
    "state_paths",
    "utc_now",
    "validated",
]

VERSION = 1

MAX_STATE_BYTES = 64 * 1024 * 1024  # far above any command; refuses a runaway file unread
CORRUPT_SUFFIX = ".corrupt"
FRESH_SUFFIX = ".fresh"

T = TypeVar("T")


class StateFileError(ValueError):
    """A state file that cannot be used; the message says why."""


def utc_now() -> str:
    """Now, as the ISO 8601 UTC time a state file records."""
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


# -- files ----------------------------------------------------------------------------------


def state_paths(state_file: str | None, reference_dir: Path) -> tuple[Path, Path]:
    """The control node's ``.json`` and the actuator node's ``.npz`` state files.

    ``state_file`` (``control.state_file``) is their common name without suffix (a ``.json``
    or ``.npz`` suffix given is dropped); by default ``state`` next to the reference directory.
    """
    base = (
        Path(state_file).expanduser() if state_file is not None else reference_dir.parent / "state"
    )
    stem = base.name.removesuffix(".json").removesuffix(".npz")
    return base.with_name(f"{stem}.json"), base.with_name(f"{stem}.npz")


def set_aside(path: Path, suffix: str = CORRUPT_SUFFIX) -> Path | None:
    """Move a state file to ``<name><suffix>`` (replacing an older one), so that the next
    write does not destroy it: ``.corrupt`` for an unusable one, ``.fresh`` for one an
    operator chose not to restore (``ffloop run --fresh``); returns the new path, or None if
    it could not be moved."""
    target = path.with_name(path.name + suffix)
    try:
        os.replace(path, target)
    except OSError:
        return None
    return target


@dataclass(frozen=True)
class Loaded(Generic[T]):
    """What :func:`read_state` found: a state, nothing (``missing``), or a reason it was not
    usable (``problem``, the file then moved to ``set_aside_to``)."""

    state: T | None = None
    missing: bool = False
    problem: str | None = None
    set_aside_to: Path | None = None


def read_state(path: Path, decode: Callable[[bytes], T]) -> Loaded[T]:
    """Read and decode ``path``; never raises for a bad or missing file.

    A file that does not decode (``StateFileError``, or one that cannot be read) is moved aside
    (:func:`set_aside`) and reported in ``problem``.
    """
    try:
        size = path.stat().st_size
        if size > MAX_STATE_BYTES:
            raise StateFileError(f"{size} bytes, more than a state file ever holds")
        state = decode(path.read_bytes())
    except FileNotFoundError:
        return Loaded(missing=True)
    except (StateFileError, OSError) as exc:
        problem = f"{path.name}: {exc}"
        return Loaded(problem=problem, set_aside_to=set_aside(path))
    except Exception as exc:  # noqa: BLE001 - a state file must never stop start-up
        problem = f"{path.name}: cannot be decoded: {type(exc).__name__}: {exc}"
        return Loaded(problem=problem, set_aside_to=set_aside(path))
    return Loaded(state=state)


def refuse_constant(name: str) -> Any:
    """``parse_constant`` for ``json.loads``: NaN and infinities are no state."""
    raise StateFileError(f"{name} is not a number a state file can hold")


def validated(model: type[BaseModel], raw: Any) -> Any:
    """``raw`` (decoded JSON) checked by ``model``; raises :class:`StateFileError`."""
    if not isinstance(raw, dict):
        raise StateFileError(f"expected a JSON object, got {type(raw).__name__}")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise StateFileError(validation_errors(exc)) from None


def validation_errors(exc: ValidationError) -> str:
    """A pydantic error as one line: where in the file, and what is wrong."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or '(file)'}: {e['msg']}" for e in exc.errors()
    )


# -- the periodic writer --------------------------------------------------------------------


class PeriodicWriter(Generic[T]):
    """Write the latest value of ``snapshot()`` to a file, at most once every ``interval_s``.

    The value's owner does nothing per update: the writer thread reads ``snapshot()`` (which
    must be safe to call from another thread, e.g. reading an immutable object) each period
    and writes it when ``key(value)`` changed. So the hot path pays nothing, and the file is at
    most ``interval_s`` behind. ``close()`` stops the thread and writes what is left.

    Parameters
    ----------
    path : Path
        The file (replaced atomically).
    interval_s : float
        Least time between two writes.
    snapshot : callable
        Returns the value to save (or None: nothing yet).
    key : callable
        Identity of a value: a write happens when it differs from the last written one's.
    encode : callable
        Value to bytes.
    log : structlog logger
        Where write failures go (once per distinct error).
    """

    def __init__(
        self,
        path: Path,
        interval_s: float,
        snapshot: Callable[[], T | None],
        key: Callable[[T], Hashable],
        encode: Callable[[T], bytes],
        log: Any,
    ) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self.path = path
        self._interval_s = interval_s
        self._snapshot, self._key, self._encode = snapshot, key, encode
        self._log = log
        self._stop = threading.Event()
        self._lock = threading.Lock()  # one write at a time (the thread, then close())
        self._thread: threading.Thread | None = None
        self._written_key: Hashable = object()
        self.writes = 0
        self.errors = 0
        self.last_error: str | None = None
        self.last_write_ns = 0

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self._run, name=f"ffloop-state-{self.path.name}", daemon=True
        )
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            self.write_if_changed()

    def write_if_changed(self) -> bool:
        """Write now if the value changed since the last write; returns whether it wrote."""
        with self._lock:
            value = self._snapshot()
            if value is None:
                return False
            key = self._key(value)
            if key == self._written_key:
                return False
            try:
                write_atomic(self.path, self._encode(value))
            except (OSError, ValueError) as exc:
                self.errors += 1
                message = f"cannot write {self.path}: {exc}"
                if message != self.last_error:
                    self._log.error("state file not written", path=str(self.path), error=str(exc))
                self.last_error = message
                return False
            self._written_key = key
            self.writes += 1
            self.last_write_ns = time.monotonic_ns()
            self.last_error = None
            return True

    def close(self) -> None:
        """Stop the thread, then write the last value if it is not on disk yet."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self.write_if_changed()
