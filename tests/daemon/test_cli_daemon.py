"""``ffloop ctl``, ``ffloop demo`` and the systemd units."""

from __future__ import annotations

import configparser
import io
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ffloop.ctl import EXIT_NO_REPLY, format_result, parse_args, run_ctl
from ffloop.demo import DemoResult, _add_row, _Rows

ROOT = Path(__file__).resolve().parents[2]


def ffloop_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``ffloop ARGS`` in a process of its own; its exit status, stdout and stderr."""
    return subprocess.run(
        [sys.executable, "-m", "ffloop.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_ctl_arguments_are_toml_values_and_paths_stay_strings():
    assert parse_args("set", ["gain=0.3", "n_stack=2", "basis=ptt", "filter=none"]) == {
        "gain": 0.3,
        "n_stack": 2,
        "basis": "ptt",
        "filter": "none",
    }
    assert parse_args("save-reference", ["night1/ref.fits"]) == {"path": "night1/ref.fits"}
    assert parse_args("load-reference", ["path=2024.npz"]) == {"path": "2024.npz"}


def test_ctl_usage_errors_and_no_daemon_give_distinct_exit_statuses(tmp_path):
    err = io.StringIO()
    assert run_ctl(f"ipc://{tmp_path}/none", "set", ["gain"], err=err) == 2
    assert "NAME=VALUE" in err.getvalue()
    err = io.StringIO()
    status = run_ctl(f"ipc://{tmp_path}/none", "status", [], timeout_s=0.2, err=err)
    assert status == EXIT_NO_REPLY and "no reply" in err.getvalue()


def test_ctl_prints_nested_results_readably():
    text = format_result({"loop": "closed", "latency_us": {"median": 1.5}, "x": None})
    assert text.splitlines() == ["loop: closed", "latency_us:", "  median: 1.5", "x: null"]


def _metrics(iteration, command_id):
    return {
        "iteration": iteration,
        "command_id": command_id,
        "strehl_estimate": 0.5,
        "latencies_us": {"frame_to_applied": 2000.0},
    }


def _bench(command_id):
    return {"command_id": command_id, "true_strehl": command_id / 100}


def test_the_demo_rows_every_iteration_the_daemon_did_with_or_without_its_truth():
    rows = _Rows(first_iteration=10, iterations=4)
    rows.metrics(_metrics(10, 20))  # from before the start: no row
    rows.metrics(_metrics(11, 21))
    assert list(rows.ready()) == []  # its truth may still come
    rows.bench(_bench(21))
    first = list(rows.ready())
    assert [r["true_strehl"] for r in first] == [0.21]
    # Iteration 12 brought no metrics (a refused command) and the bench, running late,
    # never published command 23's truth: both are known once later ones arrive.
    rows.metrics(_metrics(13, 23))
    rows.metrics(_metrics(14, 24))
    gap = list(rows.ready())
    assert gap == [
        {"iteration": 2, "strehl_estimate": None, "latency_ms": None, "true_strehl": None}
    ]
    rows.bench(_bench(24))
    late = list(rows.ready())
    assert [(r["iteration"], r["true_strehl"]) for r in late] == [(3, None), (4, 0.24)]
    assert late[1]["latency_ms"] == 2.0 and rows.complete
    result = DemoResult()
    for row in first + gap + late:
        _add_row(row, result)
    assert (result.iterations, result.unreported, result.unmeasured) == (4, 1, 1)
    assert result.final_strehl == 0.24


def test_the_demo_runs_the_daemon_closes_the_loop_and_stops_it_cleanly():
    run = ffloop_cli(
        "demo",
        str(ROOT / "configs" / "mithic-sim.toml"),
        "--iterations",
        "4",
        "--set",
        "camera.frame_rate_hz=50",
        "--set",
        "actuator.settle_time_s=0.02",
        timeout=280,  # a first start compiles the kernels: minutes on a busy machine
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "in 4 iterations" in run.stdout and "daemon exit status 0" in run.stdout


@pytest.fixture(scope="module")
def unit():
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    text = (ROOT / "systemd" / "ffloop@.service").read_text()
    parser.read_string(text)
    return parser, text


def test_the_unit_is_a_notify_service_with_a_watchdog_that_restarts_on_failure(unit):
    parser, _ = unit
    service = parser["Service"]
    assert service["Type"] == "notify"
    assert service["WatchdogSec"].endswith("s") and service["Restart"] == "on-failure"
    assert "%i" in service["ExecStart"] and service["ExecStart"].startswith("ffloop run ")
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert service[key] == "yes", key
    assert service["ProtectSystem"] == "strict" and service["StateDirectory"] == "ffloop"


def test_the_unit_names_no_user_paths(unit):
    _, text = unit
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert not [line for line in lines if "/home/" in line or "/root" in line or "~" in line]


UNITS = ("ffloop@.service", "ffloop-node@.service")


@pytest.mark.parametrize("name", UNITS)
def test_the_units_bound_capabilities_and_restarts(name):
    text = (ROOT / "systemd" / name).read_text()
    directives = [line for line in text.splitlines() if line and not line.startswith("#")]
    values = {}
    for line in directives:
        key, _, value = line.partition("=")
        values.setdefault(key, []).append(value)
    assert values["CapabilityBoundingSet"] == ["CAP_SYS_NICE"]
    assert values["ProcSubset"] == ["pid"] and values["DevicePolicy"] == ["closed"]
    assert "char-usb_device rw" in values["DeviceAllow"]
    assert values["StartLimitBurst"] and values["StartLimitIntervalSec"]
    assert values["RestartPreventExitStatus"] == ["2"]  # a configuration error stays failed
    # PrivateUsers does not fit (it voids CAP_SYS_NICE): not set, and the comments say why.
    assert "PrivateUsers" not in values and "PrivateUsers" in text


def test_the_node_services_start_and_stop_with_one_target():
    text = (ROOT / "systemd" / "ffloop-node@.service").read_text()
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read_string(text)
    assert parser["Unit"]["PartOf"] == "ffloop-nodes.target"
    assert parser["Install"]["WantedBy"] == "ffloop-nodes.target"
    target = configparser.ConfigParser(strict=False, interpolation=None)
    target.optionxform = str
    target.read_string((ROOT / "systemd" / "ffloop-nodes.target").read_text())
    assert target["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
@pytest.mark.parametrize(
    ("name", "instance"),
    [
        ("ffloop@.service", "ffloop@mithic.service"),
        # systemd-analyze verify cannot resolve an instance with ':' offline ("Couldn't process
        # aliases"); the directives are the same for every instance.
        ("ffloop-node@.service", "ffloop-node@mithic.service"),
        ("ffloop-nodes.target", "ffloop-nodes.target"),
    ],
)
def test_systemd_analyze_verifies_the_units(tmp_path, name, instance):
    text = (ROOT / "systemd" / name).read_text()
    fake = tmp_path / "bin" / "ffloop"  # verify wants ExecStart's program to exist
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    text = text.replace("ExecStart=ffloop ", f"ExecStart={fake} ").replace(
        "exec ffloop ", f"exec {fake} "
    )
    (tmp_path / name).write_text(text)
    if name != "ffloop-nodes.target":
        (tmp_path / "ffloop-nodes.target").write_text(
            (ROOT / "systemd" / "ffloop-nodes.target").read_text()
        )
    run = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(tmp_path / instance)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 0 and not run.stderr.strip(), run.stderr


@pytest.fixture(scope="module")
def node_unit():
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    text = (ROOT / "systemd" / "ffloop-node@.service").read_text()
    parser.read_string(text)
    return parser, text


def test_the_node_unit_restarts_a_dead_component_and_shares_the_state_directory(node_unit):
    parser, text = node_unit
    service = parser["Service"]
    assert service["Type"] == "notify" and service["Restart"] == "on-failure"
    assert service["WatchdogSec"].endswith("s") and service["RestartSec"].endswith("s")
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "DynamicUser"):
        assert service[key] == "yes", key
    # One dynamic user for every node service: they share /var/lib/ffloop and /run/ffloop.
    assert service["User"] == "ffloop" and service["StateDirectory"] == "ffloop"
    assert service["RuntimeDirectoryPreserve"] == "yes"
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert not [line for line in lines if "/home/" in line or "/root" in line or "~" in line]


def _systemd_argv(exec_start: str, instance: str, config_dir: str) -> list[str]:
    """ExecStart as systemd would run it: specifiers and $$ expanded, then split."""
    expanded = exec_start.replace("%i", instance).replace("%E", config_dir)
    expanded = expanded.replace("%%", "%").replace("$$", "$")
    return shlex.split(expanded)


@pytest.mark.parametrize(
    ("instance", "nodes"),
    [("mithic:worker", ["worker"]), ("sphere:camera+actuator", ["camera", "actuator"])],
)
def test_the_node_unit_runs_the_nodes_of_its_instance(node_unit, tmp_path, instance, nodes):
    parser, _ = node_unit
    fake = tmp_path / "bin" / "ffloop"  # prints the arguments it was started with
    fake.parent.mkdir()
    fake.write_text('#!/bin/sh\nfor a in "$@"; do echo "$a"; done\n')
    fake.chmod(0o755)
    argv = _systemd_argv(parser["Service"]["ExecStart"], instance, "/etc")
    run = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
        env={"PATH": f"{fake.parent}:/usr/bin:/bin"},
    )
    config = instance.split(":")[0]
    expected = ["run", f"/etc/ffloop/{config}.toml"]
    for node in nodes:
        expected += ["--node", node]
    assert run.stdout.splitlines() == expected


def test_a_port_in_use_is_one_clear_log_line_and_exit_status_4(tmp_path):
    import json
    import socket

    from ffloop.exitcodes import EXIT_START

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = ffloop_cli(
            "run",
            str(ROOT / "configs" / "mithic-sim.toml"),
            "--node",
            "control",
            "--set",
            f'control.commands="tcp://127.0.0.1:{port}"',
            "--set",
            f'control.state_file="{tmp_path / "state"}"',
            "--set",
            f'control.reference_dir="{tmp_path / "refs"}"',
            "--set",
            "web.enabled=false",
        )
    assert run.returncode == EXIT_START, run.stdout + run.stderr
    lines = [json.loads(line) for line in run.stdout.splitlines()]
    events = [line["event"] for line in lines]
    (failure,) = [line for line in lines if line["event"] == "daemon failed to start"]
    assert f"cannot bind tcp://127.0.0.1:{port}: Address already in use" in failure["error"]
    assert "exception" not in failure and len(json.dumps(failure)) < 500
    assert "daemon stopped" not in events[: events.index("daemon failed to start")]
    assert "Traceback" not in run.stderr


def test_help_lists_the_exit_statuses_and_version_prints_the_version():
    run = ffloop_cli("--help")
    assert "exit status:" in run.stdout and "4  the daemon could not start" in run.stdout
    run = ffloop_cli("--version")
    assert run.stdout.startswith("ffloop ") and run.stdout.split()[1][0].isdigit()


def test_ctl_errors_are_json_under_json(tmp_path):
    import json

    out, err = io.StringIO(), io.StringIO()
    status = run_ctl(
        f"ipc://{tmp_path}/none", "status", [], as_json=True, timeout_s=0.2, out=out, err=err
    )
    reply = json.loads(out.getvalue())
    assert status == EXIT_NO_REPLY and reply["ok"] is False
    assert reply["error"]["type"] == "no_reply" and "no reply" in reply["error"]["message"]
    out = io.StringIO()
    assert (
        run_ctl(f"ipc://{tmp_path}/none", "set", ["gain"], as_json=True, out=out, err=io.StringIO())
        == 2
    )
    assert json.loads(out.getvalue())["error"]["type"] == "usage"


def test_plain_ctl_status_is_a_short_summary():
    from ffloop.ctl import status_summary

    status = {
        "loop": "closed",
        "iteration": 120,
        "strehl_estimate": 0.91,
        "iteration_rate_hz": 9.8,
        "frames_received": 500,
        "frames_dropped": 0,
        "frames_skipped": 30,
        "frames_rejected": 1,
        "waiting_for": None,
        "restored_settings": ["gain"],
        "nodes": {
            "camera": {"alive": True},
            "worker": {"alive": True, "last_error": None},
            "actuator": {"alive": False, "error": "the actuator node is lost"},
        },
        "latency_us": {"median": 300.0, "p99": 900.0},
    }
    text = status_summary(status)
    lines = text.splitlines()
    assert len(lines) <= 8
    assert lines[0] == "loop: closed, iteration 120"
    assert "Strehl estimate: 0.910" in text and "30 skipped" in text
    assert "actuator DOWN" in text and "camera up" in text
    assert "restored settings: gain" in text and "--fresh" in text
    assert "last error: actuator: the actuator node is lost" in text
    assert "latency_us" not in text


def test_a_device_that_is_absent_is_one_clear_log_line_and_exit_status_4(tmp_path):
    import json

    from ffloop.exitcodes import EXIT_START

    missing = tmp_path / "no-such-cube.fits"
    run = ffloop_cli(
        "run",
        str(ROOT / "configs" / "fits-replay.toml"),
        "--node",
        "camera",
        "--set",
        f'camera.path="{missing}"',
    )
    assert run.returncode == EXIT_START, run.stdout + run.stderr
    failures = [json.loads(line) for line in run.stdout.splitlines() if "failed to start" in line]
    assert len(failures) == 1 and str(missing) in failures[0]["error"]
    assert "exception" not in failures[0]
