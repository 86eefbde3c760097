"""The ffloop configuration: TOML validated by pydantic, with dotted-path overrides.

Every model forbids unknown keys, so a typo is an error that names the key. A driver section
is validated by the options model of its ``kind``'s driver, found in the driver registry.
"""

from __future__ import annotations

import tomllib
import types
import typing
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Self, Union, cast

from pydantic import (
    BaseModel,
    Field,
    PlainValidator,
    SerializeAsAny,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from ffloop.config_sections import (
    BenchConfig,
    BusConfig,
    ControlConfig,
    SimulationConfig,
    Strict,
    WebConfig,
    WorkerConfig,
    check_node_commands_stay_local,
    check_one_socket_per_endpoint,
)
from ffloop.drivers.errors import DriverError
from ffloop.drivers.options import DriverOptions, Finite
from ffloop.params import FILTER_NAMES, PARAMETERS

if TYPE_CHECKING:
    from ffloop.drivers.registry import Registry
    from ffloop.drivers.sim.shared import BenchSetup


# ---------------------------------------------------------------------- drivers
# A [camera] or [actuator] section is validated by the options model its driver declares
# (``ffloop.drivers.options``), found in the registry by ``kind``: a driver registered at run
# time is configurable like the built-in ones, and its options are written in one place.

DRIVER_ROLES = ("camera", "actuator")


def driver_registry(role: str) -> Registry[Any]:
    """The registry of ``role``'s kinds (imported on first use: the drivers' interfaces load
    numpy, which reading a configuration file does not need until a section is validated)."""
    from ffloop.drivers.registry import ACTUATORS, CAMERAS

    return CAMERAS if role == "camera" else ACTUATORS


_SECTION_MODELS: dict[tuple[str, str, type[DriverOptions]], type[DriverOptions]] = {}


def section_model(role: str, kind: str) -> type[DriverOptions]:
    """The model of a ``role`` section of ``kind``: the driver's options plus ``kind``.

    Raises
    ------
    ffloop.drivers.errors.DriverError
        ``kind`` is not registered or its driver cannot be loaded.
    """
    options = driver_registry(role).options(kind)
    key = (role, kind, options)
    model: type[DriverOptions] | None = _SECTION_MODELS.get(key)
    if model is None:
        model = cast(
            "type[DriverOptions]",
            create_model(
                options.__name__,
                __base__=options,
                __module__=options.__module__,
                kind=(Literal[kind], kind),  # type: ignore[arg-type]
            ),
        )
        _SECTION_MODELS[key] = model
    return model


def simulated_kinds(role: str) -> tuple[str, ...]:
    """The registered kinds of ``role`` that drive the simulated bench (those that load)."""
    registry = driver_registry(role)
    found = []
    for kind in registry.kinds():
        try:
            simulated = registry.options(kind).SIMULATED
        except DriverError:
            continue
        if simulated:
            found.append(kind)
    return tuple(found)


def _driver_section(role: str) -> Any:
    def validate(value: Any) -> DriverOptions:
        registry = driver_registry(role)
        if isinstance(value, DriverOptions):
            kind = getattr(value, "kind", None)
            if (
                isinstance(kind, str)
                and kind in registry
                and type(value) is section_model(role, kind)
            ):
                return value
            value = value.model_dump()  # another model's section: validated again
        if not isinstance(value, dict):
            raise PydanticCustomError(
                "section_type", "expected a table with a kind, got {got}", {"got": repr(value)}
            )
        kind = value.get("kind")
        expected = ", ".join(repr(k) for k in registry.kinds())
        if kind is None:
            raise PydanticCustomError(
                "union_tag_not_found", "kind missing", {"expected_tags": expected}
            )
        if not isinstance(kind, str) or kind not in registry:
            raise PydanticCustomError(
                "union_tag_invalid",
                "unknown kind {tag}",
                {"tag": str(kind), "expected_tags": expected},
            )
        try:
            model = section_model(role, kind)
        except DriverError as exc:
            raise PydanticCustomError(
                "driver_unavailable", "{error}", {"error": str(exc)}
            ) from None
        try:
            return model.model_validate(value)
        except ValidationError as exc:
            # The kind goes into each location, as a discriminated union puts its tag.
            raise ValidationError.from_exception_data(
                exc.title,
                [
                    {
                        "type": PydanticCustomError(e["type"], "{msg}", {"msg": e["msg"]}),
                        "loc": (kind, *e["loc"]),
                        "input": e["input"],
                    }
                    for e in exc.errors()
                ],
            ) from None

    return PlainValidator(validate)


if TYPE_CHECKING:
    # Any: the model depends on the kind (section_model); code that needs a kind's own
    # options narrows with isinstance on the driver's options class.
    CameraConfig = Any
    ActuatorConfig = Any
else:
    # SerializeAsAny: a section is written by its own model (through Any, JSON would get
    # null for inf).
    CameraConfig = Annotated[SerializeAsAny[DriverOptions], _driver_section("camera")]
    ActuatorConfig = Annotated[SerializeAsAny[DriverOptions], _driver_section("actuator")]


def _loop_parameters() -> type[Strict]:
    """The ``[ff]`` keys of the loop parameters, each field built from its declaration."""
    fields: dict[str, Any] = {
        p.name: (p.annotation(), p.field(p.default))
        for p in PARAMETERS.values()
        if p.section == "ff"
    }
    return create_model("LoopParameters", __base__=Strict, __module__=__name__, **fields)


if TYPE_CHECKING:

    class LoopParameters(Strict):
        # What the type checker sees of the fields built from ffloop.params.PARAMETERS.
        def __getattr__(self, name: str) -> Any: ...

else:
    LoopParameters = _loop_parameters()


class GSConfig(Strict):
    """``[ff.gs]``: FF-GS's own parameters (``ff.algorithm = "ff-gs"``; F&F ignores them).

    What each does: ``ffloop.ff.ffgs.GSSettings`` and docs/control.md. The bounds are the
    engine's own (``GSSettings.validate``), so a configuration that loads builds an engine.
    """

    n_gs_iterations: int = Field(2, ge=0, le=50)
    amplitude_weight: float = Field(0.1, gt=0, le=1)
    amplitude_smoothing_px: float = Field(1.0, ge=0, le=10)
    max_misfit_ratio: float = Field(1.0, gt=0, le=1)
    min_trusted_radius_lod: float = Field(1.22, ge=0, le=100)
    min_even_diversity_ratio: float = Field(0.3, ge=0, le=10)
    converged_strehl: float = Field(0.95, ge=0, le=2)
    converged_snr: float = Field(100.0, gt=0)


class FFConfig(LoopParameters):
    """The F&F engine: the loop parameters (``ffloop.params``: their ranges, defaults and
    which change at run time) and the geometry, fixed at start."""

    n_zernike: int = Field(50, ge=1, le=300)
    pupil_px: int = Field(40, ge=16, le=256)
    # What F&F assumes of the pupil: 'bench' takes the simulated bench's geometry.
    pupil: Literal["clear", "vlt", "bench"] = "bench"
    smoothing_fwhm_px: float | None = Field(None, ge=0)
    reference_offset_px: tuple[float, float] = (0.0, 0.0)
    orientation: tuple[Literal["flip_x", "flip_y", "transpose"], ...] = ()
    gs: GSConfig = Field(default_factory=GSConfig)
    # The lock-in that holds a non-flat target (ffloop.ff.target.TargetSettings): its dither
    # along the target's even direction, nm RMS at the F&F wavelength, and its gain.
    target_dither_nm: float = Field(10.0, gt=0, le=50)
    target_gain: float = Field(0.002, gt=0, le=1)
    # A non-flat target (docs/control.md): Noll index -> nm RMS (Noll-normalised Zernike,
    # RMS 1 on the full disc), plus an optional map (FITS or .npz, rad or nm; ffloop.ff.target).
    target_modes_nm: dict[Annotated[int, Field(ge=2, le=300)], Finite] = Field(default_factory=dict)
    target_file: str | None = Field(None, min_length=1)
    # A known even probe on every command, cycled in sign (ffloop.ff.probe), nm RMS at the
    # F&F wavelength; 0: off. Up to 50 nm: F&F's small-phase model holds it at 677 nm.
    probe_rms_nm: float = Field(0.0, ge=0, le=50)
    probe_patterns: Literal[1, 2] = 2  # 1: +P -P; 2: +P1 +P2 -P1 -P2
    probe_steps: int = Field(0, ge=0)  # the first N steps after each (re)start; 0: every step
    # A slow second F&F on blocks of stacked frames, in the modes the fast loop's filter
    # hides (ffloop.ff.slow_stack, docs/control.md); frames 0: off. The bounds are the
    # wrapper's own (SlowStackSettings.validate), so a configuration that loads builds it.
    slow_stack_frames: int = Field(0, ge=0, le=2000)
    slow_gain: float = Field(0.5, gt=0, le=1)
    slow_response_below: float = Field(0.1, gt=0, le=1)
    slow_filter: str = "none"  # the slow engine's focal filter, of FILTER_NAMES

    @field_validator("slow_filter")
    @classmethod
    def _slow_filter_is_a_filter(cls, value: str) -> str:
        if value not in FILTER_NAMES:
            raise ValueError(f"must be one of {', '.join(map(repr, FILTER_NAMES))}")
        return value


class Config(Strict):
    bench: BenchConfig = BenchConfig()
    camera: CameraConfig = Field(default_factory=lambda: section_model("camera", "sim-coolsnap")())
    actuator: ActuatorConfig = Field(default_factory=lambda: section_model("actuator", "sim-slm")())
    ff: FFConfig = FFConfig()
    simulation: SimulationConfig = SimulationConfig()
    bus: BusConfig = Field(default_factory=BusConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    worker: WorkerConfig = Field(default_factory=WorkerConfig)
    web: WebConfig = Field(default_factory=WebConfig)

    @model_validator(mode="before")
    @classmethod
    def _bandwidth_moved_to_the_bench(cls, data: Any) -> Any:
        # camera.bandwidth_frac (sim-hawaii) was the bench's band before bench.bandwidth_frac:
        # older files and recordings still load, and say where the key went.
        if not isinstance(data, dict) or not isinstance(data.get("camera"), dict):
            return data
        if "bandwidth_frac" not in data["camera"]:
            return data
        import warnings

        data = dict(data)
        camera = dict(data["camera"])
        value = camera.pop("bandwidth_frac")
        bench = dict(data.get("bench") or {})
        if "bandwidth_frac" in bench and bench["bandwidth_frac"] != value:
            raise ValueError(
                f"camera.bandwidth_frac = {value!r} and bench.bandwidth_frac = "
                f"{bench['bandwidth_frac']!r}: the band is the bench's, give only "
                "bench.bandwidth_frac"
            )
        bench["bandwidth_frac"] = value
        warnings.warn(
            "camera.bandwidth_frac is deprecated: the spectral band is the bench's, "
            "set bench.bandwidth_frac",
            DeprecationWarning,
            stacklevel=2,
        )
        data["camera"], data["bench"] = camera, bench
        return data

    @model_validator(mode="after")
    def _simulated_drivers_go_together(self) -> Self:
        cam_sim = self.camera.SIMULATED
        act_sim = self.actuator.SIMULATED
        if cam_sim != act_sim:
            sim, real = ("camera", "actuator") if cam_sim else ("actuator", "camera")
            allowed = simulated_kinds(real)
            raise ValueError(
                f"{sim}.kind = {getattr(self, sim).kind!r} is simulated but "
                f"{real}.kind = {getattr(self, real).kind!r} is real hardware; the simulated "
                f"bench needs both simulated ({real}.kind allowed: "
                f"{', '.join(repr(k) for k in allowed)})"
            )
        return self

    @model_validator(mode="after")
    def _one_socket_per_endpoint(self) -> Self:
        check_one_socket_per_endpoint(self.control, self.bus, self.web)
        return self

    @model_validator(mode="after")
    def _node_commands_stay_local(self) -> Self:
        check_node_commands_stay_local(self.control, self.bus)
        return self

    @property
    def simulated(self) -> bool:
        """True when the camera and the actuator are the simulated bench's."""
        return bool(self.camera.SIMULATED)

    def simulated_bench_setup(self) -> BenchSetup:
        """The plain values the simulated drivers' shared bench is built from.

        The bench, camera and actuator sections mapped onto
        :class:`~ffloop.drivers.sim.shared.BenchSetup`: ``ff_spec`` delivers what F&F works on
        (``camera.fov_px`` at ``camera.sampling_px_per_lod``, what ``ffloop simulate`` needs);
        ``camera_spec`` what the simulated camera driver reads out: for ``sim-coolsnap`` with
        ``numerical_binning = "worker"`` the native 9.6 px per lambda/D window the worker will
        bin and crop (the smallest window that holds the F&F field).

        Raises
        ------
        ValueError
            The camera or the actuator is not simulated.
        """
        from ffloop.drivers.sim.actuators import SimSaxoOptions, SimSlmOptions
        from ffloop.drivers.sim.benchspec import BenchSpec
        from ffloop.drivers.sim.cameras import SimHawaiiOptions
        from ffloop.drivers.sim.coolsnap import SimCoolsnapOptions
        from ffloop.drivers.sim.detectors import CoolSnapDetector, coolsnap_native_fov
        from ffloop.drivers.sim.shared import BenchSetup

        b, cam, act = self.bench, self.camera, self.actuator
        if not isinstance(cam, SimHawaiiOptions | SimCoolsnapOptions) or not isinstance(
            act, SimSlmOptions | SimSaxoOptions
        ):
            # ValueError, not TypeError: a configuration value, not a programming error.
            raise ValueError(
                f"the simulated bench needs simulated drivers, got camera.kind={cam.kind!r} and "
                f"actuator.kind={act.kind!r} (simulated: camera {simulated_kinds('camera')}, "
                f"actuator {simulated_kinds('actuator')})"
            )
        # Every [bench] key is a BenchSpec field of the same name (lwe_coherence_time_s is
        # its drift); None leaves the simulator's default.
        bench = {k: v for k, v in b.model_dump().items() if v is not None}
        ff_spec = BenchSpec(
            drift=bench.pop("lwe_coherence_time_s", None),
            **bench,
            detector="hawaii" if isinstance(cam, SimHawaiiOptions) else "coolsnap",
            fov_px=cam.fov_px,
            sampling_px_per_lod=cam.sampling_px_per_lod,
            corrector="slm" if isinstance(act, SimSlmOptions) else "dm",
            ff_pupil_px=self.ff.pupil_px,
            read_noise_e=cam.read_noise_e,
            frame_rate_hz=cam.frame_rate_hz,
        )
        camera_spec = ff_spec
        if isinstance(cam, SimCoolsnapOptions) and cam.numerical_binning == "worker":
            native = CoolSnapDetector.NATIVE_SAMPLING
            window = coolsnap_native_fov(cam.fov_px, native, cam.sampling_px_per_lod)
            # the zero point is given in pixels of the F&F frame: the same place on native ones
            scale = native / cam.sampling_px_per_lod
            zy, zx = ff_spec.tip_tilt_zero_point_px
            camera_spec = replace(
                ff_spec,
                fov_px=window,
                sampling_px_per_lod=native,
                tip_tilt_zero_point_px=(zy * scale, zx * scale),
            )
        return BenchSetup(
            camera_spec=camera_spec,
            ff_spec=ff_spec,
            exposure_s=1.0 / cam.frame_rate_hz if cam.exposure_s is None else cam.exposure_s,
            grey_2pi=act.grey_2pi if isinstance(act, SimSlmOptions) else None,
        )


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key and the problem."""


def _section_model(loc: tuple[Any, ...]) -> tuple[type[BaseModel] | None, list[str]]:
    """The model a location points into, and the location with union tags taken out."""
    model: type[BaseModel] | None = Config
    path: list[str] = []
    parts = list(loc)
    while parts:
        part = parts.pop(0)
        path.append(str(part))
        field = model.model_fields.get(str(part)) if model is not None else None
        if field is None:
            model = None
            continue
        annotation = field.annotation
        if model is Config and part in DRIVER_ROLES and parts:
            model = _loaded_section_model(str(part), parts.pop(0))
        elif typing.get_origin(annotation) in (Union, types.UnionType) and parts:
            parts.pop(0)  # the member of the union that failed
            model = None
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            model = annotation
        else:
            model = None
    return model, path


def _loaded_section_model(role: str, kind: Any) -> type[BaseModel] | None:
    try:
        return section_model(role, str(kind))
    except DriverError:
        return None


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] in ("union_tag_invalid", "union_tag_not_found"):
            path = _section_model(loc)[1]
            expected = e.get("ctx", {}).get("expected_tags", "")
            if e["type"] == "union_tag_not_found":
                got = "missing"
            else:
                got = f"unknown kind {e.get('ctx', {}).get('tag', '')!r}"
            lines.append(f"{'.'.join(path)}.kind: {got}; allowed: {expected}")
            continue
        key = ".".join(_section_model(loc)[1])
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
            parent = _section_model(loc[:-1])[0]
            if parent is not None:
                names = sorted(parent.model_fields, key=lambda name: name != "kind")
                msg += f"; allowed keys: {', '.join(names)}"
        elif e["type"] == "literal_error":
            msg = f"{msg} (got {e['input']!r})"
        if len(loc) >= 2 and loc[0] in ("camera", "actuator") and isinstance(loc[1], str):
            msg += f" ({loc[0]}.kind = {loc[1]!r})"
        lines.append(f"{key}: {msg}" if key else msg)
    return "; ".join(lines)


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax where it parses (numbers, bools, arrays), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` strings with dotted keys (``ff.gain=0.3``) to a raw dict."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{key}: {part!r} is not a section")
            node = child
        node[parts[-1]] = parse_value(value.strip())
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Read, override and validate a configuration; raises :class:`ConfigError`."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"configuration file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return config_from_data(data, overrides)


_ABSENT = object()


def _refuse_coercions(raw: Any, value: Any, key: str = "") -> None:
    """Strict types, as TOML writes them: a string is never taken for a number or a boolean,
    a number never for a boolean nor the reverse, a float never for an integer (an integer
    for a float, an array for a tuple are fine). ``raw`` is the data as given, ``value`` what pydantic made
    of it; keys a validator moved are not followed."""
    if isinstance(raw, dict):
        for name, item in raw.items():
            if isinstance(value, dict):
                child = value.get(name, _ABSENT)
            else:
                child = getattr(value, str(name), _ABSENT)
            if child is not _ABSENT:
                _refuse_coercions(item, child, f"{key}.{name}" if key else str(name))
    elif isinstance(raw, list) and isinstance(value, list | tuple) and len(raw) == len(value):
        for item, child in zip(raw, value, strict=True):
            _refuse_coercions(item, child, key)
    elif isinstance(raw, str) and not isinstance(value, str):
        raise ConfigError(f"{key}: expected a {_kind(value)}, got the string {raw!r}")
    elif isinstance(value, bool) != isinstance(raw, bool):
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {raw!r}")
        raise ConfigError(f"{key}: expected a {_kind(value)}, got {str(raw).lower()}")
    elif type(value) is int and isinstance(raw, float):
        raise ConfigError(f"{key}: expected an integer, got {raw!r}")


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean (true or false)"
    if isinstance(value, int | float):
        return "number"
    return type(value).__name__


def config_from_data(data: dict[str, Any], overrides: list[str] | None = None) -> Config:
    """Override and validate configuration data already parsed (a recording's TOML or JSON)."""
    apply_overrides(data, overrides or [])
    try:
        cfg = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc)) from None
    # Not pydantic's strict mode: it refuses a TOML array for a tuple field.
    _refuse_coercions(data, cfg)
    return cfg
