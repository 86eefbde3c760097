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
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffloop import bus
from ffloop.client import Client, ClientError, ClientTimeout, TelemetrySubscriber
from ffloop.config import Config

__all__ = ["DemoResult", "run_demo"]

STREHL_TARGET = 0.9
# The daemon bounds each node's start itself and exits when one is late: this only catches a
# daemon hung elsewhere. A first start compiles the F&F kernels: minutes on a busy machine.
START_TIMEOUT_S = 600.0
SLOW_START_S = 15.0  # then the demo says why it still waits
TELEMETRY_TIMEOUT_S = 60.0  # the worker publishes its state every [worker] heartbeat_s
STALL_TIMEOUT_S = 30.0  # the longest the loop may go without an iteration
EXIT_TIMEOUT_S = 15.0


@dataclass
class DemoResult:
    """What the demo saw."""

    iterations: int = 0  # the table's rows, one per iteration of the daemon's
    unmeasured: int = 0  # rows with metrics but no true Strehl (the bench's truth skipped them)
    unreported: int = 0  # rows without metrics (no confirmed command, or the message lost)
    initial_strehl: float = math.nan
    final_strehl: float = math.nan  # the last row with both, as final_estimate
    final_estimate: float = math.nan
    iterations_to_target: int | None = None
    opened_after: int | None = None  # iterations done when the loop was opened
    strehl_when_opened: float = math.nan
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


def _wait_for_daemon(
    client: Client, process: subprocess.Popen[bytes], console: Any
) -> dict[str, Any]:
    started = time.monotonic()
    told = False
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the daemon exited with status {process.returncode} at start-up")
        try:
            return client.status()
        except ClientTimeout:
            waited_s = time.monotonic() - started
            if waited_s > START_TIMEOUT_S:
                raise RuntimeError(
                    f"the daemon did not answer within {START_TIMEOUT_S:g} s"
                ) from None
            if waited_s > SLOW_START_S and not told:
                told = True
                console.print(
                    "still starting: the first start compiles the F&F kernels (numba caches "
                    "them for the next), which takes a minute or more"
                )


def _wait_for_telemetry(sub: TelemetrySubscriber, process: subprocess.Popen[bytes]) -> None:
    # ZeroMQ loses what is published before a subscription is connected: wait for the
    # worker's periodic state event before closing the loop, so no iteration is missed.
    deadline = time.monotonic() + TELEMETRY_TIMEOUT_S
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
                status = _wait_for_daemon(client, process, console)
                _wait_for_telemetry(sub, process)
                result.initial_strehl = status.get("true_strehl") or math.nan
                console.print(
                    f"daemon up (pid {process.pid}); true Strehl "
                    f"{result.initial_strehl:.3f}; closing the loop"
                )
                if cfg.web.enabled:
                    # The daemon goes on without the page if the port is taken (daemon.log).
                    console.print(f"live page: http://{cfg.web.host}:{cfg.web.port}/")
                first = client.start()["iteration"]
                _closed_loop(
                    _Rows(first, iterations),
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
                # The loop went on while the table was completed: say where it opened.
                result.opened_after = client.stop()["iteration"] - first
                final = client.status()
                result.frames_dropped = final.get("frames_dropped")
                result.strehl_when_opened = final.get("true_strehl") or math.nan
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


class _Rows:
    """The demo's table, one row per iteration in order, from ``telemetry.metrics`` (what F&F
    estimated when it sent command c) and ``telemetry.bench`` (how good the wavefront really
    was once c had settled).

    Every iteration the daemon did gets its row, measured or not. The bench's truth is
    computed beside the loop: when it runs late, two commands settle between two truths and
    the first is never published. Each publisher's messages arrive in order, so a truth for
    a later command says that c's will never come: c's row then has no true Strehl. A gap
    in the iteration numbers is an iteration without metrics (its command refused or timed
    out, or the message dropped): its row has neither.
    """

    def __init__(self, first_iteration: int, iterations: int) -> None:
        self._first = first_iteration
        self._iterations = iterations
        self._metrics: dict[int, tuple[int, float, float]] = {}  # iteration -> (c, S est, ms)
        self._truth: dict[int, float] = {}  # command id -> true Strehl
        self._latest_truth_id = -1
        self._latest_iteration = 0  # the last one the daemon reported, from its start
        self._next = 1

    def metrics(self, header: Mapping[str, Any]) -> None:
        iteration = header["iteration"] - self._first
        if iteration < 1:
            return  # a step from before the loop was closed
        self._latest_iteration = max(self._latest_iteration, iteration)
        latency_ms = header["latencies_us"]["frame_to_applied"] / 1e3
        self._metrics[iteration] = (header["command_id"], header["strehl_estimate"], latency_ms)

    def bench(self, header: Mapping[str, Any]) -> None:
        command_id = header["command_id"]
        self._truth[command_id] = header["true_strehl"]
        self._latest_truth_id = max(self._latest_truth_id, command_id)

    @property
    def complete(self) -> bool:
        return self._next > self._iterations

    @property
    def latest_iteration(self) -> int:
        return self._latest_iteration

    def ready(self) -> Iterator[dict[str, Any]]:
        """The rows that can be made now, in order."""
        while not self.complete:
            iteration = self._next
            measured = self._metrics.get(iteration)
            row: dict[str, float | None]
            if measured is None:
                if self._latest_iteration <= iteration:
                    return  # not done yet
                row = {"strehl_estimate": None, "latency_ms": None, "true_strehl": None}
            else:
                command_id, estimate, latency_ms = measured
                strehl = self._truth.get(command_id)
                if strehl is None and self._latest_truth_id <= command_id:
                    return  # its truth may still come
                row = {"strehl_estimate": estimate, "latency_ms": latency_ms, "true_strehl": strehl}
                del self._metrics[iteration]
            self._next += 1
            yield {"iteration": iteration, **row}


def _closed_loop(
    rows: _Rows,
    sub: TelemetrySubscriber,
    process: subprocess.Popen[bytes],
    iterations: int,
    result: DemoResult,
    console: Any,
    progress: Any,
) -> None:
    console.print(f"{'iter':>4}  {'true S':>7}  {'S est':>6}  {'frame->applied':>14}")
    with progress:
        task = progress.add_task("loop", total=iterations, strehl="-")
        stalled_at = time.monotonic() + STALL_TIMEOUT_S
        while not rows.complete:
            if process.poll() is not None:
                raise RuntimeError(f"the daemon exited with status {process.returncode}")
            if time.monotonic() > stalled_at:
                raise RuntimeError(
                    f"the daemon did no iteration for {STALL_TIMEOUT_S:g} s "
                    f"({rows.latest_iteration} of {iterations} done)"
                )
            try:
                message = sub.recv(timeout_s=2.0)
            except ClientTimeout:
                continue
            before = rows.latest_iteration
            if message.topic == bus.TOPIC_METRICS:
                rows.metrics(message.header)
            elif message.topic == bus.TOPIC_BENCH:
                rows.bench(message.header)
            if rows.latest_iteration > before:
                stalled_at = time.monotonic() + STALL_TIMEOUT_S
            for row in rows.ready():
                _add_row(row, result)
                progress.console.print(_format_row(row))
                strehl = row["true_strehl"]
                progress.update(task, advance=1, strehl="-" if strehl is None else f"{strehl:.3f}")


def _add_row(row: dict[str, Any], result: DemoResult) -> None:
    result.rows.append(row)
    result.iterations = row["iteration"]
    strehl, estimate = row["true_strehl"], row["strehl_estimate"]
    if estimate is None:
        result.unreported += 1
        return
    if strehl is None:
        result.unmeasured += 1
        return
    result.final_strehl, result.final_estimate = strehl, estimate
    if strehl >= STREHL_TARGET and result.iterations_to_target is None:
        result.iterations_to_target = row["iteration"]


def _format_row(row: dict[str, Any]) -> str:
    def cell(key: str, form: str, unit: str = "") -> str:
        value = row[key]
        width = len(format(0.0, form) + unit)
        return "-".rjust(width) if value is None else format(value, form) + unit

    return (
        f"{row['iteration']:>4}  {cell('true_strehl', '7.3f')}  "
        f"{cell('strehl_estimate', '6.3f')}  {cell('latency_ms', '11.1f', ' ms')}"
    )


def _summary(result: DemoResult, console: Any) -> None:
    reached = (
        f"90% at iteration {result.iterations_to_target}"
        if result.iterations_to_target is not None
        else "90% never reached"
    )
    missing = ""
    if result.unmeasured:
        missing += f"; {result.unmeasured} without a true Strehl (the bench's truth ran late)"
    if result.unreported:
        missing += f"; {result.unreported} without metrics"
    console.print(
        f"true Strehl {result.initial_strehl:.3f} -> {result.final_strehl:.3f} in "
        f"{result.iterations} iterations ({reached}{missing}); loop opened after "
        f"{result.opened_after} iterations at true Strehl {result.strehl_when_opened:.3f}; "
        f"frames dropped: {result.frames_dropped}; daemon exit status {result.exit_code}"
    )
