"""Table 1 (rows 1, 2, 7, 9, 10, 13) and Fig. 5 of Wilby et al. 2018, and the rows where F&F's
assumptions bend (issue 17), for F&F and FF-GS side by side.

Usage: python benchmarks/paper_table.py [--seeds 0-9] [--few-seeds 0-2] [--noise-seeds 5]
       [--rows 1,9,xlwe] [--no-fig5] [--fig5-snr 50,100] [--engines ff,ff-gs] [--iterations 25]
       [--bend-iterations 30] [--jobs 2] [--json] [--set KEY=VALUE ...]

The paper's rows run the closed loop on the simulated MITHIC bench (677 nm, clear pupil, SLM,
CoolSnap binned to 3.3 px per lambda/D) from configs/mithic-sim.toml with the row's changes;
the bending rows (:data:`BEND_ROWS`) on the SPHERE or MITHIC bench with theirs. Each engine
(``ff.algorithm``) runs every case:

- the paper's protocol (paper rows and Fig. 5 only): one aberration (the configuration's
  ``bench.seed``), averaged over ``--noise-seeds`` pixel-noise draws, as the paper's ten
  simulations of Fig. 4 were;
- over aberration draws: one run per ``bench.seed`` of ``--seeds`` (``--few-seeds`` for the
  slow cases, :data:`SLOW_ROWS`), each with its own noise draw, reported as mean, 16-84 %
  range, worst and the lowest Strehl of the run, beside the fitting limit
  (``OpticalBench.fitting_limit_strehl``: the best the corrector can make of that draw). A
  case whose aberration has no random term (the paper's fixed LWE pattern with no low-order
  error) gives the same start for every seed: those draws differ in noise only, and the table
  says so.

Prints ours beside the paper's figures; the results and how to read them: docs/paper-results.md.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ffloop.config import load_config
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.ff.engines import ALGORITHMS
from ffloop.simulate import STREHL_TARGET, ClosedLoop

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
CONFIG = CONFIGS / "mithic-sim.toml"
# The paper's control law is a plain integrator; mithic-sim.toml's leak is for long runs
# (docs/control.md, "The leak"), and at S/N 5 it costs the start (the effective gain is small).
PAPER_INTEGRATOR = ["ff.leak=0"]
FINAL_FRAMES = 5  # the paper quotes the last five frames
NOISE_SEED_BASE = 1000  # noise seeds of the paper's protocol: 1000, 1001, ...

# row: (overrides, paper initial SR %, paper final SR %, paper final RMS nm)
TABLE_ROWS = {
    1: (
        [
            "bench.low_order_rms_nm=39",
            'bench.apodiser="weak-on-axis"',
            "bench.snr=445",
            'ff.basis="ptt+zernike"',
            "camera.fov_px=32",
        ],
        68,
        "93 ± 1",
        "32.2 ± 0.5",
    ),
    2: (
        [
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            "bench.snr=382",
            'ff.basis="ptt+zernike"',
            "camera.fov_px=32",
        ],
        72,
        "94 ± 1",
        "20.5 ± 0.8",
    ),
    7: (
        [
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            "bench.snr=6380",
            'ff.basis="ptt+zernike"',
            "camera.fov_px=32",
        ],
        73,
        "94.9 ± 0.1",
        "18 ± 1",
    ),
    9: (
        [
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            "bench.snr=5970",
            'ff.basis="ptt"',
            "camera.fov_px=32",
        ],
        73,
        "94.5 ± 0.2",
        "14.4 ± 0.6",
    ),
    10: (
        [
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            "bench.snr=6070",
            'ff.basis="ptt"',
            "camera.fov_px=100",
        ],
        73,
        "97.9 ± 0.1",
        "14.9 ± 0.5",
    ),
    13: (
        [
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            "bench.snr=5820",
            'ff.basis="none"',
            "camera.fov_px=100",
        ],
        72,
        "94.8 ± 0.2",
        "22.3 ± 0.7",
    ),
}
LOW_ORDER_1_RAD_NM = 677.0 / (2 * np.pi)  # 1 rad RMS at the MITHIC wavelength


def dim_quadrant(bench: OpticalBench, reflectivity: float = 0.7) -> None:
    """One pupil quadrant reflects ``reflectivity`` of the light (amplitude its root)."""
    n = bench.n_px
    y, x = np.mgrid[:n, :n] / n - 0.5
    bench.set_apodisation(np.where((x > 0) & (y > 0), np.sqrt(reflectivity), 1.0))


# SPHERE's slow path steps once per 50 frames, and keeps the fast loop out of its modes: the
# 30-iteration rows compare the engines' own convergence, as they were measured.
FAST_LOOP_ONLY = ("ff.slow_stack_frames=0",)
# Where F&F's assumptions (small phase, real even pupil) bend, issue 17:
# name: (configuration, overrides, bench change before the run or None, what it is)
BEND_ROWS: dict[str, tuple[str, list[str], Callable[[OpticalBench], None] | None, str]] = {
    "xlwe": (
        "sphere-dtts-sim",
        ['bench.lwe_pattern="extreme"', "bench.lwe_pv_nm=600", "bench.snr=500", *FAST_LOOP_ONLY],
        None,
        "extreme LWE: 600 nm piston on two opposite quadrants, SPHERE at 1536 nm, S/N 500",
    ),
    "vignetted": (
        "mithic-sim",
        ['bench.apodiser="off-axis"', "bench.lwe_pv_nm=600"],
        None,
        "strong off-axis vignetting apodiser + 600 nm PV LWE, MITHIC 677 nm, S/N 445",
    ),
    "quadrant": (
        "sphere-dtts-sim",
        [*FAST_LOOP_ONLY],
        dim_quadrant,
        "VLT pupil, one quadrant's reflectivity 30 % lower, SPHERE, S/N 50",
    ),
    "low-order": (
        "mithic-sim",
        [f"bench.low_order_rms_nm={LOW_ORDER_1_RAD_NM:.1f}", "bench.lwe_pv_nm=0"],
        None,
        "1 rad RMS of low-order aberration at 677 nm, MITHIC, S/N 445",
    ),
}
# The cases that take longest (100-pixel frames, the 240-pixel SPHERE bench): --few-seeds.
SLOW_ROWS = frozenset({"10", "13", "xlwe", "quadrant"})
BEND_ITERATIONS = 30

FIG5_SNR = (5, 10, 20, 50, 100, 500)
FIG5_FILTERS = ("adaptive", "none")
FIG5_BASE = [
    "bench.low_order_rms_nm=0",
    'bench.apodiser="none"',
    'ff.basis="ptt"',
    "camera.fov_px=32",
    "ff.epsilon=1e-3",
]


def fig5_overrides(filt: str, snr: float) -> list[str]:
    return [*FIG5_BASE, f"bench.snr={snr}", f'ff.filter="{filt}"']


def run_one(
    config: Path,
    overrides: list[str],
    iterations: int,
    bench_seed: int | None,
    noise_seed: int | None,
    change: Callable[[OpticalBench], None] | None = None,
) -> dict:
    """One closed-loop run: its start, its last-five-frames figures, its lowest Strehl and
    the fitting limit of its aberration.

    ``bench_seed`` None keeps the configuration's aberration; ``noise_seed`` None draws the
    pixel noise from ``bench.seed`` (each aberration draw with its own noise draw).
    """
    seed_override = [] if bench_seed is None else [f"bench.seed={bench_seed}"]
    cfg = load_config(config, overrides + seed_override)
    loop = ClosedLoop(cfg, noise_seed)
    if change is not None:
        change(loop.bench)
    fitting_limit = loop.bench.fitting_limit_strehl()
    records = list(loop.run(iterations))
    tail = records[-FINAL_FRAMES:]
    strehl = np.array([r.strehl for r in tail])
    reached = [r.iteration for r in records if r.strehl >= STREHL_TARGET]
    return {
        "bench_seed": cfg.bench.seed,
        "noise_seed": noise_seed,
        "fitting_limit": float(fitting_limit),
        "initial_strehl": records[0].strehl,
        "final_strehl": float(strehl.mean()),
        "lowest_strehl": float(min(r.strehl for r in records[1:])),
        "tail_jitter": float(strehl.std()),
        "final_rms_nm": float(np.mean([r.rms_nm for r in tail])),
        "iterations_to_90": reached[0] if reached else None,
    }


def protocol_summary(runs: Sequence[dict]) -> dict:
    """The paper's protocol: one aberration, mean and std over noise draws."""
    finals = np.array([r["final_strehl"] for r in runs])
    initials = np.array([r["initial_strehl"] for r in runs])
    to90 = [r["iterations_to_90"] for r in runs]
    reached = [t for t in to90 if t is not None]
    return {
        "initial_strehl": float(initials.mean()),
        "final_strehl": float(finals.mean()),
        "final_strehl_std": float(finals.std()),
        "tail_jitter": float(np.mean([r["tail_jitter"] for r in runs])),
        "final_rms_nm": float(np.mean([r["final_rms_nm"] for r in runs])),
        "iterations_to_90": float(np.median(reached)) if len(reached) == len(to90) else None,
        "min_final_minus_initial": float(np.min(finals - initials)),
    }


def _spread(values: np.ndarray) -> dict:
    p16, p84 = np.percentile(values, [16, 84])
    return {
        "mean": float(values.mean()),
        "std": float(values.std()),
        "p16": float(p16),
        "p84": float(p84),
    }


def draws_summary(runs: Sequence[dict]) -> dict:
    """Statistics over aberration draws: mean, spread (std, 16-84 %), the worst draw, the
    lowest Strehl any draw passed through and the fitting limit."""
    finals = np.array([r["final_strehl"] for r in runs])
    initials = np.array([r["initial_strehl"] for r in runs])
    rms = np.array([r["final_rms_nm"] for r in runs])
    worst = int(np.argmin(finals))
    to90 = [r["iterations_to_90"] for r in runs]
    return {
        "n_draws": len(runs),
        "seeds": [r["bench_seed"] for r in runs],
        # the start does not move with the seed: the aberration has no random term
        "noise_only": len(runs) > 1 and bool(np.ptp(initials) < 1e-9),
        "fitting_limit": _spread(np.array([r["fitting_limit"] for r in runs])),
        "initial_strehl": _spread(initials),
        "final_strehl": _spread(finals),
        "final_rms_nm": _spread(rms),
        "worst_final_strehl": float(finals[worst]),
        "worst_seed": runs[worst]["bench_seed"],
        "worst_final_rms_nm": float(rms.max()),
        "min_final_minus_initial": float(np.min(finals - initials)),
        "min_lowest_minus_initial": float(
            np.min([r["lowest_strehl"] - r["initial_strehl"] for r in runs])
        ),
        "never_reached_90": sum(t is None for t in to90),
        "runs": list(runs),
    }


Case = tuple[Path, list[str], Callable[[OpticalBench], None] | None, int]


def cases(
    rows: Sequence[str],
    fig5_snr: Sequence[float],
    iterations: int,
    bend_iterations: int = BEND_ITERATIONS,
) -> dict[tuple[str, str], Case]:
    """(table, key) -> (configuration, overrides, bench change, iterations), in print order.

    Tables: "table1" (the paper's rows), "bend" (:data:`BEND_ROWS`), "fig5"."""
    out: dict[tuple[str, str], Case] = {}
    for row in rows:
        if row in BEND_ROWS:
            config, ov, change, _ = BEND_ROWS[row]
            # they start far from the goal: give them time
            path = CONFIGS / f"{config}.toml"
            ov = PAPER_INTEGRATOR + ov if path == CONFIG else ov
            out[("bend", row)] = (path, ov, change, bend_iterations)
        else:
            ov = PAPER_INTEGRATOR + TABLE_ROWS[int(row)][0]
            out[("table1", row)] = (CONFIG, ov, None, iterations)
    for filt in FIG5_FILTERS:
        for snr in fig5_snr:
            ov = PAPER_INTEGRATOR + fig5_overrides(filt, snr)
            out[("fig5", f"{filt}/{snr}")] = (CONFIG, ov, None, iterations)
    return out


ALL_ROWS = [*map(str, TABLE_ROWS), *BEND_ROWS]


def run_tables(
    rows: Sequence[int | str] = tuple(ALL_ROWS),
    fig5_snr: Sequence[float] = FIG5_SNR,
    seeds: Sequence[int] = tuple(range(10)),
    noise_seeds: int = 5,
    iterations: int = 25,
    overrides: Sequence[str] = (),
    jobs: int = 2,
    on_run: Callable[[], None] | None = None,
    engines: Sequence[str] = ALGORITHMS,
    few_seeds: Sequence[int] | None = None,
    bend_iterations: int = BEND_ITERATIONS,
) -> dict:
    """Run every case with every engine, both ways, and return the results.

    Returns ``{engine: {"table1": {row: protocol}, "fig5": {"filter/snr": protocol},
    "draws": {"table1": {row: draws}, "bend": {name: draws}, "fig5": {...}}}}``:
    ``protocol`` is :func:`protocol_summary` over ``noise_seeds`` noise draws of the
    configuration's aberration (0 skips it; the bending rows have no protocol), ``draws`` is
    :func:`draws_summary` over one run per ``bench.seed`` in ``seeds`` (``few_seeds`` for
    :data:`SLOW_ROWS`, default ``seeds``; empty skips it). ``jobs`` > 1 runs cases in that
    many processes; ``on_run`` is called after each run (a progress bar). The bending rows
    run ``bend_iterations`` iterations, the others ``iterations``.
    """
    keys = [str(r) for r in rows]
    unknown = sorted(set(keys) - set(ALL_ROWS))
    if unknown:
        raise ValueError(f"rows {unknown} are not reproduced; known rows: {ALL_ROWS}")
    bad_engines = sorted(set(engines) - set(ALGORITHMS))
    if bad_engines:
        raise ValueError(f"engines {bad_engines} unknown; known: {list(ALGORITHMS)}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    few = list(seeds) if few_seeds is None else list(few_seeds)
    planned = []
    for engine in engines:
        algorithm = [f'ff.algorithm="{engine}"']
        for key, (config, ov, change, its) in cases(
            keys, fig5_snr, iterations, bend_iterations
        ).items():
            ov = list(ov) + list(overrides) + algorithm
            if key[0] != "bend":
                for k in range(noise_seeds):
                    args = (config, ov, its, None, NOISE_SEED_BASE + k, change)
                    planned.append((engine, key, "protocol", args))
            for seed in few if key[1] in SLOW_ROWS else seeds:
                planned.append((engine, key, "draws", (config, ov, its, seed, None, change)))

    results: list[dict] = []
    if jobs == 1:
        for *_, args in planned:
            results.append(run_one(*args))
            if on_run is not None:
                on_run()
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(run_one, *args) for *_, args in planned]
            for future in futures:
                results.append(future.result())
                if on_run is not None:
                    on_run()

    grouped: dict[tuple[str, str, tuple[str, str]], list[dict]] = {}
    for (engine, key, way, _), result in zip(planned, results, strict=True):
        grouped.setdefault((engine, way, key), []).append(result)
    out: dict = {
        engine: {"table1": {}, "fig5": {}, "draws": {"table1": {}, "bend": {}, "fig5": {}}}
        for engine in engines
    }
    for (engine, way, (table, name)), runs in grouped.items():
        if way == "protocol":
            out[engine][table][name] = protocol_summary(runs)
        else:
            out[engine]["draws"][table][name] = draws_summary(runs)
    return out


def parse_seeds(text: str) -> list[int]:
    """``0-9``, ``0,3,5`` or a mix (``0-4,8``) -> the list of seeds."""
    seeds: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, sep, hi = part.partition("-")
        try:
            seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(part)])
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not a seed list: {text!r} (e.g. 0-9 or 0,3,5)"
            ) from None
    if not seeds:
        raise argparse.ArgumentTypeError("the seed list is empty")
    return seeds


def parse_snr(text: str) -> list[float]:
    """``50,100`` -> [50, 100] (integers stay integers: they name the cases)."""
    try:
        values = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an S/N list: {text!r} (e.g. 50,100)") from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"not an S/N list: {text!r} (e.g. 50,100)")
    return [int(v) if v.is_integer() else v for v in values]


def parse_rows(text: str) -> list[str]:
    """``1,9,xlwe``, ``paper`` (Table 1's rows), ``bend`` (:data:`BEND_ROWS`), ``all`` or
    ``none``."""
    groups = {"all": ALL_ROWS, "paper": list(map(str, TABLE_ROWS)), "bend": list(BEND_ROWS)}
    rows: list[str] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        if part == "none":
            continue
        rows.extend(groups.get(part, [part]))
    unknown = sorted(set(rows) - set(ALL_ROWS))
    if unknown:
        raise argparse.ArgumentTypeError(
            f"rows {unknown} not reproduced; known: {', '.join(ALL_ROWS)}, paper, bend, all, none"
        )
    return rows


def parse_engines(text: str) -> list[str]:
    engines = [p.strip() for p in text.split(",") if p.strip()]
    unknown = sorted(set(engines) - set(ALGORITHMS))
    if unknown or not engines:
        raise argparse.ArgumentTypeError(
            f"not an engine list: {text!r}; known: {', '.join(ALGORITHMS)}"
        )
    return engines


ENGINE_NAMES = {"ff": "F&F", "ff-gs": "FF-GS"}


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _row_label(table: str, key: str) -> str:
    if table == "bend":
        return key
    kv = dict(o.split("=", 1) for o in TABLE_ROWS[int(key)][0])
    basis = kv["ff.basis"].strip('"')
    return f"{key} ({basis}, {kv['camera.fov_px']} px, S/N {kv['bench.snr']})"


def print_protocol(out: dict, noise_seeds: int, iterations: int) -> None:
    engines = list(out)
    first = out[engines[0]]
    if first["table1"]:
        print(
            f"Table 1, the paper's protocol (bench seed 1, {noise_seeds} noise seeds, "
            f"{iterations} iterations; SR = mean of the last {FINAL_FRAMES} iterations, %)\n"
        )
        cells = " | ".join(f"{ENGINE_NAMES[e]} SR | RMS nm | it. to 90" for e in engines)
        print(f"| row | paper SR0 | ours SR0 | paper SR | {cells} | paper RMS nm |")
        print("| --- " * (5 + 3 * len(engines)) + "|")
        for key in first["table1"]:
            _, p0, psr, prms = TABLE_ROWS[int(key)]
            cells = []
            for e in engines:
                r = out[e]["table1"][key]
                it90 = "never" if r["iterations_to_90"] is None else f"{r['iterations_to_90']:.0f}"
                cells.append(
                    f"{_pct(r['final_strehl'])} ± {100 * r['final_strehl_std']:.1f} | "
                    f"{r['final_rms_nm']:.1f} | {it90}"
                )
            r0 = first["table1"][key]["initial_strehl"]
            print(
                f"| {_row_label('table1', key)} | {p0} | {_pct(r0)} | {psr} | "
                f"{' | '.join(cells)} | {prms} |"
            )
    if not first["fig5"]:
        return
    print(
        "\nFig. 5, the paper's protocol (319 nm PV LWE at 677 nm, PTT basis, 32x32; paper: start"
        " 74 % / 59 nm, stable at all S/N with the filter, > 95 % for S/N > 100, diverges below"
        " S/N 20 without it). SR %, RMS nm, worst final minus start\n"
    )
    cells = " | ".join(f"{ENGINE_NAMES[e]} {f}" for f in FIG5_FILTERS for e in engines)
    print(f"| S/N | {cells} |")
    print("| --- " * (1 + len(engines) * len(FIG5_FILTERS)) + "|")
    for snr in _fig5_keys(first["fig5"]):
        cells = []
        for f in FIG5_FILTERS:
            for e in engines:
                r = out[e]["fig5"][f"{f}/{snr}"]
                cells.append(
                    f"{_pct(r['final_strehl'])}, {r['final_rms_nm']:.1f}, "
                    f"{100 * r['min_final_minus_initial']:+.1f}"
                )
        print(f"| {snr} | {' | '.join(cells)} |")


def _fig5_keys(fig5: dict) -> list[str]:
    return sorted({k.split("/", 1)[1] for k in fig5}, key=float)


def _draw_cells(d: dict) -> str:
    f = d["final_strehl"]
    return (
        f"{_pct(f['mean'])} ± {100 * f['std']:.1f} [{_pct(f['p16'])}-{_pct(f['p84'])}] | "
        f"{_pct(d['worst_final_strehl'])} (s{d['worst_seed']}) | "
        f"{100 * d['min_lowest_minus_initial']:+.1f} | {d['never_reached_90']}"
    )


def _start_cells(d: dict) -> str:
    s, lim = d["initial_strehl"], d["fitting_limit"]
    start = f"{_pct(s['mean'])} [{_pct(s['p16'])}-{_pct(s['p84'])}]"
    if d["noise_only"]:
        start = f"{_pct(s['mean'])} (noise only)"
    return f"{d['n_draws']} | {_pct(lim['mean'])} | {start}"


def print_draws(out: dict) -> None:
    engines = list(out)
    first = out[engines[0]]["draws"]
    if not any(first.values()):
        return
    print(
        "\nOver aberration draws (each bench.seed with its own noise draw): fitting limit and "
        "start (mean [16-84 %]), then per engine the final SR (mean of the last "
        f"{FINAL_FRAMES}) mean ± std [16-84 %], the worst draw (seed), the largest dip below "
        "the start in any iteration (min over draws of lowest - start, points), and the "
        "draws that never reached 90 %. SR in %.\n"
    )
    cells = " | ".join(f"{ENGINE_NAMES[e]} SR | worst | dip | <90" for e in engines)
    print(f"| case | draws | fitting limit | start | {cells} |")
    print("| --- " * (4 + 4 * len(engines)) + "|")
    for table in ("table1", "bend"):
        for key, d in first[table].items():
            cells = " | ".join(_draw_cells(out[e]["draws"][table][key]) for e in engines)
            print(f"| {_row_label(table, key)} | {_start_cells(d)} | {cells} |")
    for snr in _fig5_keys(first["fig5"]):
        for f in FIG5_FILTERS:
            d = first["fig5"][f"{f}/{snr}"]
            cells = " | ".join(_draw_cells(out[e]["draws"]["fig5"][f"{f}/{snr}"]) for e in engines)
            print(f"| Fig. 5 S/N {snr}, {f} | {_start_cells(d)} | {cells} |")
    bends = first["bend"]
    if bends:
        print()
        for key in bends:
            print(f"- {key}: {BEND_ROWS[key][3]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seeds",
        type=parse_seeds,
        default=list(range(10)),
        metavar="LIST",
        help="aberration draws (bench.seed), e.g. 0-9 or 0,3,5 (default 0-9)",
    )
    parser.add_argument(
        "--few-seeds",
        type=parse_seeds,
        default=None,
        metavar="LIST",
        help=f"the draws of the slow cases ({', '.join(sorted(SLOW_ROWS))}; default --seeds)",
    )
    parser.add_argument(
        "--noise-seeds",
        type=int,
        default=5,
        help="noise draws of the paper's protocol, on the configuration's "
        "aberration (default 5; 0 skips it)",
    )
    parser.add_argument("--no-draws", action="store_true", help="only the paper's protocol")
    parser.add_argument(
        "--rows",
        type=parse_rows,
        default=ALL_ROWS,
        help=f"rows, e.g. 9,10,xlwe (default all: {','.join(ALL_ROWS)}; paper, bend, none)",
    )
    parser.add_argument(
        "--fig5",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the Fig. 5 S/N sweep (default on)",
    )
    parser.add_argument(
        "--engines",
        type=parse_engines,
        default=list(ALGORITHMS),
        help=f"ff.algorithm values, side by side (default {','.join(ALGORITHMS)})",
    )
    parser.add_argument(
        "--fig5-snr",
        type=parse_snr,
        default=list(FIG5_SNR),
        metavar="LIST",
        help=f"the S/N of the Fig. 5 sweep, e.g. 50,100 (default {','.join(map(str, FIG5_SNR))})",
    )
    parser.add_argument("--iterations", type=int, default=25, help="iterations (default 25)")
    parser.add_argument(
        "--bend-iterations",
        type=int,
        default=BEND_ITERATIONS,
        help=f"iterations of the bending rows (default {BEND_ITERATIONS})",
    )
    parser.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra configuration override for every case",
    )
    args = parser.parse_args()
    if args.noise_seeds < 0 or min(args.jobs, args.iterations, args.bend_iterations) < 1:
        parser.error("--noise-seeds must be >= 0, --jobs and the iterations >= 1")
    seeds = [] if args.no_draws else args.seeds
    few = None if args.few_seeds is None or args.no_draws else args.few_seeds
    fig5_snr = args.fig5_snr if args.fig5 else ()
    n_runs = 0
    for table, key in cases(args.rows, fig5_snr, args.iterations, args.bend_iterations):
        draws = len(seeds if few is None or key not in SLOW_ROWS else few)
        n_runs += draws + (args.noise_seeds if table != "bend" else 0)
    n_runs *= len(args.engines)

    from rich.progress import Progress

    with Progress(transient=True) as progress:
        task = progress.add_task("paper cases", total=n_runs)
        out = run_tables(
            args.rows,
            fig5_snr,
            seeds,
            args.noise_seeds,
            args.iterations,
            args.overrides,
            args.jobs,
            on_run=lambda: progress.advance(task),
            engines=args.engines,
            few_seeds=few,
            bend_iterations=args.bend_iterations,
        )
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print_protocol(out, args.noise_seeds, args.iterations)
    print_draws(out)


if __name__ == "__main__":
    main()
