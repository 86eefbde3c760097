"""The F&F worker over inproc://, the test playing camera and actuator with exact timing."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from daemon_helpers import SpyEngine, Subscriber
from polling import wait_until

from ffloop import bus
from ffloop.commands import CommandFailed, NoArgs, ReferenceArgs, SetArgs
from ffloop.config import load_config
from ffloop.daemon.worker import Worker
from ffloop.ff.configure import ff_geometry, ff_settings
from ffloop.ff.engines import build_engine

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"
_names = itertools.count()


class Loop:
    """A worker between a fake camera and a fake actuator that the test drives by hand."""

    def __init__(self, tmp_path: Path, **worker_options) -> None:
        cfg = load_config(CONFIG, ["ff.pupil_px=24", "ff.n_zernike=10"])
        self.reference_dir = tmp_path
        self.ctx = zmq.Context()
        name = f"inproc://worker-test-{next(_names)}"
        self.camera = bus.make_pub(self.ctx, f"{name}/frames", 10000)
        self.actuator = bus.make_pub(self.ctx, f"{name}/applied", 10000)
        geometry, settings = ff_geometry(cfg), ff_settings(cfg)
        self.engine = SpyEngine(
            build_engine(worker_options.pop("algorithm", "ff"), geometry, settings),
            worker_options.pop("step_delay_s", 0.0),
        )
        options = {
            "n_stack": 1,
            "applied_timeout_s": 5.0,
            "heartbeat_s": 60.0,
            "stall_timeout_s": 60.0,  # the tests send frames when they like
            **worker_options,
        }
        self.worker = Worker(
            self.ctx,
            geometry,
            settings,
            frames=f"{name}/frames",
            applied=f"{name}/applied",
            publish=f"{name}/worker",
            engine=self.engine,
            reference_dir=tmp_path,
            **options,
        )
        self.worker.start()
        self.out = Subscriber(self.ctx, f"{name}/worker", ["correction", "telemetry."])
        # until its subscription reaches the worker, a correction would go nowhere
        wait_until(
            lambda: self.worker.corrections.heard_by_actuator, 3.0, "the worker to hear `out`"
        )
        n = self.worker.command_shape[0]
        self.zero = np.zeros((n, n))
        self.image = np.ascontiguousarray(self.engine.a2 * 1e4)
        self.handlers = self.worker.handlers()
        self.frame_number = 0
        # what the camera node puts in each frame header: change them to restart the camera
        self.camera_boot_id = 1
        self.camera_run = 1
        try:
            self._join()
        except BaseException:
            self.close()  # no sockets left for the garbage collector to warn about in another test
            raise
        self.dropped0 = self.worker.frames_dropped
        self.received0 = self.worker.frames_received
        self.engine.calls.clear()  # the warm-up step at start-up

    def _join(self) -> None:
        # Slow joiners: repeat until the worker has heard both publishers and we hear it.
        wait_until(self._probe, 5.0, "the worker to hear the camera and the actuator")
        wait_until(self._hear_worker, 5.0, "the test to hear the worker")
        # The probe frames went to the loop; a last one marks when they are all gone. Handled,
        # or skipped at receipt: a closed loop (autostart) may have stepped on a probe and now
        # skips every frame until the command it sent is applied.
        marker = self.frame(command_id=0, host_ns=time.monotonic_ns())
        wait_until(
            lambda: (
                marker in (self.worker.last_frame_number, self.worker.receiver.last_frame_number)
            ),
            5.0,
            "the probes consumed",
        )

    def _probe(self) -> bool:
        self.applied(0, self.zero, time.monotonic_ns() - 10**9)
        self.frame(command_id=0, host_ns=time.monotonic_ns())
        return self.worker.applied.command_id == 0 and self.worker.frames_received > 0

    def _hear_worker(self) -> bool:
        # ``set`` always publishes an event; the value is the current one, so nothing changes.
        self.call("set", gain=self.engine.settings.gain)
        try:
            self.out.recv_topic(bus.TOPIC_EVENT, 0.2)
        except AssertionError:
            return False
        return True

    def call(self, cmd: str, **args):
        model = {
            "set": SetArgs,
            "save-reference": ReferenceArgs,
            "load-reference": ReferenceArgs,
        }.get(cmd, NoArgs)
        context = {"reference_dir": self.reference_dir}
        return self.handlers[cmd](model.model_validate(args, context=context))

    def frame(
        self,
        command_id: int,
        host_ns: int,
        image: np.ndarray | None = None,
        number: int | None = None,
        exposure_s: float = 1e-3,
        saturated: bool = False,
    ) -> int:
        number = self.frame_number if number is None else number
        self.frame_number = number + 1
        header = {
            "kind": "frame",
            "frame_number": number,
            "timestamp_ns": host_ns,
            "exposure_s": exposure_s,
            "saturated": saturated,
            "command_id": command_id,
            "host_ns": host_ns,
            "camera_boot_id": self.camera_boot_id,
            "camera_run": self.camera_run,
        }
        bus.send(self.camera, "frames.cam0", header, self.image if image is None else image)
        return number

    def applied(
        self,
        command_id: int,
        array: np.ndarray,
        timestamp_ns: int,
        settle_time_s: float = 0.0,
        **extra,
    ) -> None:
        header = {
            "kind": "applied",
            "command_id": command_id,
            "timestamp_ns": timestamp_ns,
            "iteration": -1,
            "clipped": False,
            "settle_time_s": settle_time_s,
            **extra,
        }
        bus.send(self.actuator, "applied", header, np.ascontiguousarray(array, dtype=float))

    def correction(self, timeout_s: float = 3.0) -> bus.Message:
        return self.out.recv_topic("correction", timeout_s)

    def close(self) -> None:
        self.worker.stop()
        self.out.close()
        self.camera.close(linger=0)
        self.actuator.close(linger=0)
        self.ctx.destroy(linger=0)


@pytest.fixture
def loop(tmp_path):
    harness = Loop(tmp_path)
    yield harness
    harness.close()


def test_each_step_uses_the_applied_command_reported_for_its_frames(loop):
    loop.call("start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    first = loop.correction()
    command_id = first.header["command_id"]
    requested = np.array(first.arrays[0])
    # The device reproduced only half of it: that, not the request, is the next diversity.
    reproduced = 0.5 * requested
    applied_ns = time.monotonic_ns()
    loop.applied(command_id, reproduced, applied_ns, settle_time_s=0.05)
    settled_ns = applied_ns + 50_000_000
    loop.frame(command_id=0, host_ns=settled_ns + 10**8)  # exposed under the old command
    loop.frame(command_id=command_id, host_ns=settled_ns)  # started 1 ms before settling
    loop.frame(command_id=command_id, host_ns=settled_ns + 2_000_000)  # usable
    second = loop.correction()
    assert second.header["command_id"] == command_id + 1
    assert len(loop.engine.calls) == 2
    np.testing.assert_array_equal(loop.engine.calls[0]["applied"], loop.zero)
    np.testing.assert_array_equal(loop.engine.calls[1]["applied"], reproduced)
    assert not np.array_equal(loop.engine.calls[1]["applied"], requested)
    assert loop.worker.frames_skipped == 2


def test_no_step_while_no_one_subscribes_to_the_corrections(loop):
    # A correction sent before the actuator's subscription reaches the worker is lost without
    # a trace (ZeroMQ drops it), as when the worker starts after the actuator node.
    loop.call("start")
    loop.out.close()
    wait_until(lambda: not loop.worker.corrections.heard_by_actuator, 3.0, "the unsubscription")
    unused = loop.worker.counts.frames_unused
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    wait_until(lambda: loop.worker.counts.frames_unused == unused + 1, 3.0, "the frame held back")
    assert loop.worker.counts.commands_sent == 0 and loop.engine.calls == []
    assert loop.call("status")["waiting_for"] == "actuator"
    loop.out = Subscriber(loop.ctx, loop.worker.publish_endpoint, ["correction", "telemetry."])
    wait_until(lambda: loop.worker.corrections.heard_by_actuator, 3.0, "the new subscription")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    assert loop.correction().header["command_id"] == 1


def test_the_step_is_primed_once_per_command_before_its_frame_with_what_was_applied(loop):
    order: list[tuple[str, np.ndarray]] = []
    engine, spy = loop.engine.wrapped, loop.engine
    prime, step = engine.prime, spy.step
    engine.prime = lambda applied: order.append(("prime", np.array(applied))) or prime(applied)
    spy.step = lambda image, applied: (
        order.append(("step", np.array(applied))) or step(image, applied)
    )
    loop.call("start")
    wait_until(lambda: order, 3.0, "the step primed for the command applied before the start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    command_id = loop.correction().header["command_id"]
    reproduced = np.full_like(loop.zero, 1e-3)
    applied_ns = time.monotonic_ns()
    loop.applied(command_id, reproduced, applied_ns)
    wait_until(lambda: len(order) == 3, 3.0, "the step primed for the new command")
    # exposed (for 1 ms) from 1 ms after the command was applied: usable
    loop.frame(command_id=command_id, host_ns=applied_ns + 2_000_000)
    loop.correction()
    assert [what for what, _ in order] == ["prime", "step", "prime", "step"]
    for (_, primed_with), (_, stepped_with) in zip(order[::2], order[1::2], strict=True):
        np.testing.assert_array_equal(primed_with, stepped_with)
    np.testing.assert_array_equal(order[2][1], reproduced)


def test_the_step_is_primed_when_the_next_frame_may_be_the_first_usable_one(loop):
    primes: list[int] = []
    engine = loop.engine.wrapped
    prime = engine.prime
    engine.prime = lambda applied: primes.append(1) or prime(applied)
    loop.call("start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    command_id = loop.correction().header["command_id"]
    primed_before = len(primes)
    applied_ns = time.monotonic_ns()
    loop.applied(command_id, loop.zero, applied_ns, settle_time_s=0.05)
    # Frames 1 ms apart, each exposed for the 1 ms before it: frame k's exposure starts at
    # applied + (k - 1) ms, so frame 51 is the first usable one and frame 50 the one before.
    for k in range(1, 50):
        loop.frame(command_id=command_id, host_ns=applied_ns + k * 1_000_000)
    wait_until(lambda: loop.worker.receiver.last_frame_number == loop.frame_number - 1, 3.0, "49")
    time.sleep(0.1)
    assert len(primes) == primed_before  # not yet: the next frame cannot be used
    loop.frame(command_id=command_id, host_ns=applied_ns + 50 * 1_000_000)
    wait_until(lambda: len(primes) == primed_before + 1, 3.0, "the priming before frame 51")
    loop.frame(command_id=command_id, host_ns=applied_ns + 51 * 1_000_000)
    assert loop.correction().header["command_id"] == command_id + 1
    assert len(primes) == primed_before + 1


def test_a_frame_under_a_command_not_yet_reported_is_never_used(loop):
    loop.call("start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    command_id = loop.correction().header["command_id"]
    loop.applied(command_id, loop.zero + 0.1, time.monotonic_ns())
    loop.frame(command_id=command_id + 5, host_ns=time.monotonic_ns() + 10**8)
    wait_until(lambda: loop.worker.counts.frames_skipped_ahead == 1, 3.0, "the frame to be skipped")
    assert len(loop.engine.calls) == 1


def test_frames_lost_before_the_worker_count_as_dropped(loop):
    before = loop.dropped0
    base = loop.frame_number
    for number in (base, base + 1, base + 4, base + 5):
        loop.frame(command_id=0, host_ns=time.monotonic_ns(), number=number)
    wait_until(lambda: loop.worker.frames_dropped == before + 2, 3.0, "2 frames counted lost")
    status = loop.call("status")
    assert status["frames_dropped"] == before + 2
    assert status["frames_lost_upstream"] == 2


@pytest.mark.parametrize(
    ("policy", "kept_from"), [("drop_oldest", 16), ("drop_newest", 0), ("reject", 0)]
)
def test_ring_overflow_follows_its_policy_and_counts_every_drop(tmp_path, policy, kept_from):
    harness = Loop(tmp_path, ring_capacity=4, overflow=policy)
    try:
        harness.call("start")
        harness.frame(command_id=-1, host_ns=time.monotonic_ns())
        command_id = harness.correction().header["command_id"]
        # No applied report yet: the loop waits for it and the ring fills up.
        future_ns = time.monotonic_ns() + 10 * 10**9
        first = harness.frame_number
        for k in range(20):
            harness.frame(command_id=-1, host_ns=future_ns, number=first + k)
        wait_until(
            lambda: (
                harness.worker.frames_received + harness.worker.ring.counters["rejected"]
                >= harness.received0 + 21
            ),
            3.0,
            "20 frames in",
        )
        assert harness.worker.frames_dropped - harness.dropped0 == 16
        harness.applied(command_id, harness.zero, time.monotonic_ns())
        second = harness.correction()
        harness.applied(second.header["command_id"], harness.zero, time.monotonic_ns())
        metrics = harness.out.recv_topic(
            bus.TOPIC_METRICS,
            3.0,
            where=lambda m: m.header["command_id"] == second.header["command_id"],
        )
        assert metrics.header["first_frame_number"] == first + kept_from
        assert metrics.header["frames_dropped"] - harness.dropped0 == 16
    finally:
        harness.close()


def test_frames_older_than_a_pending_command_are_skipped_at_receipt_not_queued(tmp_path):
    harness = Loop(tmp_path, ring_capacity=4, overflow="drop_oldest")
    try:
        harness.call("start")
        harness.frame(command_id=-1, host_ns=time.monotonic_ns())
        command_id = harness.correction().header["command_id"]
        # No applied report yet; 20 frames exposed before the command was sent: they show
        # the old command, can never drive a step, and must not overflow the ring.
        past_ns = time.monotonic_ns() - 10**9
        skipped0 = harness.worker.frames_skipped
        for _ in range(20):
            harness.frame(command_id=-1, host_ns=past_ns)
        wait_until(lambda: harness.worker.frames_skipped - skipped0 == 20, 3.0, "20 frames skipped")
        assert harness.worker.frames_dropped == harness.dropped0
        assert len(harness.worker.ring) == 0
        # the loop goes on with frames of the new command
        harness.applied(command_id, harness.zero, time.monotonic_ns())
        harness.frame(command_id=command_id, host_ns=time.monotonic_ns() + 10**6)
        assert harness.correction().header["command_id"] == command_id + 1
    finally:
        harness.close()


def test_a_backlog_the_loop_works_through_is_not_dropped(tmp_path):
    harness = Loop(tmp_path, ring_capacity=4, overflow="drop_oldest")
    try:
        # The loop thread is held (a long command) while 20 frames pile up in ZeroMQ.
        held = threading.Thread(
            target=lambda: harness.worker.mailbox.call(lambda: time.sleep(0.3), 2.0)
        )
        held.start()
        time.sleep(0.05)
        last = None
        for _ in range(20):
            last = harness.frame(command_id=0, host_ns=time.monotonic_ns())
        held.join()
        wait_until(lambda: harness.worker.last_frame_number == last, 3.0, "the backlog taken")
        assert harness.worker.frames_received - harness.received0 == 20
        assert harness.worker.frames_dropped == harness.dropped0
    finally:
        harness.close()


def test_set_takes_effect_at_a_frame_boundary(tmp_path):
    harness = Loop(tmp_path, n_stack=2)
    try:
        harness.call("start")
        command_id = 0
        now = time.monotonic_ns
        harness.frame(command_id=0, host_ns=now())
        harness.frame(command_id=0, host_ns=now())
        command_id = harness.correction().header["command_id"]
        used = harness.call("status")["frames_used"]
        harness.applied(command_id, harness.zero, now())
        harness.frame(command_id=command_id, host_ns=now() + 10**6)  # half a stack
        wait_until(
            lambda: harness.call("status")["frames_used"] == used + 1, 3.0, "one frame stacked"
        )
        reply = harness.call("set", gain=0.3)
        assert reply["changed"] == {"gain": 0.3}
        assert reply["effective_iteration"] == 2
        harness.frame(command_id=command_id, host_ns=now() + 10**6)
        harness.correction()
        gains = [call["gain"] for call in harness.engine.calls]
        assert gains == [1.0, 0.3]  # the step whose stack straddled the change used the new gain
        with pytest.raises(CommandFailed, match="camera node"):
            harness.call("set", frame_rate_hz=50.0)
    finally:
        harness.close()


def test_an_unusable_image_holds_the_last_command(loop):
    loop.call("start")
    # Positive flux, but too little over the noise for F&F to normalise: the engine refuses.
    noise = np.random.default_rng(0).normal(0.0, 1.0, loop.image.shape)
    faint = loop.image / loop.image.sum() * 10.0 + (noise - noise.mean())
    loop.frame(command_id=0, host_ns=time.monotonic_ns(), image=faint)
    wait_until(lambda: loop.worker.counts.steps_rejected == 1, 3.0, "the faint image rejected")
    assert loop.out.nothing_within("correction", 0.2)
    status = loop.call("status")
    assert status["steps_rejected_by_reason"] == {"no_flux": 0, "low_flux": 1, "invalid": 0}
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    assert loop.correction().header["command_id"] == 1


def test_stop_opens_the_loop_and_sends_nothing(loop):
    loop.call("start")
    assert loop.call("stop")["loop"] == "open"
    unused = loop.worker.counts.frames_unused
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    wait_until(lambda: loop.worker.counts.frames_unused == unused + 1, 3.0, "the frame unused")
    assert loop.out.nothing_within("correction", 0.2)
    with pytest.raises(CommandFailed, match="not closed"):
        loop.call("pause")


def test_a_correction_never_reported_applied_is_given_up(tmp_path):
    harness = Loop(tmp_path, applied_timeout_s=0.2)
    try:
        harness.call("start")
        harness.frame(command_id=0, host_ns=time.monotonic_ns())
        harness.correction()
        wait_until(lambda: harness.worker.counts.applied_timeouts == 1, 3.0, "the timeout")
        assert harness.call("status")["waiting_for"] == "actuator"
        # Until the actuator reports again, frames are not used.
        harness.frame(command_id=0, host_ns=time.monotonic_ns())
        assert harness.out.nothing_within("correction", 0.2)
        harness.applied(0, harness.zero, time.monotonic_ns())
        wait_until(lambda: harness.call("status")["waiting_for"] is None, 3.0, "a fresh state")
        harness.frame(command_id=0, host_ns=time.monotonic_ns() + 10**6)
        assert harness.correction().header["command_id"] == 2
    finally:
        harness.close()


def test_a_refused_correction_releases_the_loop(loop):
    loop.call("start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns())
    command_id = loop.correction().header["command_id"]
    loop.applied(
        0, loop.zero, time.monotonic_ns(), refused_command_id=command_id, refused_reason="rejected"
    )
    wait_until(lambda: loop.worker.counts.commands_refused == 1, 3.0, "the refusal seen")
    loop.frame(command_id=0, host_ns=time.monotonic_ns() + 10**6)
    assert loop.correction().header["command_id"] == command_id + 1


def test_save_and_load_reference_through_the_loop(loop, tmp_path):
    shape = loop.zero.shape
    held = np.linspace(-0.2, 0.2, shape[0] * shape[1]).reshape(shape)
    loop.applied(3, held, time.monotonic_ns())
    wait_until(lambda: loop.worker.applied.command_id == 3, 3.0, "the applied command")
    saved = loop.call("save-reference", path="refs/a.fits")
    assert saved["command_id"] == 3 and (tmp_path / "refs" / "a.fits").is_file()
    loop.call("set", gain=0.4, n_stack=3)
    loaded = loop.call("load-reference", path="refs/a.fits")
    assert loaded["settings"]["gain"] == 1.0 and loaded["settings"]["n_stack"] == 1
    sent = loop.correction()
    np.testing.assert_allclose(sent.arrays[0], held)
    assert loop.call("get")["gain"] == 1.0
    with pytest.raises(CommandFailed, match="no reference") as missing:
        loop.call("load-reference", path="refs/none.npz")
    assert missing.value.type == "not_found"


def test_commands_wait_for_a_frame_boundary_not_for_frames(loop):
    # No frames arrive: a command still lands within the loop's bounded wait.
    started = time.monotonic()
    loop.call("start")
    loop.call("pause")
    assert loop.call("resume")["loop"] == "closed"
    assert time.monotonic() - started < 1.0


def test_state_events_tell_late_subscribers_the_loop_state(tmp_path):
    harness = Loop(tmp_path, heartbeat_s=0.05)
    try:
        harness.call("start")
        late = Subscriber(harness.ctx, harness.worker.publish_endpoint, bus.TOPIC_EVENT)
        try:
            event = late.recv_topic(
                bus.TOPIC_EVENT, 3.0, where=lambda m: m.header["event"] == "state"
            )
            assert event.header["loop"] == "closed"
        finally:
            late.close()
    finally:
        harness.close()


def test_the_worker_serves_status_while_its_loop_is_busy(tmp_path):
    harness = Loop(tmp_path, step_delay_s=0.5)
    try:
        harness.call("start")
        harness.frame(command_id=0, host_ns=time.monotonic_ns())
        wait_until(lambda: harness.engine.calls, 3.0, "a step to begin")
        done = threading.Event()
        result = {}

        def ask():
            result.update(harness.call("status"))
            done.set()

        threading.Thread(target=ask).start()
        assert done.wait(0.3), "status waited for the step"
        assert result["loop"] == "closed"
    finally:
        harness.close()


def test_autostart_closes_the_loop_from_the_start(tmp_path):
    harness = Loop(tmp_path, autostart=True)
    try:
        assert harness.call("status")["loop"] == "closed"
    finally:
        harness.close()


def test_applied_commands_go_out_on_telemetry_with_the_array_the_device_holds(tmp_path):
    harness = Loop(tmp_path, telemetry_correction_interval_s=60.0)  # decimated: 1 a minute
    try:
        harness.call("start")
        harness.frame(command_id=0, host_ns=time.monotonic_ns())
        first = harness.correction()
        command_id = first.header["command_id"]
        assert first.header["iteration"] == 1  # steps since the reset count from 1
        reproduced = 0.5 * np.array(first.arrays[0])  # quantised, say
        harness.applied(command_id, reproduced, time.monotonic_ns(), reason="correction")
        # The correction was the one on telemetry (none before it within the interval), so
        # its outcome goes out however decimated the stream is.
        message = harness.out.recv_topic(
            bus.TOPIC_TELEMETRY_APPLIED, 3.0, lambda m: m.header["command_id"] == command_id
        )
        assert message.header["kind"] == bus.KIND_APPLIED
        assert message.header["reason"] == "correction"
        assert type(message.header["seq"]) is int
        np.testing.assert_array_equal(message.arrays[0], reproduced)
    finally:
        harness.close()


def test_every_telemetry_message_carries_a_per_topic_seq(tmp_path):
    harness = Loop(tmp_path, telemetry_frame_interval_s=0, telemetry_correction_interval_s=0)
    seen: list[bus.Message] = []

    def until(topic: str) -> bus.Message:
        while True:
            message = harness.out.recv(3.0)
            seen.append(message)
            if message.topic == topic:
                return message

    try:
        harness.call("start")
        command_id = 0
        for _ in range(3):
            # Exposed well after the last applied command: usable.
            harness.frame(command_id=command_id, host_ns=time.monotonic_ns() + 10**7)
            correction = until(bus.TOPIC_CORRECTION)
            command_id = correction.header["command_id"]
            harness.applied(command_id, correction.arrays[0], time.monotonic_ns())
            until(bus.TOPIC_METRICS)
    finally:
        harness.close()
    seqs: dict[str, list[int]] = {}
    for message in seen:
        if message.topic.startswith("telemetry."):
            seqs.setdefault(message.topic, []).append(message.header["seq"])
    for topic in (
        bus.TOPIC_TELEMETRY_FRAME,
        bus.TOPIC_TELEMETRY_CORRECTION,
        bus.TOPIC_TELEMETRY_APPLIED,
        bus.TOPIC_METRICS,
        bus.TOPIC_EVENT,
    ):
        values = seqs[topic]
        assert len(values) >= 3 or topic == bus.TOPIC_EVENT, (topic, values)
        assert values == list(range(values[0], values[0] + len(values))), (topic, values)


@pytest.mark.parametrize("algorithm", ["ff", "ff-gs"])
def test_an_engine_amplitude_estimate_goes_out_with_the_telemetry_correction(tmp_path, algorithm):
    """FF-GS's pupil amplitude estimate is published beside the correction on telemetry, for
    the operator to see the pupil; F&F keeps none and publishes none."""
    harness = Loop(tmp_path, algorithm=algorithm, telemetry_correction_interval_s=0)
    seen: list[bus.Message] = []
    try:
        harness.call("start")
        harness.frame(command_id=0, host_ns=time.monotonic_ns())
        command_id = harness.correction().header["command_id"]
        harness.applied(command_id, harness.zero, time.monotonic_ns(), reason="correction")
        # the metrics of this step follow its telemetry on the same socket: all is in by then
        while not seen or seen[-1].topic != bus.TOPIC_METRICS:
            seen.append(harness.out.recv(3.0))
        estimate = getattr(harness.worker.engine, "amplitude_estimate", None)
        n = harness.worker.command_shape[0]
    finally:
        harness.close()
    amplitudes = [m for m in seen if m.topic == bus.TOPIC_TELEMETRY_AMPLITUDE]
    if algorithm == "ff":
        assert amplitudes == []
        return
    assert [m.header["command_id"] for m in amplitudes] == [command_id]
    (message,) = amplitudes
    assert message.header["kind"] == bus.KIND_AMPLITUDE
    assert message.header["iteration"] == 1
    assert type(message.header["seq"]) is int
    assert message.arrays[0].shape == (n, n)
    np.testing.assert_array_equal(message.arrays[0], estimate)
    assert message.arrays[0].min() >= 0.0 and message.arrays[0].max() <= 1.0
    assert message.arrays[0].max() > 0.5  # the pupil, not an empty buffer


def test_pupil_rotation_and_tip_tilt_mode_are_set_at_run_time(loop):
    """Field tracking turns the spiders: ``set pupil_rotation_deg`` rebuilds the engine on a
    turned pupil; ``global_tip_tilt`` reaches the engine's settings."""
    before = np.array(loop.worker.engine.basis)
    reply = loop.call("set", pupil_rotation_deg=20.0, global_tip_tilt="ignore")
    assert reply["changed"] == {"pupil_rotation_deg": 20.0, "global_tip_tilt": "ignore"}
    wait_until(lambda: loop.call("get")["pupil_rotation_deg"] == 20.0, 5.0, "the new pupil")
    settings = loop.call("get")
    assert settings["global_tip_tilt"] == "ignore"
    # the segments of the piston-tip-tilt modes turned with the pupil
    assert not np.allclose(np.array(loop.worker.engine.basis), before)
    with pytest.raises(ValueError, match="less than or equal to 360"):
        SetArgs.model_validate({"pupil_rotation_deg": 400.0})
