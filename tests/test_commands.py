"""Command table (ffloop.commands), dispatcher and command server (ffloop.command_server)."""

from __future__ import annotations

import itertools
import os

import msgpack
import numpy as np
import pytest
import structlog
import zmq
from fuzzing import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from polling import wait_until

from ffloop import bus
from ffloop.client import Client
from ffloop.command_server import ERROR_TYPES, CommandServer, Dispatcher
from ffloop.commands import COMMANDS, CommandFailed, NoArgs, ReferenceArgs, SetArgs

ALL_COMMANDS = [
    "status",
    "start",
    "stop",
    "pause",
    "resume",
    "reset",
    "set",
    "get",
    "flat",
    "save-reference",
    "load-reference",
    "shutdown",
]

_inproc_names = itertools.count()


def echo_handlers():
    """Handlers that return what they were given, for every command."""

    def handler(args):
        if isinstance(args, ReferenceArgs):
            return {"path": str(args.resolved_path)}
        if isinstance(args, SetArgs):
            return args.changes()
        return "done"

    return dict.fromkeys(ALL_COMMANDS, handler)


@pytest.fixture
def dispatcher(tmp_path):
    return Dispatcher(echo_handlers(), reference_dir=tmp_path)


def request(dispatcher, cmd, args=None, **extra):
    body = {"cmd": cmd, **extra}
    if args is not None:
        body["args"] = args
    return msgpack.unpackb(dispatcher.dispatch(msgpack.packb(body)))


def assert_error(reply, error_type, *fragments):
    assert reply["ok"] is False, reply
    assert reply["error"]["type"] == error_type, reply
    for fragment in fragments:
        assert fragment in reply["error"]["message"], reply
    assert "result" not in reply


def assert_well_formed(raw):
    reply = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    assert isinstance(reply, dict)
    assert set(reply) - {"id"} in ({"ok", "result"}, {"ok", "error"})
    assert isinstance(reply["ok"], bool)
    if reply["ok"]:
        assert "result" in reply
    else:
        assert set(reply["error"]) == {"type", "message"}
        assert reply["error"]["type"] in ERROR_TYPES
        assert isinstance(reply["error"]["message"], str)
    if "id" in reply:
        assert type(reply["id"]) in (int, str)
    return reply


class TestTable:
    def test_table_holds_exactly_the_documented_commands(self):
        assert list(COMMANDS) == ALL_COMMANDS
        assert COMMANDS["set"].args is SetArgs
        assert COMMANDS["save-reference"].args is ReferenceArgs
        assert COMMANDS["load-reference"].args is ReferenceArgs
        for name in set(ALL_COMMANDS) - {"set", "save-reference", "load-reference"}:
            assert COMMANDS[name].args is NoArgs

    def test_table_is_read_only(self):
        with pytest.raises(TypeError):
            COMMANDS["evil"] = COMMANDS["status"]

    def test_unknown_handler_names_are_refused(self, tmp_path):
        with pytest.raises(ValueError, match="no such command"):
            Dispatcher({"self_destruct": lambda args: None})

    def test_path_handlers_need_a_reference_dir(self):
        with pytest.raises(ValueError, match="reference_dir"):
            Dispatcher({"load-reference": lambda args: None})

    def test_handlers_must_be_callable(self):
        with pytest.raises(TypeError, match="callable"):
            Dispatcher({"status": "not a function"})


class TestDispatch:
    def test_ok_reply_carries_result_and_echoes_id(self, dispatcher):
        assert request(dispatcher, "status", id=41) == {"ok": True, "result": "done", "id": 41}
        assert request(dispatcher, "status", {}, id="abc") == {
            "ok": True,
            "result": "done",
            "id": "abc",
        }
        assert request(dispatcher, "start") == {"ok": True, "result": "done"}

    def test_handler_receives_the_validated_model(self, tmp_path):
        received = []
        d = Dispatcher({"set": received.append, "stop": received.append})
        request(d, "set", {"gain": 0.5, "n_stack": 4, "basis": "ptt+zernike"})
        request(d, "stop")
        args, no_args = received
        assert isinstance(args, SetArgs)
        assert args.changes() == {"gain": 0.5, "n_stack": 4, "basis": "ptt+zernike"}
        assert args.leak is None
        assert isinstance(no_args, NoArgs)

    @pytest.mark.parametrize(
        "args",
        [
            {"gain": 1},
            {"gain": 1e-3},
            {"leak": 0},
            {"leak": 0.5},
            {"basis": "none"},
            {"basis": "zernike"},
            {"epsilon": 1e-6},
            {"epsilon": 1.0},
            {"filter": "adaptive"},
            {"n_stack": 1},
            {"n_stack": 100},
            {"frame_rate_hz": 0.1},
            {"frame_rate_hz": 2000.0},
        ],
    )
    def test_set_accepts_values_at_the_edges_of_their_range(self, dispatcher, args):
        assert request(dispatcher, "set", args) == {"ok": True, "result": args}

    @pytest.mark.parametrize(
        ("args", "fragments"),
        [
            ({"gain": 0}, ["gain", "0.001 <= gain <= 1", "got 0"]),
            ({"gain": 1e-300}, ["gain", "0.001 <= gain <= 1"]),
            ({"gain": 1.5}, ["gain", "0.001 <= gain <= 1"]),
            ({"gain": "0.5"}, ["gain", "valid number"]),
            ({"gain": True}, ["gain"]),
            ({"gain": float("nan")}, ["gain"]),
            ({"leak": 1}, ["leak", "0 <= leak <= 0.5"]),
            ({"leak": -0.1}, ["leak"]),
            ({"basis": "fourier"}, ["basis", "'ptt', 'zernike', 'ptt+zernike', 'none'"]),
            ({"epsilon": 0}, ["epsilon", "1e-06 <= epsilon <= 1"]),
            ({"epsilon": 5e-324}, ["epsilon", "1e-06 <= epsilon <= 1"]),
            ({"epsilon": float("inf")}, ["epsilon"]),
            ({"filter": "kalman"}, ["filter", "'adaptive', 'none'"]),
            ({"n_stack": 0}, ["n_stack", "1 <= n_stack <= 100"]),
            ({"n_stack": 1000}, ["n_stack", "1 <= n_stack <= 100"]),
            ({"n_stack": 10**9}, ["n_stack", "1 <= n_stack <= 100"]),
            ({"n_stack": 2.0}, ["n_stack", "integer"]),
            ({"frame_rate_hz": -5}, ["frame_rate_hz", "0.1 <= frame_rate_hz <= 100000"]),
            ({"frame_rate_hz": 1e-9}, ["frame_rate_hz", "0.1 <= frame_rate_hz"]),
            ({"gian": 0.5}, ["unexpected argument 'gian'", "allowed: gain, leak, basis"]),
            ({}, ["at least one parameter", "gain"]),
        ],
    )
    def test_set_refuses_bad_values_naming_field_and_range(self, dispatcher, args, fragments):
        assert_error(request(dispatcher, "set", args, id=1), "invalid_args", "set: ", *fragments)

    def test_commands_without_arguments_refuse_some(self, dispatcher):
        reply = request(dispatcher, "start", {"now": True})
        assert_error(reply, "invalid_args", "start", "takes no arguments", "now")

    @pytest.mark.parametrize(
        "cmd", ["launch", "", "__class__", "dispatch", "_handlers", "STATUS", "set "]
    )
    def test_unknown_commands_are_refused_listing_the_known_ones(self, dispatcher, cmd):
        reply = request(dispatcher, cmd, id=5)
        assert_error(reply, "unknown_command", "known: status, start")
        assert reply["id"] == 5

    @pytest.mark.parametrize(
        ("raw", "fragment"),
        [
            (b"\xc1", "cannot decode"),
            (b"", "cannot decode"),
            (b"\x92\x01", "cannot decode"),
            (msgpack.packb([1, 2]), "must be a map"),
            (msgpack.packb("status"), "must be a map"),
            (msgpack.packb({}), "'cmd'"),
            (msgpack.packb({"cmd": 3}), "'cmd'"),
            (msgpack.packb({"cmd": b"status"}), "'cmd'"),
            (msgpack.packb({"cmd": "set", "args": [1]}), "'args' must be a map"),
            (msgpack.packb({"cmd": "set", "args": None}), "'args' must be a map"),
            (msgpack.packb({"cmd": "set", "args": {b"gain": 1}}), "names must be strings"),
            (msgpack.packb({"cmd": "status", "extra": 1}), "unexpected request field"),
            (msgpack.packb({"cmd": "status", "id": 1.5}), "'id'"),
            (msgpack.packb({"cmd": "status", "id": "x" * 300}), "'id'"),
            (msgpack.packb({1: "status"}), "cannot decode"),
            (msgpack.packb({"cmd": "status"}) + b"\x00", "cannot decode"),
        ],
    )
    def test_malformed_requests_get_malformed_errors(self, dispatcher, raw, fragment):
        reply = assert_well_formed(dispatcher.dispatch(raw))
        assert_error(reply, "malformed", fragment)

    def test_malformed_request_still_echoes_a_valid_id(self, dispatcher):
        reply = msgpack.unpackb(
            dispatcher.dispatch(msgpack.packb({"cmd": 7, "id": 12})), strict_map_key=False
        )
        assert_error(reply, "malformed")
        assert reply["id"] == 12

    def test_oversize_requests_are_refused(self, tmp_path):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path, max_request_bytes=100)
        raw = msgpack.packb({"cmd": "status", "id": "x" * 200})
        assert_error(msgpack.unpackb(d.dispatch(raw)), "oversize", "at most 100")
        assert d.counters["oversize"] == 1

    @pytest.mark.parametrize(
        "raw",
        [
            # {"cmd": "status", "cmd": "shutdown"}: the last key won and shut the daemon down
            b"\x82\xa3cmd\xa6status\xa3cmd\xa8shutdown",
            # "gain" twice inside args
            b"\x82\xa3cmd\xa3set\xa4args\x82\xa4gain\xcb?\xe0"
            + bytes(6)
            + b"\xa4gain\xcb?\xf0"
            + bytes(6),
        ],
        ids=["cmd twice", "argument twice"],
    )
    def test_a_key_given_twice_is_malformed_and_nothing_runs(self, raw):
        calls = []
        d = Dispatcher({"status": calls.append, "shutdown": calls.append, "set": calls.append})
        assert_error(msgpack.unpackb(d.dispatch(raw)), "malformed", "appears twice")
        assert calls == []

    def test_garbage_is_logged_rate_limited_with_its_count(self, tmp_path):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path, max_request_bytes=100)
        with structlog.testing.capture_logs() as logs:
            for _ in range(5):
                d.dispatch(b"\x00" * 200)
                d.dispatch(b"\xc1")
        lines = [(e["error_type"], e["count"]) for e in logs if e["event"] == "requests refused"]
        assert lines == [("oversize", 1), ("malformed", 1)]  # then quiet for 10 s
        assert d.counters["oversize"] == 5 and d.counters["malformed"] == 5

    def test_known_command_without_handler_is_unsupported(self):
        d = Dispatcher({"status": lambda args: "ok"})
        assert_error(request(d, "flat"), "unsupported", "flat")
        assert_error(request(d, "load-reference", {"path": "x"}), "unsupported")

    def test_handler_exception_becomes_handler_error(self):
        def boom(args):
            raise RuntimeError("actuator on fire")

        d = Dispatcher({"flat": boom})
        assert_error(request(d, "flat", id=3), "handler_error", "RuntimeError", "actuator on fire")
        assert d.counters["handler_error"] == 1

    def test_command_failed_sets_the_error_type(self):
        def refuse(args):
            raise CommandFailed("loop is not paused", type="invalid_state")

        d = Dispatcher({"resume": refuse})
        assert_error(request(d, "resume"), "invalid_state", "resume: loop is not paused")
        assert d.counters["failed"] == 1

    def test_command_failed_type_must_be_an_identifier(self):
        with pytest.raises(ValueError, match="error type"):
            CommandFailed("x", type="Bad Type!")

    def test_numpy_results_are_converted(self, tmp_path):
        d = Dispatcher(
            {
                "get": lambda args: {"gain": np.float32(0.25), "modes": np.arange(3)},
                "status": lambda args: tmp_path,
            }
        )
        assert request(d, "get")["result"] == {"gain": 0.25, "modes": [0, 1, 2]}
        assert request(d, "status")["result"] == os.fspath(tmp_path)

    def test_unserialisable_result_becomes_handler_error(self):
        d = Dispatcher({"status": lambda args: {"lock": object()}})
        assert_error(request(d, "status", id=2), "handler_error", "not serialisable")

    def test_counters_count_every_outcome(self, dispatcher):
        request(dispatcher, "status")
        request(dispatcher, "set", {"gain": 9})
        request(dispatcher, "nope")
        dispatcher.dispatch(b"\xc1")
        counters = dispatcher.counters
        assert counters["ok"] == 1
        assert counters["invalid_args"] == 1
        assert counters["unknown_command"] == 1
        assert counters["malformed"] == 1
        assert set(counters) == {"ok", *ERROR_TYPES}


class TestReferencePaths:
    def test_relative_paths_resolve_inside_the_reference_dir(self, dispatcher, tmp_path):
        reply = request(dispatcher, "save-reference", {"path": "ref.fits"})
        assert reply == {"ok": True, "result": {"path": str(tmp_path.resolve() / "ref.fits")}}
        reply = request(dispatcher, "load-reference", {"path": "night1/../night2/ref.fits"})
        assert reply["result"]["path"] == str(tmp_path.resolve() / "night2" / "ref.fits")

    @pytest.mark.parametrize(
        ("path", "fragment"),
        [
            ("../secret.fits", "outside the reference directory"),
            ("a/../../secret.fits", "outside the reference directory"),
            ("/etc/passwd", "must be relative"),
            (".", "outside the reference directory"),
            ("ref\x00.fits", "NUL"),
            ("", "path"),
            ("x" * 300, "path"),
        ],
    )
    def test_paths_escaping_the_reference_dir_are_refused(self, dispatcher, path, fragment):
        for cmd in ("save-reference", "load-reference"):
            reply = request(dispatcher, cmd, {"path": path})
            assert_error(reply, "invalid_args", fragment)

    def test_symlink_pointing_outside_is_refused(self, tmp_path):
        refs = tmp_path / "refs"
        refs.mkdir()
        (refs / "escape").symlink_to(tmp_path)
        d = Dispatcher(echo_handlers(), reference_dir=refs)
        reply = request(d, "load-reference", {"path": "escape/other.fits"})
        assert_error(reply, "invalid_args", "outside the reference directory")

    def test_path_is_required_and_typed(self, dispatcher):
        assert_error(request(dispatcher, "save-reference", {}), "invalid_args", "path")
        assert_error(request(dispatcher, "save-reference", {"path": 3}), "invalid_args", "path")

    def test_model_refuses_validation_without_a_reference_dir(self):
        with pytest.raises(ValueError, match="no reference directory"):
            ReferenceArgs.model_validate({"path": "ref.fits"})


# Requests shaped like real ones but with arbitrary contents.
_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=12)
)
_objects = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4), inner, max_size=4)
    ),
    max_leaves=12,
)
_arg_names = st.sampled_from([*SetArgs.model_fields, "path", "bogus"]) | st.text(max_size=8)
_requests = st.fixed_dictionaries(
    {},
    optional={
        "cmd": st.sampled_from(ALL_COMMANDS) | _objects,
        "args": st.dictionaries(_arg_names, _objects | st.sampled_from(["ptt", "../x"])) | _objects,
        "id": st.integers(-(2**63), 2**64 - 1) | st.text(max_size=300) | _objects,
        "extra": _objects,
    },
)


def test_soak_runs_ask_for_more_examples(monkeypatch):
    monkeypatch.delenv("FFLOOP_FUZZ_EXAMPLES", raising=False)
    assert examples(800) == 800
    monkeypatch.setenv("FFLOOP_FUZZ_EXAMPLES", "100000")
    assert examples(800) == 100000
    for bad in ("0", "many"):
        monkeypatch.setenv("FFLOOP_FUZZ_EXAMPLES", bad)
        with pytest.raises(ValueError, match="FFLOOP_FUZZ_EXAMPLES"):
            examples(800)


class TestFuzz:
    @settings(max_examples=examples(800), deadline=None)
    @given(raw=st.binary(max_size=256))
    def test_random_bytes_always_get_a_well_formed_reply(self, raw, tmp_path_factory):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path_factory.getbasetemp())
        assert_well_formed(d.dispatch(raw))

    @settings(max_examples=examples(800), deadline=None)
    @given(obj=_objects)
    def test_random_msgpack_objects_always_get_a_well_formed_reply(self, obj, tmp_path_factory):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path_factory.getbasetemp())
        assert_well_formed(d.dispatch(msgpack.packb(obj)))

    @settings(
        max_examples=examples(1200), deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )
    @given(req=_requests)
    def test_request_shaped_objects_always_get_a_well_formed_reply(self, req, tmp_path_factory):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path_factory.getbasetemp())
        reply = assert_well_formed(d.dispatch(msgpack.packb(req)))
        if reply["ok"]:
            assert req["cmd"] in COMMANDS
        assert sum(d.counters.values()) == 1


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


def raw_client(ctx, endpoint, kind=zmq.REQ):
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 2000)
    sock.connect(endpoint)
    return sock


class TestCommandServer:
    def test_serves_requests_over_inproc(self, ctx, dispatcher):
        endpoint = f"inproc://test-commands-{next(_inproc_names)}"
        with CommandServer(dispatcher, endpoint, ctx=ctx) as server:
            sock = raw_client(ctx, server.endpoint)
            try:
                sock.send(msgpack.packb({"cmd": "status", "id": 1}))
                assert msgpack.unpackb(sock.recv()) == {"ok": True, "result": "done", "id": 1}
                sock.send(b"garbage")
                assert_error(msgpack.unpackb(sock.recv()), "malformed")
            finally:
                sock.close()
            assert server.counters["requests"] == 2
            assert server.counters["ok"] == 1
            assert server.counters["malformed"] == 1
        assert not server.running

    def test_multipart_garbage_is_answered_and_counted(self, ctx, dispatcher):
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as server:
            sock = raw_client(ctx, server.endpoint)
            try:
                sock.send_multipart([b"part one", b"part two"])
                assert_error(msgpack.unpackb(sock.recv()), "malformed", "one part")
            finally:
                sock.close()
            assert server.counters["multipart"] == 1

    def test_dealer_without_delimiter_is_answered(self, ctx, dispatcher):
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as server:
            sock = raw_client(ctx, server.endpoint, zmq.DEALER)
            try:
                sock.send(msgpack.packb({"cmd": "get"}))
                assert msgpack.unpackb(sock.recv()) == {"ok": True, "result": "done"}
            finally:
                sock.close()

    def test_oversize_inproc_request_gets_an_error(self, ctx, tmp_path):
        d = Dispatcher(echo_handlers(), reference_dir=tmp_path, max_request_bytes=64)
        endpoint = f"inproc://test-commands-{next(_inproc_names)}"
        with CommandServer(d, endpoint, ctx=ctx, max_msg_size=64) as server:
            sock = raw_client(ctx, server.endpoint)
            try:
                sock.send(b"\x00" * 1000)
                assert_error(msgpack.unpackb(sock.recv()), "oversize")
            finally:
                sock.close()
            assert server.counters["oversize"] == 1

    @pytest.mark.parametrize("size", [65 * 1024, 8 * 1024 * 1024])
    def test_an_oversize_tcp_request_is_answered_and_counted(self, ctx, dispatcher, size):
        # Issue 15: 65 kB to 100 MB got no reply and the counter stayed 0 (MAXMSGSIZE).
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as server:
            sock = raw_client(ctx, server.endpoint)
            sock.setsockopt(zmq.RCVTIMEO, 30_000)
            try:
                sock.send(b"\x00" * size)
                assert_error(msgpack.unpackb(sock.recv()), "oversize", f"{size} bytes")
            finally:
                sock.close()
            assert server.counters["oversize"] == 1

    def test_replies_zeromq_cannot_queue_are_counted_in_send_failed(self, ctx):
        # Issue 15: 20 000 pipelined DEALER requests, 4500 replies dropped, send_failed 0.
        # Replies as large as a status, so that the kernel's buffers cannot hold them all.
        dispatcher = Dispatcher({"status": lambda args: "x" * 10_000})
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as server:
            sock = raw_client(ctx, server.endpoint, zmq.DEALER)
            sock.setsockopt(zmq.RCVHWM, 10)
            sock.setsockopt(zmq.SNDHWM, 0)
            request_parts = [b"", msgpack.packb({"cmd": "status"})]
            n = 3000
            try:
                for _ in range(n):
                    sock.send_multipart(request_parts)
                wait_until(lambda: server.counters["requests"] == n, 60.0, "every request served")
                replies = 0
                while sock.poll(500):
                    sock.recv_multipart()
                    replies += 1
            finally:
                sock.close()
            counters = server.counters
            assert counters["send_failed"] > 0
            assert replies + counters["send_failed"] == n

    def test_oversize_tcp_peer_is_cut_off_and_server_keeps_serving(self, ctx, dispatcher):
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx, max_msg_size=1024) as server:
            big = raw_client(ctx, server.endpoint)
            big.setsockopt(zmq.RCVTIMEO, 200)
            try:
                big.send(b"\x00" * 10_000)
                with pytest.raises(zmq.Again):
                    big.recv()
            finally:
                big.close()
            good = raw_client(ctx, server.endpoint)
            try:
                good.send(msgpack.packb({"cmd": "status"}))
                assert msgpack.unpackb(good.recv())["ok"] is True
            finally:
                good.close()
            assert server.counters["requests"] == 1

    def test_bind_failure_is_raised_by_start(self, ctx, dispatcher):
        with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as first:
            second = CommandServer(dispatcher, first.endpoint, ctx=ctx)
            with pytest.raises(bus.BusError, match="cannot bind"):
                second.start()
            assert not second.running

    def test_handler_can_stop_the_server_after_replying(self, ctx):
        holder = {}

        def shutdown(args):
            holder["server"].request_stop()
            return "bye"

        server = CommandServer(Dispatcher({"shutdown": shutdown}), "tcp://127.0.0.1:0", ctx=ctx)
        holder["server"] = server
        server.start()
        sock = raw_client(ctx, server.endpoint)
        try:
            sock.send(msgpack.packb({"cmd": "shutdown"}))
            assert msgpack.unpackb(sock.recv()) == {"ok": True, "result": "bye"}
        finally:
            sock.close()
        assert server.wait(5)
        assert not server.running

    def test_start_twice_is_an_error(self, ctx, dispatcher):
        server = CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx)
        with server, pytest.raises(RuntimeError, match="already"):
            server.start()

    def test_endpoint_before_start_is_an_error(self, ctx, dispatcher):
        with pytest.raises(RuntimeError, match="not started"):
            _ = CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx).endpoint


# Frames as a misbehaving DEALER peer would send them: any number of parts, empty ones
# (routing delimiters) among them, bodies from garbage to well-formed requests.
_bodies = (
    st.binary(max_size=300)
    | _requests.map(lambda req: msgpack.packb(req))
    | st.sampled_from([b"", msgpack.packb({"cmd": "status", "id": 7})])
).filter(lambda body: len(body) <= 1024)  # larger parts are cut off by MAXMSGSIZE: no reply
_multipart = st.lists(_bodies, min_size=1, max_size=6)


@pytest.fixture
def fuzzed_server(ctx, tmp_path):
    d = Dispatcher(echo_handlers(), reference_dir=tmp_path, max_request_bytes=256)
    with CommandServer(d, "tcp://127.0.0.1:0", ctx=ctx, max_msg_size=1024) as server:
        yield server


def expected_reply_frames(frames):
    """What a DEALER gets back: the routing parts up to the first empty one, then one reply."""
    end = next((i for i, frame in enumerate(frames) if frame == b""), -1)
    return frames[: end + 1]


class TestSocketFuzz:
    @settings(
        max_examples=examples(1000),
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )
    @given(frames=_multipart)
    def test_random_multipart_messages_always_get_one_reply(self, ctx, fuzzed_server, frames):
        before = fuzzed_server.counters
        sock = raw_client(ctx, fuzzed_server.endpoint, zmq.DEALER)
        try:
            sock.send_multipart(frames)
            reply = sock.recv_multipart()
        finally:
            sock.close()
        envelope = expected_reply_frames(frames)
        assert reply[:-1] == envelope
        decoded = assert_well_formed(reply[-1])
        after = fuzzed_server.counters
        assert after["requests"] == before["requests"] + 1
        outcomes = ("ok", "multipart", *ERROR_TYPES)
        assert sum(after[k] for k in outcomes) == sum(before[k] for k in outcomes) + 1
        if len(frames) - len(envelope) != 1:
            assert decoded["error"]["type"] == "malformed"
            assert after["multipart"] == before["multipart"] + 1

    def test_flood_of_mixed_requests_and_oversize_peers_is_all_answered(self, ctx, fuzzed_server):
        n = 2000
        valid = msgpack.packb({"cmd": "status"})
        kinds = [valid, b"\xc1garbage", b"", msgpack.packb({"cmd": "rm -rf"}), b"x" * 300]
        sock = raw_client(ctx, fuzzed_server.endpoint, zmq.DEALER)
        oversize = []
        try:
            for i in range(n):  # pipelined: no waiting for replies
                sock.send_multipart([b"", kinds[i % len(kinds)]])
                if i % 500 == 0:  # peers ZeroMQ cuts off at MAXMSGSIZE, mid-flood
                    big = raw_client(ctx, fuzzed_server.endpoint, zmq.DEALER)
                    big.send_multipart([b"", b"\x00" * 5000])
                    oversize.append(big)
            replies = [msgpack.unpackb(sock.recv_multipart()[-1]) for _ in range(n)]
            for big in oversize:
                big.setsockopt(zmq.RCVTIMEO, 100)
                with pytest.raises(zmq.Again):
                    big.recv_multipart()
        finally:
            sock.close()
            for big in oversize:
                big.close()
        assert sum(r["ok"] for r in replies) == n // len(kinds)
        counters = fuzzed_server.counters
        assert counters["requests"] == n  # the oversize messages never reached the server
        assert counters["ok"] == n // len(kinds)
        assert counters["malformed"] == 2 * n // len(kinds)  # garbage and the empty body
        assert counters["unknown_command"] == n // len(kinds)
        assert counters["oversize"] == n // len(kinds)  # 300 bytes: under MAXMSGSIZE, over 256
        with Client(fuzzed_server.endpoint, 2.0, ctx=ctx) as client:
            assert client.status() == "done"  # still serving
