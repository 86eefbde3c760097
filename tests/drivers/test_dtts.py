"""DttsStreamCamera: wire-format validation, rejection counting and logging, drops, resync."""

from __future__ import annotations

from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import structlog
import zmq
from dtts_publisher import DROP, TOPIC, DttsTestPublisher
from polling import wait_until

from ffloop.commands import NoArgs
from ffloop.daemon.camera import CameraNode
from ffloop.drivers.dtts import REJECT_REASONS, DttsStreamCamera
from ffloop.drivers.errors import FrameTimeout, NotSupported

SHAPE = (32, 32)
TIMEOUT_S = 2.0


@pytest.fixture
def publisher() -> Iterator[DttsTestPublisher]:
    publisher = DttsTestPublisher(shape=SHAPE, dtype="<u2", stream=False)
    yield publisher
    publisher.close()


@pytest.fixture
def camera(publisher: DttsTestPublisher) -> Iterator[DttsStreamCamera]:
    camera = DttsStreamCamera(
        endpoint=publisher.endpoint, shape=SHAPE, dtype="<u2", saturation_level=4000
    )
    camera.open()
    camera.start(100.0)
    publisher.wait_subscribed()
    yield camera
    camera.close()


def read(camera: DttsStreamCamera, timeout_s: float = TIMEOUT_S) -> tuple[np.ndarray, object]:
    out = np.zeros(SHAPE, dtype=np.uint16)
    meta = camera.read_into(out, timeout_s)
    return out, meta


def good_after(publisher: DttsTestPublisher, camera: DttsStreamCamera) -> None:
    """A valid frame sent after a bad message arrives intact."""
    number = publisher.send_frame()
    out, meta = read(camera)
    assert meta.frame_number == number
    np.testing.assert_array_equal(out, publisher.frame(number))


def _seen(rejected: dict[str, int]) -> dict[str, int]:
    """The reasons counted at least once (``rejected`` holds every reason)."""
    return {reason: n for reason, n in rejected.items() if n}


def header_bytes(publisher: DttsTestPublisher, number: int, **overrides: object) -> bytes:
    return msgpack.packb(publisher.header(number, **overrides))


PIXELS = np.zeros(SHAPE, dtype=np.uint16).tobytes()


@pytest.mark.parametrize(
    ("reason", "parts"),
    [
        ("msgpack", lambda p: [TOPIC, b"\xc1\xff not msgpack", PIXELS]),
        ("msgpack", lambda p: [TOPIC, b"\x81" + b"\x00" * 5000, PIXELS]),
        ("header", lambda p: [TOPIC, msgpack.packb([1, 2, 3]), PIXELS]),
        ("version", lambda p: [TOPIC, header_bytes(p, 0, v=2), PIXELS]),
        ("version", lambda p: [TOPIC, header_bytes(p, 0, v=DROP), PIXELS]),
        ("missing_field", lambda p: [TOPIC, header_bytes(p, 0, exposure_s=DROP), PIXELS]),
        ("missing_field", lambda p: [TOPIC, header_bytes(p, 0, frame_number=DROP), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, frame_number="7"), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, frame_number=-1), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, timestamp_ns=1.5), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, exposure_s=-0.1), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, exposure_s=True), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, saturated=1), PIXELS]),
        ("shape", lambda p: [TOPIC, header_bytes(p, 0, shape=[32, 31]), PIXELS]),
        ("shape", lambda p: [TOPIC, header_bytes(p, 0, shape=[32, 32, 1]), PIXELS]),
        ("dtype", lambda p: [TOPIC, header_bytes(p, 0, dtype="<f4"), PIXELS]),
        ("dtype", lambda p: [TOPIC, header_bytes(p, 0, dtype=">u2"), PIXELS]),
        ("dtype", lambda p: [TOPIC, header_bytes(p, 0, dtype="not a dtype"), PIXELS]),
        ("size", lambda p: [TOPIC, header_bytes(p, 0), PIXELS[:-2]]),
        ("size", lambda p: [TOPIC, header_bytes(p, 0), PIXELS + b"\x00\x00"]),
        ("parts", lambda p: [TOPIC, header_bytes(p, 0)]),
        ("parts", lambda p: [TOPIC]),
        ("parts", lambda p: [TOPIC, header_bytes(p, 0), PIXELS, b"extra"]),
        ("topic", lambda p: [TOPIC + b".debug", header_bytes(p, 0), PIXELS]),
        # integers the frame ring cannot hold (the daemon died of 2**63: issue 15, D1)
        ("header", lambda p: [TOPIC, header_bytes(p, 2**63), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 2**64 - 1), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, timestamp_ns=2**63), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, timestamp_ns=2**64 - 1), PIXELS]),
        ("header", lambda p: [TOPIC, header_bytes(p, 0, exposure_s=1e300), PIXELS]),
        ("version", lambda p: [TOPIC, header_bytes(p, 0, v=1.0), PIXELS]),
        ("version", lambda p: [TOPIC, header_bytes(p, 0, v=True), PIXELS]),
        ("msgpack", lambda p: [TOPIC, b"\x82\xa1v\x01\xa1v\x01", PIXELS]),  # "v" twice
    ],
)
def test_malformed_messages_are_rejected_counted_and_logged(
    publisher: DttsTestPublisher, camera: DttsStreamCamera, reason: str, parts: object
) -> None:
    with structlog.testing.capture_logs() as logs:
        publisher.send_raw(parts(publisher))  # type: ignore[operator]
        # messages on one connection arrive in order: the good one comes after the bad one
        good_after(publisher, camera)
    assert _seen(camera.rejected) == {reason: 1}
    warnings = [entry for entry in logs if entry["log_level"] == "warning"]
    assert [entry["reason"] for entry in warnings] == [reason]
    assert warnings[0]["count"] == 1 and warnings[0]["detail"]


def test_rejected_header_does_not_touch_the_buffer(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    pixels = np.full(SHAPE, 1234, dtype=np.uint16).tobytes()
    publisher.send_raw([TOPIC, header_bytes(publisher, 0, shape=[16, 64]), pixels])
    out = np.full(SHAPE, 7, dtype=np.uint16)
    with pytest.raises(FrameTimeout):
        camera.read_into(out, 0.2)
    assert np.all(out == 7)


def test_frame_numbers_and_timestamps_must_increase(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    publisher.send_frame(10, timestamp_ns=2_000)
    publisher.send_frame(10, timestamp_ns=3_000)  # repeated number
    publisher.send_frame(9, timestamp_ns=4_000)  # backwards
    publisher.send_frame(11, timestamp_ns=1_000)  # time going backwards
    publisher.send_frame(12, timestamp_ns=2_000)  # equal timestamps are fine
    out, meta = read(camera)
    assert (meta.frame_number, meta.timestamp_ns) == (10, 2_000)
    out, meta = read(camera)
    assert (meta.frame_number, meta.timestamp_ns) == (12, 2_000)
    np.testing.assert_array_equal(out, publisher.frame(12))
    assert _seen(camera.rejected) == {"non_monotonic_frame_number": 2, "non_monotonic_timestamp": 1}
    assert camera.dropped == 1  # number 11 never arrived intact


def test_gaps_are_counted_as_dropped(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    for number in (0, 1, 5, 6, 10):
        publisher.send_frame(number)
    numbers = [read(camera)[1].frame_number for _ in range(5)]
    assert numbers == [0, 1, 5, 6, 10]
    assert camera.dropped == 3 + 3
    assert _seen(camera.rejected) == {}


def test_repeated_rejections_are_counted_but_logged_at_most_once_per_interval(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    with structlog.testing.capture_logs() as logs:
        for _ in range(5):
            publisher.send_raw([TOPIC, b"\xc1", PIXELS])
        good_after(publisher, camera)
    assert _seen(camera.rejected) == {"msgpack": 5}
    assert len([entry for entry in logs if entry.get("reason") == "msgpack"]) == 1


def test_metadata_comes_from_the_header(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    low = np.full(SHAPE, 10, dtype=np.uint16)
    high = low.copy()
    high[3, 4] = 4000
    publisher.send_frame(0, pixels=low, exposure_s=0.25, timestamp_ns=123_456_789)
    publisher.send_frame(1, pixels=low, saturated=True)
    publisher.send_frame(2, pixels=high)  # no flag: the saturation level decides
    publisher.send_frame(3, pixels=high, saturated=False)  # the gateway's flag wins
    metas = [read(camera)[1] for _ in range(4)]
    assert metas[0].exposure_s == 0.25 and metas[0].timestamp_ns == 123_456_789
    assert [m.saturated for m in metas] == [False, True, True, False]
    assert all(m.command_id == -1 for m in metas)
    assert camera.exposure_s == publisher.exposure_s
    with pytest.raises(NotSupported):
        camera.exposure_s = 0.01


def test_stop_start_resyncs_after_a_gateway_restart(
    publisher: DttsTestPublisher, camera: DttsStreamCamera
) -> None:
    publisher.send_frame(500)
    assert read(camera)[1].frame_number == 500
    publisher.send_frame(0)
    with pytest.raises(FrameTimeout):
        read(camera, 0.1)
    assert _seen(camera.rejected) == {"non_monotonic_frame_number": 1}
    camera.stop()
    # the old subscription must be gone first, or wait_subscribed could answer for it
    wait_until(lambda: not publisher.subscribed.is_set(), 5.0, "the old subscription to go")
    camera.start(100.0)
    publisher.wait_subscribed()
    publisher.send_frame(1)
    assert read(camera)[1].frame_number == 1


def test_inproc_endpoint_with_a_shared_context() -> None:
    context = zmq.Context()
    publisher = context.socket(zmq.PUB)
    publisher.bind("inproc://dtts-test")
    camera = DttsStreamCamera(
        endpoint="inproc://dtts-test", shape=(2, 3), dtype="<f4", context=context
    )
    try:
        camera.open()
        camera.start(10.0)
        frame = np.arange(6, dtype="<f4").reshape(2, 3)
        header = {
            "v": 1,
            "frame_number": 4,
            "timestamp_ns": 9,
            "exposure_s": 0.1,
            "dtype": "<f4",
            "shape": [2, 3],
        }
        out = np.zeros((2, 3), dtype=np.float32)
        meta = None
        for _ in range(100):  # inproc subscriptions propagate asynchronously
            publisher.send_multipart([TOPIC, msgpack.packb(header), frame.tobytes()])
            try:
                meta = camera.read_into(out, 0.01)
                break
            except FrameTimeout:
                continue
        assert meta is not None and meta.frame_number == 4
        np.testing.assert_array_equal(out, frame)
    finally:
        camera.close()
        publisher.close(linger=0)
        context.term()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"endpoint": "localhost:5555"},
        {"endpoint": "tcp://127.0.0.1:1", "dtype": ">u2"},
        {"endpoint": "tcp://127.0.0.1:1", "dtype": "U4"},
        {"endpoint": "tcp://127.0.0.1:1", "shape": (32,)},
        {"endpoint": "tcp://127.0.0.1:1", "topic": b""},
        {"endpoint": "tcp://127.0.0.1:1", "sampling_px_per_lod": -3.5},
    ],
)
def test_bad_configuration_is_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises((ValueError, TypeError)):
        DttsStreamCamera(**kwargs)  # type: ignore[arg-type]


def test_the_camera_node_reports_the_drivers_rejections_by_reason(publisher):
    # Issue 15, D6: the counts were only in a log line per reason every 10 s.
    camera = DttsStreamCamera(endpoint=publisher.endpoint, shape=SHAPE, dtype="<u2")
    camera.open()
    ctx = zmq.Context()
    node = CameraNode(ctx, camera, publish="inproc://dtts-camera-node", frame_rate_hz=100.0)
    node.start()  # starts the camera: it subscribes
    try:
        publisher.wait_subscribed()
        publisher.send_raw([TOPIC, header_bytes(publisher, 2**63), PIXELS])
        publisher.send_raw([TOPIC, header_bytes(publisher, 0, v=1.0), PIXELS])
        status = node.handlers()["status"]
        wait_until(lambda: status(NoArgs())["rejected"]["version"] == 1, 5.0, "the counts")
        assert status(NoArgs())["rejected"] == {
            **dict.fromkeys(REJECT_REASONS, 0),
            "header": 1,
            "version": 1,
        }
    finally:
        node.stop()
        ctx.destroy(linger=0)
        camera.close()
