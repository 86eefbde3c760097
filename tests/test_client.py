"""Command client and telemetry subscriber of ffloop.client, against real sockets."""

from __future__ import annotations

import socket
import threading

import msgpack
import numpy as np
import pytest
import zmq

from ffloop import bus
from ffloop.client import Client, ClientTimeout, CommandError, ProtocolError, TelemetrySubscriber
from ffloop.command_server import CommandServer, Dispatcher
from ffloop.commands import COMMANDS, NoArgs, ReferenceArgs, SetArgs


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
def calls():
    return []


@pytest.fixture
def server(ctx, tmp_path, calls):
    def handler_for(name):
        def handler(args):
            calls.append((name, args))
            return {"cmd": name}

        return handler

    dispatcher = Dispatcher({name: handler_for(name) for name in COMMANDS}, reference_dir=tmp_path)
    with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as running:
        yield running


@pytest.fixture
def client(ctx, server):
    with Client(server.endpoint, timeout_s=2.0, ctx=ctx) as c:
        yield c


def free_tcp_endpoint():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{probe.getsockname()[1]}"


class FakeServer:
    """A ROUTER that answers the n-th request with ``replies[n]`` (None: never answer)."""

    def __init__(self, ctx, replies):
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, 5000)
        self.endpoint = bus.attach(self.sock, "tcp://127.0.0.1:0", bind=True)
        self.replies = replies
        self.requests = []
        self.thread = threading.Thread(target=self._serve)

    def _serve(self):
        for reply in self.replies:
            try:
                identity, delimiter, body = self.sock.recv_multipart()
            except zmq.Again:
                return
            request = msgpack.unpackb(body)
            self.requests.append((identity, request))
            if reply is not None:
                payload = reply(request) if callable(reply) else reply
                self.sock.send_multipart([identity, delimiter, payload])

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc_info):
        self.thread.join(5)
        self.sock.close()


class TestCommands:
    @pytest.mark.parametrize(
        ("method", "cmd"),
        [
            ("status", "status"),
            ("start", "start"),
            ("stop", "stop"),
            ("pause", "pause"),
            ("resume", "resume"),
            ("reset", "reset"),
            ("get", "get"),
            ("flat", "flat"),
            ("shutdown", "shutdown"),
        ],
    )
    def test_each_method_sends_its_command(self, client, calls, method, cmd):
        assert getattr(client, method)() == {"cmd": cmd}
        ((name, args),) = calls
        assert name == cmd
        assert isinstance(args, NoArgs)

    def test_set_sends_the_parameters(self, client, calls):
        assert client.set(gain=0.4, basis="zernike", n_stack=3) == {"cmd": "set"}
        ((name, args),) = calls
        assert name == "set"
        assert isinstance(args, SetArgs)
        assert args.changes() == {"gain": 0.4, "basis": "zernike", "n_stack": 3}

    def test_reference_paths_reach_the_handler_resolved(self, client, calls, tmp_path):
        client.save_reference("ref.fits")
        client.load_reference("old/ref.fits")
        (save, save_args), (load, load_args) = calls
        assert (save, load) == ("save-reference", "load-reference")
        assert isinstance(save_args, ReferenceArgs)
        assert save_args.resolved_path == tmp_path.resolve() / "ref.fits"
        assert load_args.resolved_path == tmp_path.resolve() / "old" / "ref.fits"

    def test_numpy_scalars_are_sent_as_plain_numbers(self, client, calls):
        client.set(gain=np.float32(0.5), n_stack=np.int64(2))
        assert calls[0][1].changes() == {"gain": 0.5, "n_stack": 2}
        with pytest.raises(TypeError, match="cannot send"):
            client.set(gain=np.zeros(2))

    def test_generic_call(self, client, calls):
        assert client.call("status") == {"cmd": "status"}
        assert client.call("set", leak=0.1) == {"cmd": "set"}
        assert calls[1][1].leak == 0.1

    def test_refused_command_raises_command_error(self, client, calls):
        with pytest.raises(CommandError) as excinfo:
            client.set(gain=5)
        assert excinfo.value.type == "invalid_args"
        assert "gain" in excinfo.value.message
        assert "0.001 <= gain <= 1" in str(excinfo.value)
        with pytest.raises(CommandError) as excinfo:
            client.call("self-destruct")
        assert excinfo.value.type == "unknown_command"
        with pytest.raises(CommandError) as excinfo:
            client.load_reference("../../etc/passwd")
        assert excinfo.value.type == "invalid_args"
        assert calls == []

    def test_client_keeps_working_after_an_error(self, client):
        with pytest.raises(CommandError):
            client.set(basis="bogus")
        assert client.status() == {"cmd": "status"}

    def test_close_and_reuse(self, client):
        client.status()
        client.close()
        assert client.status() == {"cmd": "status"}

    def test_defaults(self, ctx):
        c = Client(ctx=ctx)
        assert c.endpoint == "tcp://127.0.0.1:7600"
        assert c.timeout_s == 2.0
        c.close()
        with pytest.raises(ValueError, match="timeout_s"):
            Client(timeout_s=0, ctx=ctx)
        with pytest.raises(ValueError, match="endpoint"):
            Client("localhost:7600", ctx=ctx)


class TestTimeouts:
    def test_timeout_then_recovery_with_a_fresh_socket(self, ctx, tmp_path):
        endpoint = free_tcp_endpoint()
        with Client(endpoint, timeout_s=0.2, ctx=ctx) as c:
            with pytest.raises(ClientTimeout, match="no reply to 'status'"):
                c.status()
            # A REQ socket that timed out cannot send again: the client must replace it.
            dispatcher = Dispatcher({"status": lambda args: "up"})
            with CommandServer(dispatcher, endpoint, ctx=ctx) as server:
                assert c.status() == "up"
                assert c.status() == "up"
                # The lost request never reached the new server.
                assert server.counters["requests"] == 2

    def test_client_timeout_is_a_timeout_error(self, ctx):
        client = Client(free_tcp_endpoint(), timeout_s=0.05, ctx=ctx)
        with client, pytest.raises(TimeoutError):
            client.get()

    def test_retry_goes_out_on_a_new_socket(self, ctx):
        def answer(request):
            return msgpack.packb({"ok": True, "result": "second", "id": request["id"]})

        with (
            FakeServer(ctx, [None, answer]) as fake,
            Client(fake.endpoint, timeout_s=0.2, retries=1, ctx=ctx) as c,
        ):
            assert c.status() == "second"
        (first_identity, first), (second_identity, second) = fake.requests
        assert first_identity != second_identity
        assert first == second == {"cmd": "status", "args": {}, "id": first["id"]}

    @pytest.mark.parametrize(
        ("reply", "match"),
        [
            (b"\xc1", "not valid msgpack"),
            (msgpack.packb([True]), "boolean 'ok'"),
            (msgpack.packb({"ok": "yes"}), "boolean 'ok'"),
            (msgpack.packb({"ok": True}), "without 'result'"),
            (msgpack.packb({"ok": False, "error": "bad"}), "type and message"),
            (msgpack.packb({"ok": True, "result": 1, "id": 999}), "does not match"),
        ],
    )
    def test_malformed_replies_raise_protocol_error(self, ctx, reply, match):
        with (
            FakeServer(ctx, [reply]) as fake,
            Client(fake.endpoint, ctx=ctx) as c,
            pytest.raises(ProtocolError, match=match),
        ):
            c.status()


def publish_until_received(pub, sub):
    """Publish probes until the subscriber gets one; then drain up to a final marker."""
    for _ in range(500):
        bus.send(pub, "telemetry.event", {"kind": "event", "event": "probe"})
        try:
            sub.recv(timeout_s=0.01)
            break
        except ClientTimeout:
            continue
    else:
        raise AssertionError("subscriber never received a probe")
    bus.send(pub, "telemetry.event", {"kind": "event", "event": "marker"})
    while sub.recv(timeout_s=2).header["event"] != "marker":
        continue  # skip until the awaited message


METRICS = {
    "kind": "metrics",
    "iteration": 12,
    "strehl_estimate": 0.82,
    "residual_estimate_rad": 0.31,
    "latencies_us": {"wfs": 120.5, "total": 410.0},
    "frames_received": 1000,
    "frames_dropped": 2,
}


class TestTelemetrySubscriber:
    @pytest.fixture
    def pub_sub(self, ctx):
        pub = bus.make_pub(ctx, "tcp://127.0.0.1:0", sndhwm=100)
        sub = TelemetrySubscriber(bus.last_endpoint(pub), timeout_s=2.0, ctx=ctx)
        publish_until_received(pub, sub)
        yield pub, sub
        sub.close()
        pub.close()

    def test_yields_decoded_messages(self, pub_sub):
        pub, sub = pub_sub
        image = np.arange(6, dtype="<f4").reshape(2, 3)
        frame_header = {
            "kind": "frame",
            "frame_number": 5,
            "timestamp_ns": 1,
            "exposure_s": 0.001,
            "saturated": False,
            "command_id": 4,
        }
        bus.send(pub, bus.TOPIC_METRICS, METRICS)
        bus.send(pub, bus.TOPIC_TELEMETRY_FRAME, frame_header, image)
        received = []
        for message in sub:
            received.append(message)
            if len(received) == 2:
                break
        (metrics_topic, metrics, no_arrays), (frame_topic, _, arrays) = received
        assert metrics_topic == "telemetry.metrics"
        assert metrics["latencies_us"] == {"wfs": 120.5, "total": 410.0}
        assert metrics["frames_dropped"] == 2
        assert no_arrays == ()
        assert frame_topic == "telemetry.frame"
        np.testing.assert_array_equal(arrays[0], image)

    def test_malformed_messages_are_skipped_and_counted(self, pub_sub):
        pub, sub = pub_sub
        pub.send_multipart([b"telemetry.metrics", b"\xc1"])
        pub.send_multipart([b"telemetry.metrics", msgpack.packb({"v": 99})])
        bus.send(pub, bus.TOPIC_METRICS, METRICS)
        assert sub.recv().header["iteration"] == 12
        assert sub.malformed == 2
        assert sub.malformed_by_reason == {"header": 2}

    def test_only_subscribed_topics_arrive(self, ctx):
        pub = bus.make_pub(ctx, "tcp://127.0.0.1:0", sndhwm=100)
        sub = TelemetrySubscriber(
            bus.last_endpoint(pub), topics=["telemetry.metrics", "telemetry.event"], ctx=ctx
        )
        try:
            publish_until_received(pub, sub)
            bus.send(pub, bus.TOPIC_TELEMETRY_FRAME, {**METRICS, "kind": "event", "event": "x"})
            bus.send(pub, bus.TOPIC_METRICS, METRICS)
            assert sub.recv(timeout_s=2).topic == "telemetry.metrics"
        finally:
            sub.close()
            pub.close()

    def test_timeout_raises_client_timeout(self, pub_sub):
        _, sub = pub_sub
        with pytest.raises(ClientTimeout, match="no telemetry"):
            sub.recv(timeout_s=0.02)

    def test_default_endpoint(self, ctx):
        with TelemetrySubscriber(ctx=ctx) as sub:
            assert sub.endpoint == "tcp://127.0.0.1:7601"


class TestHandshakeRefusals:
    def test_a_peer_refused_at_the_handshake_is_counted_and_the_server_keeps_serving(
        self, ctx, server
    ):
        host, port = server.endpoint.removeprefix("tcp://").rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=2) as raw:
            # A ZMTP 3.1 greeting asking for a mechanism the server does not use.
            greeting = b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x01" + b"PLAIN".ljust(20, b"\x00")
            raw.sendall(greeting + b"\x00" * 32)
            raw.settimeout(2)
            try:
                while raw.recv(4096):  # ZeroMQ closes the connection
                    pass  # read and discard until it does
            except (ConnectionResetError, TimeoutError):
                pass  # reset or silent: either way the server kept serving (checked below)
        deadline = threading.Event()
        for _ in range(100):
            if server.counters["handshake_failures"]:
                break
            deadline.wait(0.02)
        assert server.counters["handshake_failures"] == 1
        assert server.counters["auth_failures"] == 0
        assert server.counters["requests"] == 0
        with Client(server.endpoint, timeout_s=2.0, ctx=ctx) as c:
            assert c.status() == {"cmd": "status"}

    def test_timeouts_of_a_curve_client_point_at_the_keys(self, ctx, tmp_path):
        from ffloop import auth

        for name in ("server", "alice"):
            auth.keygen(name, tmp_path)
        keys = auth.ClientKeys.load(tmp_path / "alice.key_secret", tmp_path / "server.key")
        with (
            Client(free_tcp_endpoint(), timeout_s=0.05, ctx=ctx, curve=keys) as c,
            pytest.raises(ClientTimeout, match="allowed_clients_dir"),
        ):
            c.status()
        with (
            TelemetrySubscriber(free_tcp_endpoint(), ctx=ctx, curve=keys) as sub,
            pytest.raises(ClientTimeout, match="may not accept this key"),
        ):
            sub.recv(timeout_s=0.05)
        with (
            Client(free_tcp_endpoint(), timeout_s=0.05, ctx=ctx) as c,
            pytest.raises(ClientTimeout) as plain,
        ):
            c.status()
        assert "key" not in str(plain.value)  # node-to-node clients: no misleading hint


class _StuckReq:
    """A REQ socket left refusing its receive (EFSM), as one whose peer vanished can be."""

    def __init__(self):
        self.closed = False

    def send(self, payload):
        pass  # accepted, as libzmq does

    def recv(self):
        raise zmq.ZMQError(zmq.EFSM)

    def close(self, linger=None):
        self.closed = True


def test_a_socket_in_a_bad_state_costs_one_attempt_not_the_caller(ctx, server):
    with Client(server.endpoint, timeout_s=2.0, retries=1, ctx=ctx) as c:
        stuck = c._sock = _StuckReq()
        assert c.status() == {"cmd": "status"}  # the retry went out on a fresh socket
        assert stuck.closed and "errno" in c.last_socket_error
    with Client(server.endpoint, timeout_s=2.0, ctx=ctx) as c:
        c._sock = _StuckReq()
        with pytest.raises(ClientTimeout):
            c.status()
