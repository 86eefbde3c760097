"""Driver options: declared by the driver, validated by the configuration through the registry."""

from __future__ import annotations

import inspect
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import Field

from ffloop.config import ConfigError, load_config
from ffloop.drivers.camera import Camera, FrameMeta
from ffloop.drivers.factory import build_camera
from ffloop.drivers.options import CameraOptions
from ffloop.drivers.registry import ACTUATORS, CAMERAS, Registry

# What the factory gives a driver besides its options.
SUPPLIED = {"n_pupil", "bench", "context"}
DRIVERS = [(CAMERAS, kind) for kind in CAMERAS.kinds()] + [
    (ACTUATORS, kind) for kind in ACTUATORS.kinds()
]


def constructor_keywords(cls: type) -> dict[str, inspect.Parameter]:
    """The keyword parameters a driver's constructor takes, following ``**kwargs`` to its bases."""
    found: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None:
            continue
        parameters = list(inspect.signature(init).parameters.values())[1:]
        for p in parameters:
            if p.kind is not inspect.Parameter.VAR_KEYWORD:
                found.setdefault(p.name, p)
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            break
    return found


@pytest.mark.parametrize(("registry", "kind"), DRIVERS, ids=[f"{r._what}-{k}" for r, k in DRIVERS])
def test_every_option_reaches_the_constructor_with_the_constructors_default(
    registry: Registry[Any], kind: str
) -> None:
    """A driver built from a configuration and one built in code behave the same: each option
    is a constructor keyword, and where both give a default it is the same one."""
    cls, options = registry.get(kind), registry.options(kind)
    keywords = constructor_keywords(cls)
    passed = set(options.model_fields) - set(options.BENCH_FIELDS)
    assert passed == set(keywords) - SUPPLIED, "options and constructor keywords differ"
    for name in sorted(passed):
        field = options.model_fields[name]
        default = keywords[name].default
        if field.is_required() or default is inspect.Parameter.empty:
            continue
        if isinstance(default, bytes):
            default = default.decode()  # a ZeroMQ topic: TOML writes it as a string
        elif isinstance(default, tuple):
            default = list(default)  # TOML has arrays only
        option_default = field.get_default(call_default_factory=True)
        if isinstance(option_default, tuple):
            option_default = list(option_default)
        assert option_default == default, (
            f"{kind}: {name} defaults to {option_default!r} in {options.__name__} but to "
            f"{default!r} in {cls.__name__}"
        )


class TinyOptions(CameraOptions):
    exposure_ms: float = Field(2.0, gt=0)


class TinyCamera(Camera):
    """A plug-in camera, registered at run time: frames of one value."""

    Options = TinyOptions

    def __init__(self, *, exposure_ms: float = 2.0, **common: Any) -> None:
        super().__init__(**common)
        self.exposure_ms = exposure_ms

    shape = property(lambda self: (8, 8))
    dtype = property(lambda self: np.dtype("<u2"))
    max_rate_hz = property(lambda self: 100.0)

    def _open_hw(self) -> None:
        pass  # no device

    def _close_hw(self) -> None:
        pass  # no device

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        out[...] = 1
        return FrameMeta(frame_number=0, timestamp_ns=0, exposure_s=self._get_exposure_s())

    def _get_exposure_s(self) -> float:
        return self.exposure_ms * 1e-3


@pytest.fixture
def tiny_camera() -> Iterator[str]:
    CAMERAS.register("tiny", f"{__name__}:TinyCamera")
    yield "tiny"
    CAMERAS.unregister("tiny")


def tiny_config(tmp_path: Path, camera: str) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(
        f'[camera]\nkind = "tiny"\n{camera}\n[actuator]\nkind = "slm"\nsink_dir = "{tmp_path}"\n'
    )
    return path


def test_a_driver_registered_at_run_time_is_configured_from_toml(
    tiny_camera: str, tmp_path: Path
) -> None:
    cfg = load_config(tiny_config(tmp_path, "exposure_ms = 5.0\nwavelength_nm = 1600.0"))
    assert (cfg.camera.kind, cfg.camera.exposure_ms) == ("tiny", 5.0)
    assert not cfg.simulated
    camera = build_camera(cfg)
    assert isinstance(camera, TinyCamera)
    assert camera.exposure_ms == 5.0 and camera.wavelength_nm == 1600.0


def test_a_misspelt_option_of_a_plug_in_names_the_key_and_the_allowed_keys(
    tiny_camera: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(tiny_config(tmp_path, "exposure_msec = 5.0"))
    message = str(info.value)
    assert message.startswith("camera.exposure_msec: unknown key; allowed keys: kind, ")
    assert "exposure_ms" in message.split("allowed keys:")[1]
    assert message.endswith("(camera.kind = 'tiny')")
    with pytest.raises(ConfigError, match=r"^camera\.exposure_ms: Input should be greater than 0"):
        load_config(tiny_config(tmp_path, "exposure_ms = -1.0"))


def test_an_unregistered_plug_in_is_an_unknown_kind(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"camera\.kind: unknown kind 'tiny'; allowed: 'dtts'"):
        load_config(tiny_config(tmp_path, ""))


def test_a_plug_in_whose_module_is_missing_names_the_key(tmp_path: Path) -> None:
    CAMERAS.register("tiny", "no_such_vendor_module:Camera")
    try:
        with pytest.raises(ConfigError, match=r"^camera: camera kind 'tiny': module 'no_such"):
            load_config(tiny_config(tmp_path, ""))
    finally:
        CAMERAS.unregister("tiny")
