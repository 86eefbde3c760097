"""``ffloop run`` processes on the simulated bench that a test can kill and start again."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from ffloop import Client
from ffloop.client import ClientTimeout

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"


class DaemonProcesses:
    """Processes of one configuration, linked over ipc:// in a private directory.

    Parameters
    ----------
    layout : dict of str to list of str
        Process name -> the nodes it runs (``[]``: all of them, one process).
    overrides : tuple of str
        More ``--set KEY=VALUE`` for every process.
    """

    def __init__(self, layout: dict[str, list[str]], overrides: tuple[str, ...] = ()) -> None:
        # ipc:// paths must stay short (108 bytes): not under pytest's deep tmp_path.
        self.base = b = Path(tempfile.mkdtemp(prefix="ffl-", dir="/tmp"))
        self.layout = layout
        self.commands, self.telemetry = f"ipc://{b}/cmd", f"ipc://{b}/tlm"
        self.state_json, self.state_npz = b / "state.json", b / "state.npz"
        settings = [
            "camera.frame_rate_hz=100",
            "actuator.settle_time_s=0.02",
            f"control.commands={self.commands}",
            f"control.telemetry={self.telemetry}",
            f"control.reference_dir={b}/refs",  # so the state files are b/state.*
            "control.summary_interval_s=1",
            *[
                f"bus.{node}.{socket}=ipc://{b}/{node}.{socket[:3]}"
                for node in ("camera", "worker", "actuator")
                for socket in ("publish", "commands")
            ],
            *overrides,
        ]
        self._args = [a for item in settings for a in ("--set", item)]
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, env: dict[str, str] | None = None) -> None:
        """Start process ``name`` (again), with ``env`` added to its environment."""
        command = [sys.executable, "-m", "ffloop.cli", "run", str(CONFIG), *self._args]
        command += [a for node in self.layout[name] for a in ("--node", node)]
        with (self.base / f"{name}.log").open("ab") as log:
            self.procs[name] = subprocess.Popen(
                command, stdout=log, stderr=subprocess.STDOUT, env={**_env(), **(env or {})}
            )

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        proc = self.procs[name]
        proc.send_signal(sig)
        return proc.wait(15)

    def log(self, name: str) -> str:
        return (self.base / f"{name}.log").read_text(errors="replace")

    def answering(self) -> bool:
        """Whether every node answers through the control node (fails if a process exited)."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise AssertionError(f"{name} exited with {proc.returncode}:\n{self.log(name)}")
        try:
            with Client(self.commands, timeout_s=0.5) as client:
                status = client.status()
        except ClientTimeout:
            return False
        return all("error" not in node for node in status["nodes"].values())

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        shutil.rmtree(self.base, ignore_errors=True)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    return {**env, "PYTHONUNBUFFERED": "1"}
