"""The worker bins native CoolSnap frames (9.6 px per lambda/D) to the F&F frame, as the paper did."""

from __future__ import annotations

import threading
from pathlib import Path

from polling import wait_until

from ffloop import Client
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.daemon.runner import frame_binner
from ffloop.sdnotify import Notifier

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_native_coolsnap_frames_are_binned_by_the_worker_and_the_loop_closes(tmp_path):
    cfg = load_config(
        CONFIGS / "mithic-sim.toml",
        [
            'camera.numerical_binning="worker"',
            "camera.roi=[600, 420, 200, 200]",
            "camera.psf_xy_px=[700, 520]",
            "camera.frame_rate_hz=50",
            "actuator.settle_time_s=0.02",
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
        ],
    )
    binner = frame_binner(cfg)
    assert binner is not None and binner.native_shape == (200, 200)
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    daemon.start()
    exit_code: list[int] = []
    waiter = threading.Thread(target=lambda: exit_code.append(daemon.wait()))
    waiter.start()
    try:
        with Client(f"ipc://{tmp_path}/cmd", timeout_s=3.0) as client:
            before = client.status()
            client.start()
            status = wait_until(
                lambda: (s := client.status())["iteration"] >= 6 and s, 20.0, "6 iterations"
            )
            assert status["true_strehl"] > max(0.9, before["true_strehl"] + 0.1)
            client.shutdown()
        waiter.join(10.0)
        assert exit_code == [0]
    finally:
        daemon.request_stop()
        waiter.join(10.0)
        daemon.close()


def test_a_real_camera_with_a_framing_section_gets_a_worker():
    cfg = load_config(
        CONFIGS / "pvcam.toml",
        [
            "camera.roi=[600, 420, 200, 200]",
            "camera.binning=[1, 1]",
            "worker.framing.fov_px=32",
            "worker.framing.sampling_px_per_lod=3.3",
            "worker.framing.axis_xy_px=[100.0, 100.0]",
        ],
    )
    binner = frame_binner(cfg)
    assert binner is not None and binner.native_shape == (200, 200)
    Daemon(cfg, ["worker"])  # nothing opens yet: the configuration is enough


def test_a_pvcam_without_roi_delivers_its_whole_sensor_binned():
    cfg = load_config(
        CONFIGS / "pvcam.toml",
        [
            "camera.binning=[2, 2]",
            "worker.framing.fov_px=32",
            "worker.framing.sampling_px_per_lod=3.3",
            "worker.framing.axis_xy_px=[348.0, 260.0]",
        ],
    )
    cfg.camera.roi = None  # the shipped configuration reads a window out
    binner = frame_binner(cfg)
    assert binner is not None and binner.native_shape == (520, 696)
