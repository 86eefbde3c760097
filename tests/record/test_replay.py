"""Replay: a recorded closed loop goes back through F&F offline."""

from __future__ import annotations

import json
from itertools import pairwise

import numpy as np
import pytest
from recording_helpers import CONFIGS, record_closed_loop, rewrite

from ffloop.cli import main
from ffloop.config import load_config
from ffloop.ff.configure import ff_geometry
from ffloop.metrics import residual_rms
from ffloop.record.recording import Recording
from ffloop.record.replay import replay
from ffloop.record.steps import StepData


@pytest.fixture(scope="module")
def rec(loop_recording) -> Recording:
    return Recording.open(loop_recording)


@pytest.fixture(scope="module")
def unlinked(loop_recording, tmp_path_factory) -> Recording:
    """The same loop from a publisher whose metrics do not name their frames."""
    out = tmp_path_factory.mktemp("unlinked")

    def unlink(topic, header):
        if header["kind"] == "metrics":
            for name in ("command_id", "first_frame_number", "last_frame_number"):
                del header[name]
        return header

    rewrite(loop_recording, out, unlink)
    return Recording.open(out)


@pytest.mark.parametrize("which", ["linked", "unlinked"])
def test_pairs_each_step_with_its_frames_diversity_and_correction(which, rec, unlinked):
    data = StepData(rec if which == "linked" else unlinked)
    assert [s.iteration for s in data.steps] == list(range(1, 9))
    assert all(s.diversity == "applied" and len(s.frame_rows) == 1 for s in data.steps)
    assert [s.fresh for s in data.steps] == [True] + [False] * 7
    assert [s.metrics_row for s in data.steps] == list(range(8))
    first = data.steps[0]
    np.testing.assert_array_equal(data.diversity(first, (40, 40)), 0.0)  # the flat
    # Each step's diversity is the previous step's correction as the SLM applied it
    # (quantised), not as requested.
    applied = rec.applied
    for before, after in pairwise(data.steps):
        assert after.command_id == before.command_id + 1
        row = list(applied.column("command_id")).index(after.command_id)
        diversity = data.diversity(after, (40, 40))
        np.testing.assert_array_equal(diversity, applied.arrays[0][row])
        assert not np.array_equal(diversity, data.correction(before))


@pytest.mark.parametrize("which", ["linked", "unlinked"])
def test_same_parameters_reproduce_the_recorded_corrections(which, rec, unlinked):
    rec = rec if which == "linked" else unlinked
    result = replay(rec, rec.config())
    assert result.same_config and result.skipped == 0
    assert len(result.steps) == 8 and not any(s.warmup or s.rejected for s in result.steps)
    data = StepData(rec)
    sizes = [residual_rms(data.correction(s), np.ones((40, 40))) for s in data.steps]
    assert min(sizes) > 0.1  # the loop corrected something worth reproducing
    for step in result.steps:
        assert step.baseline_vs_recorded_rad < 1e-12
        assert step.trial_vs_recorded_rad < 1e-12
        assert step.trial_strehl == pytest.approx(step.recorded_strehl, abs=1e-12)


def test_another_gain_changes_the_corrections_but_not_the_estimates(rec):
    baseline = rec.config()
    result = replay(rec, rec.config(["ff.gain=0.5"]), baseline)
    assert not result.same_config
    data = StepData(rec)
    pupil = ff_geometry(baseline).pupil  # the weights of the replay's RMS
    previous = None
    for step, recorded in zip(result.steps, data.steps, strict=True):
        # The loop integrates its own command: the first step from the applied one.
        base = data.diversity(recorded, (40, 40)) if previous is None else data.correction(previous)
        update = data.correction(recorded) - (1.0 - baseline.ff.leak) * base
        previous = recorded
        # command = (1 - leak) base - g * estimate: half the gain leaves half of g * estimate
        # undone.
        assert step.trial_vs_recorded_rad == pytest.approx(
            0.5 * residual_rms(update, pupil), rel=1e-9
        )
        assert step.trial_vs_recorded_rad > 0.01
        assert step.baseline_vs_recorded_rad < 1e-12
        assert step.coefficient_rms == 0.0  # the estimate itself does not depend on the gain
    np.testing.assert_array_equal(result.trial_coefficients, result.baseline_coefficients)
    assert result.trial_coefficients.shape[0] == 8 and result.trial_coefficients.shape[1] > 3


def test_another_regularisation_changes_the_modal_estimates(rec):
    result = replay(rec, rec.config(["ff.epsilon=0.1"]), rec.config())
    assert all(s.coefficient_rms > 1e-3 for s in result.steps)
    assert all(s.trial_vs_recorded_rad > 1e-3 for s in result.steps)
    assert all(s.baseline_vs_recorded_rad < 1e-12 for s in result.steps)
    assert not np.allclose(result.trial_coefficients, result.baseline_coefficients)


def test_a_lost_iteration_costs_one_cold_step(loop_recording, tmp_path, mithic_config):
    lost = 2  # the frame of iteration 3

    def drop(topic, header):
        return None if header["kind"] == "frame" and header["frame_number"] == lost else header

    rewrite(loop_recording, tmp_path, drop)
    assert Recording.open(loop_recording).metrics.headers()[2]["first_frame_number"] == lost
    result = replay(Recording.open(tmp_path), mithic_config)
    assert [s.iteration for s in result.steps] == [1, 2, 4, 5, 6, 7, 8]
    assert result.skipped == 1  # iteration 3: its metrics name a frame never recorded
    cold = {s.iteration: s for s in result.steps if s.warmup}
    assert list(cold) == [4]
    assert cold[4].baseline_vs_recorded_rad > 0.01  # no history: not comparable
    assert all(s.baseline_vs_recorded_rad < 1e-12 for s in result.steps if s.iteration != 4)
    assert result.summary()["compared"] == 6


def test_a_frame_without_light_is_rejected_as_the_loop_would(loop_recording, tmp_path):
    def darken(topic, header):
        if header["kind"] == "frame" and header["frame_number"] == 4:  # iteration 5
            header["arrays"] = [np.zeros_like(header["arrays"][0])]
        return header

    rewrite(loop_recording, tmp_path, darken)
    rec = Recording.open(tmp_path)
    result = replay(rec, rec.config())
    assert [s.iteration for s in result.steps if s.rejected] == [5]
    assert np.isnan(result.trial_coefficients[4]).all()
    assert np.isfinite(result.trial_coefficients[5]).all()  # the replay went on
    assert np.isnan(result.steps[4].trial_strehl)
    assert result.summary()["rejected"] == 1 and result.summary()["compared"] == 7


def test_the_baseline_follows_the_loops_settings_changes(tmp_path, mithic_config, mithic_text):
    record_closed_loop(mithic_config, 6, tmp_path, mithic_text, settings_at={4: {"gain": 0.5}})
    rec = Recording.open(tmp_path)
    assert [s.settings for s in StepData(rec).steps] == [{}, {}, {}, {"gain": 0.5}, {}, {}]
    result = replay(rec, rec.config(["ff.epsilon=0.002"]), rec.config())
    assert all(s.baseline_vs_recorded_rad < 1e-12 for s in result.steps)
    # The trial keeps gain 1: the loop's later halving shows as a difference, about the
    # loop's own update at that step (gain 0.5 of the estimate, where the trial takes 1).
    before, after = result.steps[2], result.steps[3]
    steps = StepData(rec).steps
    update = StepData(rec).correction(steps[3]) - StepData(rec).correction(steps[2])
    pupil = ff_geometry(rec.config()).pupil
    assert after.trial_vs_recorded_rad > 2 * before.trial_vs_recorded_rad
    assert after.trial_vs_recorded_rad > 0.5 * residual_rms(update, pupil)


def test_stacked_frames_are_summed_as_the_loop_did(tmp_path, mithic_config, mithic_text):
    cfg = mithic_config.model_copy(
        update={"ff": mithic_config.ff.model_copy(update={"n_stack": 3})}
    )
    record_closed_loop(cfg, 2, tmp_path, mithic_text)
    result = replay(Recording.open(tmp_path), cfg)
    assert [s.n_frames for s in result.steps] == [3, 3]
    # Summation order may differ from the loop's running sum: rounding only.
    assert all(s.baseline_vs_recorded_rad < 1e-9 for s in result.steps)


def test_replay_command_prints_the_differences(loop_recording, capsys):
    assert main(["replay", str(loop_recording), "--set", "ff.gain=0.5", "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    *steps, summary = lines
    assert len(steps) == 8 and summary["summary"] is True
    assert summary["trial_vs_recorded_rad_max"] > 0.01
    assert summary["baseline_vs_recorded_rad_max"] < 1e-12
    assert main(["replay", str(loop_recording), "--set", "ff.epsilon=0.1"]) == 0
    out = capsys.readouterr().out
    assert "8 of 8 steps compared" in out and "trial vs recorded" in out
    assert "only through the loop" not in out


def test_replay_says_a_gain_cannot_show_in_an_open_loop_replay(loop_recording, capsys):
    assert main(["replay", str(loop_recording), "--set", "ff.gain=0.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["loop_only_changed"] == ["ff.gain"]
    assert "acts only through the loop (ff.gain, ff.leak)" in summary["note"]
    assert main(["replay", str(loop_recording), "--set", "ff.leak=0.1"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "ff.leak changed: an open-loop replay feeds the recorded frames" in out


def test_replay_command_refuses_a_bad_override(loop_recording, capsys):
    assert main(["replay", str(loop_recording), "--set", "ff.gain=3"]) == 2
    assert "ff.gain" in capsys.readouterr().err


@pytest.mark.parametrize("wrapper", ["none", "target", "probe"])
def test_the_slow_path_on_stacked_frames_replays_as_the_loop_ran(tmp_path, wrapper):
    # SPHERE's slow path in blocks of 4 frames, so that 13 steps hold three slow steps; with
    # a 20 nm focus target, which the slow path leaves to the target's lock-in, or a 10 nm
    # probe, which adds back its response outside the slow path's modes.
    text = (CONFIGS / "sphere-dtts-sim.toml").read_text()
    added = {
        "none": "",
        "target": "\ntarget_modes_nm = { 4 = 20.0 }",
        "probe": "\nprobe_rms_nm = 10.0",
    }
    text = text.replace("slow_stack_frames = 50", "slow_stack_frames = 4" + added[wrapper], 1)
    assert "slow_stack_frames = 4" in text
    path = tmp_path / "sphere.toml"
    path.write_text(text)
    cfg = load_config(path)
    assert bool(cfg.ff.target_modes_nm) == (wrapper == "target")
    assert (cfg.ff.probe_rms_nm > 0) == (wrapper == "probe")
    record_closed_loop(cfg, 13, tmp_path / "rec", text)
    rec = Recording.open(tmp_path / "rec")
    result = replay(rec, rec.config())
    assert result.same_config and len(result.steps) == 13
    assert all(s.baseline_vs_recorded_rad < 1e-12 for s in result.steps)
    # Without the slow path, or without the other wrapper, the same frames give other
    # commands: the replay above ran the loop's own wrappers, not fewer.
    without = {"none": [], "target": [["ff.target_modes_nm={}"]], "probe": [["ff.probe_rms_nm=0"]]}
    for overrides in [["ff.slow_stack_frames=0"], *without[wrapper]]:
        other = replay(rec, rec.config(overrides), rec.config())
        assert all(s.baseline_vs_recorded_rad < 1e-12 for s in other.steps)
        assert min(s.trial_vs_recorded_rad for s in other.steps) > 1e-6
