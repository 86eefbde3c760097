"""The control node: routing commands to the nodes, status with a node down, the relay."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import time
from types import MappingProxyType

import pytest
import zmq
from daemon_helpers import Subscriber
from polling import wait_until

from ffloop import bus, params
from ffloop.atomicfile import write_atomic
from ffloop.client import Client, CommandError
from ffloop.command_server import CommandServer, Dispatcher
from ffloop.commands import CommandFailed
from ffloop.config import load_config
from ffloop.config_sections import NodeEndpoints
from ffloop.daemon.control import ControlNode
from ffloop.daemon.control_state import ControlState, baseline

_names = itertools.count()


class FakeNode:
    """A node command server that records what it is asked and answers from a table."""

    def __init__(self, ctx, endpoint, answers, reference_dir=None):
        self.calls = []
        self.answers = answers

        def handler_for(cmd):
            def handler(args):
                self.calls.append((cmd, args.model_dump(exclude_none=True)))
                answer = answers[cmd]
                if isinstance(answer, Exception):
                    raise answer
                return answer

            return handler

        self.server = CommandServer(
            Dispatcher({cmd: handler_for(cmd) for cmd in answers}, reference_dir=reference_dir),
            endpoint,
            ctx=ctx,
        )
        self.server.start()


@contextlib.contextmanager
def control_node(tmp_path, **options):
    """A control node on fake nodes; ``options`` go to ``ControlNode`` (no node checks by
    default: they would add status calls to what the fakes record)."""
    ctx = zmq.Context()
    name = f"inproc://control-test-{next(_names)}"
    endpoints = {
        node: NodeEndpoints(publish=f"{name}/{node}/pub", commands=f"{name}/{node}/cmd")
        for node in ("camera", "worker", "actuator")
    }
    publishers = {node: bus.make_pub(ctx, ep.publish, 100_000) for node, ep in endpoints.items()}
    settings = {
        "gain": 1.0,
        "leak": 0.0,
        "epsilon": 1e-3,
        "filter": "adaptive",
        "basis": "ptt+zernike",
        "n_stack": 1,
    }
    nodes = {
        "worker": FakeNode(
            ctx,
            endpoints["worker"].commands,
            {
                "status": {
                    "loop": "closed",
                    "iteration": 4,
                    "strehl_estimate": float("nan"),
                    "frames_received": 10,
                    "frames_dropped": 0,
                },
                "start": {"loop": "closed"},
                "stop": {"loop": "open"},
                "set": {"effective_iteration": 5, "frame_number": 40},
                "get": settings,
                "load-reference": {"path": "ref.npz", "command_id": 6, "settings": settings},
                "shutdown": {"stopping": True},
            },
            reference_dir=tmp_path,
        ),
        "camera": FakeNode(
            ctx,
            endpoints["camera"].commands,
            {
                "status": {"frame_rate_hz": 100.0, "true_strehl": 0.93, "rms_nm": 20.0},
                "set": {"frame_rate_hz": 50.0},
                "get": {"frame_rate_hz": 100.0},
                "shutdown": {"stopping": True},
            },
        ),
        "actuator": FakeNode(
            ctx,
            endpoints["actuator"].commands,
            {
                "status": {"commands_applied": 4, "commands_refused": 0, "command_id": 4},
                "flat": {"command_id": 5},
                "shutdown": {"stopping": True},
            },
        ),
    }
    stopped = []
    cfg = load_config(None)
    node = ControlNode(
        ctx,
        cfg,
        nodes=endpoints,
        telemetry=f"{name}/telemetry",
        node_timeout_s=0.3,
        commands_endpoint=f"{name}/commands",
        reference_dir=tmp_path,
        on_shutdown=lambda: stopped.append(True),
        **{"node_check_interval_s": None, **options},
    )
    node.start()
    client = Client(f"{name}/commands", timeout_s=3.0, ctx=ctx)
    try:
        yield {
            "client": client,
            "nodes": nodes,
            "node": node,
            "ctx": ctx,
            "name": name,
            "publishers": publishers,
            "stopped": stopped,
            "endpoints": endpoints,
        }
    finally:
        client.close()
        node.stop()
        for fake in nodes.values():
            if fake.server.running:
                fake.server.stop()
        for pub in publishers.values():
            pub.close(linger=0)
        ctx.destroy(linger=0)


@pytest.fixture
def control(tmp_path):
    with control_node(tmp_path) as harness:
        yield harness


def test_status_gathers_the_nodes_and_prints_as_json(control):
    status = control["client"].status()
    assert status["loop"] == "closed" and status["iteration"] == 4
    assert status["strehl_estimate"] is None  # NaN is reported as null
    assert status["frames_received"] == 10 and status["frames_dropped"] == 0
    assert status["commands_applied"] == 4 and status["true_strehl"] == 0.93
    assert status["frame_rate_hz"] == 100.0
    assert set(status["nodes"]) == {"camera", "worker", "actuator"}


def test_status_still_answers_with_a_node_down(control):
    control["nodes"]["worker"].server.stop()
    started = time.monotonic()
    status = control["client"].status()
    assert time.monotonic() - started < 2.0
    assert status["loop"] == "unknown"
    assert "did not answer" in status["nodes"]["worker"]["error"]
    assert status["true_strehl"] == 0.93
    with pytest.raises(CommandError) as refused:
        control["client"].start()
    assert refused.value.type == "node_unavailable"


def test_set_routes_the_frame_rate_to_the_camera_and_the_rest_to_the_worker(control):
    reply = control["client"].set(gain=0.3, frame_rate_hz=50.0)
    assert reply["effective_iteration"] == 5 and reply["camera"]["frame_rate_hz"] == 50.0
    assert control["nodes"]["worker"].calls[-1] == ("set", {"gain": 0.3})
    assert control["nodes"]["camera"].calls[-1] == ("set", {"frame_rate_hz": 50.0})


@pytest.fixture
def n_stack_on_the_camera(monkeypatch):
    """The parameter table with ``n_stack`` owned by the camera node: routing must follow it."""
    table = dict(params.PARAMETERS)
    table["n_stack"] = dataclasses.replace(table["n_stack"], owner="camera")
    monkeypatch.setattr(params, "PARAMETERS", MappingProxyType(table))


def test_set_and_get_go_to_the_node_the_parameter_table_names(tmp_path, n_stack_on_the_camera):
    with control_node(tmp_path, state_file=tmp_path / "state.json") as control:
        worker, camera = control["nodes"]["worker"], control["nodes"]["camera"]
        camera.answers["get"] = {"frame_rate_hz": 100.0, "n_stack": 4}
        reply = control["client"].set(gain=0.3, n_stack=4)
        assert _sets(camera) == [{"n_stack": 4}] and _sets(worker) == [{"gain": 0.3}]
        assert reply["camera"] == camera.answers["set"] and reply["effective_iteration"] == 5
        assert control["client"].get()["ff"]["n_stack"] == 4  # the camera's, not the worker's


def test_saved_settings_go_back_to_the_node_the_parameter_table_names(
    tmp_path, n_stack_on_the_camera
):
    path = tmp_path / "state.json"
    write_atomic(
        path, ControlState({"gain": 0.3, "n_stack": 4}, None, baseline(load_config(None))).encode()
    )
    with control_node(tmp_path, state_file=path, node_check_interval_s=0.05) as control:
        worker, camera = control["nodes"]["worker"], control["nodes"]["camera"]
        wait_until(lambda: _sets(worker) and _sets(camera), 5.0, "the saved settings to go out")
        assert _sets(worker) == [{"gain": 0.3}] and _sets(camera) == [{"n_stack": 4}]


def test_node_refusals_come_back_with_their_type(control):
    control["nodes"]["worker"].calls.clear()
    control["nodes"]["worker"].server.dispatcher._handlers["start"] = _raise(
        CommandFailed("the loop is paused", "invalid_state")
    )
    with pytest.raises(CommandError) as refused:
        control["client"].start()
    assert refused.value.type == "invalid_state" and "paused" in refused.value.message
    with pytest.raises(CommandError) as invalid:
        control["client"].set(gain=2.0)
    assert invalid.value.type == "invalid_args"  # validated by control, never forwarded
    assert not control["nodes"]["worker"].calls


def _raise(exc):
    def handler(args):
        raise exc

    return handler


def test_flat_opens_the_loop_before_flattening(control):
    assert control["client"].flat() == {"loop": "open", "command_id": 5}
    assert control["nodes"]["worker"].calls[-1][0] == "stop"
    assert control["nodes"]["actuator"].calls[-1][0] == "flat"


def test_get_returns_the_running_configuration(control):
    config = control["client"].get()
    assert config["ff"]["gain"] == 1.0 and config["camera"]["frame_rate_hz"] == 100.0
    assert config["control"]["commands"] == "tcp://127.0.0.1:7600"


def test_shutdown_reaches_every_node_then_the_process(control):
    reply = control["client"].shutdown()
    assert reply["nodes"] == {"camera": True, "worker": True, "actuator": True}
    assert control["stopped"] == [True]


def test_telemetry_is_relayed_and_a_stuck_subscriber_does_not_hold_it_up(control):
    ctx, name = control["ctx"], control["name"]
    stuck = bus.make_sub(ctx, f"{name}/telemetry", "telemetry.", 10)  # never read
    reader = Subscriber(ctx, f"{name}/telemetry", "telemetry.metrics")
    worker_pub = control["publishers"]["worker"]
    header = {
        "kind": "metrics",
        "iteration": 0,
        "strehl_estimate": 0.5,
        "residual_estimate_rad": 0.1,
        "latencies_us": {},
        "frames_received": 0,
        "frames_dropped": 0,
    }

    def relayed() -> bool:
        bus.send(worker_pub, bus.TOPIC_METRICS, header)
        try:
            reader.recv_topic(bus.TOPIC_METRICS, 0.05)
        except AssertionError:
            return False
        return True

    wait_until(relayed, 5.0, "the relay to connect both ends")
    forwarded = control["node"].forwarded
    for i in range(5000):
        bus.send(worker_pub, bus.TOPIC_METRICS, {**header, "iteration": i})
    # The stuck subscriber's queue (10) is long full; the relay keeps forwarding.
    wait_until(lambda: control["node"].forwarded >= forwarded + 4000, 5.0, "forwarding")
    last = None
    while reader.sock.poll(200):
        last = bus.recv(reader.sock)
    assert last is not None and last.header["iteration"] > 1000
    stuck.close(linger=0)
    reader.close()


# -- restarts and process death ---------------------------------------------------------------


def _sets(fake):
    return [args for cmd, args in fake.calls if cmd == "set"]


def _event(sub, event, **match):
    return sub.recv_topic(
        bus.TOPIC_EVENT,
        5.0,
        where=lambda m: (
            m.header["event"] == event and all(m.header.get(k) == v for k, v in match.items())
        ),
    ).header


def test_run_time_changes_are_saved_and_a_refused_one_is_not(tmp_path):
    path = tmp_path / "state.json"
    with control_node(tmp_path, state_file=path) as control:
        client, worker = control["client"], control["nodes"]["worker"]
        client.set(gain=0.3, frame_rate_hz=50.0)
        assert ControlState.decode(path.read_bytes()).settings == {
            "gain": 0.3,
            "frame_rate_hz": 50.0,
        }
        worker.answers["set"] = CommandFailed("no", "invalid_args")
        with pytest.raises(CommandError):
            client.set(leak=0.1)
        assert "leak" not in ControlState.decode(path.read_bytes()).settings
        client.load_reference("ref.npz")
        saved = ControlState.decode(path.read_bytes())
        # The reference's settings are the run-time settings now.
        assert saved.reference == "ref.npz" and saved.settings["gain"] == 1.0
        assert saved.settings["frame_rate_hz"] == 50.0
        state = client.status()["control"]["state"]
        assert state["reference"] == "ref.npz" and state["writes"] == 3


def test_a_set_that_cannot_be_saved_says_so(tmp_path):
    # Issue 15: with the state directory read-only or full, set answered ok and nothing more.
    path = tmp_path / "state.json"
    with control_node(tmp_path, state_file=path) as control:
        client = control["client"]
        assert client.set(gain=0.3)["saved"] is True
        path.unlink()
        path.mkdir()  # the state file cannot be replaced now (as a read-only directory)
        reply = client.set(gain=0.4)
        assert reply["saved"] is False and str(path) in reply["save_error"]
        assert control["nodes"]["worker"].calls[-1] == (
            "set",
            {"gain": 0.4},
        )  # applied all the same
        loaded = client.load_reference("ref.npz")
        assert loaded["saved"] is False
    with control_node(tmp_path) as control:  # no state file at all
        assert control["client"].set(gain=0.3)["saved"] is None


def test_a_node_refusal_is_quoted_once(control):
    # Issue 15: `set frame_rate_hz=...` refused by the camera came back as "set: set: ...".
    control["nodes"]["camera"].answers["set"] = CommandFailed("the camera refused it", "failed")
    with pytest.raises(CommandError) as refused:
        control["client"].set(frame_rate_hz=50.0)
    assert refused.value.message == "set: the camera refused it"


def test_saved_settings_are_sent_to_the_nodes_that_own_them_at_start(tmp_path):
    path = tmp_path / "state.json"
    saved = ControlState(
        {"gain": 0.3, "frame_rate_hz": 50.0}, "ref.npz", baseline(load_config(None))
    )
    write_atomic(path, saved.encode())
    with control_node(tmp_path, state_file=path, node_check_interval_s=0.05) as control:
        worker, camera = control["nodes"]["worker"], control["nodes"]["camera"]
        wait_until(lambda: _sets(worker) and _sets(camera), 5.0, "the saved settings to go out")
        assert _sets(worker) == [{"gain": 0.3}] and _sets(camera) == [{"frame_rate_hz": 50.0}]
        status = control["client"].status()
        assert status["control"]["state"]["restore"]["outcome"] == "restored"
        # What an operator reads: these values are the state file's, not the configuration's.
        assert status["restored_settings"] == ["frame_rate_hz", "gain"]


def test_settings_saved_on_another_configuration_are_not_sent(tmp_path):
    path = tmp_path / "state.json"
    other = baseline(load_config(None, ["ff.gain=0.5"]))
    write_atomic(path, ControlState({"gain": 0.3}, None, other).encode())
    with control_node(tmp_path, state_file=path, node_check_interval_s=0.05) as control:
        worker = control["nodes"]["worker"]
        wait_until(lambda: worker.calls, 5.0, "a node check")
        restore = control["client"].status()["control"]["state"]["restore"]
        assert restore["outcome"] == "ignored" and "ff" not in restore["reason"]
        assert "gain: 0.5 -> 1.0" in restore["reason"]
        assert (tmp_path / "state.json.corrupt").exists() and not _sets(worker)
        assert control["client"].status()["restored_settings"] == []


def test_a_node_that_dies_is_reported_lost_and_back_and_gets_the_saved_settings(tmp_path):
    options = {"state_file": tmp_path / "state.json", "node_check_interval_s": 0.05}
    with control_node(tmp_path, node_lost_s=0.3, **options) as control:
        client, ctx, name = control["client"], control["ctx"], control["name"]
        events = Subscriber(ctx, f"{name}/telemetry", bus.TOPIC_EVENT)
        try:
            client.set(gain=0.4)
            worker = control["nodes"]["worker"]
            worker.server.stop()  # the worker process dies
            lost = _event(events, "node_lost", target="worker")
            assert lost["last_seen_s"] >= 0.3
            status = client.status()
            assert status["nodes"]["worker"]["alive"] is False
            assert "lost" in status["nodes"]["worker"]["error"]  # known dead: not asked
            assert status["nodes"]["camera"]["alive"] is True and status["true_strehl"] == 0.93
            assert status["loop"] == "unknown"
            # systemd restarts it: a new process, with the configured settings.
            control["nodes"]["worker"] = reborn = FakeNode(
                ctx, control["endpoints"]["worker"].commands, worker.answers, tmp_path
            )
            back = _event(events, "node_back", target="worker")
            assert back["silent_s"] >= 0.3
            restored = _event(events, "state_restored", target="worker")
            assert restored["settings"] == {"gain": 0.4} and restored["cause"] == "node_back"
            assert _sets(reborn) == [{"gain": 0.4}]
            wait_until(
                lambda: client.status()["nodes"]["worker"]["alive"], 5.0, "the worker answering"
            )
        finally:
            events.close()


def test_a_node_restarted_faster_than_the_lost_time_is_noticed(tmp_path):
    with control_node(tmp_path, node_check_interval_s=0.05) as control:
        events = Subscriber(control["ctx"], f"{control['name']}/telemetry", bus.TOPIC_EVENT)
        try:
            camera = control["nodes"]["camera"]
            camera.answers["status"]["uptime_s"] = 100.0
            wait_until(lambda: len(camera.calls) >= 3, 5.0, "a few checks")
            camera.answers["status"]["uptime_s"] = 0.5
            assert _event(events, "node_restarted", target="camera")["silent_s"] == 0.0
        finally:
            events.close()
