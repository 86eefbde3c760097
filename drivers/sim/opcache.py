"""Operators of the simulated bench kept on disk between runs, as FFTW wisdom is.

The DM fit inverse and SAXO's loop operators depend on the geometry only and take about a
second of start-up to build; they are kept as ``.npz`` files in ``FFLOOP_CACHE`` (default
``~/.cache/ffloop``), named by a digest of everything they depend on. A missing, unreadable or
unwritable cache only costs the rebuild.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["cache_dir", "load_or_build"]

# Bump when what a builder computes changes: old files are then simply not found.
VERSION = 1


def cache_dir() -> Path:
    return Path(os.environ.get("FFLOOP_CACHE", Path.home() / ".cache" / "ffloop"))


def load_or_build(
    name: str, key: bytes, build: Callable[[], dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    """The arrays ``build()`` returns for ``key``, from the cache when they are there.

    ``build`` must be a pure function of ``key``. Arrays come back read-only.
    """
    digest = hashlib.sha256(b"%d:%s:" % (VERSION, name.encode()) + key).hexdigest()[:32]
    path = cache_dir() / f"sim-{name}-{digest}.npz"
    arrays: dict[str, np.ndarray] | None = None
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {k: stored[k] for k in stored.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        arrays = None
    if arrays is None:
        arrays = build()
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tmp.open("wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)  # readers never see a partial file
        except OSError:
            with contextlib.suppress(OSError):
                tmp.unlink()
    for array in arrays.values():
        array.setflags(write=False)
    return arrays
