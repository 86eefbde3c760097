"""The divergence watchdog: alone, in the worker, and on the simulated bench diverging for real."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import SpyEngine
from polling import wait_until
from test_worker import Loop

from ffloop import Client, bus
from ffloop.client import ClientTimeout, TelemetrySubscriber
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.daemon.watchdog import DivergenceWatchdog, WatchdogSettings
from ffloop.sdnotify import Notifier

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SHAPE = (4, 4)


def _feed(watchdog, strehls, residuals=None):
    """Observe a series; returns (iteration, divergence) of the first firing, else None."""
    residuals = residuals if residuals is not None else [0.1] * len(strehls)
    for k, (strehl, residual) in enumerate(zip(strehls, residuals, strict=True), start=1):
        divergence = watchdog.observe(k, strehl, residual, np.full(SHAPE, float(k)))
        if divergence is not None:
            return k, divergence
    return None


def test_a_converging_noisy_loop_never_fires():
    rng = np.random.default_rng(3)
    strehl = np.clip(0.95 - 0.6 * np.exp(-np.arange(200) / 4) + rng.normal(0, 0.04, 200), 0, 1)
    residual = 0.05 + 0.3 * np.exp(-np.arange(200) / 4) + np.abs(rng.normal(0, 0.03, 200))
    assert _feed(DivergenceWatchdog(WatchdogSettings(), SHAPE), strehl, residual) is None


def test_one_outlier_does_not_fire_a_sustained_fall_does():
    watchdog = DivergenceWatchdog(WatchdogSettings(), SHAPE)
    assert _feed(watchdog, [0.9, 0.92, 0.5, 0.91, 0.9, 0.93, 0.9]) is None
    watchdog.reset()
    fired = _feed(watchdog, [0.9, 0.93, 0.91, 0.7, 0.6, 0.5, 0.4])
    assert fired is not None
    iteration, divergence = fired
    assert iteration == 5  # the median of the last three fell by > 0.2 from 0.91
    assert divergence.test == "strehl_drop"
    assert divergence.best_strehl_estimate == pytest.approx(0.91)
    assert divergence.strehl_estimate == pytest.approx(0.7)
    # The command back on the actuator: the one whose own image was best (iteration 2).
    assert divergence.best_iteration == 2
    np.testing.assert_array_equal(watchdog.last_good_command(), np.full(SHAPE, 2.0))


def test_a_growing_residual_fires_only_above_its_floor():
    steady = [0.9] * 8
    watchdog = DivergenceWatchdog(WatchdogSettings(), SHAPE)
    # x10 growth of a noise-level residual: below the floor, ignored.
    assert _feed(watchdog, steady, [0.01, 0.01, 0.01, 0.1, 0.1, 0.1, 0.1, 0.1]) is None
    watchdog.reset()
    fired = _feed(watchdog, steady, [0.1, 0.1, 0.1, 0.2, 0.4, 0.8, 1.0, 1.0])
    assert fired is not None and fired[1].test == "residual_growth" and fired[0] == 6
    off = DivergenceWatchdog(WatchdogSettings(residual_growth=0.0), SHAPE)
    assert _feed(off, steady, [0.1, 0.1, 0.1, 0.2, 0.4, 0.8, 1.0, 1.0]) is None


def test_a_disabled_watchdog_never_fires():
    watchdog = DivergenceWatchdog(WatchdogSettings(enabled=False), SHAPE)
    assert _feed(watchdog, [0.9, 0.9, 0.9, 0.1, 0.1, 0.1, 0.1]) is None


def test_bad_settings_are_refused():
    for bad in (
        {"strehl_drop": 0.0},
        {"window_iterations": 0},
        {"residual_growth": 0.5},
        {"smoothing_iterations": 0},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            WatchdogSettings(**bad)


class ScriptedStrehl(SpyEngine):
    """The real engine's commands, with Strehl estimates read from a script."""

    def __init__(self, engine, strehls):
        super().__init__(engine)
        self.strehls = list(strehls)
        self.last_strehl = float("nan")

    def step(self, image, applied_rad):
        command = super().step(image, applied_rad)
        self.last_strehl = self.strehls[len(self.calls) - 1]
        return command


def test_the_worker_opens_the_loop_and_sends_back_the_last_good_command(tmp_path):
    harness = Loop(tmp_path)
    harness.worker.engine = engine = ScriptedStrehl(
        harness.engine.wrapped, [0.8, 0.9, 0.88, 0.6, 0.5, 0.4, 0.3]
    )
    try:
        harness.call("start")
        command_id, applied, sent = 0, {}, {}
        for step in range(1, 8):
            harness.frame(command_id=command_id, host_ns=time.monotonic_ns() + 10**6)
            correction = harness.correction()
            command_id = correction.header["command_id"]
            if step == 5:
                break
            sent[step + 1] = np.array(correction.arrays[0])
            # The device reproduces a correction only approximately (as SAXO does): its
            # applied state is not the correction, and reproducing it again would differ.
            applied[step + 1] = 0.5 * sent[step + 1] + 0.01 * step  # the next diversity
            harness.applied(command_id, applied[step + 1], time.monotonic_ns())
        # Step 5 fired (median 0.6 vs the best median 0.88): its correction puts back the
        # command step 2's image was exposed under, the best Strehl estimate of the window:
        # the correction the device answered with it, not that applied array (issue 15: on
        # the SAXO bench the restored state differed by 0.57 rad in 148 pixels).
        assert len(engine.calls) == 5
        np.testing.assert_array_equal(correction.arrays[0], sent[2])
        assert not np.array_equal(sent[2], applied[2])
        event = harness.out.recv_topic(
            bus.TOPIC_EVENT, 3.0, lambda m: m.header["event"] == "diverged"
        )
        assert event.header["best_iteration"] == 2
        assert event.header["restored_command_id"] == command_id
        assert event.header["strehl_drop"] == pytest.approx(0.28)
        status = harness.call("status")
        assert status["loop"] == "open" and status["opened_reason"] == "diverged"
        assert status["divergences"] == 1
        # Open: the next frames drive nothing.
        harness.applied(command_id, applied[2], time.monotonic_ns())
        harness.frame(command_id=command_id, host_ns=time.monotonic_ns() + 10**6)
        assert harness.out.nothing_within("correction", 0.3)
        assert len(engine.calls) == 5
        # An operator closing it again starts afresh.
        harness.call("start")
        assert harness.call("status")["opened_reason"] is None
    finally:
        harness.close()


def test_real_fast_and_furious_divergence_on_the_bench_is_caught(tmp_path):
    # F&F told the camera is mirrored when it is not: every step makes the wavefront worse.
    cfg = load_config(
        CONFIGS / "sphere-dtts-sim.toml",
        [
            "ff.orientation=['flip_x']",
            "worker.telemetry_correction_interval_s=0",
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
        ],
    )
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    daemon.start()
    waiter = threading.Thread(target=daemon.wait)
    waiter.start()
    applied: dict[int, np.ndarray] = {}
    diversity: dict[int, int] = {}  # iteration -> applied command id its frames were under
    events: list[dict] = []
    true_strehl: list[float] = []

    def pump(telemetry, timeout_s=0.2):
        try:
            message = telemetry.recv(timeout_s=timeout_s)
        except ClientTimeout:
            return
        if message.topic == bus.TOPIC_TELEMETRY_APPLIED:
            applied[message.header["command_id"]] = np.array(message.arrays[0])
        elif message.topic == bus.TOPIC_METRICS:
            diversity[message.header["iteration"]] = message.header["applied_command_id"]
        elif message.topic == bus.TOPIC_EVENT:
            events.append(message.header)
        elif message.topic == bus.TOPIC_BENCH:
            true_strehl.append(message.header["true_strehl"])

    def diverged():
        return next((e for e in events if e["event"] == "diverged"), None)

    try:
        with (
            Client(f"ipc://{tmp_path}/cmd", timeout_s=3.0) as client,
            TelemetrySubscriber(
                f"ipc://{tmp_path}/tlm",
                [
                    bus.TOPIC_EVENT,
                    bus.TOPIC_TELEMETRY_APPLIED,
                    bus.TOPIC_METRICS,
                    bus.TOPIC_BENCH,
                ],
            ) as telemetry,
        ):
            wait_until(lambda: pump(telemetry) or events, 30.0, "telemetry flowing")
            initial = client.status()["true_strehl"]
            client.start()
            event = wait_until(lambda: pump(telemetry) or diverged(), 60.0, "the watchdog")
            assert event["best_strehl_estimate"] - event["strehl_estimate"] > 0.2
            restored_id = event["restored_command_id"]
            status = wait_until(
                lambda: (
                    (s := client.status())["nodes"]["actuator"]["command_id"] == restored_id and s
                ),
                30.0,
                "the last good command applied",
            )
            assert status["loop"] == "open"
            assert status["nodes"]["worker"]["opened_reason"] == "diverged"
            # What the actuator holds is what it held when the best image was taken.
            wait_until(
                lambda: pump(telemetry) or restored_id in applied, 30.0, "the restored command"
            )
            restored = applied[restored_id]
            good = applied[diversity[event["best_iteration"]]]
            # The same correction sent again: SAXO reproduces it the same (it reproduces its
            # own reproduction differently, up to 1.5 rad: sending that back was the defect).
            np.testing.assert_allclose(restored, good, atol=1e-9)
            # The bench recovers once the command has settled (the truth is sampled, not live).
            recovered = wait_until(
                lambda: (s := client.status()["true_strehl"]) > 0.9 * initial and s,
                30.0,  # the truth is recomputed off the frame path: late on a busy machine
                "the bench back to a good Strehl",
            )
            # telemetry.bench is sampled (at most one per bench interval): a divergence caught
            # within the first may leave no sample to show the worst of it
            lowest = min(true_strehl, default=float("nan"))
            print(
                f"true Strehl: start {initial:.3f}, lowest sampled {lowest:.3f}, "
                f"after the restore {recovered:.3f}"
            )
            client.shutdown()
    finally:
        daemon.request_stop()
        waiter.join(10.0)
        daemon.close()
