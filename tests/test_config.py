"""Driver sections of the configuration: validated by the options of each registered kind."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from ffloop.cli import main
from ffloop.config import (
    Config,
    ConfigError,
    config_from_data,
    load_config,
    simulated_kinds,
)
from ffloop.drivers.registry import ACTUATORS, CAMERAS
from ffloop.params import PARAMETERS

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

# The smallest valid section of each kind (required options only).
CAMERAS_MIN: dict[str, dict[str, Any]] = {
    "sim-hawaii": {},
    "sim-coolsnap": {},
    "dtts": {"endpoint": "tcp://127.0.0.1:5560"},
    "fits-replay": {"path": "cube.fits"},
    "pvcam": {},
    "milk": {"stream": "ffcam", "sampling_px_per_lod": 3.5, "wavelength_nm": 1550.0},
}
ACTUATORS_MIN: dict[str, dict[str, Any]] = {
    "sim-slm": {},
    "sim-saxo": {},
    "slm": {"sink_dir": "out"},
    "saxo": {"endpoint": "tcp://127.0.0.1:5571", "pixel_scale_arcsec_per_px": 0.4},
    "milk": {
        "stream": "dm00disp05",
        "wavelength_nm": 1550.0,
        "wavefront_nm_per_unit": 2000.0,
        "pupil_diameter_act": 45.0,
        "stroke_rad": 6.0,
    },
}
# (role, kind): a kind may name a camera and an actuator ("milk").
KINDS = [("camera", k) for k in CAMERAS_MIN] + [("actuator", k) for k in ACTUATORS_MIN]
SIMULATED = simulated_kinds("camera") + simulated_kinds("actuator")


def role_of(kind: str) -> str:
    return "camera" if kind in CAMERAS_MIN else "actuator"


def section(kind: str, role: str | None = None) -> dict[str, Any]:
    table = CAMERAS_MIN if (role or role_of(kind)) == "camera" else ACTUATORS_MIN
    return {"kind": kind, **table[kind]}


def partner(kind: str, role: str) -> str:
    """A kind of the other interface that goes with ``kind`` (simulated with simulated)."""
    simulated = kind in SIMULATED
    if role == "camera":
        return "sim-slm" if simulated else "slm"
    return "sim-coolsnap" if simulated else "pvcam"


def config_with(kind: str, role: str | None = None, **options: Any) -> dict[str, Any]:
    role = role or role_of(kind)
    own = {**section(kind, role), **options}
    other = section(partner(kind, role))
    return (
        {"camera": own, "actuator": other}
        if role == "camera"
        else {"camera": other, "actuator": own}
    )


def test_every_registered_kind_has_a_smallest_section_here() -> None:
    assert set(CAMERAS_MIN) == set(CAMERAS.kinds())
    assert set(ACTUATORS_MIN) == set(ACTUATORS.kinds())


@pytest.mark.parametrize(("role", "kind"), KINDS)
def test_each_kind_validates(role: str, kind: str) -> None:
    cfg = config_from_data(config_with(kind, role))
    assert kind in (cfg.camera.kind, cfg.actuator.kind)
    assert cfg.simulated == (kind in SIMULATED)
    assert SIMULATED == ("sim-coolsnap", "sim-hawaii", "sim-saxo", "sim-slm")


def test_an_unknown_kind_names_the_key_and_the_kinds() -> None:
    data = config_with("sim-coolsnap")
    data["camera"]["kind"] = "webcam"
    with pytest.raises(ConfigError) as info:
        config_from_data(data)
    message = str(info.value)
    assert "camera.kind" in message and "'webcam'" in message
    for kind in CAMERAS.kinds():
        assert repr(kind) in message
    with pytest.raises(ConfigError, match=r"actuator\.kind: unknown kind 'dm'.*'sim-saxo'"):
        load_config(CONFIGS / "mithic-sim.toml", ['actuator.kind="dm"'])


def test_a_missing_kind_names_the_key() -> None:
    with pytest.raises(
        ConfigError,
        match=r"actuator\.kind: missing; allowed: 'milk', 'saxo', 'sim-saxo', 'sim-slm', 'slm'$",
    ):
        config_from_data({"actuator": {"settle_time_s": 0.1}})


@pytest.mark.parametrize(
    "kind, typo, right",
    [
        ("sim-slm", "settle_time", "settle_time_s"),
        ("sim-coolsnap", "exposure", "exposure_s"),
        ("saxo", "pixel_scale", "pixel_scale_arcsec_per_px"),
        ("dtts", "endpont", "endpoint"),
    ],
)
def test_a_misspelt_option_names_the_key_and_the_allowed_keys(
    kind: str, typo: str, right: str
) -> None:
    side = "camera" if kind in CAMERAS_MIN else "actuator"
    with pytest.raises(ConfigError) as info:
        config_from_data(config_with(kind, **{typo: 1}))
    message = str(info.value)
    assert f"{side}.{typo}: unknown key" in message
    assert right in message.split(f"{side}.{typo}: unknown key")[1]
    assert f"{side}.kind = {kind!r}" in message


def test_bad_values_name_the_key_and_the_allowed_values() -> None:
    with pytest.raises(ConfigError, match=r"camera\.numerical_binning: .*'camera' or 'worker'"):
        config_from_data(config_with("sim-coolsnap", numerical_binning="ccd"))
    with pytest.raises(ConfigError, match=r"actuator\.limit_policy: .*'clip' or 'refuse'"):
        config_from_data(config_with("sim-saxo", limit_policy="wrap"))
    with pytest.raises(ConfigError, match=r"camera\.endpoint: Field required"):
        config_from_data({"camera": {"kind": "dtts"}, "actuator": section("slm")})


def test_options_that_need_each_other() -> None:
    with pytest.raises(ConfigError, match=r"actuator: sink = 'file' needs sink_dir"):
        config_from_data(config_with("slm", sink_dir=None))
    with pytest.raises(ConfigError, match=r"actuator: sink = 'req' needs endpoint"):
        config_from_data(config_with("saxo", endpoint=None))
    with pytest.raises(ConfigError, match=r"camera: roi, binning need numerical_binning"):
        config_from_data(config_with("sim-coolsnap", roi=[0, 0, 64, 64], binning=[2, 2]))
    with pytest.raises(ConfigError, match=r"exposure_s=0\.2 is longer than a frame"):
        config_from_data(config_with("sim-hawaii", exposure_s=0.2, frame_rate_hz=10.0))


def test_simulated_and_real_drivers_do_not_mix() -> None:
    data = config_with("sim-hawaii")
    data["actuator"] = section("saxo")
    with pytest.raises(ConfigError, match=r"camera\.kind = 'sim-hawaii' is simulated.*'saxo'"):
        config_from_data(data)


def test_the_default_configuration_is_the_simulated_mithic_bench() -> None:
    cfg = Config()
    assert (cfg.camera.kind, cfg.actuator.kind) == ("sim-coolsnap", "sim-slm") and cfg.simulated


@pytest.mark.parametrize("output", [["--json"], []], ids=["json", "table"])
@pytest.mark.parametrize("name", ["pvcam.toml", "dtts.toml"])
def test_simulate_refuses_real_drivers(
    name: str, output: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["simulate", str(CONFIGS / name), "--iterations", "1", *output]) == 2
    err = capsys.readouterr().err
    assert "camera.kind" in err and "simulated bench" in err and "'sim-hawaii'" in err


def test_a_string_is_never_taken_for_a_number_or_a_boolean() -> None:
    with pytest.raises(
        ConfigError, match=r"camera\.fov_px: expected a number, got the string '32'"
    ):
        config_from_data(config_with("sim-coolsnap", fov_px="32"))
    with pytest.raises(ConfigError, match=r"control\.autostart: expected a boolean .*'true'"):
        config_from_data({"control": {"autostart": "true"}})
    with pytest.raises(ConfigError, match=r"ff\.gain: expected a number, got the string '0\.5'"):
        config_from_data({"ff": {"gain": "0.5"}})
    with pytest.raises(ConfigError, match=r"camera\.roi: expected a number, got the string '0'"):
        config_from_data(
            config_with("sim-coolsnap", numerical_binning="worker", roi=["0", 0, 200, 200])
        )
    with pytest.raises(ConfigError, match=r"control\.autostart: expected true or false, got 1"):
        config_from_data({"control": {"autostart": 1}})
    with pytest.raises(ConfigError, match=r"ff\.gain: expected a number, got true"):
        config_from_data({"ff": {"gain": True}})
    with pytest.raises(ConfigError, match=r"camera\.fov_px: expected an integer, got 32\.0"):
        config_from_data(config_with("sim-coolsnap", fov_px=32.0))


def test_toml_natural_types_stay_valid_under_strict_types() -> None:
    cfg = config_from_data(
        {
            "ff": {"gain": 1, "reference_offset_px": [0, 0.5]},  # an int for a float, an array
            "camera": {
                **section("sim-coolsnap"),
                "numerical_binning": "worker",
                "roi": [0, 0, 200, 200],
            },
            "actuator": {**section("sim-slm"), "max_step_rad": float("inf")},
        }
    )
    assert cfg.ff.gain == 1.0 and cfg.ff.reference_offset_px == (0.0, 0.5)
    assert cfg.camera.roi == (0, 0, 200, 200) and cfg.actuator.max_step_rad == float("inf")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"control": {"commands": "tcp://127.0.0.1:7700", "telemetry": "tcp://localhost:7700"}},
            r"control\.telemetry = 'tcp://localhost:7700' is already control\.commands's",
        ),
        (
            {"control": {"telemetry": "tcp://*:7612"}},
            r"bus\.worker\.publish = 'tcp://127\.0\.0\.1:7612' is already control\.telemetry's",
        ),
        (
            {
                "bus": {
                    "camera": {"commands": "ipc:///run/ffloop/w"},
                    "worker": {"publish": "ipc:///run/ffloop/w"},
                }
            },
            r"bus\.worker\.publish = 'ipc:///run/ffloop/w' is already bus\.camera\.commands's",
        ),
        (
            {"web": {"enabled": True, "port": 7600}},
            r"web = 'tcp://127\.0\.0\.1:7600' is already control\.commands's",
        ),
    ],
)
def test_two_sockets_on_one_endpoint_are_refused(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_data(data)


def test_sockets_on_free_ports_or_other_hosts_do_not_clash() -> None:
    config_from_data(
        {"control": {"commands": "tcp://127.0.0.1:0", "telemetry": "tcp://127.0.0.1:0"}}
    )
    config_from_data(
        {
            "bus": {
                "camera": {"publish": "tcp://10.0.0.1:7700"},
                "worker": {"publish": "tcp://10.0.0.2:7700"},
            }
        }
    )


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("epsilon", 5e-324),  # issue 15, D8: accepted, and the loop diverged in 18 iterations
        ("epsilon", 10.0),
        ("gain", 1e-300),
        ("leak", 0.9),
        ("n_stack", 1000),
    ],
)
def test_loop_parameters_outside_their_bounds_are_refused(key: str, value: float) -> None:
    bound = PARAMETERS[key]
    with pytest.raises(ConfigError, match=f"ff.{key}"):
        config_from_data({"ff": {key: value}})
    for edge in (bound.low, bound.high):
        assert getattr(config_from_data({"ff": {key: edge}}).ff, key) == edge
