"""``kill -9`` of the daemon: on restart the actuator holds the last saved command, the run-time
settings are back, and the loop is open (a separate process on the simulated bench)."""

from __future__ import annotations

import signal

import numpy as np
import pytest
from daemon_processes import CONFIG, DaemonProcesses
from polling import wait_until

from ffloop import Client
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.daemon.actuator_state import ActuatorState
from ffloop.daemon.state import StateFileError
from ffloop.sdnotify import Notifier


def _saved_id(path) -> int:
    try:
        return ActuatorState.decode(path.read_bytes()).command_id
    except (FileNotFoundError, StateFileError):
        return -2


@pytest.fixture
def daemon():
    procs = DaemonProcesses({"daemon": []}, ("control.state_interval_s=0.2",))
    try:
        yield procs
    finally:
        procs.close()


@pytest.mark.slow
def test_after_kill_9_the_command_and_the_gain_are_restored_with_the_loop_open(daemon):
    daemon.start("daemon")
    wait_until(daemon.answering, 60.0, "the daemon to answer", poll_s=0.1)
    with Client(daemon.commands, timeout_s=3.0) as client:
        before = client.status()
        assert before["loop"] == "open" and before["true_strehl"] < 0.8
        client.start()
        wait_until(lambda: client.status()["iteration"] >= 5, 10.0, "5 iterations", poll_s=0.1)
        client.set(gain=0.5)
        # Wait for a write of a command applied after the change, loop still running.
        target = client.status()["command_id"]
        wait_until(lambda: _saved_id(daemon.state_npz) >= target, 5.0, "a state write")
    assert daemon.kill("daemon", signal.SIGKILL) == -signal.SIGKILL
    saved = ActuatorState.decode(daemon.state_npz.read_bytes())  # what kill -9 left on disk
    assert saved.command_id >= target and saved.actuator_kind == "sim-slm"

    daemon.start("daemon")
    wait_until(daemon.answering, 60.0, "the restarted daemon to answer", poll_s=0.1)
    with Client(daemon.commands, timeout_s=3.0) as client:
        status = wait_until(
            lambda: (s := client.status())["settings"]["gain"] == 0.5 and s,
            10.0,
            "the gain to be sent to the worker again",
        )
        actuator = status["nodes"]["actuator"]
        assert actuator["state"]["restore"]["outcome"] == "restored"
        assert actuator["command_id"] == saved.command_id
        command = saved.command_rad
        assert actuator["command_rms_rad"] == pytest.approx(np.sqrt(np.mean(command**2)))
        assert actuator["command_peak_rad"] == pytest.approx(np.abs(command).max())
        # The command is on the (fresh) bench again: the Strehl ratio the loop had reached.
        assert status["true_strehl"] > before["true_strehl"] + 0.1
        assert status["loop"] == "open" and status["iteration"] == 0
        assert status["control"]["state"]["restore"]["outcome"] == "restored"
        assert client.get()["ff"]["gain"] == 0.5
        client.shutdown()
    assert daemon.procs["daemon"].wait(15) == 0
    assert "actuator state restored" in daemon.log("daemon")


def test_corrupt_state_files_are_set_aside_and_the_daemon_starts_flat(tmp_path):
    (tmp_path / "state.npz").write_bytes(b"PK\x03\x04 torn by a power cut")
    (tmp_path / "state.json").write_text('{"format": "ffloop-control-state", "vers')
    cfg = load_config(
        CONFIG,
        [
            "camera.frame_rate_hz=100",
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
        ],
    )
    with Daemon(cfg, notifier=Notifier(env={})), Client(f"ipc://{tmp_path}/cmd", 3.0) as client:
        status = client.status()
        actuator = status["nodes"]["actuator"]
        assert actuator["state"]["restore"]["outcome"] == "ignored"
        assert actuator["command_id"] == -1 and actuator["command_peak_rad"] == 0.0
        assert status["control"]["state"]["restore"]["outcome"] == "ignored"
        assert status["loop"] == "open"
    assert (tmp_path / "state.npz.corrupt").read_bytes().startswith(b"PK\x03\x04 torn")
    assert (tmp_path / "state.json.corrupt").exists()
    # The stop wrote what the actuator held: a good file for the next start.
    assert ActuatorState.decode((tmp_path / "state.npz").read_bytes()).command_id == -1
