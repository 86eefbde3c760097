"""Operators of the simulated bench kept on disk between runs, as FFTW wisdom is.

The DM fit inverse and SAXO's loop operators depend on the geometry only and are slow to
build at start-up; they are kept in ``FFLOOP_CACHE`` (default ``~/.cache/ffloop``), one
directory of ``.npy`` files per operator set, named by a digest of everything they depend
on, and memory-mapped when loaded: a start-up reads only the pages it uses (copying them out
of ``.npz`` files was a large part of the start-up, docs/performance.md). A missing, unreadable or
unwritable cache only costs the rebuild.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ffloop.atomicfile import replace_dir_atomic

__all__ = ["cache_dir", "load_or_build"]

# Bump when what a builder computes, or how it is stored, changes: old entries are then
# simply not found. 2: a directory of memory-mapped .npy files (1: one .npz).
VERSION = 2


def cache_dir() -> Path:
    return Path(os.environ.get("FFLOOP_CACHE", Path.home() / ".cache" / "ffloop"))


def load_or_build(
    name: str, key: bytes, build: Callable[[], dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    """The arrays ``build()`` returns for ``key``, from the cache when they are there.

    ``build`` must be a pure function of ``key``. Arrays come back read-only.
    """
    digest = hashlib.sha256(b"%d:%s:" % (VERSION, name.encode()) + key).hexdigest()[:32]
    path = cache_dir() / f"sim-{name}-{digest}"
    arrays = _load(path)
    if arrays is None:
        arrays = build()
        _store(path, arrays)
    for array in arrays.values():
        array.setflags(write=False)
    return arrays


def _load(path: Path) -> dict[str, np.ndarray] | None:
    try:
        names = [entry for entry in os.listdir(path) if entry.endswith(".npy")]
        if not names:
            return None
        # plain ndarrays over the mappings (np.memmap's subclass would follow into results)
        return {
            entry[: -len(".npy")]: np.asarray(
                np.load(path / entry, mmap_mode="r", allow_pickle=False)
            )
            for entry in names
        }
    except (OSError, ValueError, EOFError):
        return None  # absent, unreadable, truncated: rebuilt


def _store(path: Path, arrays: dict[str, np.ndarray]) -> None:
    def fill(directory: Path) -> None:
        for name, array in arrays.items():
            np.save(directory / f"{name}.npy", array, allow_pickle=False)

    # An unwritable cache (a full disk, a read-only home) only costs the next start the build.
    # Readers never see a partial entry, and synced, none survives a power cut half-written
    # (it would load as a wrong operator). What was there could not be read (or another
    # process just stored the same): replaced.
    with contextlib.suppress(OSError):
        replace_dir_atomic(path, fill)
