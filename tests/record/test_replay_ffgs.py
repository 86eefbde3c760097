"""Replay of a loop run with FF-GS: the engine is rebuilt by ``ff.algorithm``, to the bit, in
this process and in new ones."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from recording_helpers import MITHIC, record_closed_loop

from ffloop.config import load_config
from ffloop.record.recording import Recording
from ffloop.record.replay import replay


def test_same_parameters_reproduce_an_ff_gs_loop(tmp_path, mithic_text):
    text = mithic_text.replace("[ff]\n", '[ff]\nalgorithm = "ff-gs"\n', 1)
    assert tomllib.loads(text)["ff"]["algorithm"] == "ff-gs"
    cfg = load_config(MITHIC, ['ff.algorithm="ff-gs"'])
    record_closed_loop(cfg, 6, tmp_path, text)
    rec = Recording.open(tmp_path)
    assert rec.config().ff.algorithm == "ff-gs"
    result = replay(rec, rec.config())
    assert result.same_config and len(result.steps) == 6
    for step in result.steps:
        assert step.baseline_vs_recorded_rad < 1e-12
        assert step.trial_strehl == pytest.approx(step.recorded_strehl, abs=1e-12)


def replay_in_a_new_process(recording: Path, numba_cache: Path) -> list[dict]:
    """``ffloop replay --json`` in a process of its own with ``numba_cache`` as numba's cache;
    its steps."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(numba_cache)}
    run = [sys.executable, "-m", "ffloop.cli", "replay", str(recording), "--json"]
    # An empty cache compiles every kernel: minutes on a loaded machine.
    done = subprocess.run(run, env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    return [row for row in rows if not row.get("summary")]


@pytest.mark.slow
@pytest.mark.timeout(3600)  # two new processes, one compiling every kernel
def test_an_ff_gs_loop_on_100_pixel_frames_replays_to_the_bit_in_new_processes(
    tmp_path, mithic_text
):
    """A replay runs in another process than the loop did, its kernels compiled there or
    loaded from numba's cache. A kernel another kernel calls then runs as a different
    compiled copy (its own where it was compiled, its caller's where the caller was loaded:
    docs/recording.md): both copies must give the same bits."""
    text = mithic_text.replace("[ff]\n", '[ff]\nalgorithm = "ff-gs"\n', 1)
    text = text.replace("fov_px = 32 ", "fov_px = 100 ", 1)
    cfg = load_config(MITHIC, ['ff.algorithm="ff-gs"', "camera.fov_px=100"])
    assert tomllib.loads(text)["camera"]["fov_px"] == cfg.camera.fov_px == 100
    record_closed_loop(cfg, 12, tmp_path / "rec", text)
    cache = tmp_path / "numba-cache"  # empty: the first replay compiles, the second loads
    for run in ("compiled", "loaded from the cache"):
        steps = replay_in_a_new_process(tmp_path / "rec", cache)
        assert len(steps) == 12, run
        differ = [s["iteration"] for s in steps if s["baseline_vs_recorded_rad"] != 0.0]
        assert differ == [], f"kernels {run}: the replay differs from the loop at {differ}"
        assert [s["trial_strehl"] for s in steps] == [s["recorded_strehl"] for s in steps], run
