"""The daemon's own page, on the simulated MITHIC bench with the loop closed.

Read over HTTP, then in headless Chromium (skipped, saying why, where it is not installed;
``.ci/run`` installs it): the PSF canvas is drawn, the Strehl plot has points, and the
iteration shown goes up.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from polling import wait_until
from web_helpers import get_json, request

from ffloop import Client
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.sdnotify import Notifier

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1200,1000",
)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """A daemon with the loop closed, its page on a free port."""
    tmp = tmp_path_factory.mktemp("web-daemon")
    cfg = load_config(
        CONFIGS / "mithic-sim.toml",
        [
            "camera.frame_rate_hz=100",
            "actuator.settle_time_s=0.02",
            "worker.telemetry_frame_interval_s=0.05",
            f"control.commands=ipc://{tmp}/cmd",
            f"control.telemetry=ipc://{tmp}/tlm",
            f"control.reference_dir={tmp}/refs",
            "web.port=0",
        ],
    )
    assert cfg.web.enabled  # the shipped configuration serves the page
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    daemon.start()
    try:
        assert daemon.web is not None, "the web view did not start"
        with Client(f"ipc://{tmp}/cmd", timeout_s=5.0) as client:
            client.start()
        yield daemon
    finally:
        daemon.request_stop()
        daemon.close()


def test_the_daemon_serves_the_live_loop(daemon):
    url = daemon.web.url
    assert url.startswith("http://127.0.0.1:")
    first = wait_until(
        lambda: (s := get_json(url, "/api/state"))["iteration"] and s["iteration"] >= 2 and s,
        20.0,
        "two iterations on /api/state",
    )
    assert first["loop"] == "closed" and 0 < first["strehl_estimate"] <= 1
    assert first["frame_to_applied_us"] > 0
    wait_until(
        lambda: get_json(url, "/api/state")["iteration"] > first["iteration"],
        20.0,
        "the iteration to go up",
    )
    frame = wait_until(
        lambda: (f := get_json(url, "/api/frame"))["available"] and f, 10.0, "a frame"
    )
    assert frame["shape"] == [32, 32] and frame["max"] > frame["min"]
    correction = wait_until(
        lambda: (c := get_json(url, "/api/correction"))["available"] and c, 10.0, "a correction"
    )
    assert correction["shape"] == [40, 40]
    assert request(url, "/api/state", "POST")[0] == 405
    assert daemon.nodes["worker"].running  # a viewer changes nothing


def _chrome(tmp_path):
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip(
            f"headless Chromium is not installed ({CHROMIUM}, {CHROMEDRIVER}): "
            "apt-get install chromium chromium-driver"
        )
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path / 'chromium-profile'}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # An explicit driver: Selenium Manager downloads nothing.
    service = Service(executable_path=CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log"))
    return webdriver.Chrome(service=service, options=options)


_CANVAS_COLOURS = """
const canvas = document.getElementById(arguments[0]);
const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
const colours = new Set();
for (let i = 0; i < pixels.length; i += 4) {
  if (pixels[i + 3] > 0) colours.add(pixels[i] * 65536 + pixels[i + 1] * 256 + pixels[i + 2]);
}
return [canvas.width, canvas.height, colours.size];
"""


def test_chromium_draws_the_psf_the_plots_and_follows_the_loop(daemon, tmp_path):
    driver = _chrome(tmp_path)

    def text(element_id: str) -> str:
        return driver.find_element("id", element_id).text

    try:
        driver.get(daemon.web.url)
        first = wait_until(
            lambda: text("iteration").isdigit() and int(text("iteration")),
            20.0,
            "an iteration on the page",
        )
        assert wait_until(lambda: text("loop") == "closed", 10.0, "the loop shown closed")
        width, height, _ = wait_until(
            lambda: (c := driver.execute_script(_CANVAS_COLOURS, "frame-canvas"))[2] > 10 and c,
            20.0,
            "the PSF drawn",
        )
        assert (width, height) == (32, 32)
        assert wait_until(
            lambda: driver.execute_script(_CANVAS_COLOURS, "correction-canvas")[2] > 10,
            20.0,
            "the correction map drawn",
        )
        points = wait_until(
            lambda: (
                int(driver.find_element("id", "strehl-line").get_attribute("data-count") or 0) >= 2
            ),
            20.0,
            "points on the Strehl plot",
        )
        assert points
        latency = driver.find_element("id", "latency-line").get_attribute("points")
        assert len(latency.split()) >= 2
        wait_until(lambda: int(text("iteration")) > first, 20.0, "the iteration shown to go up")
        assert float(text("strehl")) > 0
        assert text("link") == "live"
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == []
    finally:
        driver.quit()
