"""benchmarks/robustness.py: its case table loads, a short run prints the table."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ffloop.cli import main as ffloop_main
from ffloop.config import load_config
from ffloop.simulate import ClosedLoop

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
try:
    import robustness
finally:
    sys.path.pop(0)


@pytest.mark.parametrize(
    "bench, case",
    [(b, c) for c in robustness.CASES for b in c.benches],
    ids=lambda v: v if isinstance(v, str) else v.name,
)
def test_every_case_loads_on_its_benches(bench, case):
    overrides = robustness.case_overrides(case, bench)
    cfg = load_config(robustness.CONFIGS[bench], [*overrides, "bench.seed=2"])
    assert cfg.bench.seed == 2
    assert set(case.overrides) <= set(overrides)


def test_the_combined_case_has_every_imperfection_of_its_bench():
    combined = next(c for c in robustness.CASES if c.name == "all")
    for bench in combined.benches:
        overrides = robustness.case_overrides(combined, bench)
        for case in robustness.CASES:
            if case.in_all and bench in case.benches:
                assert set(case.overrides) <= set(overrides)
    assert "bench.slm_lut_gain=0.9" not in robustness.case_overrides(combined, "sphere")


def test_a_case_is_not_run_on_a_bench_it_does_not_name():
    lut = next(c for c in robustness.CASES if c.name == "slm-lut-0.9")
    with pytest.raises(ValueError, match="not run on 'sphere'"):
        robustness.case_overrides(lut, "sphere")
    with pytest.raises(ValueError, match="unknown cases"):
        robustness.run_cases(["mithic"], ["nonsense"], 1, 2)


def test_the_trend_finds_a_slope_and_its_error():
    rng = np.random.default_rng(0)
    n = 3000
    strehl = 0.9 - 0.01 * np.arange(n + 1) / 1000 + rng.normal(0, 0.005, n + 1)
    slope, se, se_corr = robustness.trend_per_1000(strehl)
    assert abs(slope + 0.01) < 4 * se
    assert se_corr >= se
    assert robustness.trend_per_1000(strehl[:8]) == (None, None, None)


def test_a_short_run_prints_the_table(capsys):
    assert (
        robustness.main(
            [
                "--iterations",
                "2",
                "--seeds",
                "1",
                "--bench",
                "mithic",
                "--cases",
                "ideal,slm-lut-0.9",
                "--jobs",
                "1",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("| mithic |")]
    assert [line.split("|")[2].strip() for line in lines] == ["ideal", "slm-lut-0.9"]
    assert "fitting limit" in out and "of limit" in out


def test_ffloop_bench_robustness_runs_the_script(capfd):
    assert ffloop_main(["bench", "robustness", "--help"]) == 0
    out = capfd.readouterr().out
    assert "--seeds" in out and "--cases" in out and "dtts-tip-tilt-long" in out


@pytest.mark.parametrize(
    "bench, hold",
    # Measured at the configurations' seeds (80 iterations, mean of the last 30): MITHIC 0.96
    # of the limit (0.87 with the SLM wrapping at each zero crossing of the command, no
    # mid-range offset), SPHERE 0.81 (still converging; 0.90-0.91 at seeds 0 and 1, and the
    # old law integrating the applied command fell below its start within 100 iterations).
    [("mithic", 0.9), ("sphere", 0.75)],
)
def test_the_combined_case_holds_a_share_of_the_fitting_limit_on_a_short_run(bench, hold):
    combined = next(c for c in robustness.CASES if c.name == "all")
    loop = ClosedLoop(
        load_config(robustness.CONFIGS[bench], robustness.case_overrides(combined, bench))
    )
    strehl = np.array([r.strehl for r in loop.run(80)])
    limit = loop.reach()["fitting_limit_strehl"]
    assert strehl[25:].min() > strehl[0]  # no dip below the uncorrected start
    assert strehl[-30:].mean() >= hold * limit


def test_runs_kept_in_a_file_are_not_run_again(tmp_path, monkeypatch, capsys):
    runs = tmp_path / "runs.jsonl"
    args = ["--iterations", "2", "--seeds", "1", "--bench", "mithic", "--jobs", "1"]
    assert robustness.main([*args, "--cases", "ideal", "--runs", str(runs)]) == 0
    capsys.readouterr()
    kept = robustness.read_runs(runs)
    assert [(r["case"], r["iterations"]) for r in kept] == [("ideal", 8)]  # length 4
    with runs.open("a") as out:
        out.write('{"bench": "mithic", "case": "ide')  # a line cut off by an interrupted run
    ran = []
    real_run_one = robustness.run_one
    monkeypatch.setattr(
        robustness, "run_one", lambda *task: ran.append(task[1]) or real_run_one(*task)
    )
    assert robustness.main([*args, "--cases", "ideal,band-0.03", "--runs", str(runs)]) == 0
    assert ran == ["band-0.03"]
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| mithic |")]
    assert [ln.split("|")[2].strip() for ln in rows] == ["ideal", "band-0.03"]
    assert len(robustness.read_runs(runs)) == 2


def test_the_tilt_free_strehl_takes_out_global_tilt_and_nothing_else():
    from ffloop import metrics
    from ffloop.optics.pupils import make_pupil, pupil_coordinates

    pupil = make_pupil("vlt", 64)
    y, x = pupil_coordinates(64)
    focus = 0.3 * (2 * (x**2 + y**2) - 0.5)
    tilt = 2.0 * x - 1.5 * y

    class Bench:  # what tilt_free_strehl reads of an OpticalBench
        amplitude = pupil

        def residual_phase_rad(self) -> np.ndarray:
            return (focus + tilt) * (pupil > 0)

    expected = metrics.true_strehl(focus * (pupil > 0), pupil)
    with_tilt = metrics.true_strehl(Bench().residual_phase_rad(), pupil)
    assert with_tilt < expected - 0.2
    assert robustness.tilt_free_strehl(Bench()) == pytest.approx(expected, rel=1e-3)


def test_the_criterion_reads_the_limit_without_tip_tilt_only_where_the_dtts_loop_owns_it():
    def run(seed, plain, tilt_free, loop):
        return {
            "bench": "sphere",
            "case": "all",
            "seed": seed,
            "fraction_of_limit": plain,
            "fraction_of_limit_tilt_free": tilt_free,
            "tip_tilt_loop": loop,
            "initial_strehl": 0.5,
            "last100_strehl": 0.9,
        }

    owned = robustness.acceptance([run(0, 0.88, 0.93, True), run(1, 0.89, 0.91, True)])
    assert owned[0].startswith("PASS sphere all") and "worst 91.0%" in owned[0]
    free = robustness.acceptance([run(0, 0.88, 0.93, False), run(1, 0.95, 0.96, False)])
    assert free[0].startswith("FAIL sphere all") and "worst 88.0%" in free[0]
