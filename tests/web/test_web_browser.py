"""The page's own logic in headless Chromium, fed by a synthetic telemetry publisher: a worker
restart clears the plots, one latency spike does not set the axis, a silence breaks the lines,
FF-GS's amplitude map shows only while its telemetry comes.
Skipped, saying why, where Chromium is not installed."""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from polling import wait_until
from web_helpers import ChromiumMissing, Publisher, amplitude_header, chromium, metrics_header

from ffloop import bus
from ffloop.web.server import WebView


@pytest.fixture
def page(tmp_path):
    """``(driver, view, publisher)``: Chromium on a view of a test publisher."""
    try:
        driver = chromium(tmp_path / "profile", tmp_path / "chromedriver.log")
    except ChromiumMissing as exc:
        pytest.skip(str(exc))
    ctx = zmq.Context()
    publisher = Publisher(ctx, f"ipc://{tmp_path}/tlm")
    view = WebView(publisher.endpoint, port=0, ctx=ctx, heartbeat_s=0.5)
    view.start()
    try:
        publisher.join(view.state)
        driver.get(view.url)
        yield driver, view, publisher
    finally:
        driver.quit()
        view.close()
        publisher.close()
        ctx.destroy(linger=0)


def _metrics(view: WebView, publisher: Publisher, iteration: int, latency_us: float = 1500.0):
    header = metrics_header(iteration, 0.5 + iteration / 100, loop="closed")
    header["latencies_us"]["frame_to_applied"] = latency_us
    points = view.state.points
    publisher.send(bus.TOPIC_METRICS, header)
    wait_until(lambda: view.state.points > points, 10.0, f"metrics of iteration {iteration}")


def _attribute(driver, element_id: str, name: str) -> str:
    return driver.find_element("id", element_id).get_attribute(name) or ""


def _count(driver, element_id: str) -> int:
    return int(_attribute(driver, element_id, "data-count") or 0)


def test_a_restarted_worker_starts_the_plots_afresh(page):
    driver, view, publisher = page
    for iteration in range(1, 6):
        _metrics(view, publisher, iteration)
    wait_until(lambda: _count(driver, "strehl-line") == 5, 20.0, "five points plotted")
    _metrics(view, publisher, 1)  # iteration 1 again: a new worker
    wait_until(lambda: _count(driver, "strehl-line") == 1, 20.0, "the plot started afresh")
    assert "worker_restarted" in driver.find_element("id", "events").text
    assert driver.find_element("id", "iteration").text == "1"


def test_one_latency_spike_does_not_set_the_axis(page):
    driver, view, publisher = page
    for iteration in range(1, 21):
        _metrics(view, publisher, iteration, 1e6 if iteration == 10 else 1500.0 + iteration)
    wait_until(lambda: _count(driver, "latency-line") == 20, 20.0, "twenty latencies plotted")
    top = float(driver.find_element("id", "latency-max").text)
    assert 1500 < top < 3000
    assert driver.find_element("id", "latency-clipped").text == "1 above"
    assert _attribute(driver, "latency-spikes", "d").count("M") == 1


def test_a_silence_is_drawn_as_a_gap(page):
    driver, view, publisher = page
    for iteration in range(1, 4):
        _metrics(view, publisher, iteration)
    wait_until(lambda: driver.find_element("id", "loop").text == "closed", 20.0, "closed shown")
    # Nothing for longer than the stale deadline (3 heartbeats of 0.5 s), then more points.
    wait_until(lambda: driver.find_element("id", "loop").text == "unknown", 20.0, "gone stale")
    for iteration in range(4, 7):
        _metrics(view, publisher, iteration)
    wait_until(lambda: _count(driver, "strehl-line") == 6, 20.0, "six points plotted")
    assert _attribute(driver, "strehl-line", "d").count("M") == 2  # two runs of line
    assert driver.find_element("id", "loop").text == "closed"


def test_the_pupil_amplitude_map_shows_once_ff_gs_publishes_it(page):
    driver, view, publisher = page
    _metrics(view, publisher, 1)
    figure = driver.find_element("id", "amplitude-figure")
    assert not figure.is_displayed()  # F&F publishes none
    amplitude = np.ones((24, 24))
    amplitude[12:] = 0.3  # a dim half
    publisher.send(bus.TOPIC_TELEMETRY_AMPLITUDE, amplitude_header(2), amplitude)
    wait_until(figure.is_displayed, 20.0, "the amplitude map shown")
    assert driver.find_element("id", "amplitude-bar-hi").text == "1"
    wait_until(
        lambda: (
            "iteration 2" in driver.find_element("id", "amplitude-info").text
            and "old" in driver.find_element("id", "amplitude-info").text
        ),
        20.0,
        "the amplitude map's caption with its age",
    )
    for iteration in (3, 1):  # iteration back to 1: a new worker, maybe an F&F one
        _metrics(view, publisher, iteration)
    wait_until(lambda: not figure.is_displayed(), 20.0, "the amplitude map hidden again")
