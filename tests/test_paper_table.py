"""``benchmarks/paper_table.py``: the paper's protocol and the statistics over aberration draws,
for F&F and FF-GS."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "paper_table.py"


@pytest.fixture(scope="module")
def paper_table():
    spec = importlib.util.spec_from_file_location("paper_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_rows_are_reported_over_aberration_draws_beside_the_protocol(paper_table) -> None:
    both = paper_table.run_tables(
        rows=(1, 9),
        fig5_snr=(),
        seeds=(0, 1),
        noise_seeds=1,
        iterations=2,
        jobs=1,
        engines=("ff",),
    )
    assert set(both) == {"ff"}
    out = both["ff"]
    assert set(out["table1"]) == {"1", "9"}
    assert {
        "initial_strehl",
        "final_strehl",
        "final_strehl_std",
        "final_rms_nm",
        "iterations_to_90",
        "min_final_minus_initial",
    } <= set(out["table1"]["1"])

    row1 = out["draws"]["table1"]["1"]
    assert row1["n_draws"] == 2 and row1["seeds"] == [0, 1]
    assert [r["bench_seed"] for r in row1["runs"]] == [0, 1]
    # row 1 draws its 39 nm of low-order error from bench.seed: the starts differ
    assert not row1["noise_only"]
    assert row1["initial_strehl"]["p16"] < row1["initial_strehl"]["p84"]
    finals = [r["final_strehl"] for r in row1["runs"]]
    assert row1["worst_final_strehl"] == min(finals) <= row1["final_strehl"]["mean"]
    assert row1["worst_seed"] == row1["seeds"][finals.index(min(finals))]
    # the corrector could do better than where two iterations left it
    assert all(r["fitting_limit"] > r["final_strehl"] for r in row1["runs"])
    # row 9 has only the paper's fixed LWE pattern: the seeds change the noise alone
    assert out["draws"]["table1"]["9"]["noise_only"]


def test_a_bending_row_runs_each_engine_on_its_own_bench(paper_table) -> None:
    out = paper_table.run_tables(
        rows=("quadrant",),
        fig5_snr=(),
        seeds=(0,),
        few_seeds=(2,),
        iterations=5,
        bend_iterations=1,
        jobs=1,
    )
    assert set(out) == {"ff", "ff-gs"}
    for engine in out:
        assert out[engine]["table1"] == {} and out[engine]["draws"]["table1"] == {}
        quadrant = out[engine]["draws"]["bend"]["quadrant"]
        assert quadrant["seeds"] == [2]  # a slow row: --few-seeds
        run = quadrant["runs"][0]
        # the dimmed quadrant is the bench's: the corrector still reaches far above the start
        assert run["initial_strehl"] < run["fitting_limit"] <= 1.0


def test_draws_and_protocol_can_be_run_alone(paper_table) -> None:
    out = paper_table.run_tables(
        rows=(),
        fig5_snr=(50,),
        seeds=(3,),
        noise_seeds=0,
        iterations=1,
        jobs=1,
        engines=("ff",),
    )["ff"]
    assert out["fig5"] == {} and out["table1"] == {}
    assert set(out["draws"]["fig5"]) == {"adaptive/50", "none/50"}
    assert out["draws"]["fig5"]["none/50"]["seeds"] == [3]
    assert not out["draws"]["fig5"]["none/50"]["noise_only"]  # one draw shows no spread to judge


def test_unknown_rows_engines_and_bad_seed_lists_are_refused(paper_table) -> None:
    with pytest.raises(ValueError, match="rows \\['3'\\]"):
        paper_table.run_tables(rows=(3,), fig5_snr=(), seeds=(0,), noise_seeds=0, iterations=1)
    with pytest.raises(ValueError, match="engines \\['gs'\\]"):
        paper_table.run_tables(rows=(), fig5_snr=(), seeds=(0,), engines=("gs",))
    assert paper_table.parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert paper_table.parse_rows("9,bend") == ["9", *paper_table.BEND_ROWS]
    with pytest.raises(argparse.ArgumentTypeError):
        paper_table.parse_seeds("a-b")
    with pytest.raises(argparse.ArgumentTypeError):
        paper_table.parse_rows("1,3")
    with pytest.raises(argparse.ArgumentTypeError):
        paper_table.parse_engines("ff,gs")
    assert paper_table.parse_snr("50,100,2.5") == [50, 100, 2.5]
    for bad in ("50,x", "0", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            paper_table.parse_snr(bad)
