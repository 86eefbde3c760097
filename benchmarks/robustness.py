"""Does the closed loop stay converged on a real instrument? (issue 14)

Usage: python benchmarks/robustness.py [--iterations 500] [--seeds 5] [--cases a,b]
       [--bench sphere|mithic] [--jobs 2] [--runs FILE] [--json]
(also ``ffloop bench robustness ...``)

Each case is the SPHERE (configs/sphere-dtts-sim.toml) or MITHIC (configs/mithic-sim.toml)
simulated bench with one imperfection, or all of them together, run over several aberration
draws (``bench.seed`` 0, 1, ...; the pixel noise is seeded with it). Per run: the true Strehl
at iteration 25, its minimum from iteration 25 on, the mean of the last 100 iterations, the
residual to the target (nm, last 100), the fitting limit (the best Strehl the corrector can
reach on the initial aberration), the last-100 mean as a fraction of it, and the Strehl's
trend (a line fitted from iteration 500, or a quarter of the run if shorter). The table gives
the mean, spread (standard deviation) and worst over the seeds. The issue's criteria are read on
the cases run four times as long (``length=4``: 2000 iterations at the default). ``--runs FILE``
keeps every finished run in FILE (one JSON line each) and skips those already there, so a table
interrupted on a busy machine goes on where it stopped. The values and why they were chosen
are in docs/robustness.md.
"""

from __future__ import annotations

import os

# Before numpy loads: one BLAS thread per process (the runs go in parallel over --jobs).
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ffloop import metrics
from ffloop.config import load_config
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.optics.pupils import pupil_coordinates
from ffloop.simulate import ClosedLoop

CONFIGS = {
    "sphere": Path(__file__).resolve().parent.parent / "configs" / "sphere-dtts-sim.toml",
    "mithic": Path(__file__).resolve().parent.parent / "configs" / "mithic-sim.toml",
}
SPHERE, MITHIC, BOTH = ("sphere",), ("mithic",), ("sphere", "mithic")
EARLY_ITERATION = 25
TAIL = 100
TREND_FROM = 500
HOLD_FRACTION = 0.9  # issue 14: the combined case holds 90% of the fitting-limit Strehl

# The DTTS loop with its own zero point 0.3 px off F&F's reference, and vibrations.
DTTS_TIP_TILT = (
    "bench.tip_tilt_loop=true",
    "bench.tip_tilt_zero_point_px=[0.3, 0.0]",
    "bench.tip_tilt_jitter_lod=0.05",
)


@dataclass(frozen=True)
class Case:
    name: str
    benches: tuple[str, ...]
    overrides: tuple[str, ...] = ()
    in_all: bool = False  # one of the imperfections of the "all" case of its benches
    combined: bool = False  # the in_all cases of the bench together, then these overrides
    length: float = 1.0  # iterations, as a multiple of --iterations
    on_request: bool = False  # only when named in --cases (long runs, comparisons)


CASES = (
    Case("ideal", BOTH, length=4),
    Case("dm-gain-0.05", SPHERE, ("bench.actuator_gain_error_rms=0.05",), in_all=True),
    Case("dm-gain-0.10", SPHERE, ("bench.actuator_gain_error_rms=0.10",)),
    Case("dm-gain-0.20", SPHERE, ("bench.actuator_gain_error_rms=0.20",), length=4),
    Case(
        "registration",
        BOTH,
        ("bench.actuator_shift_px=[0.5, 0.0]", "bench.actuator_rotation_deg=1"),
        in_all=True,
    ),
    Case("slm-lut-0.9", MITHIC, ("bench.slm_lut_gain=0.9",), in_all=True),
    Case("band-0.03", BOTH, ("bench.bandwidth_frac=0.03",), in_all=True),
    Case("xao-halo-50nm", BOTH, ("bench.xao_halo_rms_nm=50",), in_all=True),
    Case("ncpe-20nm", BOTH, ("bench.ncpe_rms_nm=20",), in_all=True),
    Case("lwe-drift-20s", BOTH, ("bench.lwe_coherence_time_s=20",), in_all=True),
    Case("dtts-tip-tilt", SPHERE, (*DTTS_TIP_TILT, 'ff.global_tip_tilt="ignore"'), in_all=True),
    Case("rotation", BOTH, ("bench.pupil_rotation_rate_deg_s=0.1",), in_all=True),
    Case(
        "rotation-frozen",
        BOTH,
        ("bench.pupil_rotation_rate_deg_s=0.1", "ff.pupil_rotation_deg=0"),
        on_request=True,
    ),
    Case("all", BOTH, combined=True, length=4),
    # at S/N 50 the adaptive filter at 4 sigma instead of 2.5 (docs/robustness.md)
    Case("all-filter-4", SPHERE, ("ff.snr_threshold=4",), combined=True, length=4, on_request=True),
    # the SPHERE configurations' slow path (ff.slow_stack_frames = 50) off: the fast loop alone
    Case(
        "all-fast-only",
        SPHERE,
        ("ff.slow_stack_frames=0",),
        combined=True,
        length=4,
        on_request=True,
    ),
    Case("ideal-fast-only", SPHERE, ("ff.slow_stack_frames=0",), length=4, on_request=True),
    # both configurations have leak 0.01: what "all" does without it
    Case("all-leak-0", MITHIC, ("ff.leak=0",), combined=True, length=4, on_request=True),
    Case(
        "dtts-tip-tilt-long",
        SPHERE,
        (*DTTS_TIP_TILT, 'ff.global_tip_tilt="ignore"', "ff.leak=0"),
        length=10,
        on_request=True,
    ),
    Case(
        "dtts-tip-tilt-long-control",
        SPHERE,
        (*DTTS_TIP_TILT, 'ff.global_tip_tilt="control"', "ff.leak=0"),
        length=10,
        on_request=True,
    ),
    Case(
        "dtts-tip-tilt-long-leak-0.01",
        SPHERE,
        (*DTTS_TIP_TILT, 'ff.global_tip_tilt="ignore"', "ff.leak=0.01"),
        length=10,
        on_request=True,
    ),
)
CASE_NAMES = tuple(c.name for c in CASES)
DEFAULT_CASES = tuple(c.name for c in CASES if not c.on_request)


def case_overrides(case: Case, bench: str) -> list[str]:
    """The ``--set`` overrides of ``case`` on ``bench``."""
    if bench not in case.benches:
        raise ValueError(f"case {case.name!r} is not run on {bench!r} (only {case.benches})")
    if case.combined:
        together = [o for c in CASES if c.in_all and bench in c.benches for o in c.overrides]
        return [*together, *case.overrides]
    return list(case.overrides)


def case_iterations(case: Case, iterations: int) -> int:
    return max(1, round(case.length * iterations))


def trend_per_1000(strehl: np.ndarray) -> tuple[float | None, float | None, float | None]:
    """Slope of a line fitted to the Strehl from iteration :data:`TREND_FROM` (a quarter of
    the run if shorter), per 1000 iterations, with its standard error twice: as for
    independent points, and widened for the series' lag-1 autocorrelation (the points of a
    closed loop are not independent). None when fewer than 10 points."""
    start = min(TREND_FROM, len(strehl) // 4)
    y = strehl[start:]
    if y.size < 10:
        return None, None, None
    x = np.arange(start, start + y.size) / 1000.0
    slope, intercept = np.polyfit(x, y, 1)
    res = y - (slope * x + intercept)
    sxx = float(((x - x.mean()) ** 2).sum())
    se = float(np.sqrt(res @ res / (y.size - 2) / sxx))
    r1 = float(np.corrcoef(res[:-1], res[1:])[0, 1]) if res.std() > 0 else 0.0
    r1 = min(max(r1, 0.0), 0.99)
    return float(slope), se, se * float(np.sqrt((1 + r1) / (1 - r1)))


def tilt_free_strehl(bench: OpticalBench) -> float:
    """The true Strehl with global tip and tilt taken out of the residual: what the fitting
    limit compares with when the bench's tip-tilt loop owns them (it counts them corrected),
    while the loop holds its own zero point and answers the jitter."""
    phase = bench.residual_phase_rad()
    amplitude = bench.amplitude
    y, x = pupil_coordinates(phase.shape[0])
    w = amplitude.ravel()
    ramps = np.stack([np.ones_like(w), x.ravel(), y.ravel()])
    fit = np.linalg.solve((ramps * w) @ ramps.T, (ramps * w) @ phase.ravel())
    return metrics.true_strehl(phase - (fit @ ramps).reshape(phase.shape), amplitude)


def run_one(bench: str, case_name: str, seed: int, iterations: int) -> dict:
    """One closed-loop run of a case on a bench with aberration draw ``seed``."""
    case = CASES[CASE_NAMES.index(case_name)]
    n = case_iterations(case, iterations)
    cfg = load_config(CONFIGS[bench], [*case_overrides(case, bench), f"bench.seed={seed}"])
    t0 = time.perf_counter()
    loop = ClosedLoop(cfg, seed=seed)
    strehl, residual, tilt_free = np.empty(n + 1), [], []
    strehl[0] = loop.bench.true_strehl()
    tail_from = n + 1 - min(TAIL, n)
    for k in range(1, n + 1):
        loop.step()
        strehl[k] = loop.bench.true_strehl()
        if k >= tail_from:  # the residual is only reported over the tail: half the cost
            residual.append(loop.rms_to_target_nm())
            tilt_free.append(tilt_free_strehl(loop.bench))
    reach = loop.reach()
    tail = strehl[-min(TAIL, n) :]
    limit = reach["fitting_limit_strehl"]
    slope, se, se_corr = trend_per_1000(strehl)
    return {
        "bench": bench,
        "case": case_name,
        "seed": seed,
        "iterations": n,
        "requested": iterations,  # --iterations, which the case's length multiplies
        "initial_strehl": float(strehl[0]),
        "strehl_25": float(strehl[min(EARLY_ITERATION, n)]),
        "min_after_25": float(strehl[min(EARLY_ITERATION, n) :].min()),
        "last100_strehl": float(tail.mean()),
        "residual_last100_nm": float(np.mean(residual)),
        "fraction_of_limit": float(tail.mean() / limit),
        "fraction_of_limit_tilt_free": float(np.mean(tilt_free) / limit),
        "tip_tilt_loop": bool(loop.bench.tip_tilt is not None and loop.bench.tip_tilt.loop),
        "trend_per_1000": slope,
        "trend_se": se,
        "trend_se_autocorr": se_corr,
        **reach,
        "engine_rebuilds": loop.engine_rebuilds,
        "frames_rejected": loop.frames_rejected,
        "seconds": time.perf_counter() - t0,
    }


def diverged(run: dict) -> bool:
    """The loop ended below where it started (a dip on the way shows in ``min_after_25``)."""
    return run["last100_strehl"] < run["initial_strehl"]


# column: (heading, worst is the lowest)
COLUMNS = {
    "strehl_25": ("S@25", True),
    "min_after_25": ("min S >= 25", True),
    "last100_strehl": ("S last 100", True),
    "residual_last100_nm": ("residual nm", False),
    "fitting_limit_strehl": ("fitting limit", True),
    "fraction_of_limit": ("of limit", True),
    "fraction_of_limit_tilt_free": ("of limit, tip-tilt out", True),
    "trend_per_1000": ("trend /1000 it", True),
}


def aggregate(runs: list[dict]) -> list[dict]:
    """Mean, spread and worst over the seeds of each (bench, case), in the case order."""
    rows = []
    for bench in CONFIGS:
        for case in CASE_NAMES:
            group = [r for r in runs if r["bench"] == bench and r["case"] == case]
            if not group:
                continue
            row: dict = {
                "bench": bench,
                "case": case,
                "seeds": len(group),
                "iterations": group[0]["iterations"],
                "diverged": sum(diverged(r) for r in group),
            }
            for key, (_, low_is_worse) in COLUMNS.items():
                # a run kept from before a column was added has no value for it
                values = np.array([np.nan if r.get(key) is None else r[key] for r in group])
                if np.isnan(values).all():
                    row[key] = None
                    continue
                worst = np.nanmin(values) if low_is_worse else np.nanmax(values)
                row[key] = {
                    "mean": float(np.nanmean(values)),
                    "std": float(np.nanstd(values)),
                    "worst": float(worst),
                }
            rows.append(row)
    return rows


def format_table(rows: list[dict]) -> str:
    """A markdown table: each cell the mean ± spread (worst) over the seeds."""
    head = ["bench", "case", "seeds", "iterations", *(h for h, _ in COLUMNS.values()), "diverged"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        cells = [row["bench"], row["case"], str(row["seeds"]), str(row["iterations"])]
        for key in COLUMNS:
            v = row[key]
            if v is None:
                cells.append("")
            elif key == "residual_last100_nm":
                cells.append(f"{v['mean']:.1f} ± {v['std']:.1f} ({v['worst']:.1f})")
            elif key == "trend_per_1000":
                cells.append(f"{v['mean']:+.4f} ± {v['std']:.4f} ({v['worst']:+.4f})")
            else:
                cells.append(f"{v['mean']:.3f} ± {v['std']:.3f} ({v['worst']:.3f})")
        cells.append(str(row["diverged"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def held_fraction(run: dict) -> float:
    """The share of the fitting limit a run held over its last 100 iterations, read as the
    limit is: where the bench's tip-tilt loop owns global tip-tilt, the limit counts it
    corrected, so the residual is taken without it (the loop's zero point and its answer to
    the jitter are the case's, not F&F's)."""
    return run["fraction_of_limit_tilt_free" if run.get("tip_tilt_loop") else "fraction_of_limit"]


def acceptance(runs: list[dict]) -> list[str]:
    """Issue 14's criteria, on the runs there are: one line each, PASS or FAIL."""
    out = []
    for bench in CONFIGS:
        for case in (c.name for c in CASES if c.combined):
            combined = [r for r in runs if r["bench"] == bench and r["case"] == case]
            if not combined:
                continue
            held = [held_fraction(r) for r in combined]
            worst = min(held)
            ok = worst >= HOLD_FRACTION and not any(diverged(r) for r in combined)
            tilt = (
                " (global tip-tilt out: the DTTS loop's)"
                if combined[0].get("tip_tilt_loop")
                else ""
            )
            out.append(
                f"{'PASS' if ok else 'FAIL'} {bench} {case}: no divergence and the last "
                f"100 hold >= {HOLD_FRACTION:.0%} of the fitting limit{tilt} on every seed "
                f"(worst {worst:.1%}, mean {np.mean(held):.1%})"
            )
        gains = [r for r in runs if r["bench"] == bench and r["case"].startswith("dm-gain")]
        if gains:
            bad = sorted({r["case"] for r in gains if diverged(r)})
            out.append(
                f"{'FAIL' if bad else 'PASS'} {bench} DM gain errors: no divergence"
                + (f" (diverged: {', '.join(bad)})" if bad else "")
            )
    return out


def run_cases(
    benches: Iterable[str],
    cases: Iterable[str],
    seeds: int,
    iterations: int,
    jobs: int = 1,
    on_run: Callable[[dict], None] | None = None,
    done: Iterable[dict] = (),
) -> list[dict]:
    """Every run of ``cases`` (names) on ``benches`` over ``seeds`` aberration draws, in
    ``jobs`` processes (1: in this one), but those in ``done`` (runs of an earlier call, which
    are returned with the new ones). Cases not run on a bench are skipped."""
    unknown = sorted(set(cases) - set(CASE_NAMES))
    if unknown:
        raise ValueError(f"unknown cases {unknown}; known: {', '.join(CASE_NAMES)}")
    tasks = [
        (bench, c.name, seed, iterations)
        for bench in benches
        for c in CASES
        if c.name in cases and bench in c.benches
        for seed in range(seeds)
    ]
    kept = [r for r in done if (r["bench"], r["case"], r["seed"], r["requested"]) in tasks]
    finished = {(r["bench"], r["case"], r["seed"], r["requested"]) for r in kept}
    tasks = [t for t in tasks if t not in finished]
    # the longest first, so that the last process is not left alone with a long run
    tasks.sort(key=lambda t: -case_iterations(CASES[CASE_NAMES.index(t[1])], t[3]))
    runs = list(kept)
    if jobs <= 1:
        for task in tasks:
            runs.append(run_one(*task))
            if on_run is not None:
                on_run(runs[-1])
        return runs
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for future in as_completed([pool.submit(run_one, *task) for task in tasks]):
            runs.append(future.result())
            if on_run is not None:
                on_run(runs[-1])
    return runs


def read_runs(path: Path) -> list[dict]:
    """The runs kept in ``path`` (one JSON object a line; a line cut off by an interrupted
    write is skipped)."""
    runs = []
    for line in path.read_text().splitlines():
        try:
            run = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(run, dict) and {"bench", "case", "seed", "requested"} <= run.keys():
            runs.append(run)
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=500, help="per case, times its length")
    parser.add_argument("--seeds", type=int, default=5, help="aberration draws: bench.seed 0..N-1")
    parser.add_argument(
        "--cases",
        default=",".join(DEFAULT_CASES),
        help=f"comma-separated, of: {', '.join(CASE_NAMES)} (default: all but "
        f"{', '.join(c for c in CASE_NAMES if c not in DEFAULT_CASES)})",
    )
    parser.add_argument(
        "--runs",
        type=Path,
        help="keep each finished run in this file (JSON lines) and skip the runs it holds",
    )
    parser.add_argument("--bench", choices=(*CONFIGS, "both"), default="both")
    parser.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="processes; each finished run is printed on stderr as JSON",
    )
    parser.add_argument("--json", action="store_true", help="one JSON document: runs and rows")
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.seeds < 1 or args.jobs < 1:
        parser.error("--iterations, --seeds and --jobs must be >= 1")
    benches = list(CONFIGS) if args.bench == "both" else [args.bench]
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    done = []
    if args.runs is not None and args.runs.exists():
        done = read_runs(args.runs)
        text = args.runs.read_text()
        if text and not text.endswith("\n"):  # cut off mid-line: the next run on its own line
            with args.runs.open("a") as out:
                out.write("\n")

    def finished(run: dict) -> None:
        line = json.dumps(run)
        print(line, file=sys.stderr, flush=True)
        if args.runs is not None:
            with args.runs.open("a") as out:
                out.write(line + "\n")

    try:
        runs = run_cases(
            benches, cases, args.seeds, args.iterations, args.jobs, on_run=finished, done=done
        )
    except ValueError as exc:
        parser.error(str(exc))
    rows = aggregate(runs)
    if args.json:
        print(json.dumps({"runs": runs, "rows": rows, "acceptance": acceptance(runs)}, indent=1))
    else:
        print(format_table(rows))
        print()
        print("\n".join(acceptance(runs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
