"""The whole daemon in one process (threads over inproc://) on the simulated bench."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from polling import wait_until

from ffloop import Client
from ffloop.client import CommandError, TelemetrySubscriber
from ffloop.config import ConfigError, load_config
from ffloop.daemon import Daemon, LayoutError
from ffloop.daemon.runner import resolve_endpoints
from ffloop.sdnotify import Notifier

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"


def test_one_process_closes_the_loop_and_shuts_down_on_command(tmp_path):
    cfg = load_config(
        CONFIG,
        [
            "camera.frame_rate_hz=100",
            "actuator.settle_time_s=0.02",
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
        ],
    )
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    assert daemon.all_in_one and daemon.endpoints["worker"].publish.startswith("inproc://")
    daemon.start()
    exit_code = []
    waiter = threading.Thread(target=lambda: exit_code.append(daemon.wait()))
    waiter.start()
    try:
        with (
            Client(f"ipc://{tmp_path}/cmd", timeout_s=3.0) as client,
            TelemetrySubscriber(f"ipc://{tmp_path}/tlm", "telemetry.event") as events,
        ):
            before = client.status()
            assert before["loop"] == "open" and before["true_strehl"] < 0.8
            client.start()
            fifth = wait_until(
                lambda: (s := client.status())["iteration"] >= 5 and s, 30.0, "5 iterations"
            )
            # status serves the latest truth the bench computed, which a busy machine leaves
            # commands behind: wait for one of a command applied from then on.
            status = wait_until(
                lambda: (
                    (s := client.status())["nodes"]["camera"]["bench_command_id"]
                    >= fifth["command_id"]
                    and s
                ),
                30.0,
                "the truth of the fifth iteration's command",
            )
            assert status["true_strehl"] > before["true_strehl"] + 0.1
            assert status["commands_applied"] >= status["iteration"] - 1  # one may be in flight
            # the corrections' path was kept warm, and nothing but corrections was applied
            worker, actuator = daemon.nodes["worker"], daemon.nodes["actuator"]
            assert 0 < actuator.warm_ups_received <= worker.counts.warm_ups_sent
            assert actuator.malformed == 0
            client.save_reference("r.npz")
            assert (tmp_path / "refs" / "r.npz").is_file()
            with pytest.raises(CommandError) as outside:
                client.save_reference("../r.npz")
            assert outside.value.type == "invalid_args"
            assert events.recv(timeout_s=3.0).header["event"]  # telemetry reaches clients
            client.shutdown()
        waiter.join(10.0)
        assert exit_code == [0]
    finally:
        daemon.request_stop()
        waiter.join(10.0)
        daemon.close()


def test_a_split_simulated_bench_is_refused_before_anything_starts():
    cfg = load_config(CONFIG)
    with pytest.raises(LayoutError, match="--node camera --node actuator"):
        Daemon(cfg, ["camera"])
    with pytest.raises(LayoutError, match="no such node"):
        Daemon(cfg, ["camera", "actuator", "viewer"])


def test_a_worker_for_frames_that_need_binning_is_a_configuration_error():
    pvcam = load_config(CONFIG.parent / "pvcam.toml")
    pvcam.worker.framing = None  # native 9.6 px frames and no F&F frame to cut from them
    with pytest.raises(ConfigError, match="square 'shape' and 'sampling_px_per_lod'"):
        Daemon(pvcam, ["worker"])
    dtts = load_config(CONFIG.parent / "dtts.toml")
    Daemon(dtts, ["worker"])  # its frames are the F&F frames: nothing opens yet


def test_separate_nodes_need_endpoints_other_processes_can_reach():
    cfg = load_config(CONFIG, ["bus.worker.publish=inproc://worker"])
    with pytest.raises(LayoutError, match=r"bus\.worker\.publish"):
        resolve_endpoints(cfg, all_in_one=False)
