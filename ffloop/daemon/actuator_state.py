"""The actuator node's state file: the last command an actuator applied (``.npz``).

Written by :class:`ffloop.daemon.state.PeriodicWriter` off the hot path, restored by the
actuator node at start through the driver's checked ``apply``; see ``docs/state.md``.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import time
import zipfile
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ffloop.bus import unique_map
from ffloop.daemon.state import VERSION, StateFileError, refuse_constant, utc_now, validated

__all__ = ["ACTUATOR_FORMAT", "MAX_COMMAND_ID", "MIN_COMMAND_ID", "ActuatorState"]

ACTUATOR_FORMAT = "ffloop-actuator-state"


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
            "saved_utc": self.saved_utc or utc_now(),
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
                    str(meta_text), parse_constant=refuse_constant, object_pairs_hook=unique_map
                )
        except StateFileError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise StateFileError(f"not a readable .npz state file: {exc}") from None
        meta = validated(_ActuatorMeta, raw)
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
