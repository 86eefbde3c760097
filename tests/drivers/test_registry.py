"""Driver registry: names, lazy imports, errors; and the exception hierarchy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ffloop.drivers import errors
from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera
from ffloop.drivers.dtts import DttsStreamCamera
from ffloop.drivers.fits_replay import FitsReplayCamera
from ffloop.drivers.registry import ACTUATORS, CAMERAS, Registry
from ffloop.drivers.saxo import SaxoActuator
from ffloop.drivers.slm import SlmActuator


def test_every_kind_is_registered() -> None:
    assert CAMERAS.kinds() == ("dtts", "fits-replay", "milk", "pvcam", "sim-coolsnap", "sim-hawaii")
    assert ACTUATORS.kinds() == ("milk", "saxo", "sim-saxo", "sim-slm", "slm")
    assert CAMERAS.target("sim-hawaii") == "ffloop.drivers.sim.cameras:SimHawaiiCamera"
    assert CAMERAS.target("sim-coolsnap") == "ffloop.drivers.sim.coolsnap:SimCoolsnapCamera"
    assert ACTUATORS.target("sim-slm") == "ffloop.drivers.sim.actuators:SimSlmActuator"
    assert ACTUATORS.target("sim-saxo") == "ffloop.drivers.sim.actuators:SimSaxoActuator"
    assert "dtts" in CAMERAS and "slm" not in CAMERAS


def test_the_registry_imports_nothing_until_asked() -> None:
    code = (
        "import sys\n"
        "import ffloop.drivers.registry as r\n"
        "lazy = ['ffloop.drivers.sim.cameras', 'ffloop.drivers.sim.coolsnap', 'ffloop.drivers.sim.actuators', 'ffloop.drivers.dtts',\n"
        "        'ffloop.drivers.fits_replay', 'ffloop.drivers.pvcam', 'ffloop.drivers.slm', 'ffloop.drivers.saxo',\n"
        "        'pyvcam', 'pygame']\n"
        "loaded = [m for m in lazy if m in sys.modules]\n"
        "assert not loaded, loaded\n"
        "r.CAMERAS.get('dtts')\n"
        "assert 'ffloop.drivers.dtts' in sys.modules and 'ffloop.drivers.pvcam' not in sys.modules\n"
        "r.CAMERAS.get('pvcam')\n"
        "assert 'pyvcam' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_classes_resolve_and_are_cached() -> None:
    assert CAMERAS.get("dtts") is DttsStreamCamera
    assert CAMERAS.get("dtts") is CAMERAS.get("dtts")
    assert CAMERAS.get("fits-replay") is FitsReplayCamera
    assert ACTUATORS.get("slm") is SlmActuator
    assert ACTUATORS.get("saxo") is SaxoActuator
    assert issubclass(CAMERAS.get("pvcam"), Camera)


def test_create_builds_an_unopened_driver(tmp_path: Path) -> None:
    path = tmp_path / "c.fits"
    fits.PrimaryHDU(np.zeros((2, 4, 4), dtype=np.float32)).writeto(path)
    camera = CAMERAS.create("fits-replay", path=path, sampling_px_per_lod=3.5, wavelength_nm=1.0)
    assert isinstance(camera, FitsReplayCamera) and not camera.is_open


def test_unknown_kinds_list_the_known_ones() -> None:
    with pytest.raises(errors.UnknownDriver, match="known kinds: dtts, fits-replay") as info:
        CAMERAS.get("dtts2")
    assert isinstance(info.value, LookupError)
    with pytest.raises(errors.UnknownDriver):
        ACTUATORS.create("deformable-mirror")


def test_broken_entries_fail_clearly() -> None:
    registry: Registry[Camera] = Registry(
        "camera",
        Camera,
        {
            "missing-module": "ffloop.drivers.no_such_module:Camera",
            "missing-class": "ffloop.drivers.dtts:NoSuchCamera",
            "not-a-camera": "ffloop.drivers.slm:SlmActuator",
        },
    )
    with pytest.raises(errors.DriverError, match="no_such_module"):
        registry.get("missing-module")
    with pytest.raises(errors.DriverError, match="NoSuchCamera"):
        registry.get("missing-class")
    with pytest.raises(errors.DriverError, match="is not a subclass of Camera"):
        registry.get("not-a-camera")
    for bad in ("ffloop.drivers.dtts", "ffloop.drivers.dtts:", ":Camera", "drivers dtts:X"):
        with pytest.raises(ValueError):
            registry.register("x", bad)
    registry.register("dtts", "ffloop.drivers.dtts:DttsStreamCamera")
    assert registry.get("dtts") is DttsStreamCamera


def test_actuator_registry_checks_the_base_class() -> None:
    registry: Registry[Actuator] = Registry(
        "actuator", Actuator, {"dtts": "ffloop.drivers.dtts:DttsStreamCamera"}
    )
    with pytest.raises(errors.DriverError, match="is not a subclass of Actuator"):
        registry.get("dtts")


def test_exception_hierarchy() -> None:
    assert issubclass(errors.FrameTimeout, errors.CameraError)
    assert issubclass(errors.FrameTimeout, TimeoutError)
    assert issubclass(errors.EndOfData, errors.CameraError)
    assert not issubclass(errors.EndOfData, errors.FrameTimeout)
    assert issubclass(errors.CommandRejected, errors.ActuatorError)
    assert issubclass(errors.CommandRejected, ValueError)
    assert issubclass(errors.MissingExtra, ImportError)
    for name in errors.__all__:
        assert issubclass(getattr(errors, name), errors.DriverError)
