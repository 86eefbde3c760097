"""State files: atomic writes, validation on load, bad files set aside, the periodic writer."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import structlog
from fuzzing import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from polling import wait_until

from ffloop.atomicfile import write_atomic
from ffloop.commands import SetArgs
from ffloop.config import load_config
from ffloop.daemon import actuator_state, state
from ffloop.daemon.actuator_state import ActuatorState
from ffloop.daemon.control_state import ControlState, RuntimeStore, baseline
from ffloop.daemon.state import PeriodicWriter, StateFileError, read_state, state_paths

LOG = structlog.get_logger("test")


def _command(n: int = 8, value: float = 0.25) -> np.ndarray:
    command = np.full((n, n), value)
    command[0, 1] = -1.5
    return command


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _meta(**changes) -> np.ndarray:
    meta = {
        "format": "ffloop-actuator-state",
        "version": 1,
        "command_id": 3,
        "shape": [8, 8],
        "actuator_kind": "sim-slm",
        "clipped": False,
        "applied_utc": "",
        "saved_utc": "",
        **changes,
    }
    return np.array(json.dumps(meta))


def test_the_two_files_sit_next_to_the_reference_directory_by_default(tmp_path):
    assert state_paths(None, tmp_path / "refs") == (tmp_path / "state.json", tmp_path / "state.npz")
    given = state_paths(str(tmp_path / "bench" / "mithic.json"), tmp_path / "refs")
    assert given == (tmp_path / "bench" / "mithic.json", tmp_path / "bench" / "mithic.npz")


def test_an_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "state.json"
    write_atomic(path, b"one")
    write_atomic(path, b"two")
    assert path.read_bytes() == b"two"
    assert [p.name for p in path.parent.iterdir()] == ["state.json"]


def test_a_write_that_fails_keeps_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    write_atomic(path, b"old")

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(state.os, "replace", fail)
    with pytest.raises(OSError):
        write_atomic(path, b"new")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_the_actuator_state_round_trips_without_pickle():
    saved = ActuatorState(_command(), 42, "sim-slm", clipped=True, applied_utc="t0")
    data = saved.encode()
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        assert sorted(npz.files) == ["command_rad", "meta"]
    loaded = ActuatorState.decode(data)
    np.testing.assert_array_equal(loaded.command_rad, _command())
    assert not loaded.command_rad.flags.writeable
    assert (loaded.command_id, loaded.actuator_kind, loaded.clipped) == (42, "sim-slm", True)
    assert loaded.applied_utc == "t0" and loaded.saved_utc
    assert loaded.mismatch((8, 8), "sim-slm") is None
    assert "[8, 8] actuator" in loaded.mismatch((16, 16), "sim-slm")
    assert "'slm'" in loaded.mismatch((8, 8), "slm")


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "not a readable"),
        (b"\x00garbage" * 10, "not a readable"),
        (_npz(command_rad=np.zeros((8, 8))), "expected ['command_rad', 'meta']"),
        (_npz(command_rad=np.zeros((8, 8)), meta=np.array([object()], dtype=object)), "readable"),
        (_npz(command_rad=np.zeros((8, 8)), meta=np.array("{")), "readable"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(version=2)), "version"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(extra=1)), "extra"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(command_id="3")), "command_id"),
        (_npz(command_rad=np.zeros((4, 4)), meta=_meta()), "meta says"),
        (_npz(command_rad=np.zeros((8, 8), np.float32), meta=_meta()), "float32"),
        (_npz(command_rad=np.full((8, 8), np.nan), meta=_meta()), "non-finite"),
        # issue 15, D2: these passed and crashed the start-up, or the worker, every restart
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(command_id=2**64 + 5)), "command_id"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(command_id=2**64 - 1)), "command_id"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(command_id=2**53 + 1)), "command_id"),
        (_npz(command_rad=np.zeros((8, 8)), meta=_meta(command_id=-1000)), "command_id"),
        (_npz(command_rad=np.zeros((0, 8)), meta=_meta(shape=[0, 8])), "shape"),
        (
            _npz(command_rad=np.zeros((8, 8)), meta=np.array('{"version": 1, "version": 1}')),
            "twice",
        ),
    ],
    ids=[
        "empty",
        "garbage",
        "no meta",
        "pickled meta",
        "meta not json",
        "version",
        "unknown key",
        "id a string",
        "shape",
        "dtype",
        "nan",
        "id beyond uint64",
        "id at uint64",
        "id beyond 2**53",
        "id negative",
        "empty shape",
        "key twice",
    ],
)
def test_a_bad_actuator_state_is_refused_with_a_reason(data, reason):
    with pytest.raises(StateFileError, match=None) as refused:
        ActuatorState.decode(data)
    assert reason in str(refused.value)


def test_a_bad_file_is_reported_and_set_aside_and_a_missing_one_is_no_problem(tmp_path):
    path = tmp_path / "state.npz"
    assert read_state(path, ActuatorState.decode).missing
    path.write_bytes(b"half a file")
    loaded = read_state(path, ActuatorState.decode)
    assert loaded.state is None and not loaded.missing and "state.npz" in loaded.problem
    assert loaded.set_aside_to == tmp_path / "state.npz.corrupt"
    assert not path.exists() and loaded.set_aside_to.read_bytes() == b"half a file"


def test_the_control_state_round_trips_and_validates_its_settings():
    saved = ControlState({"gain": 0.5, "basis": "ptt", "frame_rate_hz": 50.0}, "ref.npz", {"a": 1})
    loaded = ControlState.decode(saved.encode())
    assert loaded.settings == {"gain": 0.5, "basis": "ptt", "frame_rate_hz": 50.0}
    assert loaded.reference == "ref.npz" and loaded.baseline == {"a": 1} and loaded.saved_utc
    body = json.loads(saved.encode())
    for bad, reason in [
        ({**body, "settings": {"gain": 3.0}}, "gain"),
        ({**body, "settings": {"shell": "rm"}}, "shell"),
        # issue 15: these loaded without a word (D8: 5e-324 diverged the loop after restart)
        ({**body, "settings": {"gain": 1e-300}}, "gain"),
        ({**body, "settings": {"epsilon": 5e-324}}, "epsilon"),
        ({**body, "settings": {"n_stack": 1000}}, "n_stack"),
        ({**body, "settings": {"frame_rate_hz": 1e-9}}, "frame_rate_hz"),
        ({**body, "reference": "../../../etc/passwd"}, "reference"),
        ({**body, "reference": "/etc/passwd"}, "reference"),
        ({**body, "reference": "a\x00b"}, "reference"),
        ({**body, "reference": ""}, "reference"),
        ({**body, "format": "other"}, "format"),
        ([1, 2], "JSON object"),
    ]:
        with pytest.raises(StateFileError) as refused:
            ControlState.decode(json.dumps(bad).encode())
        assert reason in str(refused.value)
    with pytest.raises(StateFileError, match="NaN"):
        ControlState.decode(json.dumps({**body, "settings": {"gain": float("nan")}}).encode())
    twice = json.dumps(body).replace('"version": 1', '"version": 1, "version": 1', 1)
    with pytest.raises(StateFileError, match="twice"):
        ControlState.decode(twice.encode())


@settings(max_examples=examples(300), deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
        lambda children: (
            st.lists(children, max_size=4)
            | st.dictionaries(st.text(max_size=12), children, max_size=6)
        ),
        max_leaves=20,
    ),
    st.sampled_from(["settings", "reference", "baseline", "version", "format", None]),
)
def test_the_control_state_loader_refuses_or_returns_a_valid_state(value, key):
    body = json.loads(ControlState({"gain": 0.5}, "ref.npz", {}).encode())
    if key is None:
        body = value
    else:
        body[key] = value
    try:
        data = json.dumps(body).encode()
    except ValueError:
        return
    try:
        loaded = ControlState.decode(data)
    except StateFileError:
        return
    SetArgs.model_validate(loaded.settings) if loaded.settings else None
    assert loaded.reference is None or ".." not in Path(loaded.reference).parts


@settings(max_examples=examples(200), deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["command_id", "shape", "version", "clipped", "format", "actuator_kind"]),
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats()
        | st.text(max_size=8)
        | st.lists(st.integers(), max_size=3),
        max_size=3,
    )
)
def test_the_actuator_state_loader_refuses_or_returns_a_usable_command(changes):
    try:
        meta = _meta(**changes)
    except ValueError:
        return
    shape = changes.get("shape", [8, 8])
    size = (
        shape
        if isinstance(shape, list)
        and len(shape) == 2
        and all(isinstance(n, int) and 0 <= n <= 64 for n in shape)
        else [8, 8]
    )
    try:
        loaded = ActuatorState.decode(_npz(command_rad=np.zeros(size), meta=meta))
    except StateFileError:
        return
    assert actuator_state.MIN_COMMAND_ID <= loaded.command_id <= actuator_state.MAX_COMMAND_ID
    assert np.isfinite(loaded.command_rad).all() and min(loaded.command_rad.shape) >= 1


def test_saved_settings_made_on_another_configuration_are_ignored(tmp_path):
    cfg = load_config(None)
    path = tmp_path / "state.json"
    store = RuntimeStore(path, baseline(cfg), LOG)
    store.record({"gain": 0.4})
    store.record({"n_stack": 2}, reference="ref.npz")
    again = RuntimeStore(path, baseline(cfg), LOG)
    assert again.load()["outcome"] == "restored"
    assert again.settings_for("worker") == {"gain": 0.4, "n_stack": 2}
    assert again.settings_for("camera") == {} and again.state.reference == "ref.npz"
    edited = RuntimeStore(path, baseline(load_config(None, ["ff.gain=0.7"])), LOG)
    report = edited.load()
    assert report["outcome"] == "ignored" and "gain: 1.0 -> 0.7" in report["reason"]
    assert edited.settings_for("worker") == {}
    assert not path.exists() and Path(report["set_aside_to"]).exists()


class _Value:
    def __init__(self) -> None:
        self.value: int | None = None


def _writer(path: Path, source: _Value, interval_s: float) -> PeriodicWriter[int]:
    return PeriodicWriter(
        path, interval_s, lambda: source.value, key=lambda v: v, encode=lambda v: b"%d" % v, log=LOG
    )


def test_the_writer_writes_only_changes_and_the_last_value_at_close(tmp_path):
    source, path = _Value(), tmp_path / "v"
    writer = _writer(path, source, interval_s=3600.0)  # the timer never fires in this test
    writer.start()
    assert not writer.write_if_changed()  # nothing yet
    for value in range(1000):  # a thousand commands cost no write
        source.value = value
    assert writer.writes == 0 and not path.exists()
    writer.close()
    assert writer.writes == 1 and path.read_bytes() == b"999"
    assert not writer.write_if_changed()


def test_the_writer_thread_catches_up_with_the_value(tmp_path):
    source, path = _Value(), tmp_path / "v"
    writer = _writer(path, source, interval_s=0.02)
    writer.start()
    try:
        source.value = 7
        wait_until(lambda: path.exists() and path.read_bytes() == b"7", 5.0, "a write")
        source.value = 8
        wait_until(lambda: path.read_bytes() == b"8", 5.0, "the next write")
    finally:
        writer.close()
    assert writer.writes == 2


def test_a_write_error_is_counted_and_does_not_stop_the_writer(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    source = _Value()
    writer = _writer(blocker / "v", source, interval_s=3600.0)  # its directory is a file
    source.value = 1
    assert not writer.write_if_changed()
    assert writer.errors == 1 and "cannot write" in writer.last_error


def test_a_file_that_breaks_the_decoder_itself_is_set_aside_too(tmp_path):
    path = tmp_path / "state.json"
    path.write_text("[" * 100_000 + "]" * 100_000)  # deeper than the JSON parser recurses
    loaded = read_state(path, ControlState.decode)
    assert loaded.state is None and "state.json" in loaded.problem
    assert loaded.set_aside_to == tmp_path / "state.json.corrupt"


def test_a_fresh_start_keeps_the_saved_state_aside_and_restores_nothing(tmp_path):
    from ffloop.client import Client
    from ffloop.daemon import Daemon

    cfg = load_config(
        None,
        [
            f'control.state_file="{tmp_path / "state"}"',
            f'control.reference_dir="{tmp_path / "refs"}"',
            f'control.commands="ipc://{tmp_path}/commands"',
            f'control.telemetry="ipc://{tmp_path}/telemetry"',
        ],
    )
    settings, command = state_paths(cfg.control.state_file, tmp_path / "refs")
    saved = ControlState({"gain": 0.3}, None, baseline(cfg)).encode()
    write_atomic(settings, saved)
    write_atomic(command, b"the actuator's file, which this process does not own")
    with Daemon(cfg, nodes={"control"}, fresh=True), Client(cfg.control.commands, 30) as client:
        status = client.status()
    assert status["restored_settings"] == []
    assert status["control"]["state"]["restore"]["outcome"] == "none"
    assert (tmp_path / "state.json.fresh").read_bytes() == saved
    assert command.exists()  # the actuator node's, in another process: not touched


def test_a_restart_names_the_restored_settings_in_one_line(tmp_path):
    cfg = load_config(None)
    path = tmp_path / "state.json"
    write_atomic(path, ControlState({"gain": 0.3, "leak": 0.01}, None, baseline(cfg)).encode())
    with structlog.testing.capture_logs() as logs:
        store = RuntimeStore(path, baseline(cfg), structlog.get_logger())
        store.load()
    (line,) = [entry for entry in logs if "restored_settings" in entry]
    assert line["restored_settings"] == ["gain", "leak"] and "--fresh" in line["hint"]
    assert store.restored_settings() == ["gain", "leak"]
