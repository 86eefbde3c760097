"""LiveState: what the page shows, folded from synthetic telemetry (no sockets)."""

from __future__ import annotations

import json
import math
import re
import threading

import numpy as np
import pytest
from web_helpers import amplitude_header, frame_header, message, metrics_header

from ffloop import bus
from ffloop.web import health
from ffloop.web.state import LiveState, shrink


def test_metrics_give_the_numbers_and_one_history_point_each():
    state = LiveState(history=50)
    state.update(message(bus.TOPIC_METRICS, metrics_header(1, 0.4, loop="closed", gain=0.5)), 10.0)
    state.update(message(bus.TOPIC_METRICS, metrics_header(2, 0.6)), 11.0)
    snap = state.snapshot(now_s=12.0)
    assert snap["loop"] == "closed" and snap["iteration"] == 2
    assert snap["strehl_estimate"] == 0.6 and snap["frame_to_applied_us"] == 1502.0
    assert snap["frames_received"] == 20 and snap["frames_dropped"] == 1
    assert [p["iteration"] for p in snap["history"]] == [1, 2]
    assert [p["t_s"] for p in snap["history"]] == [10.0, 11.0]
    assert snap["counters"]["metrics_points"] == 2
    assert snap["counters"]["messages"] == {bus.TOPIC_METRICS: 2}


def test_a_snapshot_is_strict_json_even_with_non_finite_values():
    state = LiveState()
    header = metrics_header(1, math.nan)
    header["latencies_us"]["frame_to_applied"] = math.inf
    state.update(message(bus.TOPIC_METRICS, header))
    snap = state.snapshot()
    json.dumps(snap, allow_nan=False)
    assert snap["strehl_estimate"] is None and snap["frame_to_applied_us"] is None
    assert snap["history"][0]["strehl_estimate"] is None


def test_history_is_bounded_and_since_gives_only_newer_points():
    state = LiveState(history=10)
    for i in range(1, 26):
        state.update(message(bus.TOPIC_METRICS, metrics_header(i, i / 25)))
    snap = state.snapshot()
    assert [p["n"] for p in snap["history"]] == list(range(16, 26))
    assert [p["n"] for p in state.snapshot(since=23)["history"]] == [24, 25]
    assert state.snapshot(since=25)["history"] == []


def test_events_set_the_loop_state_and_the_heartbeat_is_not_listed():
    state = LiveState()
    state.update(
        message(
            bus.TOPIC_EVENT, {"kind": "event", "event": "state", "node": "worker", "loop": "open"}
        )
    )
    assert state.snapshot()["loop"] == "open" and state.snapshot()["events"] == []
    state.update(
        message(
            bus.TOPIC_EVENT,
            {"kind": "event", "event": "started", "node": "worker", "note": "x" * 500, "d": {}},
        )
    )
    snap = state.snapshot()
    assert snap["loop"] == "closed"
    (event,) = snap["events"]
    assert event["event"] == "started" and event["node"] == "worker"
    assert event["fields"] == {"note": "x" * 80}  # scalars only, text cut
    for i in range(30):
        state.update(message(bus.TOPIC_EVENT, {"kind": "event", "event": f"e{i}"}))
    assert len(state.snapshot()["events"]) == 20


def test_the_latest_image_is_an_owned_float32_copy_with_its_range():
    state = LiveState()
    frame = np.arange(64, dtype="<u2").reshape(8, 8)
    state.update(message(bus.TOPIC_TELEMETRY_FRAME, frame_header(7, 0), frame))
    image = state.image("frame")
    assert image is not None and image.data.dtype == np.float32 and image.data.flags.owndata
    np.testing.assert_array_equal(image.data, frame)
    info = image.describe()
    assert info["seq"] == 1 and info["min"] == 0 and info["max"] == 63
    assert info["header"]["frame_number"] == 7
    assert state.snapshot()["images"]["frame"]["shape"] == [8, 8]


def test_ff_gs_pupil_amplitude_is_kept_as_a_fourth_image_only_once_published():
    state = LiveState()
    state.update(message(bus.TOPIC_METRICS, metrics_header(3, 0.5)), 1.0)
    assert "amplitude" not in state.snapshot(now_s=1.0)["images"]  # F&F: no such map
    amplitude = np.full((6, 6), 0.7)
    amplitude[:, :3] = 1.0
    state.update(message(bus.TOPIC_TELEMETRY_AMPLITUDE, amplitude_header(3), amplitude), 2.0)
    info = state.snapshot(now_s=2.5)["images"]["amplitude"]
    assert info["min"] == pytest.approx(0.7) and info["max"] == 1.0
    assert info["header"]["iteration"] == 3 and info["received_s"] == 2.0
    np.testing.assert_allclose(state.image("amplitude").data, amplitude)
    assert state.worker_message_s == 2.0  # worker telemetry: it keeps the page fresh


def test_non_finite_pixels_are_counted_and_left_out_of_the_range():
    state = LiveState()
    frame = np.ones((4, 4))
    frame[1, 2] = np.nan
    frame[0, 0] = 5.0
    state.update(message(bus.TOPIC_TELEMETRY_FRAME, frame_header(1, 0), frame))
    info = state.image("frame").describe()
    assert info["non_finite"] == 1 and info["max"] == 5.0 and info["min"] == 1.0


@pytest.mark.parametrize(
    "arrays",
    [(), (np.zeros((2, 3, 4)),), (np.zeros((4, 4), dtype=np.complex128),), (np.zeros((0, 4)),)],
    ids=["no-array", "3-d", "complex", "empty"],
)
def test_images_the_page_cannot_show_are_counted_not_kept(arrays):
    state = LiveState()
    state.update(message(bus.TOPIC_TELEMETRY_FRAME, frame_header(1, 0), *arrays))
    assert state.image("frame") is None
    assert state.snapshot()["counters"]["unsupported"] == 1


def test_large_images_are_block_averaged_for_the_page():
    image = np.arange(600 * 601, dtype=np.float64).reshape(600, 601)
    small = shrink(image, max_px=256)
    assert small.shape == (200, 200)  # factor 3, the last column cut
    assert small[0, 0] == pytest.approx(image[:3, :3].mean())
    assert shrink(np.ones((256, 10))).shape == (256, 10)


def test_sequence_gaps_count_as_missed():
    state = LiveState()
    for seq in (0, 1, 5):
        state.update(message(bus.TOPIC_TELEMETRY_FRAME, frame_header(seq, seq), np.ones((2, 2))))
    assert state.snapshot()["counters"]["missed"] == 3


def test_readers_wake_on_news_and_on_close():
    state = LiveState()
    version = state.version
    woke: list[int] = []
    reader = threading.Thread(target=lambda: woke.append(state.wait_newer(version, 10.0)))
    reader.start()
    state.update(message(bus.TOPIC_METRICS, metrics_header(1, 0.5)))
    reader.join(5.0)
    assert woke and woke[0] != version
    closed = threading.Thread(target=state.wait_newer, args=(state.version, 60.0))
    closed.start()
    state.close()
    closed.join(10.0)
    assert not closed.is_alive()  # a closed state never keeps a reader waiting


def _heartbeat(iteration: int, loop: str = "closed") -> bus.Message:
    header = {"kind": "event", "event": "state", "node": "worker", "loop": loop}
    return message(bus.TOPIC_EVENT, {**header, "iteration": iteration})


def test_a_silent_worker_makes_the_state_stale_and_the_loop_unknown():
    state = LiveState(stale_after_s=3.0)
    assert state.snapshot(now_s=0.0)["stale"] and state.snapshot(now_s=0.0)["loop"] == "unknown"
    state.update(message(bus.TOPIC_METRICS, metrics_header(1, 0.5, loop="closed")), 10.0)
    fresh = state.snapshot(now_s=12.0)
    assert fresh["loop"] == "closed" and not fresh["stale"] and fresh["telemetry_age_s"] == 2.0
    bench = {"kind": bus.KIND_BENCH, "true_strehl": 0.8, "command_id": 1, "timestamp_ns": 1}
    state.update(message(bus.TOPIC_BENCH, bench), 14.0)  # the camera node still talks
    stale = state.snapshot(now_s=14.0)
    assert stale["stale"] and stale["loop"] == "unknown" and stale["loop_reported"] == "closed"
    assert stale["telemetry_age_s"] == 4.0


def test_a_restarted_worker_clears_what_the_dead_one_showed():
    state = LiveState()
    for i in (1, 2, 3):
        state.update(message(bus.TOPIC_METRICS, metrics_header(i, 0.1 * i, loop="closed")), i)
    state.update(_heartbeat(3), 3.5)
    state.update(message(bus.TOPIC_TELEMETRY_FRAME, frame_header(7, 0), np.ones((4, 4))), 3.6)
    assert state.snapshot(now_s=4.0)["worker_runs"] == 1
    state.update(_heartbeat(0, loop="open"), 9.0)  # a new worker: iteration back to 0
    snap = state.snapshot(now_s=9.0)
    assert snap["worker_runs"] == 2 and snap["history"] == [] and snap["images"] == {}
    assert snap["iteration"] == 0 and snap["loop"] == "open" and snap["strehl_estimate"] is None
    assert snap["events"][-1]["event"] == "worker_restarted"
    state.update(message(bus.TOPIC_METRICS, metrics_header(1, 0.2, loop="closed")), 10.0)
    assert [p["iteration"] for p in state.snapshot(now_s=10.0)["history"]] == [1]
    assert state.snapshot()["worker_runs"] == 2  # going up again is no restart


def _status(
    alive: dict[str, bool],
    worker_uptime_s: float = 5.0,
    never_seen: frozenset = frozenset(),
    **extra,
):
    """A control node's status reply; the nodes in ``never_seen`` it has never heard from."""
    nodes = {
        name: {
            "alive": up,
            "last_seen_s": None if name in never_seen else 0.1 if up else 4.0,
            "uptime_s": worker_uptime_s,
        }
        for name, up in alive.items()
    }
    return {"loop": "closed", "iteration": 7, "strehl_estimate": 0.9, "nodes": nodes, **extra}


def test_nodes_lost_and_back_come_from_the_status_and_become_events():
    state = LiveState()
    everyone = {"camera": True, "worker": True, "actuator": True}
    not_up_yet = _status({**everyone, "worker": False}, never_seen=frozenset({"worker"}))
    state.update_status(not_up_yet, now_s=0.5)
    state.update_status(_status(everyone), now_s=1.0)
    assert state.snapshot()["nodes"]["worker"] == {
        "alive": True,
        "last_seen_s": 0.1,
        "uptime_s": 5.0,
    }
    assert state.snapshot()["events"] == []
    state.update_status(_status({**everyone, "worker": False}), now_s=2.0)
    (lost,) = state.snapshot()["events"]
    assert lost["event"] == "node_lost" and lost["fields"]["target"] == "worker"
    assert not state.snapshot()["nodes"]["worker"]["alive"]
    state.update_status(_status(everyone, worker_uptime_s=0.5), now_s=3.0)
    events = [e["event"] for e in state.snapshot()["events"]]
    assert events == ["node_lost", "node_back", "worker_restarted"]  # uptime went down
    state.update_status(None, "no reply in 2 s", now_s=4.0)
    snap = state.snapshot(now_s=4.5)
    assert snap["status_error"] == "no reply in 2 s" and snap["status_age_s"] == 0.5


def test_a_node_the_control_node_saw_is_lost_though_this_view_never_saw_it_alive():
    """The control node checks the nodes more often than the view asks it: a node can come up
    and die between two of the view's requests, and it was still lost, not never up."""
    state = LiveState()
    everyone = {"camera": True, "worker": True, "actuator": True}
    not_up_yet = _status({**everyone, "worker": False}, never_seen=frozenset({"worker"}))
    state.update_status(not_up_yet, now_s=0.5)
    assert state.snapshot()["events"] == []
    state.update_status(_status({**everyone, "worker": False}), now_s=3.0)  # seen, now gone
    (lost,) = state.snapshot()["events"]
    assert lost["event"] == "node_lost" and lost["fields"] == {
        "target": "worker",
        "last_seen_s": 4.0,
    }
    state.update_status(_status({**everyone, "worker": False}), now_s=4.0)
    assert len(state.snapshot()["events"]) == 1  # one loss, however many replies say so
    state.update_status(_status(everyone), now_s=5.0)
    assert [e["event"] for e in state.snapshot()["events"]] == ["node_lost", "node_back"]


def test_restored_settings_are_shown_when_the_status_has_them():
    state = LiveState()
    everyone = {"camera": True, "worker": True, "actuator": True}
    state.update_status(_status(everyone))
    assert state.snapshot()["restored_settings"] is None
    state.update_status(_status(everyone, restored_settings=["gain", "leak"]))
    assert state.snapshot()["restored_settings"] == ["gain", "leak"]


def test_health_needs_fresh_telemetry_and_every_node():
    state = LiveState(stale_after_s=3.0)
    report = health.health(state.snapshot(now_s=0.0), nodes_expected=True)
    assert not report["ok"] and report["reasons"][0] == "no telemetry from the worker yet"
    state.update(_heartbeat(1), 10.0)
    everyone = {"camera": True, "worker": True, "actuator": True}
    state.update_status(_status(everyone), now_s=10.0)
    assert health.health(state.snapshot(now_s=11.0), nodes_expected=True)["ok"]
    state.update_status(_status({**everyone, "actuator": False}), now_s=11.0)
    report = health.health(state.snapshot(now_s=20.0), nodes_expected=True)
    assert report["reasons"] == [
        "no telemetry from the worker for 10.0 s (stale after 3 s)",
        "the actuator node is lost",
    ]


def test_metrics_are_prometheus_text_of_the_status_numbers():
    state = LiveState()
    state.update(message(bus.TOPIC_METRICS, metrics_header(4, 0.5, loop="closed")), 10.0)
    everyone = {"camera": True, "worker": False, "actuator": True}
    state.update_status(_status(everyone, frames_received=1234, waiting_for="frames"))
    text = health.exposition(state.snapshot(now_s=11.0), state.status_numbers(), True)
    lines = [line for line in text.splitlines() if not line.startswith("#")]
    assert "ffloop_up 0" in lines and "ffloop_stale 0" in lines
    assert 'ffloop_node_alive{node="worker"} 0' in lines
    assert 'ffloop_loop_state{state="closed"} 1' in lines
    assert "ffloop_frames_received 1234" in lines and "ffloop_iteration 7" in lines
    assert "ffloop_strehl_estimate 0.9" in lines and "ffloop_telemetry_age_seconds 1" in lines
    assert not any("waiting_for" in line for line in lines)  # numbers only
    for line in lines:  # name{labels} value, nothing else
        assert re.fullmatch(r'ffloop_[a-z_]+(\{[a-z]+="[^"]*"\})? (-?[0-9.e+-]+|NaN)', line), line
    assert "# TYPE ffloop_up gauge" in text
