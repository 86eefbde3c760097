"""Every counter and status field the documents promise is in a running daemon's ``status``.

The names are read from the documents themselves (docs/protocol.md, docs/state.md,
docs/dtts-gateway.md), so a field documented and never reported, or renamed on one side only,
fails here (issue 15: the DTTS driver's rejections were documented and not reported)."""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Any

import pytest

from ffloop import Client, bus
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.daemon.frame_checks import FRAME_REJECT_REASONS
from ffloop.drivers.dtts import REJECT_REASONS
from ffloop.sdnotify import Notifier

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
NAME = re.compile(r"`([A-Za-z_][A-Za-z0-9_.]*)`")


def _section(path: Path, heading: str) -> str:
    """The text under ``heading`` up to the next heading of the same or a higher level."""
    text = path.read_text()
    start = text.index(heading)
    level = heading.split(" ")[0]
    rest = text[start + len(heading) :]
    end = re.search(rf"^#{{1,{len(level)}}} ", rest, re.MULTILINE)
    return rest if end is None else rest[: end.start()]


def _first_column(text: str) -> list[str]:
    names = []
    for line in text.splitlines():
        if line.startswith("| `"):
            names += NAME.findall(line.split("|")[1])
    return names


def _sentence(text: str, opening: str) -> str:
    start = text.index(opening)
    return text[start : text.index(".\n", start)]


def _at(status: dict[str, Any], dotted: str) -> Any:
    value: Any = status
    for part in dotted.split("."):
        assert isinstance(value, dict) and part in value, f"status has no {dotted}"
        value = value[part]
    return value


@pytest.fixture(scope="module")
def status(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("documented")
    cfg = load_config(
        ROOT / "configs" / "mithic-sim.toml",
        [
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
            "web.enabled=false",
        ],
    )
    daemon = Daemon(cfg, notifier=Notifier(env={}))
    daemon.start()
    waiter = threading.Thread(target=daemon.wait)
    waiter.start()
    try:
        with Client(f"ipc://{tmp_path}/cmd", timeout_s=5.0) as client:
            yield client.status()
    finally:
        daemon.request_stop()
        waiter.join(10.0)
        daemon.close()


def test_the_status_table_of_the_protocol(status):
    fields = _first_column(_section(DOCS / "protocol.md", "### 5.5 Status"))
    assert len(fields) > 20
    missing = [name for name in fields if name not in status]
    assert not missing, f"docs/protocol.md 5.5 lists {missing}, status has not"


def test_the_workers_fault_counters(status):
    worker = status["nodes"]["worker"]
    listed = _sentence(
        _section(DOCS / "protocol.md", "### 5.7 Faults"), "The worker's status (`nodes.worker`)"
    )
    names = [n for n in NAME.findall(listed) if n != "nodes.worker"]
    assert len(names) > 10
    assert [n for n in names if n not in worker] == []
    faults = _section(DOCS / "protocol.md", "### 5.7 Faults")
    assert list(worker["frames_rejected_by_reason"]) == list(FRAME_REJECT_REASONS)
    assert [r for r in FRAME_REJECT_REASONS if f"`{r}`" not in faults] == []


def test_the_malformed_reasons_of_the_wire_format(status):
    reasons = list(status["nodes"]["worker"]["frames_malformed_by_reason"])
    assert reasons == list(bus.MALFORMED_REASONS)
    validation = _section(DOCS / "protocol.md", "### 2.3 Validation by receivers")
    assert [r for r in reasons if f"`{r}`" not in validation] == []


def test_the_command_servers_counters(status):
    transport = _section(DOCS / "protocol.md", "### 4.1 Transport")
    counters = NAME.findall(_sentence(transport, "The server's counters"))
    error_types = _first_column(_section(DOCS / "protocol.md", "### 4.5 Error types"))
    for node in ("control", "worker", "camera", "actuator"):
        requests = (
            status[node]["requests"] if node == "control" else status["nodes"][node]["requests"]
        )
        expected = [c for c in counters if "." not in c and c not in ("status",)] + error_types
        assert [c for c in expected if c not in requests] == [], node


def test_the_dtts_rejections_reach_the_camera_nodes_status(status):
    table = _first_column(_section(DOCS / "dtts-gateway.md", "## What ffloop does with it"))
    assert table == list(REJECT_REASONS)
    camera = status["nodes"]["camera"]
    assert isinstance(camera["rejected"], dict)  # the simulated camera refuses none
    assert "frames_missed" in camera and "frames_missed" in status


def test_the_state_files_report(status):
    report = _sentence(_section(DOCS / "state.md", "## What happens at start"), "Reported in")
    paths = [n for n in NAME.findall(report) if "." in n]
    assert paths == ["nodes.actuator.state.restore", "control.state.restore"]
    for dotted in paths:
        assert "outcome" in _at(status, dotted)
    for name in ("writes", "write_errors", "last_error"):
        assert name in status["control"]["state"]
