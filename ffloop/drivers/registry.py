"""Driver kinds by name, imported on first use.

The configuration names a driver by its kind (``kind = "dtts"``); the registry maps the kind to a
``"module:Class"`` string and imports the module only when the class is asked for. A machine
without a vendor SDK, or without the simulator modules, can therefore still use every other
driver. Modules must not import their SDK at import time either (they do it in ``open()``).
A driver class declares what it can be configured with as ``Options``
(:mod:`ffloop.drivers.options`); the configuration validates a section through it, so a kind
registered here at run time is configurable like the built-in ones.

>>> from ffloop.drivers.registry import CAMERAS
>>> CAMERAS.kinds()[:3]
('dtts', 'fits-replay', 'pvcam')
>>> camera = CAMERAS.create("fits-replay", path="cube.fits")  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import re
import threading
from collections.abc import Mapping
from typing import Any, Generic, TypeVar, cast

from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera
from ffloop.drivers.errors import DriverError, UnknownDriver
from ffloop.drivers.options import DriverOptions

__all__ = ["ACTUATORS", "CAMERAS", "Registry"]

T = TypeVar("T")

_TARGET = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


class Registry(Generic[T]):
    """A table ``kind -> "module:Class"`` with lazy, cached imports.

    Parameters
    ----------
    what : str
        ``"camera"`` or ``"actuator"``, used in messages.
    base : type
        The base class every entry must subclass.
    entries : mapping
        Initial ``kind -> "module:Class"`` table.
    """

    def __init__(self, what: str, base: type, entries: Mapping[str, str]) -> None:
        self._what = what
        self._base = base
        self._targets: dict[str, str] = {}
        self._classes: dict[str, type[T]] = {}
        self._lock = threading.Lock()
        for kind, target in entries.items():
            self.register(kind, target)

    def register(self, kind: str, target: str) -> None:
        """Add or replace ``kind``; ``target`` is ``"package.module:ClassName"``."""
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"{self._what} kind must be a non-empty string, got {kind!r}")
        if not isinstance(target, str) or not _TARGET.match(target):
            raise ValueError(f"{self._what} target must look like 'module:Class', got {target!r}")
        with self._lock:
            self._targets[kind] = target
            self._classes.pop(kind, None)

    def unregister(self, kind: str) -> None:
        """Remove ``kind`` (a plug-in's, say); unknown kinds raise :class:`UnknownDriver`."""
        self.target(kind)
        with self._lock:
            self._targets.pop(kind, None)
            self._classes.pop(kind, None)

    def kinds(self) -> tuple[str, ...]:
        """Registered kinds, sorted."""
        return tuple(sorted(self._targets))

    def target(self, kind: str) -> str:
        """The ``"module:Class"`` string of ``kind`` (nothing imported)."""
        try:
            return self._targets[kind]
        except KeyError:
            raise UnknownDriver(
                f"unknown {self._what} kind {kind!r}; known kinds: {', '.join(self.kinds())}"
            ) from None

    def get(self, kind: str) -> type[T]:
        """Import (once) and return the driver class of ``kind``."""
        target = self.target(kind)
        with self._lock:
            cached = self._classes.get(kind)
            if cached is not None:
                return cached
            loaded = _load(target, f"{self._what} kind {kind!r}")
            if not (isinstance(loaded, type) and issubclass(loaded, self._base)):
                raise DriverError(
                    f"{self._what} kind {kind!r}: {target} is not a subclass of {self._base.__name__}"
                )
            cls = cast("type[T]", loaded)
            self._classes[kind] = cls
            return cls

    def options(self, kind: str) -> type[DriverOptions]:
        """The options model the driver of ``kind`` declares (its class's ``Options``)."""
        cls = self.get(kind)
        model = getattr(cls, "Options", None)
        if not (isinstance(model, type) and issubclass(model, DriverOptions)):
            raise DriverError(
                f"{self._what} kind {kind!r}: {cls.__name__}.Options is not a DriverOptions model"
            )
        return model

    def create(self, kind: str, /, **kwargs: Any) -> T:
        """Instantiate the driver of ``kind`` with keyword arguments (not opened)."""
        return self.get(kind)(**kwargs)

    def __contains__(self, kind: object) -> bool:
        return kind in self._targets


def _load(target: str, what: str) -> Any:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise DriverError(f"{what}: module {module_name!r} is not available ({exc})") from exc
    try:
        return getattr(module, attr)
    except AttributeError:
        raise DriverError(f"{what}: module {module_name!r} has no {attr!r}") from None


CAMERAS: Registry[Camera] = Registry(
    "camera",
    Camera,
    {
        "sim-hawaii": "ffloop.drivers.sim.cameras:SimHawaiiCamera",
        "sim-coolsnap": "ffloop.drivers.sim.coolsnap:SimCoolsnapCamera",
        "dtts": "ffloop.drivers.dtts:DttsStreamCamera",
        "fits-replay": "ffloop.drivers.fits_replay:FitsReplayCamera",
        "pvcam": "ffloop.drivers.pvcam:PvcamCamera",
        "milk": "ffloop.drivers.milk:MilkCamera",
    },
)

ACTUATORS: Registry[Actuator] = Registry(
    "actuator",
    Actuator,
    {
        "slm": "ffloop.drivers.slm:SlmActuator",
        "sim-slm": "ffloop.drivers.sim.actuators:SimSlmActuator",
        "saxo": "ffloop.drivers.saxo:SaxoActuator",
        "sim-saxo": "ffloop.drivers.sim.actuators:SimSaxoActuator",
        "milk": "ffloop.drivers.milk:MilkActuator",
    },
)
