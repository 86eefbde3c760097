"""The loop parameters' one declaration (``ffloop.params``): the configuration, ``set``, the
engine settings and the routing of ``set`` all take each parameter from it."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import msgpack
import pytest

from ffloop.command_server import Dispatcher
from ffloop.config import ConfigError, config_from_data
from ffloop.daemon.control import NODES
from ffloop.ff.configure import ff_settings
from ffloop.ff.engine import FFSettings
from ffloop.params import PARAMETERS, Parameter, by_owner, settable

PROTOCOL = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
RANGED = [p for p in PARAMETERS.values() if (p.low, p.high) != (None, None)]
CHOSEN = [p for p in PARAMETERS.values() if p.choices]


def _set(args: dict[str, Any]) -> dict[str, Any]:
    """The reply to a ``set`` with ``args``, through the command table's validation."""
    dispatcher = Dispatcher({"set": lambda a: a.changes()})
    return msgpack.unpackb(dispatcher.dispatch(msgpack.packb({"cmd": "set", "args": args})))


def _around(p: Parameter) -> tuple[list[Any], list[Any]]:
    """The nearest values outside the range, and its edges (or the nearest values inside)."""
    outside, inside = [], []
    if p.low is not None:
        if p.type is int:
            outside.append(int(p.low) - 1)
            inside.append(int(p.low))
        elif p.low_exclusive:
            outside.append(p.low)
            inside.append(math.nextafter(p.low, math.inf))
        else:
            outside.append(math.nextafter(p.low, -math.inf))
            inside.append(p.low)
    if p.high is not None:
        outside.append(int(p.high) + 1 if p.type is int else math.nextafter(p.high, math.inf))
        inside.append(int(p.high) if p.type is int else p.high)
    return outside, inside


@pytest.mark.parametrize("p", RANGED, ids=lambda p: p.name)
def test_a_range_is_enforced_by_the_configuration_and_by_set(p: Parameter) -> None:
    outside, inside = _around(p)
    if p.section == "ff":
        for value in outside:
            with pytest.raises(ConfigError, match=rf"ff\.{p.name}: "):
                config_from_data({"ff": {p.name: value}})
        for value in inside:
            assert getattr(config_from_data({"ff": {p.name: value}}).ff, p.name) == value
    if p.runtime:
        for value in outside:
            error = _set({p.name: value})["error"]
            assert error["type"] == "invalid_args"
            assert error["message"].startswith(f"set: {p.name}: ")
            assert f"allowed: {p.allowed()})" in error["message"]
        for value in inside:
            assert _set({p.name: value}) == {"ok": True, "result": {p.name: value}}


@pytest.mark.parametrize("p", CHOSEN, ids=lambda p: p.name)
def test_the_choices_are_the_same_for_the_configuration_and_set(p: Parameter) -> None:
    for choice in p.choices:
        assert getattr(config_from_data({"ff": {p.name: choice}}).ff, p.name) == choice
        if p.runtime:
            assert _set({p.name: choice})["ok"]
    with pytest.raises(ConfigError, match=rf"ff\.{p.name}: .*'bogus'"):
        config_from_data({"ff": {p.name: "bogus"}})
    if p.runtime:
        assert f"allowed: {p.allowed()}" in _set({p.name: "bogus"})["error"]["message"]


def _not_the_default(p: Parameter) -> Any:
    if p.choices:
        return next(c for c in p.choices if c != p.default)
    low = None if p.low_exclusive else p.low
    double = 2 * p.default if p.default else None
    return next(v for v in (p.high, low, double, 1.5) if v is not None and v != p.default)


def test_the_engine_gets_each_engine_setting_as_configured() -> None:
    engine = [p for p in PARAMETERS.values() if p.engine]
    assert {f.name for f in dataclasses.fields(FFSettings)} == {p.name for p in engine}
    defaults = FFSettings()
    assert {p.name: getattr(defaults, p.name) for p in engine} == {
        p.name: p.default for p in engine
    }
    configured = {p.name: _not_the_default(p) for p in engine}
    settings = ff_settings(config_from_data({"ff": configured}))
    assert {name: getattr(settings, name) for name in configured} == configured


def test_set_goes_to_each_parameters_owner_in_node_order() -> None:
    owners = {p.name: p.owner for p in settable()}
    changes = {"gain": 0.5, "frame_rate_hz": 50.0, "n_stack": 2}
    routed = by_owner(changes, NODES)
    assert list(routed) == [node for node in NODES if node in routed]
    for node, owned in routed.items():
        assert all(owners[name] == node for name in owned)
    assert {k: v for owned in routed.values() for k, v in owned.items()} == changes
    with pytest.raises(ValueError, match="frame_rate_hz"):
        by_owner(changes, ("worker",))


def test_a_declaration_that_contradicts_itself_is_refused() -> None:
    with pytest.raises(ValueError, match="reason"):
        Parameter("x", float, 0.0, "a range set reaches", low=0, high=1, runtime=True)
    with pytest.raises(ValueError, match="choices"):
        Parameter("x", str, "a", "a string with no choices")
    with pytest.raises(ValueError, match="load-reference"):
        Parameter("x", float, 0.0, "saved in references, never set", card="X")
    with pytest.raises(ValueError, match="worker"):
        Parameter("x", float, 0.0, "an engine setting", owner="camera", engine=True)


# A parameter added to the table before anything reads it: the configuration, `set`, the
# routing and the state file's baseline must all have it, with its range, without another edit.
_ADDED = textwrap.dedent(
    """
    import types

    from ffloop import params

    params.PARAMETERS = types.MappingProxyType({
        **params.PARAMETERS,
        "dither_rad": params.Parameter(
            "dither_rad", float, 0.1, "a parameter the table gained", low=0.0, high=0.5,
            reason="the range of a parameter added by a test", runtime=True,
        ),
    })

    import msgpack

    from ffloop.command_server import Dispatcher
    from ffloop.config import ConfigError, config_from_data
    from ffloop.daemon.control import NODES

    assert config_from_data({}).ff.dither_rad == 0.1
    assert config_from_data({"ff": {"dither_rad": 0.5}}).ff.dither_rad == 0.5
    try:
        config_from_data({"ff": {"dither_rad": 0.6}})
    except ConfigError as exc:
        assert "ff.dither_rad: " in str(exc), exc
    else:
        raise AssertionError("the configuration took dither_rad out of its range")

    def set_(args):
        dispatcher = Dispatcher({"set": lambda a: a.changes()})
        return msgpack.unpackb(dispatcher.dispatch(msgpack.packb({"cmd": "set", "args": args})))

    assert set_({"dither_rad": 0.3}) == {"ok": True, "result": {"dither_rad": 0.3}}
    refused = set_({"dither_rad": 0.6})["error"]
    assert refused["type"] == "invalid_args", refused
    assert "allowed: 0 <= dither_rad <= 0.5" in refused["message"], refused

    routed = params.by_owner({"dither_rad": 0.3, "frame_rate_hz": 50.0}, NODES)
    assert routed == {"camera": {"frame_rate_hz": 50.0}, "worker": {"dither_rad": 0.3}}, routed
    assert params.configured(config_from_data({}))["dither_rad"] == 0.1  # the state's baseline
    print("derived")
    """
)


def test_a_parameter_added_to_the_table_reaches_the_configuration_set_and_its_owner() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _ADDED], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("derived")


def _set_table() -> dict[str, tuple[str, str]]:
    text = PROTOCOL.read_text()
    table = text[text.index("**`set`** takes one or more of:") :]
    rows = re.findall(r"^\| `(\w+)` \| (\w+) \| (.+) \|$", table.split("\n\n")[1], re.M)
    return {name: (kind, allowed) for name, kind, allowed in rows}


def test_the_protocol_lists_every_parameter_set_takes_with_its_range() -> None:
    documented = _set_table()
    assert list(documented) == [p.name for p in settable()]
    for p in settable():
        kind, allowed = documented[p.name]
        assert kind == p.type.__name__, p.name
        if p.choices:
            assert re.findall(r'`"([^"]+)"`', allowed) == list(p.choices), p.name
        else:
            assert allowed.startswith(p.allowed()), p.name
