"""CurveZMQ keys, the allow-list, secured command and telemetry sockets (ffloop.auth)."""

from __future__ import annotations

import io
import stat
import threading
import time
from pathlib import Path

import pytest
import zmq

from ffloop import auth, bus
from ffloop.cli import main
from ffloop.client import Client, ClientTimeout, TelemetrySubscriber
from ffloop.command_server import CommandServer, Dispatcher
from ffloop.config import ConfigError, config_from_data, load_config
from ffloop.ctl import EXIT_NO_REPLY, run_ctl

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def wait_until(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    pause = threading.Event()
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        pause.wait(0.02)
    return value


@pytest.fixture
def keys(tmp_path):
    """Keys of a server, an allowed client (alice) and an unknown one (mallory)."""
    key_dir = tmp_path / "keys"
    for name in ("server", "alice", "mallory"):
        auth.keygen(name, key_dir)
    clients = key_dir / "clients"
    clients.mkdir()
    (clients / "alice.key").write_bytes((key_dir / "alice.key").read_bytes())
    return key_dir


def client_keys(key_dir, name):
    return auth.ClientKeys.load(key_dir / f"{name}.key_secret", key_dir / "server.key")


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
def authenticator(ctx, keys):
    with auth.Authenticator(ctx, keys / "clients") as running:
        yield running


@pytest.fixture
def secure_server(ctx, keys, authenticator):
    dispatcher = Dispatcher({"status": lambda args: {"loop": "open"}})
    server_keys = auth.ServerKeys.load(keys / "server.key_secret")
    with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx, curve=server_keys) as server:
        yield server


# -- key files -------------------------------------------------------------------------------


class TestKeygen:
    def test_makes_a_pair_with_a_private_secret(self, tmp_path):
        public, secret = auth.keygen("bench", tmp_path / "k")
        assert (public.name, secret.name) == ("bench.key", "bench.key_secret")
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
        pub, sec = auth.load_secret_key(secret)
        assert auth.load_public_key(public) == pub and len(sec) == 40
        assert sorted(p.name for p in public.parent.iterdir()) == ["bench.key", "bench.key_secret"]

    def test_never_overwrites(self, tmp_path):
        public, secret = auth.keygen("bench", tmp_path)
        before = secret.read_bytes()
        with pytest.raises(FileExistsError, match="never overwritten"):
            auth.keygen("bench", tmp_path)
        secret.unlink()
        with pytest.raises(FileExistsError, match=r"bench\.key exists"):
            auth.keygen("bench", tmp_path)  # a lone public file also blocks
        assert not secret.exists() and public.exists() and before

    @pytest.mark.parametrize("name", ["", "../x", "a/b", ".hidden", "-flag", "x" * 65])
    def test_refuses_names_that_are_not_plain_file_names(self, tmp_path, name):
        with pytest.raises(ValueError, match="key name"):
            auth.keygen(name, tmp_path)

    def test_cli(self, tmp_path, capsys):
        assert main(["keygen", "alice", "--dir", str(tmp_path)]) == 0
        assert "alice.key_secret" in capsys.readouterr().out
        assert main(["keygen", "alice", "--dir", str(tmp_path)]) == 1
        assert "never overwritten" in capsys.readouterr().err


class TestLoading:
    def test_secret_readable_by_others_is_refused(self, keys):
        secret = keys / "alice.key_secret"
        secret.chmod(0o640)
        with pytest.raises(auth.KeyFileError, match="chmod 600"):
            auth.load_secret_key(secret)

    def test_public_file_is_not_a_secret(self, keys):
        with pytest.raises(auth.KeyFileError, match="public key only"):
            auth.load_secret_key(keys / "alice.key")

    def test_missing_and_garbage_files(self, tmp_path):
        with pytest.raises(auth.KeyFileError, match="not found"):
            auth.load_public_key(tmp_path / "none.key")
        (tmp_path / "junk.key").write_text("hello\n")
        with pytest.raises(auth.KeyFileError, match="not a ZeroMQ key file"):
            auth.load_public_key(tmp_path / "junk.key")

    def test_client_keys_from_arguments_or_environment(self, keys):
        assert auth.client_keys(env={}) is None
        env = {
            auth.CLIENT_KEY_ENV: str(keys / "alice.key_secret"),
            auth.SERVER_KEY_ENV: str(keys / "server.key"),
        }
        from_env = auth.client_keys(env=env)
        assert from_env.public == auth.load_public_key(keys / "alice.key")
        assert from_env.server_public == auth.load_public_key(keys / "server.key")
        with pytest.raises(auth.KeyFileError, match="needs both"):
            auth.client_keys(keys / "alice.key_secret", env={})

    def test_keys_do_not_show_in_repr(self, keys):
        secret = auth.load_secret_key(keys / "alice.key_secret")[1]
        assert secret.decode() not in repr(client_keys(keys, "alice"))


# -- binding and configuration ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp://127.0.0.1:7600", True),
        ("tcp://127.1.2.3:7600", True),
        ("tcp://localhost:7600", True),
        ("tcp://[::1]:7600", True),
        ("ipc:///run/ffloop/cmd", True),
        ("inproc://x", True),
        ("tcp://0.0.0.0:7600", False),
        ("tcp://*:7600", False),
        ("tcp://192.168.1.5:7600", False),
        ("tcp://eth0:7600", False),
        ("tcp://bench-pc:7600", False),
    ],
)
def test_loopback_endpoints(endpoint, local):
    assert auth.is_loopback_endpoint(endpoint) is local


class TestConfig:
    def test_remote_commands_without_auth_are_refused_naming_the_keys(self):
        with pytest.raises(ConfigError) as refused:
            config_from_data({"control": {"commands": "tcp://0.0.0.0:7600"}})
        message = str(refused.value)
        for key in ("control.commands", "control.auth", "control.allow_insecure_remote"):
            assert key in message

    def test_remote_commands_with_auth_or_explicit_opt_out(self):
        remote = {"commands": "tcp://*:7600"}
        config_from_data({"control": {**remote, "allow_insecure_remote": True}})
        section = {"server_secret_key": "s.key_secret", "allowed_clients_dir": "clients"}
        cfg = config_from_data({"control": {**remote, "auth": section}})
        assert cfg.control.auth.secure_telemetry is True

    @pytest.mark.parametrize("node", ["camera", "worker", "actuator"])
    @pytest.mark.parametrize("with_auth", [True, False], ids=["auth", "no auth"])
    def test_a_remote_node_command_socket_is_refused_with_or_without_auth(self, node, with_auth):
        # Issue 15, D4: with [control.auth], bus.worker.commands on 0.0.0.0 passed
        # check-config and a client with no key ran set, start and flat on the nodes.
        control = {"auth": {"server_secret_key": "s.key_secret", "allowed_clients_dir": "c"}}
        data = {
            "control": control if with_auth else {},
            "bus": {node: {"commands": "tcp://0.0.0.0:7699"}},  # a port no default takes
        }
        with pytest.raises(ConfigError) as refused:
            config_from_data(data)
        message = str(refused.value)
        for key in (f"bus.{node}.commands", "control.allow_insecure_remote", "127.0.0.1"):
            assert key in message
        data["control"] = {**data["control"], "allow_insecure_remote": True}
        assert getattr(config_from_data(data).bus, node).commands == "tcp://0.0.0.0:7699"
        data = {"control": control, "bus": {node: {"commands": "ipc:///run/ffloop/n.cmd"}}}
        config_from_data(data)  # one host's nodes over ipc:// need nothing more

    @pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
    def test_shipped_configurations_bind_the_command_socket_to_loopback(self, path):
        cfg = load_config(path)
        assert auth.is_loopback_endpoint(cfg.control.commands)
        assert cfg.control.auth is None or cfg.control.auth.secure_telemetry

    def test_daemon_refuses_an_unusable_server_key(self, keys):
        server_keys = auth.server_keys
        base = {"allowed_clients_dir": str(keys / "clients")}
        missing = config_from_data(
            {"control": {"auth": {**base, "server_secret_key": str(keys / "nope.key_secret")}}}
        )
        with pytest.raises(ConfigError, match=r"control\.auth\.server_secret_key: key file"):
            server_keys(missing.control.auth)
        from ffloop.daemon import Daemon

        with pytest.raises(ConfigError, match=r"control\.auth\.server_secret_key"):
            Daemon(missing)  # before anything opens
        public = config_from_data(
            {"control": {"auth": {**base, "server_secret_key": str(keys / "server.key")}}}
        )
        with pytest.raises(ConfigError, match="public key only"):
            server_keys(public.control.auth)
        no_dir = config_from_data(
            {
                "control": {
                    "auth": {
                        "server_secret_key": str(keys / "server.key_secret"),
                        "allowed_clients_dir": str(keys / "none"),
                    }
                }
            }
        )
        with pytest.raises(ConfigError, match=r"control\.auth\.allowed_clients_dir"):
            server_keys(no_dir.control.auth)

    def test_check_config_reads_the_key_files(self, keys, capsys):
        base = [
            str(CONFIGS / "mithic-sim.toml"),
            "--set",
            f"control.auth.allowed_clients_dir={keys}/clients",
            "--set",
        ]
        assert main(["check-config", *base, f"control.auth.server_secret_key={keys}/x"]) == 2
        assert "control.auth.server_secret_key" in capsys.readouterr().err
        good = f"control.auth.server_secret_key={keys}/server.key_secret"
        assert main(["check-config", *base, good]) == 0


# -- secured sockets -------------------------------------------------------------------------


def test_a_curve_server_needs_a_zap_handler(keys):
    context = zmq.Context()
    try:
        server_keys = auth.ServerKeys.load(keys / "server.key_secret")
        with pytest.raises(RuntimeError, match="no ZAP handler"):
            server_keys.context(context)
        server = CommandServer(Dispatcher({}), "tcp://127.0.0.1:0", ctx=context, curve=server_keys)
        with pytest.raises(RuntimeError, match="no ZAP handler"):
            server.start()
    finally:
        context.destroy(linger=0)


def test_the_zap_check_gives_its_probe_address_back_at_once():
    # The probe's inproc address used to come back only when libzmq's reaper closed it: a
    # second check soon after found it taken and took that for a handler (seen under load).
    context = zmq.Context()
    try:
        for _ in range(200):
            with pytest.raises(RuntimeError, match="no ZAP handler"):
                auth.require_zap_handler(context)
    finally:
        context.destroy(linger=0)


class TestSecureCommands:
    def test_allowed_key_gets_replies(self, ctx, keys, secure_server):
        with Client(secure_server.endpoint, 2.0, ctx=ctx, curve=client_keys(keys, "alice")) as c:
            assert c.status() == {"loop": "open"}
            assert c.status() == {"loop": "open"}
        assert secure_server.counters["ok"] == 2
        assert secure_server.counters["auth_failures"] == 0

    def test_unknown_key_gets_nothing_and_is_counted(self, ctx, keys, secure_server):
        mallory = client_keys(keys, "mallory")
        with (
            Client(secure_server.endpoint, 0.3, ctx=ctx, curve=mallory) as c,
            pytest.raises(ClientTimeout, match=r"may not accept this key.*allowed_clients_dir"),
        ):
            c.status()
        wait_until(lambda: secure_server.counters["auth_failures"] >= 1, 5.0, "auth failure")
        assert secure_server.counters["requests"] == 0

    def test_no_key_gets_nothing(self, ctx, secure_server):
        with Client(secure_server.endpoint, 0.3, ctx=ctx) as c, pytest.raises(ClientTimeout):
            c.status()
        wait_until(lambda: secure_server.counters["handshake_failures"] >= 1, 5.0, "refusal")
        assert secure_server.counters["requests"] == 0

    def test_wrong_server_key_gets_nothing(self, ctx, keys, secure_server):
        wrong = auth.ClientKeys.load(keys / "alice.key_secret", keys / "mallory.key")
        with (
            Client(secure_server.endpoint, 0.3, ctx=ctx, curve=wrong) as c,
            pytest.raises(ClientTimeout, match="server key"),
        ):
            c.status()
        wait_until(lambda: secure_server.counters["handshake_failures"] >= 1, 5.0, "refusal")
        assert secure_server.counters["requests"] == 0

    def test_ctl_with_and_without_keys(self, keys, secure_server):
        out, err = io.StringIO(), io.StringIO()
        code = run_ctl(
            secure_server.endpoint, "status", [], curve=client_keys(keys, "alice"), out=out, err=err
        )
        assert code == 0 and "loop: open" in out.getvalue()
        code = run_ctl(secure_server.endpoint, "status", [], timeout_s=0.3, out=out, err=err)
        assert code == EXIT_NO_REPLY and "--key and --server-key" in err.getvalue()

    def test_cli_key_options_and_environment(self, keys, secure_server, capsys, monkeypatch):
        ctl = ["ctl", "--endpoint", secure_server.endpoint, "--timeout", "2"]
        key_args = ["--key", f"{keys}/alice.key_secret", "--server-key", f"{keys}/server.key"]
        assert main([*ctl, *key_args, "status"]) == 0
        assert "loop: open" in capsys.readouterr().out
        assert main([*ctl, "--key", f"{keys}/alice.key_secret", "status"]) == 2
        assert "needs both" in capsys.readouterr().err
        monkeypatch.setenv(auth.CLIENT_KEY_ENV, f"{keys}/alice.key_secret")
        monkeypatch.setenv(auth.SERVER_KEY_ENV, f"{keys}/server.key")
        assert main([*ctl, "status"]) == 0


def test_secured_telemetry_reaches_allowed_subscribers_only(ctx, keys, authenticator):
    server_keys = auth.ServerKeys.load(keys / "server.key_secret")
    pub = bus.make_pub(server_keys.context(ctx), "tcp://127.0.0.1:0", 100)
    endpoint = bus.last_endpoint(pub)
    allowed = TelemetrySubscriber(endpoint, "telemetry.", ctx=ctx, curve=client_keys(keys, "alice"))
    unknown = TelemetrySubscriber(
        endpoint, "telemetry.", ctx=ctx, curve=client_keys(keys, "mallory")
    )
    open_sub = TelemetrySubscriber(endpoint, "telemetry.", ctx=ctx)
    try:
        header = {"kind": bus.KIND_EVENT, "event": "x", "node": "control", "timestamp_ns": 0}

        def allowed_received():
            bus.send(pub, bus.TOPIC_EVENT, {**header, "seq": 0})
            try:
                return allowed.recv(timeout_s=0.05)
            except ClientTimeout:
                return None

        assert wait_until(allowed_received, 5.0, "telemetry to the allowed key").topic
        for seq in range(1, 5):
            bus.send(pub, bus.TOPIC_EVENT, {**header, "seq": seq})
        assert allowed.recv(timeout_s=1.0).header["seq"] >= 1
        for refused in (unknown, open_sub):
            with pytest.raises(ClientTimeout):
                refused.recv(timeout_s=0.2)
            assert refused.received == 0
    finally:
        for sub in (allowed, unknown, open_sub):
            sub.close()
        pub.close(linger=0)


def test_daemon_with_auth_serves_allowed_clients_only(tmp_path, keys):
    from ffloop.daemon import Daemon
    from ffloop.sdnotify import Notifier

    commands, telemetry = f"ipc://{tmp_path}/cmd", f"ipc://{tmp_path}/tlm"
    cfg = load_config(
        CONFIGS / "mithic-sim.toml",
        [
            f"control.commands={commands}",
            f"control.telemetry={telemetry}",
            f"control.reference_dir={tmp_path}/refs",
            f"control.auth.server_secret_key={keys}/server.key_secret",
            f"control.auth.allowed_clients_dir={keys}/clients",
        ],
    )
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    daemon.start()
    try:
        alice, mallory = client_keys(keys, "alice"), client_keys(keys, "mallory")
        with Client(commands, 0.3, curve=mallory) as c, pytest.raises(ClientTimeout):
            c.status()
        with Client(commands, 0.3) as c, pytest.raises(ClientTimeout):
            c.status()
        with (
            Client(commands, 5.0, curve=alice) as c,
            TelemetrySubscriber(telemetry, "telemetry.", curve=alice) as allowed,
            TelemetrySubscriber(telemetry, "telemetry.", curve=mallory) as unknown,
        ):
            assert allowed.recv(timeout_s=5.0).topic.startswith("telemetry.")
            with pytest.raises(ClientTimeout):
                unknown.recv(timeout_s=0.3)
            status = c.status()
            assert status["loop"] == "open"
            requests = status["control"]["requests"]
            assert requests["auth_failures"] >= 1 and requests["handshake_failures"] >= 1
    finally:
        daemon.close()


# -- nothing from a socket is unpickled or evaluated ------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
# Modules that turn bytes into arbitrary objects or code.
_UNSAFE_MODULES = frozenset(
    {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "shelve", "marshal", "jsonpickle"}
)
_UNSAFE_BUILTINS = frozenset({"eval", "exec", "compile", "__import__"})
# pyzmq's *_pyobj pickle; yaml.load and unsafe_load build arbitrary objects.
_UNSAFE_METHODS = frozenset({"recv_pyobj", "send_pyobj", "unsafe_load", "read_pickle"})


def unsafe_calls(source: str, filename: str = "<source>") -> list[str]:
    """Lines of ``source`` that import a pickle-like module, evaluate code or load unsafely."""
    import ast

    problems = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            names = []
        for name in names:
            if name.split(".")[0] in _UNSAFE_MODULES:
                problems.append(f"{where}: imports {name}")
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Name) and func.id in _UNSAFE_BUILTINS:
            problems.append(f"{where}: calls {func.id}()")
        if isinstance(func, ast.Attribute):
            owner = func.value.id if isinstance(func.value, ast.Name) else ""
            if func.attr in _UNSAFE_METHODS or (owner == "yaml" and func.attr == "load"):
                problems.append(f"{where}: calls {owner or '...'}.{func.attr}()")
            if owner in ("np", "numpy") and func.attr == "load":
                safe = any(
                    kw.arg == "allow_pickle"
                    and isinstance(kw.value, ast.Constant)
                    and kw.value.value is False
                    for kw in node.keywords
                )
                if not safe:
                    problems.append(f"{where}: {owner}.load without allow_pickle=False")
    return problems


def test_no_module_unpickles_or_evaluates_anything():
    files = sorted((ROOT / "ffloop").rglob("*.py"))
    assert len(files) > 30
    problems = []
    for path in files:
        problems += unsafe_calls(path.read_text(), str(path.relative_to(ROOT)))
    assert problems == []


@pytest.mark.parametrize(
    "source",
    [
        "import pickle",
        "import pickle as p",
        "from pickle import loads",
        "from _pickle import loads",
        "import marshal",
        "import dill.settings",
        "eval(text)",
        "exec(code)",
        "compile(src, 'f', 'exec')",
        "__import__(name)",
        "yaml.load(f)",
        "obj = sock.recv_pyobj()",
        "np.load(path)",
        "numpy.load(path, allow_pickle=True)",
        "np.load(path, allow_pickle=flag)",
    ],
)
def test_the_scan_catches(source):
    assert unsafe_calls(source)


@pytest.mark.parametrize(
    "source",
    [
        "np.load(path, allow_pickle=False)",
        "re.compile('x')",
        "yaml.safe_load(f)",
        "msgpack.unpackb(raw, raw=False)",
        "model.eval()",
    ],
)
def test_the_scan_lets_through(source):
    assert unsafe_calls(source) == []
