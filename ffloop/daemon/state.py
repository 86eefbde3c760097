"""State files: what the daemon restores after a restart (``kill -9`` included).

Two files, one writer each, so no two processes ever write one file:

``<state_file>.npz`` (actuator node)
    ``command_rad`` (float64, ``(N, N)``, the last applied command) and ``meta``, a JSON string
    (0-d unicode array: loads with ``allow_pickle=False``) with the command id, shape, actuator
    kind and times. Written by a background thread at most once every ``state_interval_s``,
    and at stop.
``<state_file>.json`` (control node)
    The parameters changed at run time with ``set`` (and by ``load-reference``), the last
    loaded reference name, and the configured values they override (``baseline``). Written
    after each such command.

Every write is atomic: a temporary file in the same directory, flush, fsync, rename, fsync of
the directory; a reader sees the old file or the new one, never half of one. A file that
cannot be used (unreadable, invalid, for another actuator, refused by the driver) is reported,
moved aside to ``<name>.corrupt`` and ignored; start-up goes on. See ``docs/state.md``.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import math
import os
import threading
import time
import zipfile
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Generic, Literal, TypeVar

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from ffloop import params
from ffloop.atomicfile import write_atomic
from ffloop.bus import unique_map
from ffloop.commands import SetArgs

__all__ = [
    "ACTUATOR_FORMAT",
    "CONTROL_FORMAT",
    "ActuatorState",
    "ControlState",
    "Loaded",
    "PeriodicWriter",
    "RuntimeStore",
    "StateFileError",
    "baseline",
    "read_state",
    "set_aside",
    "state_paths",
]

ACTUATOR_FORMAT = "ffloop-actuator-state"
CONTROL_FORMAT = "ffloop-control-state"
VERSION = 1
MAX_STATE_BYTES = 64 * 1024 * 1024  # far above any command; refuses a runaway file unread
CORRUPT_SUFFIX = ".corrupt"
FRESH_SUFFIX = ".fresh"

T = TypeVar("T")


class StateFileError(ValueError):
    """A state file that cannot be used; the message says why."""


def _utc_now() -> str:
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


# -- the actuator's state -------------------------------------------------------------------


# Command ids a state file may hold: -1 (the flat an actuator opens with) up to an id every
# JSON reader holds exactly (2**53), that still counts on for 28 000 years at 10 kHz without
# reaching the bus's 64-bit bound; a file beyond either was not written by ffloop.
MIN_COMMAND_ID = -1
MAX_COMMAND_ID = 2**53
MAX_ACTUATOR_PX = 4096  # across: above any corrector the F&F grid (ff.pupil_px <= 256) maps to


class _ActuatorMeta(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    format: Literal["ffloop-actuator-state"]
    version: Literal[1]
    command_id: int = Field(ge=MIN_COMMAND_ID, le=MAX_COMMAND_ID)
    # JSON has no tuples
    shape: list[Annotated[int, Field(ge=1, le=MAX_ACTUATOR_PX)]] = Field(min_length=2, max_length=2)
    actuator_kind: str
    clipped: bool
    applied_utc: str
    saved_utc: str


@dataclass(frozen=True, eq=False)
class ActuatorState:
    """The last command an actuator applied.

    Attributes
    ----------
    command_rad : numpy.ndarray
        ``(N, N)`` float64, what the device held (``Applied.command_rad``).
    command_id : int
        Its id.
    actuator_kind : str
        ``actuator.kind`` of the configuration it was applied with.
    clipped : bool
        Whether a limit had changed it.
    applied_utc, saved_utc : str
        ISO 8601 times it was applied and written.
    """

    command_rad: np.ndarray
    command_id: int
    actuator_kind: str
    clipped: bool = False
    applied_utc: str = ""
    saved_utc: str = ""

    @classmethod
    def from_applied(cls, applied: Any, actuator_kind: str) -> ActuatorState:
        """From a ``ffloop.drivers.actuator.Applied`` (its monotonic timestamp turned into UTC)."""
        age_s = (time.monotonic_ns() - applied.timestamp_ns) / 1e9
        applied_at = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=max(age_s, 0.0))
        return cls(
            command_rad=applied.command_rad,
            command_id=int(applied.command_id),
            actuator_kind=actuator_kind,
            clipped=bool(applied.clipped),
            applied_utc=applied_at.isoformat(timespec="milliseconds"),
        )

    def encode(self) -> bytes:
        command = np.ascontiguousarray(self.command_rad, dtype=np.float64)
        meta = {
            "format": ACTUATOR_FORMAT,
            "version": VERSION,
            "command_id": self.command_id,
            "shape": list(command.shape),
            "actuator_kind": self.actuator_kind,
            "clipped": self.clipped,
            "applied_utc": self.applied_utc,
            "saved_utc": self.saved_utc or _utc_now(),
        }
        buf = io.BytesIO()
        np.savez(buf, command_rad=command, meta=np.array(json.dumps(meta)))
        return buf.getvalue()

    @classmethod
    def decode(cls, data: bytes) -> ActuatorState:
        """Parse and validate ``.npz`` bytes; raises :class:`StateFileError`."""
        try:
            loaded = np.load(io.BytesIO(data), allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise StateFileError("not an .npz archive")
            with loaded as npz:
                names = set(npz.files)
                if names != {"command_rad", "meta"}:
                    raise StateFileError(f"holds {sorted(names)}, expected ['command_rad', 'meta']")
                command = np.array(npz["command_rad"])
                meta_text = npz["meta"]
                if meta_text.dtype.kind != "U" or meta_text.ndim != 0:
                    raise StateFileError("'meta' is not a JSON string")
                raw = json.loads(
                    str(meta_text), parse_constant=_no_constant, object_pairs_hook=unique_map
                )
        except StateFileError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise StateFileError(f"not a readable .npz state file: {exc}") from None
        meta = _validated(_ActuatorMeta, raw)
        if command.dtype != np.float64 or list(command.shape) != meta.shape:
            raise StateFileError(
                f"command is {command.dtype} {list(command.shape)}, meta says float64 "
                f"{list(meta.shape)}"
            )
        if not np.isfinite(command).all():
            raise StateFileError("command has non-finite values")
        command.setflags(write=False)
        return cls(
            command_rad=command,
            command_id=meta.command_id,
            actuator_kind=meta.actuator_kind,
            clipped=meta.clipped,
            applied_utc=meta.applied_utc,
            saved_utc=meta.saved_utc,
        )

    def mismatch(self, shape: tuple[int, int], actuator_kind: str) -> str | None:
        """Why this state does not belong to an actuator of ``shape`` and kind, or None."""
        if tuple(self.command_rad.shape) != tuple(shape):
            return f"saved for a {list(self.command_rad.shape)} actuator, this one is {list(shape)}"
        if self.actuator_kind != actuator_kind:
            return f"saved for actuator.kind {self.actuator_kind!r}, this one is {actuator_kind!r}"
        return None


# -- the control node's state ---------------------------------------------------------------


def _reference_name(name: str) -> str:
    """A name ``load-reference`` could have been given: relative, inside the reference
    directory (no ``..``), no NUL. The directory itself is checked when the name is used."""
    path = PurePosixPath(name)
    if "\x00" in name or path.is_absolute() or ".." in path.parts:
        raise ValueError(f"{name[:80]!r} is not a name inside the reference directory")
    return name


class _ControlFile(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    format: Literal["ffloop-control-state"]
    version: Literal[1]
    saved_utc: str
    settings: dict[str, Any]
    reference: (
        Annotated[str, Field(min_length=1, max_length=255), AfterValidator(_reference_name)] | None
    )
    baseline: dict[str, Any]


def baseline(cfg: Any) -> dict[str, Any]:
    """The configured values of what ``set`` can change (:func:`ffloop.params.configured`).
    A saved state made on top of another baseline is not restored."""
    return params.configured(cfg)


@dataclass
class ControlState:
    """Run-time changes of the loop parameters and the last loaded reference.

    Attributes
    ----------
    settings : dict
        Parameters changed at run time (keys of ``SetArgs``), their latest values.
    reference : str or None
        Path (relative to the reference directory) of the last ``load-reference``.
    baseline : dict
        The configured values (:func:`baseline`) these changes were made on.
    saved_utc : str
        When it was written.
    """

    settings: dict[str, Any] = field(default_factory=dict)
    reference: str | None = None
    baseline: dict[str, Any] = field(default_factory=dict)
    saved_utc: str = ""

    def encode(self) -> bytes:
        body = {
            "format": CONTROL_FORMAT,
            "version": VERSION,
            "saved_utc": _utc_now(),
            "settings": self.settings,
            "reference": self.reference,
            "baseline": self.baseline,
        }
        return (json.dumps(body, indent=1, allow_nan=False) + "\n").encode()

    @classmethod
    def decode(cls, data: bytes) -> ControlState:
        """Parse and validate JSON bytes; raises :class:`StateFileError`."""
        try:
            raw = json.loads(
                data.decode("utf-8"), parse_constant=_no_constant, object_pairs_hook=unique_map
            )
        except (UnicodeDecodeError, ValueError) as exc:
            raise StateFileError(f"not JSON: {exc}") from None
        body = _validated(_ControlFile, raw)
        settings = body.settings
        if settings:
            try:
                settings = SetArgs.model_validate(settings).changes()
            except ValidationError as exc:
                raise StateFileError(f"invalid settings: {_errors(exc)}") from None
        return cls(
            settings=settings,
            reference=body.reference,
            baseline=body.baseline,
            saved_utc=body.saved_utc,
        )

    def baseline_change(self, configured: dict[str, Any]) -> str | None:
        """Which configured values changed since this state was saved, or None."""
        keys = sorted(set(self.baseline) | set(configured))
        changed = [
            f"{key}: {self.baseline.get(key)!r} -> {configured.get(key)!r}"
            for key in keys
            if not _same(self.baseline.get(key), configured.get(key))
        ]
        return ", ".join(changed) or None


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)
    return bool(a == b)


def _no_constant(name: str) -> Any:
    raise StateFileError(f"{name} is not a number a state file can hold")


def _validated(model: type[BaseModel], raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise StateFileError(f"expected a JSON object, got {type(raw).__name__}")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise StateFileError(_errors(exc)) from None


def _errors(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or '(file)'}: {e['msg']}" for e in exc.errors()
    )


# -- the actuator's writer ------------------------------------------------------------------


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


# -- the control node's keeper --------------------------------------------------------------


class RuntimeStore:
    """The control node's run-time changes, in memory and in its state file (its one writer).

    Parameters
    ----------
    path : Path
        The ``.json`` state file.
    configured : dict
        :func:`baseline` of the running configuration.
    log : structlog logger
        Where loading and writing problems go.

    Notes
    -----
    ``lock`` serialises a change (routed to a node, then recorded) with a re-send of the saved
    changes to a node that came back, so neither overtakes the other; it may be held for a
    request's time, so the data has its own short lock and ``status`` never waits on a node.
    """

    def __init__(self, path: Path, configured: dict[str, Any], log: Any) -> None:
        self.path = path
        self._configured = dict(configured)
        self._log = log
        self.state = ControlState(baseline=dict(configured))
        self.lock = threading.RLock()
        self._data = threading.Lock()
        self.report: dict[str, Any] = {"outcome": "none"}
        self.writes = 0
        self.errors = 0
        self.last_error: str | None = None

    def load(self) -> dict[str, Any]:
        """Take the saved changes from the file, unless it is unusable or was made on another
        configuration (then it is moved aside); returns the report (``outcome``, ``reason``)."""
        loaded = read_state(self.path, ControlState.decode)
        state, problem, aside = loaded.state, loaded.problem, loaded.set_aside_to
        if loaded.missing:
            self.report = {"outcome": "none", "reason": f"no state file {self.path}"}
            self._log.info("no run-time settings to restore", path=str(self.path))
            return self.report
        if state is not None:
            changed = state.baseline_change(self._configured)
            if changed is None:
                with self._data:
                    self.state = state
                self.report = {
                    "outcome": "restored",
                    "settings": dict(state.settings),
                    "reference": state.reference,
                    "saved_utc": state.saved_utc,
                }
                # One line an operator cannot miss: these values are not the file's.
                self._log.warning(
                    "saved run-time settings win over the configuration file",
                    restored_settings=self.restored_settings(),
                    hint="ffloop run --fresh starts from the configuration file",
                    path=str(self.path),
                    **self.report,
                )
                return self.report
            problem = f"the configuration changed since it was saved ({changed})"
            aside = set_aside(self.path)
        self.report = {
            "outcome": "ignored",
            "reason": problem,
            "set_aside_to": str(aside) if aside is not None else None,
        }
        self._log.error("run-time settings ignored", path=str(self.path), **self.report)
        return self.report

    def record(self, settings: dict[str, Any], reference: str | None = None) -> str | None:
        """Merge changes (and the reference just loaded, if any) and write the file; returns
        why it could not be written (the changes are then kept in memory only), or None."""
        with self._data:
            self.state.settings.update(settings)
            if reference is not None:
                self.state.reference = reference
            try:
                write_atomic(self.path, self.state.encode())
            except (OSError, ValueError) as exc:
                self.errors += 1
                self.last_error = f"cannot write {self.path}: {exc}"
                self._log.error("state file not written", path=str(self.path), error=str(exc))
                return self.last_error
            self.writes += 1
            self.last_error = None
            return None

    def settings_for(self, node: str) -> dict[str, Any]:
        """The saved changes ``node`` owns (``ffloop.params``)."""
        with self._data:
            return params.owned_by(node, self.state.settings)

    def reference(self) -> str | None:
        with self._data:
            return self.state.reference

    def restored_settings(self) -> list[str]:
        """Names of the parameters taken from the state file at start, not from the
        configuration (``status.restored_settings``)."""
        if self.report.get("outcome") != "restored":
            return []
        return sorted(self.report.get("settings", {}))

    def status(self) -> dict[str, Any]:
        with self._data:
            return {
                "file": str(self.path),
                "restore": self.report,
                "settings": dict(self.state.settings),
                "reference": self.state.reference,
                "writes": self.writes,
                "write_errors": self.errors,
                "last_error": self.last_error,
            }
