"""The configuration's plain sections: [bench], [simulation], [bus], [control], [worker], [web].

Each is a pydantic model that forbids unknown keys, with its own checks, plus the checks
across the daemon's sockets (:func:`check_one_socket_per_endpoint`,
:func:`check_node_commands_stay_local`). The root model, the loop's [ff], the driver
sections and loading are :mod:`ffloop.config`.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from ffloop.drivers.options import Finite
from ffloop.endpoints import is_loopback_endpoint, is_loopback_host

__all__ = [
    "NODE_PORTS",
    "BenchConfig",
    "BusConfig",
    "ControlAuthConfig",
    "ControlConfig",
    "FramingConfig",
    "NodeEndpoints",
    "SimulationConfig",
    "Strict",
    "WatchdogConfig",
    "WebConfig",
    "WorkerConfig",
    "check_node_commands_stay_local",
    "check_one_socket_per_endpoint",
]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class BenchConfig(Strict):
    """The simulated optical bench (used by the ``sim-*`` drivers and ``ffloop simulate``).

    Each key and its unit is in ``docs/bench.md``; ``ffloop.drivers.sim.benchspec.BenchSpec``
    is what they become.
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
    # None: the simulator's defaults (ffloop.drivers.sim.benchspec.BenchSpec); they need the loop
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


NODE_PORTS = {"camera": 7610, "worker": 7612, "actuator": 7614}


def _node(publish_port: int) -> NodeEndpoints:
    return NodeEndpoints(
        publish=f"tcp://127.0.0.1:{publish_port}", commands=f"tcp://127.0.0.1:{publish_port + 1}"
    )


class BusConfig(Strict):
    """How the daemon's nodes find each other when they run in separate processes or hosts.

    ``ffloop run CONFIG`` (all nodes in one process) links them over inproc:// and ignores
    these endpoints; ``ffloop run CONFIG --node NAME`` binds and connects them.
    """

    camera: NodeEndpoints = Field(default_factory=lambda: _node(NODE_PORTS["camera"]))
    worker: NodeEndpoints = Field(default_factory=lambda: _node(NODE_PORTS["worker"]))
    actuator: NodeEndpoints = Field(default_factory=lambda: _node(NODE_PORTS["actuator"]))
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
            for node, port in NODE_PORTS.items():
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


def bound_endpoints(
    control: ControlConfig, bus: BusConfig, web: WebConfig
) -> list[tuple[str, str]]:
    """Every address the daemon binds, by key (the [bus] ones in the multi-process layout)."""
    found = [
        ("control.commands", control.commands),
        ("control.telemetry", control.telemetry),
    ]
    for node in ("camera", "worker", "actuator"):
        pair = getattr(bus, node)
        found += [
            (f"bus.{node}.publish", pair.publish),
            (f"bus.{node}.commands", pair.commands),
        ]
    if web.enabled:
        found.append(("web", f"tcp://{web.host}:{web.port}"))
    return found


def check_one_socket_per_endpoint(control: ControlConfig, bus: BusConfig, web: WebConfig) -> None:
    """Two sockets cannot bind one endpoint: raise ``ValueError`` naming both keys."""
    seen: dict[tuple[str, str, str], str] = {}
    for key, endpoint in bound_endpoints(control, bus, web):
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


def check_node_commands_stay_local(control: ControlConfig, bus: BusConfig) -> None:
    """The nodes' command sockets stay on this host unless insecure remotes are allowed."""
    # The nodes' command sockets take the whole command table with no CurveZMQ (only the
    # public control.commands has it): reachable from the network, they would let anyone
    # around [control.auth] to the actuator.
    if control.allow_insecure_remote:
        return
    for node in NODE_PORTS:
        endpoint = getattr(bus, node).commands
        if not is_loopback_endpoint(endpoint):
            guard = (
                "[control.auth] does not cover it (it protects control.commands only)"
                if control.auth is not None
                else "[control.auth] is not set"
            )
            raise ValueError(
                f"bus.{node}.commands = {endpoint!r} is reachable from other machines and "
                f"{guard}: anyone on the network could drive the {node} node; bind it to "
                "127.0.0.1 or ipc:// (run the nodes of one host together), or set "
                "control.allow_insecure_remote = true on a network you trust"
            )
