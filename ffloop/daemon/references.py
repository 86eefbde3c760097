"""F&F reference files: the applied command and the loop settings, saved and loaded.

``save-reference`` writes what the corrector holds (the applied command, radians at the F&F
resolution) together with the loop parameters and the geometry it was made with;
``load-reference`` checks the geometry matches, validates the parameters like ``set`` does and
returns them. Two formats, chosen by the file name:

``.npz``
    ``command_rad`` (float64, ``(N, N)``) and ``meta``, a JSON string (0-d unicode array, so it
    loads with ``allow_pickle=False``).
``.fits`` / ``.fit``
    The command as the primary image, the metadata as header cards: one per loop parameter
    a reference keeps (its ``card`` in ``ffloop.params``: ``GAIN``, ``LEAK``, ``EPSILON``,
    ``FILTER``, ``BASIS``, ``NSTACK``), ``CMDID``, ``NPUPIL``, ``FOVPX``, ``SAMPLING``,
    ``DATE`` (UTC), ``ORIGIN = 'ffloop'``.

Files are written atomically (``ffloop.atomicfile``).
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from pydantic import ValidationError

from ffloop.atomicfile import write_atomic
from ffloop.commands import SetArgs
from ffloop.params import REFERENCE_CARDS

__all__ = ["SETTING_KEYS", "ReferenceError", "ReferenceState", "load_reference", "save_reference"]

# The loop parameters a reference keeps: those with a FITS card.
_FITS_CARDS = REFERENCE_CARDS
SETTING_KEYS = tuple(_FITS_CARDS)
_SUFFIXES = (".npz", ".fits", ".fit")


class ReferenceError(ValueError):
    """A reference file that cannot be written or used; the message says why."""


@dataclass(frozen=True)
class ReferenceState:
    """What a reference file holds.

    Attributes
    ----------
    command_rad : numpy.ndarray
        ``(N, N)`` applied command, radians at the F&F wavelength.
    settings : dict
        Loop parameters, the keys of ``SETTING_KEYS``.
    command_id : int
        Id of the command when it was saved.
    n_pupil_px, fov_px : int
        F&F pupil and image sizes it belongs to.
    sampling_px_per_lod : float
        Image sampling it belongs to.
    saved_utc : str
        ISO 8601 time of saving.
    """

    command_rad: np.ndarray
    settings: dict[str, Any]
    command_id: int
    n_pupil_px: int
    fov_px: int
    sampling_px_per_lod: float
    saved_utc: str = ""

    def check_geometry(self, n_pupil_px: int, fov_px: int, sampling_px_per_lod: float) -> None:
        """Raise ``ReferenceError`` unless the reference was made for this geometry."""
        mine = (self.n_pupil_px, self.fov_px, round(self.sampling_px_per_lod, 6))
        theirs = (n_pupil_px, fov_px, round(sampling_px_per_lod, 6))
        if mine != theirs:
            raise ReferenceError(
                f"reference is for pupil {mine[0]} px, image {mine[1]} px at {mine[2]} px per "
                f"lambda/D; the loop runs pupil {theirs[0]} px, image {theirs[1]} px at "
                f"{theirs[2]} px per lambda/D"
            )


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ReferenceError(f"reference file must end in .npz or .fits, got {path.name!r}")
    return suffix


def _meta(state: ReferenceState) -> dict[str, Any]:
    return {
        "settings": {key: state.settings[key] for key in SETTING_KEYS},
        "command_id": state.command_id,
        "n_pupil_px": state.n_pupil_px,
        "fov_px": state.fov_px,
        "sampling_px_per_lod": state.sampling_px_per_lod,
        "saved_utc": state.saved_utc or dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }


def save_reference(path: Path, state: ReferenceState) -> Path:
    """Write ``state`` to ``path`` (format from the suffix), atomically; returns the path."""
    suffix = _suffix(path)
    meta = _meta(state)
    command = np.ascontiguousarray(state.command_rad, dtype=np.float64)

    def write(fh: BinaryIO) -> None:
        if suffix == ".npz":
            np.savez(fh, command_rad=command, meta=np.array(json.dumps(meta)))
        else:
            _fits_hdu(command, meta).writeto(fh)

    write_atomic(path, write)
    return path


def _fits_hdu(command: np.ndarray, meta: dict[str, Any]) -> Any:
    from astropy.io import fits

    hdu = fits.PrimaryHDU(command)
    header = hdu.header
    header["ORIGIN"] = ("ffloop", "F&F reference: applied command, rad")
    header["BUNIT"] = "rad"
    for key, card in _FITS_CARDS.items():
        header[card] = meta["settings"][key]
    header["CMDID"] = (meta["command_id"], "command id when saved")
    header["NPUPIL"] = (meta["n_pupil_px"], "F&F pupil size, px")
    header["FOVPX"] = (meta["fov_px"], "F&F image size, px")
    header["SAMPLING"] = (meta["sampling_px_per_lod"], "px per lambda/D")
    header["DATE"] = (meta["saved_utc"], "UTC time of saving")
    return hdu


def load_reference(path: Path) -> ReferenceState:
    """Read and validate a reference file.

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    ReferenceError
        If the file is not a usable reference (format, missing keys, bad values).
    """
    suffix = _suffix(path)
    if not path.is_file():
        raise FileNotFoundError(f"no reference file {path.name!r}")
    try:
        if suffix == ".npz":
            command, meta = _read_npz(path)
        else:
            command, meta = _read_fits(path)
    except ReferenceError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReferenceError(f"{path.name}: not a readable reference: {exc}") from exc
    if command.ndim != 2 or command.shape[0] != command.shape[1]:
        raise ReferenceError(
            f"{path.name}: command must be a square 2-D array, got {command.shape}"
        )
    if not np.isfinite(command).all():
        raise ReferenceError(f"{path.name}: command has non-finite values")
    try:
        settings = SetArgs.model_validate(meta["settings"]).changes()
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise ReferenceError(f"{path.name}: invalid settings: {problems}") from None
    missing = sorted(set(SETTING_KEYS) - set(settings))
    if missing:
        raise ReferenceError(f"{path.name}: settings lack {', '.join(missing)}")
    try:
        return ReferenceState(
            command_rad=np.ascontiguousarray(command, dtype=np.float64),
            settings=settings,
            command_id=int(meta["command_id"]),
            n_pupil_px=int(meta["n_pupil_px"]),
            fov_px=int(meta["fov_px"]),
            sampling_px_per_lod=float(meta["sampling_px_per_lod"]),
            saved_utc=str(meta.get("saved_utc", "")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ReferenceError(f"{path.name}: incomplete metadata: {exc}") from None


def _read_npz(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    with np.load(path, allow_pickle=False) as data:
        command = np.array(data["command_rad"])
        meta = json.loads(str(data["meta"]))
    if not isinstance(meta, dict) or not isinstance(meta.get("settings"), dict):
        raise ReferenceError(f"{path.name}: 'meta' is not a map with 'settings'")
    return command, meta


def _read_fits(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    from astropy.io import fits

    with fits.open(path, memmap=False) as hdul:
        hdu = hdul[0]
        if hdu.data is None:
            raise ReferenceError(f"{path.name}: the primary HDU holds no command")
        command = np.array(hdu.data, dtype=np.float64)
        header = hdu.header
        missing = [
            card
            for card in (*_FITS_CARDS.values(), "CMDID", "NPUPIL", "FOVPX", "SAMPLING")
            if card not in header
        ]
        if missing:
            raise ReferenceError(f"{path.name}: header lacks {', '.join(missing)}")
        meta = {
            "settings": {key: header[card] for key, card in _FITS_CARDS.items()},
            "command_id": header["CMDID"],
            "n_pupil_px": header["NPUPIL"],
            "fov_px": header["FOVPX"],
            "sampling_px_per_lod": header["SAMPLING"],
            "saved_utc": header.get("DATE", ""),
        }
    return command, meta
