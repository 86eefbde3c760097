"""docs/protocol.md's table of status fields is what the daemon's nodes really send."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from ffloop import Client
from ffloop.config import load_config
from ffloop.daemon import Daemon
from ffloop.daemon.worker_status import WorkerStatus
from ffloop.sdnotify import Notifier

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = ROOT / "docs" / "protocol.md"
CONFIG = ROOT / "configs" / "mithic-sim.toml"
NODE_NAMES = ("worker", "camera", "actuator")


def documented_fields() -> dict[str, str]:
    """Field -> the node it comes from, from the table of section 5.5."""
    text = PROTOCOL.read_text()
    section = text[text.index("### 5.5 Status") :]
    section = section[: section.index("\n### ", 1)]
    fields = {}
    for line in section.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`"):
            continue
        for name in re.findall(r"`([a-z_]+)`", cells[0]):
            fields[name] = cells[2]
    return fields


def test_the_table_is_read() -> None:
    fields = documented_fields()
    assert fields["loop"] == "worker" and fields["rms_nm"] == "camera"
    assert fields["commands_applied"] == "actuator" and fields["control"] == "control"


def test_the_fields_documented_as_the_workers_are_declared_in_its_status() -> None:
    # WorkerStatus is the one list of what the worker sends: no daemon needed to check it.
    declared = {field.name for field in dataclasses.fields(WorkerStatus)}
    documented = {name for name, node in documented_fields().items() if node == "worker"}
    assert documented - declared == set()


def test_the_documented_status_fields_are_the_ones_sent(tmp_path) -> None:
    cfg = load_config(
        CONFIG,
        [
            "camera.frame_rate_hz=100",
            f"control.commands=ipc://{tmp_path}/cmd",
            f"control.telemetry=ipc://{tmp_path}/tlm",
            f"control.reference_dir={tmp_path}/refs",
        ],
    )
    with Daemon(cfg, notifier=Notifier(env={})), Client(f"ipc://{tmp_path}/cmd", 10.0) as client:
        status = client.status()
    fields = documented_fields()
    assert sorted(status) == sorted(fields)
    assert all(status["nodes"][name]["alive"] for name in NODE_NAMES)
    # The control node fills a field a node does not send with null: each must be in the
    # status of the node the table names.
    missing = {
        field: node
        for field, node in fields.items()
        if node in NODE_NAMES and field not in status["nodes"][node]
    }
    assert missing == {}
