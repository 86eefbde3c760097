"""The recorder on the real daemon: ``ffloop run`` on the simulated bench, over loopback.

The camera and actuator nodes run in one process (they share the simulated bench), the worker
and control nodes in another, linked over tcp, so that the recorder can subscribe to the
actuator's ``applied`` commands beside the daemon's telemetry. The recording must then replay
exactly: same images, same diversities, same engine.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ffloop.client import Client, ClientTimeout, CommandError
from ffloop.record.recorder import Recorder, RecordingWriter, daemon_config
from ffloop.record.recording import Recording
from ffloop.record.replay import replay

MITHIC = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"
pytestmark = pytest.mark.skipif(
    not (Path(__file__).resolve().parents[2] / "ffloop" / "daemon" / "runner.py").exists(),
    reason="the daemon (ffloop/daemon) is not there",
)


def free_ports(n: int) -> list[int]:
    sockets = [socket.socket() for _ in range(n)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def call_until_ok(endpoint: str, command: str, attempts: int = 60) -> object:
    """``command`` once the daemon takes it (its nodes start in parallel, in their time)."""
    pause = threading.Event()
    for _ in range(attempts):
        try:
            with Client(endpoint, timeout_s=0.5) as client:
                return client.call(command)
        except ClientTimeout:
            continue
        except CommandError:
            pause.wait(0.25)
    raise AssertionError(f"the daemon did not take {command!r} on {endpoint}")


def record_until_iterations(recorder: Recorder, commands: str, iterations: int = 8) -> None:
    """Record until the loop has made ``iterations`` corrections (a loaded machine makes
    them slowly), within a generous deadline."""
    deadline = time.monotonic() + 90.0
    while True:
        recorder.run(duration_s=0.5)
        status = call_until_ok(commands, "status")
        assert isinstance(status, dict)
        if status["iteration"] >= iterations:
            return
        assert time.monotonic() < deadline, f"{status['iteration']} iterations in 90 s"


@pytest.mark.slow
def test_records_the_daemon_and_replays_it_exactly(tmp_path):
    ports = free_ports(8)
    url = [f"tcp://127.0.0.1:{p}" for p in ports]
    commands, telemetry, applied = url[0], url[1], url[6]
    overrides = [
        f"control.commands={commands}",
        f"control.telemetry={telemetry}",
        f"bus.camera.publish={url[2]}",
        f"bus.camera.commands={url[3]}",
        f"bus.worker.publish={url[4]}",
        f"bus.worker.commands={url[5]}",
        f"bus.actuator.publish={applied}",
        f"bus.actuator.commands={url[7]}",
        "worker.telemetry_frame_interval_s=0",  # every frame and correction on telemetry
        "worker.telemetry_correction_interval_s=0",
        "camera.frame_rate_hz=50",
        "actuator.settle_time_s=0.02",
    ]
    args = [a for o in overrides for a in ("--set", o)]
    run = [sys.executable, "-m", "ffloop.cli", "run", str(MITHIC), *args, "--log-level", "warning"]
    logs = [tmp_path / "camera-actuator.log", tmp_path / "worker-control.log"]
    procs = []
    for nodes, log in zip((["camera", "actuator"], ["worker", "control"]), logs, strict=True):
        with log.open("w") as out:
            node_args = [a for n in nodes for a in ("--node", n)]
            procs.append(subprocess.Popen([*run, *node_args], stdout=out, stderr=out))
    writer = RecordingWriter(tmp_path / "rec", config=daemon_config(commands))
    try:
        call_until_ok(commands, "status")
        with Recorder(writer, [telemetry, applied]) as recorder:
            recorder.run(duration_s=0.5)  # subscribed before the loop closes
            call_until_ok(commands, "start")
            record_until_iterations(recorder, commands)
        with Client(commands, timeout_s=2.0) as client:
            client.shutdown()
        for proc, log in zip(procs, logs, strict=True):
            assert proc.wait(timeout=20) == 0, log.read_text()
    finally:
        writer.close()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    rec = Recording.open(tmp_path / "rec")
    metrics = rec.metrics
    missing = rec.missing()
    # Frames the loop itself lost never reach telemetry either: without a per-topic ``seq``
    # they show as gaps too. Nothing else may be missing.
    assert missing.pop("telemetry.frame", 0) <= metrics.column("frames_dropped")[-1]
    assert missing == {}
    iterations = metrics.column("iteration")
    assert len(iterations) >= 5
    np.testing.assert_array_equal(np.diff(iterations), 1)
    assert rec.config().ff.gain == 1.0  # the daemon's own configuration, asked with 'get'
    assert len(rec.of_kind("bench")) == 1  # the simulated bench's truth came along

    result = replay(rec, rec.config())
    assert result.skipped == 0 and len(result.steps) == len(iterations)
    assert all(s.diversity == "applied" for s in result.steps)
    assert all(s.baseline_vs_recorded_rad < 1e-9 for s in result.steps)
    np.testing.assert_allclose(
        [s.trial_strehl for s in result.steps], metrics.column("strehl_estimate"), rtol=1e-12
    )


def record_single_process_run(tmp_path: Path, *settings: str) -> Recording:
    """Record the telemetry socket of a one-process ``ffloop run`` (every frame and correction
    published) over at least 8 iterations of closed loop, with ``settings`` as more ``--set`` overrides."""
    commands, telemetry = (f"tcp://127.0.0.1:{p}" for p in free_ports(2))
    overrides = [
        f"control.commands={commands}",
        f"control.telemetry={telemetry}",
        "worker.telemetry_frame_interval_s=0",
        "worker.telemetry_correction_interval_s=0",
        "camera.frame_rate_hz=50",
        "actuator.settle_time_s=0.02",
        *settings,
    ]
    args = [a for o in overrides for a in ("--set", o)]
    log = tmp_path / "run.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ffloop.cli",
                "run",
                str(MITHIC),
                *args,
                "--log-level",
                "warning",
            ],
            stdout=out,
            stderr=out,
        )
    writer = RecordingWriter(tmp_path / "rec", config=daemon_config(commands))
    try:
        call_until_ok(commands, "status")
        with Recorder(writer, [telemetry]) as recorder:
            recorder.run(duration_s=0.5)
            call_until_ok(commands, "start")
            record_until_iterations(recorder, commands)
        with Client(commands, timeout_s=2.0) as client:
            client.shutdown()
        assert proc.wait(timeout=20) == 0, log.read_text()
    finally:
        writer.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return Recording.open(tmp_path / "rec")


def test_a_single_process_run_records_the_applied_commands_on_telemetry(tmp_path):
    """``ffloop run`` in one process: the telemetry socket alone carries what replay needs,
    the worker's ``telemetry.applied`` being the real diversities (SLM quantisation included)."""
    rec = record_single_process_run(tmp_path)
    assert rec.amplitude is None  # F&F keeps no amplitude estimate
    assert "applied" not in rec.streams  # only the telemetry socket was recorded
    assert rec.applied is not None and rec.applied.topic == "telemetry.applied"
    # Every telemetry stream carries seq: nothing is missing, the loop's own drops included.
    assert rec.missing() == {}
    # But frames exposed while the corrector settled were never published: the file says so.
    skipped = rec.metrics.column("frames_skipped")
    assert rec.header["FSKIPPED"] == skipped[-1] - skipped[0] > 0
    iterations = rec.metrics.column("iteration")
    assert len(iterations) >= 5
    result = replay(rec, rec.config())
    assert result.skipped == 0 and len(result.steps) == len(iterations)
    assert all(s.diversity == "applied" for s in result.steps)
    assert all(s.baseline_vs_recorded_rad < 1e-9 for s in result.steps)


def test_an_ff_gs_run_records_its_pupil_amplitude_beside_each_correction(tmp_path):
    rec = record_single_process_run(tmp_path, "ff.algorithm=ff-gs")
    amplitude, corrections = rec.amplitude, rec.corrections
    assert amplitude is not None and amplitude.topic == "telemetry.amplitude"
    assert rec.missing() == {}
    assert len(amplitude) >= 5
    # each one the estimate after the step of the correction published with it
    np.testing.assert_array_equal(
        amplitude.column("command_id"), corrections.column("command_id")[-len(amplitude) :]
    )
    maps = amplitude.arrays[0]
    assert maps.shape[1:] == corrections.arrays[0].shape[1:]
    assert maps.min() >= 0.0 and maps.max() <= 1.0 and maps[-1].max() > 0.5
