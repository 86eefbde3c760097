"""``ffloop demo CONFIG``: the daemon on the simulated bench, driven by a client.

It starts ``ffloop run CONFIG`` as a child process with private ipc:// command and telemetry
sockets in a temporary directory (so it neither needs nor disturbs the default ports), waits
for it to answer, subscribes to its telemetry, closes the loop with ``start``, shows the true
Strehl ratio (from the bench) and the estimate (from F&F) climbing, then opens the loop and
shuts the daemon down, and checks it exited cleanly. Everything it does goes through
``ffloop.Client`` and ``ffloop.client.TelemetrySubscriber``, as any client would.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffloop import bus
from ffloop.client import Client, ClientError, ClientTimeout, TelemetrySubscriber
from ffloop.config import Config

__all__ = ["DemoResult", "run_demo"]

STREHL_TARGET = 0.9
START_TIMEOUT_S = 60.0
EXIT_TIMEOUT_S = 15.0


@dataclass
class DemoResult:
    """What the demo saw."""

    iterations: int = 0
    initial_strehl: float = math.nan
    final_strehl: float = math.nan
    final_estimate: float = math.nan
    iterations_to_target: int | None = None
    exit_code: int | None = None
    frames_dropped: int | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)


@contextlib.contextmanager
def _daemon(config: str, overrides: list[str], workdir: Path) -> Iterator[subprocess.Popen[bytes]]:
    log_path = workdir / "daemon.log"
    command = [sys.executable, "-m", "ffloop.cli", "run", config]
    for item in overrides:
        command += ["--set", item]
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            command,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _wait_for_daemon(client: Client, process: subprocess.Popen[bytes]) -> dict[str, Any]:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the daemon exited with status {process.returncode} at start-up")
        try:
            return client.status()
        except ClientTimeout:
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"the daemon did not answer within {START_TIMEOUT_S} s"
                ) from None


def _wait_for_telemetry(sub: TelemetrySubscriber, process: subprocess.Popen[bytes]) -> None:
    # ZeroMQ loses what is published before a subscription is connected: wait for the
    # worker's periodic state event before closing the loop, so no iteration is missed.
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the daemon exited with status {process.returncode}")
        with contextlib.suppress(ClientTimeout):
            sub.recv(timeout_s=0.5)
            return
    raise RuntimeError("no telemetry from the daemon")


def run_demo(
    cfg: Config, config_path: str, overrides: list[str], iterations: int, console: Any = None
) -> DemoResult:
    """Run the demo; ``console`` is a ``rich.console.Console`` (``None``: a new one)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = console if console is not None else Console()
    result = DemoResult()
    with tempfile.TemporaryDirectory(prefix="ffloop-demo-") as tmp:
        workdir = Path(tmp)
        commands = f"ipc://{workdir}/commands"
        telemetry = f"ipc://{workdir}/telemetry"
        private = [
            f"control.commands={commands}",
            f"control.telemetry={telemetry}",
            f"control.reference_dir={workdir / 'references'}",
            "control.bench_interval_s=0",
            "control.autostart=false",
        ]
        console.print(
            f"[bold]ffloop demo[/] {config_path}: starting the daemon "
            f"(camera {cfg.camera.kind} at {getattr(cfg.camera, 'frame_rate_hz', 0):g} Hz, "
            f"actuator {cfg.actuator.kind})"
        )
        with (
            _daemon(config_path, overrides + private, workdir) as process,
            Client(commands, timeout_s=2.0) as client,
            TelemetrySubscriber(
                telemetry, ("telemetry.metrics", bus.TOPIC_BENCH, bus.TOPIC_EVENT)
            ) as sub,
        ):
            try:
                status = _wait_for_daemon(client, process)
                _wait_for_telemetry(sub, process)
                result.initial_strehl = status.get("true_strehl") or math.nan
                console.print(
                    f"daemon up (pid {process.pid}); true Strehl "
                    f"{result.initial_strehl:.3f}; closing the loop"
                )
                if cfg.web.enabled:
                    # The daemon goes on without the page if the port is taken (daemon.log).
                    console.print(f"live page: http://{cfg.web.host}:{cfg.web.port}/")
                _closed_loop(
                    client,
                    sub,
                    process,
                    iterations,
                    result,
                    console,
                    Progress(
                        TextColumn("closed loop"),
                        BarColumn(),
                        TextColumn("{task.completed}/{task.total} iterations"),
                        TextColumn("true Strehl {task.fields[strehl]}"),
                        TimeElapsedColumn(),
                        console=console,
                        transient=True,
                    ),
                )
                client.stop()
                final = client.status()
                result.frames_dropped = final.get("frames_dropped")
                if final.get("true_strehl") is not None:
                    result.final_strehl = final["true_strehl"]
                client.shutdown()
            except (ClientError, RuntimeError) as exc:
                console.print(f"[red]demo failed:[/] {exc}")
                log = (workdir / "daemon.log").read_text(errors="replace").splitlines()
                console.print("\n".join(log[-20:]))
                raise
            try:
                result.exit_code = process.wait(EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                result.exit_code = None
    _summary(result, console)
    return result


def _closed_loop(
    client: Client,
    sub: TelemetrySubscriber,
    process: subprocess.Popen[bytes],
    iterations: int,
    result: DemoResult,
    console: Any,
    progress: Any,
) -> None:
    # A metrics message says what F&F estimated when it sent command c; the bench message
    # for c says how good the wavefront really was once c had settled. Rows need both.
    metrics: dict[int, tuple[int, float, float]] = {}  # command id -> (iteration, S est, ms)
    truth: dict[int, float] = {}  # command id -> true Strehl
    first = client.start()["iteration"]
    console.print(f"{'iter':>4}  {'true S':>7}  {'S est':>6}  {'frame->applied':>14}")
    with progress:
        task = progress.add_task("loop", total=iterations, strehl="-")
        deadline = time.monotonic() + 30.0 + iterations
        while len(result.rows) < iterations:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"only {len(result.rows)} of {iterations} iterations seen")
            try:
                message = sub.recv(timeout_s=2.0)
            except ClientTimeout:
                continue
            header = message.header
            if message.topic == bus.TOPIC_METRICS and header["iteration"] > first:
                latency_ms = header["latencies_us"]["frame_to_applied"] / 1e3
                metrics[header["command_id"]] = (
                    header["iteration"] - first,
                    header["strehl_estimate"],
                    latency_ms,
                )
            elif message.topic == bus.TOPIC_BENCH:
                truth[header["command_id"]] = header["true_strehl"]
            for command_id in sorted(set(metrics) & set(truth)):
                iteration, estimate, latency_ms = metrics.pop(command_id)
                if iteration > iterations:
                    continue
                strehl = truth[command_id]
                result.rows.append(
                    {
                        "iteration": iteration,
                        "true_strehl": strehl,
                        "strehl_estimate": estimate,
                        "latency_ms": latency_ms,
                    }
                )
                if strehl >= STREHL_TARGET and result.iterations_to_target is None:
                    result.iterations_to_target = iteration
                result.iterations = iteration
                result.final_strehl, result.final_estimate = strehl, estimate
                progress.console.print(
                    f"{iteration:>4}  {strehl:7.3f}  {estimate:6.3f}  {latency_ms:11.1f} ms"
                )
                progress.update(task, advance=1, strehl=f"{strehl:.3f}")


def _summary(result: DemoResult, console: Any) -> None:
    reached = (
        f"90% at iteration {result.iterations_to_target}"
        if result.iterations_to_target is not None
        else "90% never reached"
    )
    console.print(
        f"true Strehl {result.initial_strehl:.3f} -> {result.final_strehl:.3f} in "
        f"{result.iterations} iterations ({reached}); frames dropped: "
        f"{result.frames_dropped}; daemon exit status {result.exit_code}"
    )
