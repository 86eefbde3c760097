"""An engine around an engine: what a wrapper passes through to the engine it wraps.

The probe (``ffloop.ff.probe``) and the target (``ffloop.ff.target``) change what an engine
is told and what it returns, through the :class:`~ffloop.ff.engines.Engine` protocol only. A
wrapper sets ``engine`` and writes ``step``, ``reset`` and ``resync``; the protocol's
attributes, ``prime`` and ``update`` are the wrapped engine's. Two calls pass between
wrappers so that no part of the engine's estimate is added back twice: ``hold_out`` tells
the wrappers inside of a direction one outside holds (the target's), ``kept_out`` tells one
outside where those inside already add back the whole estimate (the slow path's modes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ffloop.ff.engines import Engine

__all__ = ["EngineWrapper"]


class _Forwarded:
    """An attribute of the wrapped engine, read and written through the wrapper."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, wrapper: EngineWrapper, owner: type | None = None) -> Any:
        return getattr(wrapper.engine, self.name)

    def __set__(self, wrapper: EngineWrapper, value: Any) -> None:
        setattr(wrapper.engine, self.name, value)


class EngineWrapper:
    """The part of the Engine protocol a wrapper passes through to ``engine``."""

    engine: Engine

    geometry = _Forwarded()
    settings = _Forwarded()
    n_pupil_px = _Forwarded()
    fov_px = _Forwarded()
    pupil = _Forwarded()
    a2 = _Forwarded()
    basis = _Forwarded()
    coefficients = _Forwarded()
    iteration = _Forwarded()
    last_strehl = _Forwarded()
    last_cutoff_px = _Forwarded()
    last_noise_sigma = _Forwarded()
    # Not the protocol's: what the daemon reads of an engine that has it (FF-GS's pupil
    # amplitude, worker_telemetry); missing on one that has not, as on the engine itself.
    amplitude_estimate = _Forwarded()

    def prime(self, applied_rad: np.ndarray) -> None:
        self.engine.prime(applied_rad)

    def update(self, **changes: Any) -> None:
        self.engine.update(**changes)

    def hold_out(self, direction: np.ndarray) -> None:
        """A wrapper outside this one holds the modal ``direction`` by itself: passed on to
        the wrappers inside that hold directions of their own (the slow path,
        :meth:`ffloop.ff.slow_stack.SlowStackedEngine.hold_out`), which then leave it alone.
        An engine has no such method: it holds nothing of its own."""
        inner = getattr(self.engine, "hold_out", None)
        if inner is not None:
            inner(direction)

    def kept_out(self) -> np.ndarray | None:
        """The projector (modes x modes) onto the directions in which the wrappers inside
        add the engine's whole estimate back each step (the slow path's), or None."""
        inner = getattr(self.engine, "kept_out", None)
        return None if inner is None else inner()

    # A wrapper whose commands add something of its own to the engine's: after a resync to
    # the applied command its next step takes that part out again (``_first``).
    _first: bool

    def _resync_adding(self, command_rad: np.ndarray | None, added: np.ndarray) -> None:
        """``resync`` of a wrapper whose commands are the engine's plus ``added``: the engine
        integrates from ``command_rad`` less ``added``, or, by default, from what was applied
        (and the next step takes the added part out of it)."""
        if command_rad is None:
            self.engine.resync()
            self._first = True
            return
        self.engine.resync(np.asarray(command_rad, dtype=float) - added)
