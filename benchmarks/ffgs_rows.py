"""F&F against FF-GS where F&F's assumptions bend (issue 17's rows), beside the fitting limit.

Usage: python benchmarks/ffgs_rows.py [--seeds 3] [--iterations 30] [--json]

Each row runs the closed loop (``ffloop.simulate.ClosedLoop``) on a simulated bench from a
shipped configuration with the row's changes, once per aberration seed (``bench.seed``) and
engine (``ff.algorithm``). The reference is the fitting limit: the best true Strehl the
corrector can make of that seed's aberration (``OpticalBench.fitting_limit_strehl``).
Figures: true Strehl at the start, mean of the last five iterations, the lowest over the
second half of the run (stability), and the first iteration at 0.9.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ffloop.config import load_config
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.simulate import ClosedLoop

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
ENGINES = ("ff", "ff-gs")
LOW_ORDER_1_RAD_NM = 677.0 / (2 * np.pi)  # 1 rad RMS at the MITHIC wavelength


def dim_quadrant(bench: OpticalBench, reflectivity: float = 0.7) -> None:
    """One pupil quadrant reflects ``reflectivity`` of the light (amplitude its root)."""
    n = bench.n_px
    y, x = np.mgrid[:n, :n] / n - 0.5
    bench.set_apodisation(np.where((x > 0) & (y > 0), np.sqrt(reflectivity), 1.0))


# row: (configuration, overrides, bench change before the run or None)
ROWS: dict[str, tuple[str, list[str], Callable[[OpticalBench], None] | None]] = {
    "extreme LWE, SPHERE, S/N 500": (
        "sphere-dtts-sim",
        ['bench.lwe_pattern="extreme"', "bench.lwe_pv_nm=600", "bench.snr=500"],
        None,
    ),
    "off-axis vignetting apodiser + 600 nm PV LWE, MITHIC 677 nm": (
        "mithic-sim",
        ['bench.apodiser="off-axis"', "bench.lwe_pv_nm=600"],
        None,
    ),
    "VLT pupil, one quadrant at 70 % reflectivity, SPHERE": ("sphere-dtts-sim", [], dim_quadrant),
    "1 rad RMS low order, MITHIC 677 nm": (
        "mithic-sim",
        [f"bench.low_order_rms_nm={LOW_ORDER_1_RAD_NM:.1f}", "bench.lwe_pv_nm=0"],
        None,
    ),
}


def run_one(
    config: str, overrides: list[str], change, seed: int, engine: str, iterations: int
) -> dict:
    cfg = load_config(
        CONFIGS / f"{config}.toml", [*overrides, f"bench.seed={seed}", f'ff.algorithm="{engine}"']
    )
    loop = ClosedLoop(cfg)
    if change is not None:
        change(loop.bench)
    fitting = loop.bench.fitting_limit_strehl()
    strehl = np.array([r.strehl for r in loop.run(iterations)])
    reached = np.flatnonzero(strehl >= 0.9)
    return {
        "fitting_limit": float(fitting),
        "initial": float(strehl[0]),
        "final": float(strehl[-5:].mean()),
        "lowest_second_half": float(strehl[len(strehl) // 2 :].min()),
        "iterations_to_90": int(reached[0]) if reached.size else None,
    }


def summarise(runs: list[dict]) -> dict:
    def stat(key):
        v = np.array([r[key] for r in runs])
        return float(v.mean()), float(v.std())

    reached = [r["iterations_to_90"] for r in runs if r["iterations_to_90"] is not None]
    return {
        **{k: stat(k) for k in ("fitting_limit", "initial", "final", "lowest_second_half")},
        "reached_90": f"{len(reached)}/{len(runs)}",
        "iterations_to_90": float(np.mean(reached)) if reached else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--only", default="", help="run the rows whose name has this text")
    args = parser.parse_args()
    results: dict[str, dict] = {}
    for row, (config, overrides, change) in ROWS.items():
        if args.only not in row:
            continue
        results[row] = {}
        for engine in ENGINES:
            runs = [
                run_one(config, overrides, change, seed, engine, args.iterations)
                for seed in range(1, args.seeds + 1)
            ]
            results[row][engine] = {"summary": summarise(runs), "runs": runs}
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(
        f"{args.seeds} aberration seeds, {args.iterations} iterations; true Strehl, "
        "mean ± std over seeds\n"
    )
    print(
        "| row | engine | fitting limit | start | final (last 5) | lowest, 2nd half "
        "| reached 0.9 | it. to 0.9 |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for row, by_engine in results.items():
        for engine, result in by_engine.items():
            s = result["summary"]
            mean_std = {
                k: f"{s[k][0]:.3f} ± {s[k][1]:.3f}"
                for k in ("fitting_limit", "initial", "final", "lowest_second_half")
            }
            to90 = "-" if s["iterations_to_90"] is None else f"{s['iterations_to_90']:.1f}"
            print(
                f"| {row} | {engine} | {mean_std['fitting_limit']} | {mean_std['initial']} | "
                f"{mean_std['final']} | {mean_std['lowest_second_half']} | "
                f"{s['reached_90']} | {to90} |"
            )


if __name__ == "__main__":
    main()
