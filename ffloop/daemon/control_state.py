"""The control node's state file: run-time ``set`` changes and the last loaded reference
(``.json``), and :class:`RuntimeStore`, the control node's one writer of it; see
``docs/state.md``.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from ffloop import params
from ffloop.atomicfile import write_atomic
from ffloop.bus import unique_map
from ffloop.commands import SetArgs
from ffloop.daemon.state import (
    VERSION,
    StateFileError,
    read_state,
    refuse_constant,
    set_aside,
    utc_now,
    validated,
    validation_errors,
)

__all__ = ["CONTROL_FORMAT", "ControlState", "RuntimeStore", "baseline"]

CONTROL_FORMAT = "ffloop-control-state"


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
            "saved_utc": utc_now(),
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
                data.decode("utf-8"), parse_constant=refuse_constant, object_pairs_hook=unique_map
            )
        except (UnicodeDecodeError, ValueError) as exc:
            raise StateFileError(f"not JSON: {exc}") from None
        body = validated(_ControlFile, raw)
        settings = body.settings
        if settings:
            try:
                settings = SetArgs.model_validate(settings).changes()
            except ValidationError as exc:
                raise StateFileError(f"invalid settings: {validation_errors(exc)}") from None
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
