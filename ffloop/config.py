"""The ffloop configuration: TOML validated by pydantic, with dotted-path overrides.

Every model forbids unknown keys, so a typo is an error that names the key. Driver
sections are discriminated unions on ``kind``.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Self, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from ffloop.endpoints import is_loopback_endpoint, is_loopback_host
from ffloop.ff.engines import ALGORITHMS

if TYPE_CHECKING:
    from ffloop.drivers.sim.shared import BenchSetup


# A camera's read-out window: (x, y, width, height) in unbinned sensor pixels.
SensorRoi = tuple[
    Annotated[int, Field(ge=0)],
    Annotated[int, Field(ge=0)],
    Annotated[int, Field(ge=1)],
    Annotated[int, Field(ge=1)],
]
Binning = tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]  # (x, y) pixels


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


Finite = Annotated[float, Field(allow_inf_nan=False)]


class BenchConfig(Strict):
    """The simulated optical bench (used by the ``sim-*`` drivers and ``ffloop simulate``).

    Each key and its unit is in ``docs/bench.md``; ``ffloop.drivers.sim.bench.BenchSpec`` is what
    they become.
    """

    wavelength_nm: float = Field(677.0, gt=0)
    pupil: Literal["clear", "vlt"] = "clear"
    pupil_px: int = Field(273, ge=32, le=1024)
    pupil_rotation_deg: Finite = 0.0
    pupil_rotation_rate_deg_s: Finite = 0.0  # field tracking: the pupil turns with the clock
    apodiser: Literal["none", "weak-on-axis", "off-axis", "aplc"] = "none"
    bandwidth_frac: float = Field(0.0, ge=0, le=0.2)  # full fractional band (DTTS: 0.03)
    lwe_pv_nm: float = Field(0.0, ge=0)
    lwe_pattern: Literal["random", "paper", "extreme"] = "paper"
    low_order_rms_nm: float = Field(0.0, ge=0)
    ncpe_rms_nm: float = Field(0.0, ge=0)
    lwe_coherence_time_s: float | None = Field(None, gt=0)
    xao_halo_rms_nm: float = Field(0.0, ge=0)
    snr: float = Field(1000.0, gt=0)
    seed: int = 1
    actuator_gain_error_rms: float = Field(0.0, ge=0, le=0.5)  # DM only
    actuator_shift_px: tuple[Finite, Finite] = (0.0, 0.0)  # (y, x), F&F pixels
    actuator_rotation_deg: Finite = 0.0
    actuator_magnification: float = Field(1.0, ge=0.5, le=2.0)
    slm_lut_gain: float = Field(1.0, gt=0, le=2.0)  # SLM only
    tip_tilt_loop: bool = False
    # None: the simulator's defaults (ffloop.drivers.sim.bench.BenchSpec); they need the loop
    tip_tilt_loop_gain: float | None = Field(None, gt=0, le=1)
    tip_tilt_zero_point_px: tuple[Finite, Finite] | None = None  # (y, x), F&F frame pixels
    tip_tilt_jitter_lod: float = Field(0.0, ge=0, le=10)  # per axis, per frame

    @model_validator(mode="after")
    def _loop_settings_need_the_loop(self) -> Self:
        names = ("tip_tilt_loop_gain", "tip_tilt_zero_point_px")
        given = [name for name in names if getattr(self, name) is not None]
        if given and not self.tip_tilt_loop:
            raise ValueError(
                f"{', '.join(sorted(given))} set but tip_tilt_loop = false: set "
                "tip_tilt_loop = true for the bench's tip-tilt loop"
            )
        return self


# ---------------------------------------------------------------------- drivers
# Each driver section is a model with exactly the options its driver's constructor takes (the
# factory ``ffloop.drivers.factory`` passes them through), plus ``kind``. Options the driver gets from
# elsewhere are not repeated: the F&F resolution (``n_pupil``) is ``ff.pupil_px``, and the
# simulated drivers get the shared bench. The ``sim-*`` camera fields listed in ``BENCH_FIELDS``
# shape the simulated bench's detector rather than the driver.

SIMULATED_CAMERAS = ("sim-hawaii", "sim-coolsnap")
SIMULATED_ACTUATORS = ("sim-slm", "sim-saxo")
INF = float("inf")
PixelYX = tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]]
LimitPolicy = Literal["clip", "refuse"]


class DriverConfig(Strict):
    """A driver section: ``kind`` plus the driver's constructor options."""

    BENCH_FIELDS: ClassVar[tuple[str, ...]] = ()

    def driver_options(self) -> dict[str, Any]:
        """Keyword arguments for the driver's constructor."""
        skip = {"kind", *self.BENCH_FIELDS}
        return {name: getattr(self, name) for name in type(self).model_fields if name not in skip}


class SimCameraFaults(DriverConfig):
    """Fault knobs of the simulated cameras (``ffloop.drivers.sim.cameras``)."""

    stall_after_frames: int | None = Field(None, ge=0)
    stall_s: float | None = Field(None, gt=0)  # None: the stall lasts until changed at run time
    nan_pixels: list[PixelYX] = []
    saturated_pixels: list[PixelYX] = []
    error_every_n_frames: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _exposure_fits_a_frame(self) -> Self:
        exposure = getattr(self, "exposure_s", None)
        rate = self.frame_rate_hz  # type: ignore[attr-defined]
        if exposure is not None and exposure * rate > 1.0 + 1e-9:
            raise ValueError(
                f"exposure_s={exposure} is longer than a frame at frame_rate_hz={rate}"
            )
        return self


class SimHawaiiCameraConfig(SimCameraFaults):
    """``sim-hawaii``: the SPHERE DTTS (Hawaii-I), simulated."""

    BENCH_FIELDS = ("fov_px", "sampling_px_per_lod", "frame_rate_hz", "read_noise_e")
    kind: Literal["sim-hawaii"] = "sim-hawaii"
    fov_px: int = Field(32, ge=8, le=512)
    sampling_px_per_lod: float = Field(3.5, gt=1.0, le=20.0)
    # up to 4 kHz, beyond the real DTTS (1 kHz, ffloop/drivers/dtts.py), to measure the loop's margin
    frame_rate_hz: float = Field(100.0, ge=1.0, le=4000.0)  # nominal: bench clock, exposure
    read_noise_e: float | None = Field(None, ge=0)
    exposure_s: float | None = Field(None, ge=2.5e-4, le=1.0)  # None: 1 / frame_rate_hz


class SimCoolsnapCameraConfig(SimCameraFaults):
    """``sim-coolsnap``: the MITHIC CoolSnap HQ2, simulated.

    ``fov_px`` and ``sampling_px_per_lod`` are the F&F frame (32 px at 3.3 on MITHIC);
    ``numerical_binning`` says who bins the native 9.6 px per lambda/D to it: the simulated
    camera (``"camera"``) or the worker (``"worker"``: the camera delivers the CCD's own pixels,
    the ``roi`` (default the full frame) with on-chip ``binning``).
    """

    BENCH_FIELDS = ("fov_px", "sampling_px_per_lod", "frame_rate_hz", "read_noise_e")
    kind: Literal["sim-coolsnap"] = "sim-coolsnap"
    fov_px: int = Field(32, ge=8, le=512)
    sampling_px_per_lod: float = Field(3.3, gt=1.0, le=9.6)
    frame_rate_hz: float = Field(10.0, gt=0, le=100)
    read_noise_e: float | None = Field(None, ge=0)
    numerical_binning: Literal["camera", "worker"] = "camera"
    exposure_s: float = Field(1e-3, ge=1e-5, le=60.0)
    roi: SensorRoi | None = None
    binning: Binning = (1, 1)
    psf_xy_px: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]] | None = None

    @model_validator(mode="after")
    def _sensor_options_need_native_frames(self) -> Self:
        if self.numerical_binning == "camera":
            used = [k for k in ("roi", "psf_xy_px") if getattr(self, k) is not None]
            if self.binning != (1, 1):
                used.append("binning")
            if used:
                raise ValueError(
                    f"{', '.join(used)} need numerical_binning = 'worker' (allowed: "
                    "'camera', 'worker'); with 'camera' the frames are binned numerically"
                )
        return self


class DttsCameraConfig(DriverConfig):
    """``dtts``: real DTTS frames from the instrument gateway's ZeroMQ stream."""

    kind: Literal["dtts"] = "dtts"
    endpoint: str = Field(pattern=r"^[a-z]+://.+")
    shape: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] = (32, 32)
    dtype: str = "<u2"
    sampling_px_per_lod: float = Field(3.5, gt=0)
    wavelength_nm: float = Field(1536.0, gt=0)
    nominal_exposure_s: float = Field(1e-3, gt=0)
    max_rate_hz: float = Field(1000.0, gt=0)
    saturation_level: float | None = None
    rcvhwm: int = Field(64, ge=1)
    topic: str = Field("dtts.frame", min_length=1)
    log_interval_s: float = Field(10.0, gt=0)

    def driver_options(self) -> dict[str, Any]:
        options = super().driver_options()
        options["topic"] = self.topic.encode()
        return options


class FitsReplayCameraConfig(DriverConfig):
    """``fits-replay``: a recorded FITS cube replayed at a chosen rate."""

    kind: Literal["fits-replay"] = "fits-replay"
    path: str = Field(min_length=1)
    hdu: int | str | None = None
    loop: bool = False
    drop_late: bool = False
    sampling_px_per_lod: float | None = Field(None, gt=0)
    wavelength_nm: float | None = Field(None, gt=0)
    exposure_s: float | None = Field(None, gt=0)
    saturation_level: float | None = None
    max_rate_hz: float = Field(10_000.0, gt=0)
    memmap: bool = True


class PvcamCameraConfig(DriverConfig):
    """``pvcam``: the CoolSnap HQ2 through Photometrics PVCAM (extra ``pvcam``)."""

    kind: Literal["pvcam"] = "pvcam"
    camera_name: str | None = None
    sampling_px_per_lod: float = Field(9.6, gt=0)  # unbinned pixels
    wavelength_nm: float = Field(677.0, gt=0)
    exposure_s: float = Field(1e-3, gt=0)
    roi: SensorRoi | None = None
    binning: Binning = (1, 1)
    buffer_frame_count: int = Field(16, ge=2)
    max_rate_hz: float = Field(30.0, gt=0)
    saturation_level: float | None = None
    readout_port: int | None = None
    gain: int | None = None
    clear_mode: str | int | None = None


MilkStreamName = Annotated[str, Field(pattern=r"^[^/\x00]{1,79}$")]


class MilkCameraConfig(DriverConfig):
    """``milk``: frames from a CACAO / milk shared-memory stream (``docs/milk.md``)."""

    kind: Literal["milk"] = "milk"
    stream: MilkStreamName
    shm_dir: str | None = None  # None: $MILK_SHM_DIR, /milk/shm, /tmp (as ImageStreamIO)
    shape: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] | None = None
    sampling_px_per_lod: float = Field(gt=0)
    wavelength_nm: float = Field(gt=0)
    exposure_s: float = Field(1e-3, gt=0)
    max_rate_hz: float = Field(10_000.0, gt=0)
    saturation_level: float | None = None
    wake: Literal["semaphore", "poll"] = "semaphore"
    semaphore_index: int | None = Field(None, ge=0, le=65535)
    poll_interval_s: float = Field(1e-4, gt=0, le=1)


CameraConfig = Annotated[
    SimHawaiiCameraConfig
    | SimCoolsnapCameraConfig
    | DttsCameraConfig
    | FitsReplayCameraConfig
    | PvcamCameraConfig
    | MilkCameraConfig,
    Field(discriminator="kind"),
]


class ActuatorLimits(DriverConfig):
    """Limits every actuator takes (``ffloop.drivers.actuator.Actuator``)."""

    stroke_rad: float = Field(gt=0)
    max_step_rad: float = Field(INF, gt=0)
    limit_policy: LimitPolicy = "clip"
    settle_time_s: float = Field(ge=0)


class SimActuatorFaults(ActuatorLimits):
    """Slow settling and failures of the simulated actuators (``ffloop.drivers.sim.actuators``)."""

    block_until_settled: bool = False
    fail_every_n: int | None = Field(None, ge=1)
    fail_after_n: int | None = Field(None, ge=0)


class SlmRegistration(Strict):
    """Where the F&F pupil sits on the SLM panel and how phase becomes grey levels."""

    panel_shape: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] = (1024, 1272)
    pupil_center_xy_px: tuple[float, float] | None = None
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    interpolation_order: Literal[1, 3] = 1
    flat_path: str | None = None
    flat_units: Literal["rad", "grey"] = "rad"
    grey_2pi: int = Field(213, ge=2, le=256)


class SlmActuatorConfig(SlmRegistration, ActuatorLimits):
    """``slm``: the Hamamatsu LCOS-SLM, on its display output or a file sink."""

    kind: Literal["slm"] = "slm"
    stroke_rad: float = Field(4.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.1, ge=0)
    pupil_diameter_px: float = Field(273.0, gt=0)
    lut_path: str | None = None
    sink: Literal["file", "display"] = "file"
    sink_dir: str | None = None
    file_format: Literal["png", "npy", "fits"] = "png"
    basename: str = Field("slm", pattern=r"^[^/]+$")
    history: bool = False
    display_index: int = Field(1, ge=0)

    @model_validator(mode="after")
    def _file_sink_needs_a_directory(self) -> Self:
        if self.sink == "file" and self.sink_dir is None:
            raise ValueError("sink = 'file' needs sink_dir (or sink = 'display')")
        return self


class SimSlmActuatorConfig(SlmRegistration, SimActuatorFaults):
    """``sim-slm``: the LCOS-SLM, simulated (the same mapping, applied to the bench)."""

    kind: Literal["sim-slm"] = "sim-slm"
    stroke_rad: float = Field(4.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.1, ge=0)
    pupil_diameter_px: float | None = Field(None, gt=0)  # None: the bench's beam (bench.pupil_px)


class ShackHartmannOptions(Strict):
    """The SAXO Shack-Hartmann geometry (``ffloop.drivers.saxo.ShackHartmannModel``)."""

    n_subap: int = Field(40, ge=1)
    telescope_diameter_m: float = Field(8.0, gt=0)
    obscuration: float = Field(0.14, ge=0, lt=1)
    illumination_threshold: float = Field(0.5, gt=0, le=1)
    valid_mask_path: str | None = None
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    max_slope_px: float = Field(INF, gt=0)


class SaxoActuatorConfig(ShackHartmannOptions, ActuatorLimits):
    """``saxo``: reference-slope offsets to the SAXO RTC gateway or FITS files."""

    kind: Literal["saxo"] = "saxo"
    stroke_rad: float = Field(2.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.5, ge=0)
    sink: Literal["req", "push", "file"] = "req"
    endpoint: str | None = Field(None, pattern=r"^[a-z]+://.+")
    request_timeout_s: float = Field(2.0, gt=0)
    sink_dir: str | None = None
    basename: str = Field("saxo_refslopes", pattern=r"^[^/]+$")
    history: bool = False
    wavelength_nm: float = Field(1536.0, gt=0)
    pixel_scale_arcsec_per_px: float = Field(gt=0)
    rcond: float = Field(1e-9, gt=0)

    @model_validator(mode="after")
    def _sink_needs_a_target(self) -> Self:
        if self.sink in ("req", "push") and self.endpoint is None:
            raise ValueError(f"sink = {self.sink!r} needs endpoint (e.g. 'tcp://saxo-gw:5571')")
        if self.sink == "file" and self.sink_dir is None:
            raise ValueError("sink = 'file' needs sink_dir")
        return self


class SimSaxoActuatorConfig(ShackHartmannOptions, SimActuatorFaults):
    """``sim-saxo``: SAXO offsets, simulated: an AO loop around a 41x41 DM on the bench."""

    kind: Literal["sim-saxo"] = "sim-saxo"
    stroke_rad: float = Field(2.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.02, ge=0)
    wavelength_nm: float | None = Field(None, gt=0)  # None: the bench's
    pixel_scale_arcsec_per_px: float = Field(0.4, gt=0)
    smoothness: float = Field(1e-3, ge=0)
    regularisation: float = Field(1e-6, gt=0)
    stuck_actuators: list[
        tuple[Annotated[int, Field(ge=0, le=40)], Annotated[int, Field(ge=0, le=40)], float]
    ] = []
    actuator_stroke_rad: float | None = Field(None, gt=0)


class MilkActuatorConfig(ActuatorLimits):
    """``milk``: commands written to a CACAO DM channel stream (``docs/milk.md``)."""

    kind: Literal["milk"] = "milk"
    stream: MilkStreamName
    shm_dir: str | None = None
    wavelength_nm: float = Field(gt=0)
    wavefront_nm_per_unit: float = Field(gt=0)  # 2000: a channel in um of DM surface
    pupil_diameter_act: float = Field(gt=0)
    pupil_center_xy_act: tuple[float, float] | None = None  # None: the actuator grid's centre
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    settle_time_s: float = Field(1e-3, ge=0)


ActuatorConfig = Annotated[
    SlmActuatorConfig
    | SimSlmActuatorConfig
    | SaxoActuatorConfig
    | SimSaxoActuatorConfig
    | MilkActuatorConfig,
    Field(discriminator="kind"),
]


@dataclass(frozen=True)
class LoopBound:
    """The range of a loop parameter that can change at run time, and why."""

    low: float
    high: float
    reason: str

    def field(self, default: Any, name: str) -> Any:
        """A pydantic field of this range (``default`` None: optional, as in ``set``)."""
        return Field(default, ge=self.low, le=self.high, description=self.describe(name))

    def describe(self, name: str) -> str:
        return f"{self.low:g} <= {name} <= {self.high:g}"


# The one statement of these ranges: [ff], the `set` command (ffloop.commands.SetArgs) and the
# state loader (which validates saved settings as a `set`) take them from here.
LOOP_BOUNDS: dict[str, LoopBound] = {
    "gain": LoopBound(
        1e-3,
        1.0,
        "F&F estimates the whole residual (1); below 1e-3 a step corrects less than "
        "the noise of one estimate and the loop is an open loop that pretends",
    ),
    "leak": LoopBound(
        0.0,
        0.5,
        "a leak forgets that share of the correction at each step; beyond half the "
        "loop cannot hold a correction at all",
    ),
    "epsilon": LoopBound(
        1e-6,
        1.0,
        "regularises y = a p / (2 a^2 + epsilon) where a (peak 1) vanishes; the paper "
        "sets it ten times the image noise floor. Below 1e-6 (the noise of no camera, near "
        "float32 resolution) it no longer regularises and the loop diverges; at 1 it halves "
        "the even estimate at the PSF core",
    ),
    "n_stack": LoopBound(
        1,
        100,
        "frames summed per step: 100 gains the SNR tenfold and is already 10 s per step "
        "at 10 Hz; more holds the loop for longer than the low wind effect lasts",
    ),
    "frame_rate_hz": LoopBound(
        0.1,
        100_000.0,
        "slower than one frame in 10 s a stall (worker.stall_timeout_s) cannot "
        "be told from a frame; faster than 100 kHz no camera F&F runs on delivers",
    ),
}


class FFConfig(Strict):
    """The F&F engine (geometry fixed at start; the rest can change at run time)."""

    algorithm: Literal[ALGORITHMS] = "ff"  # type: ignore[valid-type]  # ffloop.ff.engines

    gain: float = LOOP_BOUNDS["gain"].field(1.0, "gain")
    leak: float = LOOP_BOUNDS["leak"].field(0.0, "leak")
    epsilon: float = LOOP_BOUNDS["epsilon"].field(1e-3, "epsilon")
    basis: Literal["ptt", "zernike", "ptt+zernike", "none"] = "ptt+zernike"
    n_zernike: int = Field(50, ge=1, le=300)
    filter: Literal["adaptive", "none"] = "adaptive"
    snr_threshold: float = Field(2.5, gt=0)
    filter_width_px: float = Field(1.0, gt=0, le=20)
    noise_sigma: float | None = Field(None, gt=0)
    n_stack: int = LOOP_BOUNDS["n_stack"].field(1, "n_stack")
    pupil_px: int = Field(40, ge=16, le=256)
    # What F&F assumes of the pupil: 'bench' takes the simulated bench's geometry.
    pupil: Literal["clear", "vlt", "bench"] = "bench"
    pupil_rotation_deg: float | None = None  # None: the bench's rotation
    smoothing_fwhm_px: float | None = Field(None, ge=0)
    reference_offset_px: tuple[float, float] = (0.0, 0.0)
    orientation: tuple[Literal["flip_x", "flip_y", "transpose"], ...] = ()
    # "ignore": global tip-tilt belongs to another loop (SPHERE's DTTS): F&F recentres
    # each image and never corrects it (docs/control.md).
    global_tip_tilt: Literal["control", "ignore"] = "control"
    # A non-flat target (docs/control.md): Noll index -> nm RMS (Noll-normalised Zernike,
    # RMS 1 on the full disc), plus an optional map (FITS or .npz, rad or nm; ffloop.ff.target).
    target_modes_nm: dict[Annotated[int, Field(ge=2, le=300)], Finite] = Field(default_factory=dict)
    target_file: str | None = Field(None, min_length=1)


class SimulationConfig(Strict):
    iterations: int = Field(25, ge=1, le=100000)


def _endpoint(value: str) -> str:
    # Imported here so that reading a configuration does not load ZeroMQ and numpy.
    from ffloop import bus

    bus.check_endpoint(value)
    return value


Endpoint = Annotated[str, AfterValidator(_endpoint)]


class NodeEndpoints(Strict):
    """Where one daemon node publishes, and where it takes commands from the control node."""

    publish: Endpoint
    commands: Endpoint


_NODE_PORTS = {"camera": 7610, "worker": 7612, "actuator": 7614}


def _node(publish_port: int) -> NodeEndpoints:
    return NodeEndpoints(
        publish=f"tcp://127.0.0.1:{publish_port}", commands=f"tcp://127.0.0.1:{publish_port + 1}"
    )


class BusConfig(Strict):
    """How the daemon's nodes find each other when they run in separate processes or hosts.

    ``ffloop run CONFIG`` (all nodes in one process) links them over inproc:// and ignores
    these endpoints; ``ffloop run CONFIG --node NAME`` binds and connects them.
    """

    camera: NodeEndpoints = Field(default_factory=lambda: _node(_NODE_PORTS["camera"]))
    worker: NodeEndpoints = Field(default_factory=lambda: _node(_NODE_PORTS["worker"]))
    actuator: NodeEndpoints = Field(default_factory=lambda: _node(_NODE_PORTS["actuator"]))
    camera_name: str = Field("cam0", pattern=r"^[A-Za-z0-9_-]{1,32}$")
    hwm: int = Field(1000, ge=1, le=1_000_000)
    send_buffers: int = Field(8, ge=2, le=1024)
    heartbeat_s: float = Field(1.0, gt=0, le=60)
    node_timeout_s: float = Field(2.0, gt=0, le=60)

    @model_validator(mode="before")
    @classmethod
    def _fill_node_defaults(cls, data: Any) -> Any:
        # Setting one endpoint of a node (--set bus.camera.publish=...) keeps the other default.
        if isinstance(data, dict):
            data = dict(data)
            for node, port in _NODE_PORTS.items():
                given = data.get(node)
                if isinstance(given, dict):
                    data[node] = {**_node(port).model_dump(), **given}
        return data


class ControlAuthConfig(Strict):
    """CurveZMQ on the public sockets (``ffloop.auth``); paths may start with ``~``."""

    server_secret_key: str  # the daemon's NAME.key_secret (ffloop keygen), mode 0600
    allowed_clients_dir: str  # client public NAME.key files: the allow-list
    secure_telemetry: bool = True  # False: anyone who reaches the telemetry socket reads it


class ControlConfig(Strict):
    """The daemon's public face: the command and telemetry sockets, and what it does on exit."""

    commands: Endpoint = "tcp://127.0.0.1:7600"
    telemetry: Endpoint = "tcp://127.0.0.1:7601"
    telemetry_hwm: int = Field(1000, ge=1, le=1_000_000)
    reference_dir: str | None = None  # None: $STATE_DIRECTORY/references or the XDG state dir
    on_exit: Literal["hold", "flat"] = "hold"
    autostart: bool = False  # the loop starts closed
    summary_interval_s: float = Field(5.0, gt=0, le=3600)
    bench_interval_s: float = Field(0.1, ge=0, le=60)
    # Restarts (docs/state.md): <state_file>.npz (actuator) and <state_file>.json (control);
    # None: "state" next to the reference directory.
    state_file: str | None = None
    state_interval_s: float = Field(1.0, gt=0, le=3600)  # least time between actuator writes
    restore_state: bool = True  # re-apply the saved command and run-time settings at start
    node_check_interval_s: float = Field(0.5, gt=0, le=60)  # control asks each node's status
    node_lost_s: float = Field(3.0, gt=0, le=600)  # no answer for this long: node_lost
    auth: ControlAuthConfig | None = None
    allow_insecure_remote: bool = False  # let anyone who reaches a remote bind drive the actuator

    @model_validator(mode="after")
    def _remote_commands_need_auth(self) -> Self:
        open_remote = self.auth is None and not is_loopback_endpoint(self.commands)
        if open_remote and not self.allow_insecure_remote:
            raise ValueError(
                f"control.commands = {self.commands!r} is reachable from other machines but "
                "[control.auth] is not set: anyone on the network could drive the actuator; "
                "set control.auth.server_secret_key and control.auth.allowed_clients_dir "
                "(keys from 'ffloop keygen'), bind to 127.0.0.1, or set "
                "control.allow_insecure_remote = true"
            )
        return self


class FramingConfig(Strict):
    """The F&F frame the worker bins and crops out of a camera's native frames.

    ``axis_xy_px`` is the optical axis on the delivered frame (pixel centres at integers).
    """

    fov_px: int = Field(32, ge=8, le=512)
    sampling_px_per_lod: float = Field(3.3, gt=1.0)
    axis_xy_px: tuple[float, float]


class WatchdogConfig(Strict):
    """The divergence watchdog (ffloop/daemon/watchdog.py): opens the loop and sends back the
    last good command when the (median-smoothed) Strehl estimate falls by more than
    ``strehl_drop`` within ``window_iterations``, or the residual estimate grows by more than
    ``residual_growth`` times (0: off) above ``residual_floor_rad``."""

    enabled: bool = True
    strehl_drop: float = Field(0.2, gt=0, le=1)
    window_iterations: int = Field(5, ge=1, le=1000)
    residual_growth: float = Field(3.0, ge=0)
    residual_floor_rad: float = Field(0.3, ge=0)
    smoothing_iterations: int = Field(3, ge=1, le=100)

    @model_validator(mode="after")
    def _growth_is_off_or_a_growth(self) -> Self:
        if 0 < self.residual_growth <= 1:
            raise ValueError("residual_growth must be 0 (off) or > 1")
        return self


class WorkerConfig(Strict):
    """The F&F worker: its frame ring, actuator timeout, faults and telemetry decimation."""

    ring_capacity: int = Field(64, ge=1, le=100_000)
    overflow: Literal["drop_oldest", "drop_newest", "reject"] = "drop_oldest"
    applied_timeout_s: float = Field(1.0, gt=0, le=60)
    # No frame for this long with the loop closed pauses it until frames return (0: never);
    # it must exceed the frame period.
    stall_timeout_s: float = Field(2.0, ge=0, le=3600)
    open_on_refusal: bool = False  # a limit refusal opens the loop too (a driver error always)
    watchdog: WatchdogConfig = Field(default_factory=WatchdogConfig)
    telemetry_frame_interval_s: float = Field(0.2, ge=0, le=3600)
    telemetry_correction_interval_s: float = Field(0.2, ge=0, le=3600)
    # For real cameras whose frames are not yet the F&F frame (the CoolSnap at 9.6 px per
    # lambda/D); sim-coolsnap with numerical_binning = "worker" derives it from its section.
    framing: FramingConfig | None = None


def _web_host(value: str) -> str:
    import ipaddress

    if value != "localhost":
        try:
            ipaddress.ip_address(value.strip("[]"))
        except ValueError:
            raise ValueError(f"must be an IP address or 'localhost', got {value!r}") from None
    return value


class WebConfig(Strict):
    """The live web page the daemon serves (``docs/web.md``); read-only, off by default.

    A non-loopback ``host`` shows the telemetry to the network, so it also needs
    ``allow_remote = true``.
    """

    enabled: bool = False
    host: Annotated[str, AfterValidator(_web_host)] = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)  # 0: any free port (the log gives the URL)
    history: int = Field(600, ge=10, le=100_000)  # metrics points kept for the plots
    allow_remote: bool = False

    @model_validator(mode="after")
    def _remote_is_explicit(self) -> Self:
        if not self.allow_remote and not is_loopback_host(self.host):
            raise ValueError(
                f"host {self.host!r} is not loopback: set allow_remote = true to serve the "
                "telemetry to other machines"
            )
        return self


class Config(Strict):
    bench: BenchConfig = BenchConfig()
    camera: CameraConfig = SimCoolsnapCameraConfig()
    actuator: ActuatorConfig = SimSlmActuatorConfig()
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
        cam_sim = self.camera.kind in SIMULATED_CAMERAS
        act_sim = self.actuator.kind in SIMULATED_ACTUATORS
        if cam_sim != act_sim:
            sim, real = ("camera", "actuator") if cam_sim else ("actuator", "camera")
            allowed = SIMULATED_ACTUATORS if cam_sim else SIMULATED_CAMERAS
            raise ValueError(
                f"{sim}.kind = {getattr(self, sim).kind!r} is simulated but "
                f"{real}.kind = {getattr(self, real).kind!r} is real hardware; the simulated "
                f"bench needs both simulated ({real}.kind allowed: "
                f"{', '.join(repr(k) for k in allowed)})"
            )
        return self

    @model_validator(mode="after")
    def _one_socket_per_endpoint(self) -> Self:
        seen: dict[tuple[str, str, str], str] = {}
        for key, endpoint in self._bound_endpoints():
            address = _bind_address(endpoint)
            if address is None:
                continue
            clash = next((k for a, k in seen.items() if _same_bind(a, address)), None)
            if clash is not None:
                raise ValueError(
                    f"{key} = {endpoint!r} is already {clash}'s: two sockets cannot bind one "
                    "endpoint; give each its own port or path"
                )
            seen[address] = key
        return self

    def _bound_endpoints(self) -> list[tuple[str, str]]:
        """Every address the daemon binds, by key (the [bus] ones in the multi-process layout)."""
        found = [
            ("control.commands", self.control.commands),
            ("control.telemetry", self.control.telemetry),
        ]
        for node in ("camera", "worker", "actuator"):
            pair = getattr(self.bus, node)
            found += [
                (f"bus.{node}.publish", pair.publish),
                (f"bus.{node}.commands", pair.commands),
            ]
        if self.web.enabled:
            found.append(("web", f"tcp://{self.web.host}:{self.web.port}"))
        return found

    @model_validator(mode="after")
    def _node_commands_stay_local(self) -> Self:
        # The nodes' command sockets take the whole command table with no CurveZMQ (only the
        # public control.commands has it): reachable from the network, they would let anyone
        # around [control.auth] to the actuator.
        if self.control.allow_insecure_remote:
            return self
        for node in _NODE_PORTS:
            endpoint = getattr(self.bus, node).commands
            if not is_loopback_endpoint(endpoint):
                guard = (
                    "[control.auth] does not cover it (it protects control.commands only)"
                    if self.control.auth is not None
                    else "[control.auth] is not set"
                )
                raise ValueError(
                    f"bus.{node}.commands = {endpoint!r} is reachable from other machines and "
                    f"{guard}: anyone on the network could drive the {node} node; bind it to "
                    "127.0.0.1 or ipc:// (run the nodes of one host together), or set "
                    "control.allow_insecure_remote = true on a network you trust"
                )
        return self

    @property
    def simulated(self) -> bool:
        """True when the camera and the actuator are the simulated bench's."""
        return self.camera.kind in SIMULATED_CAMERAS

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
        from ffloop.drivers.sim.bench import BenchSpec
        from ffloop.drivers.sim.detectors import CoolSnapDetector, coolsnap_native_fov
        from ffloop.drivers.sim.shared import BenchSetup

        b, cam, act = self.bench, self.camera, self.actuator
        if not isinstance(cam, SimHawaiiCameraConfig | SimCoolsnapCameraConfig) or not isinstance(
            act, SimSlmActuatorConfig | SimSaxoActuatorConfig
        ):
            # ValueError, not TypeError: a configuration value, not a programming error.
            raise ValueError(
                f"the simulated bench needs simulated drivers, got camera.kind={cam.kind!r} and "
                f"actuator.kind={act.kind!r} (simulated: camera {SIMULATED_CAMERAS}, "
                f"actuator {SIMULATED_ACTUATORS})"
            )
        ff_spec = BenchSpec(
            wavelength_nm=b.wavelength_nm,
            pupil=b.pupil,
            pupil_px=b.pupil_px,
            pupil_rotation_deg=b.pupil_rotation_deg,
            apodiser=b.apodiser,
            lwe_pv_nm=b.lwe_pv_nm,
            lwe_pattern=b.lwe_pattern,
            low_order_rms_nm=b.low_order_rms_nm,
            ncpe_rms_nm=b.ncpe_rms_nm,
            drift=b.lwe_coherence_time_s,
            xao_halo_rms_nm=b.xao_halo_rms_nm,
            snr=b.snr,
            seed=b.seed,
            detector="hawaii" if cam.kind == "sim-hawaii" else "coolsnap",
            fov_px=cam.fov_px,
            sampling_px_per_lod=cam.sampling_px_per_lod,
            corrector="slm" if act.kind == "sim-slm" else "dm",
            ff_pupil_px=self.ff.pupil_px,
            actuator_gain_error_rms=b.actuator_gain_error_rms,
            bandwidth_frac=b.bandwidth_frac,
            read_noise_e=cam.read_noise_e,
            frame_rate_hz=cam.frame_rate_hz,
            tip_tilt_loop=b.tip_tilt_loop,
            tip_tilt_jitter_lod=b.tip_tilt_jitter_lod,
            actuator_shift_px=b.actuator_shift_px,
            actuator_rotation_deg=b.actuator_rotation_deg,
            actuator_magnification=b.actuator_magnification,
            slm_lut_gain=b.slm_lut_gain,
            pupil_rotation_rate_deg_s=b.pupil_rotation_rate_deg_s,
        )
        if b.tip_tilt_loop_gain is not None:
            ff_spec.tip_tilt_loop_gain = b.tip_tilt_loop_gain
        if b.tip_tilt_zero_point_px is not None:
            ff_spec.tip_tilt_zero_point_px = b.tip_tilt_zero_point_px
        camera_spec = ff_spec
        if isinstance(cam, SimCoolsnapCameraConfig) and cam.numerical_binning == "worker":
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
            grey_2pi=act.grey_2pi if isinstance(act, SimSlmActuatorConfig) else None,
        )


_ANY_HOST = ("*", "0.0.0.0", "::", "")


def _bind_address(endpoint: str) -> tuple[str, str, str] | None:
    """``(scheme, host, port-or-path)`` of a bind, ``None`` for one on a free port (``*``, 0)."""
    scheme, _, address = endpoint.partition("://")
    if scheme != "tcp":
        return scheme, "", address
    host, _, port = address.rpartition(":")
    if port in ("*", "0"):
        return None
    host = host.strip("[]")
    return scheme, "127.0.0.1" if host == "localhost" else host, port


def _same_bind(a: tuple[str, str, str], b: tuple[str, str, str]) -> bool:
    # A wildcard host binds the port on every interface of its machine.
    same_host = a[1] == b[1] or a[1] in _ANY_HOST or b[1] in _ANY_HOST
    return a[0] == b[0] and a[2] == b[2] and same_host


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
        if typing.get_origin(annotation) in (Union, types.UnionType) and parts:
            tag = parts.pop(0)
            members = [m for m in typing.get_args(annotation) if _kind_of(m) == tag]
            model = members[0] if members else None
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            model = annotation
        else:
            model = None
    return model, path


def _kind_of(model: Any) -> Any:
    field = getattr(model, "model_fields", {}).get("kind")
    return None if field is None else field.default


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] in ("union_tag_invalid", "union_tag_not_found"):
            path = _section_model(loc)[1]
            field = Config.model_fields.get(path[0]) if len(path) == 1 else None
            kinds = [_kind_of(m) for m in typing.get_args(field.annotation)] if field else []
            expected = ", ".join(repr(k) for k in kinds) or e.get("ctx", {}).get(
                "expected_tags", ""
            )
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
