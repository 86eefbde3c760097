"""Does a deliberate even probe (``ff.probe_rms_nm``, ffloop/ff/probe.py) help? (issue 14)

Usage: python benchmarks/even_probe.py sphere [--cases all,ideal] [--seeds 0-2]
           [--iterations 600] [--probe-nm 0,10,20] [--set KEY=VALUE ...]
       python benchmarks/even_probe.py dips [--engine ff-gs] [--snr 100] [--seeds 0-6]
           [--iterations 25] [--probe-nm 0,10,20] [--set KEY=VALUE ...]

``sphere``: a case of benchmarks/robustness.py on the SPHERE bench with the probe, one line
per run: the fraction of the fitting limit held over iterations 101 to the end and over the
last 100, and the median even part of the diversity (the change of the applied command
between two frames, pupil-weighted RMS, rad), which the probe is there to enlarge.
``dips``: the Fig. 5 set-up of benchmarks/paper_table.py (adaptive filter), where FF-GS's first
GS steps can fall below the start: per probe size, how many seeds did, the deepest fall, and
the mean and worst of the last five iterations. The results: docs/robustness.md.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import json

import numpy as np
from paper_table import CONFIG as MITHIC_CONFIG
from paper_table import fig5_overrides, parse_seeds
from robustness import CASE_NAMES, CASES, CONFIGS, TAIL, case_overrides

from ffloop.config import load_config

NO_SLOW = ("ff.slow_stack_frames=0",)
from ffloop.simulate import ClosedLoop

HELD_FROM = 100  # iterations left out of the held fraction: the convergence


def even_rms(phase: np.ndarray, pupil: np.ndarray) -> float:
    """Pupil-weighted RMS of the even part (point reflection) of ``phase``."""
    even = 0.5 * (phase + phase[::-1, ::-1])
    inside = pupil > 0
    w = pupil[inside]
    return float(np.sqrt((even[inside] ** 2) @ w / w.sum()))


def sphere_run(case_name: str, seed: int, iterations: int, overrides: list[str]) -> dict:
    case = CASES[CASE_NAMES.index(case_name)]
    cfg = load_config(
        CONFIGS["sphere"], [*case_overrides(case, "sphere"), f"bench.seed={seed}", *overrides]
    )
    loop = ClosedLoop(cfg, seed=seed)
    pupil = loop.engine.pupil
    strehl = [loop.bench.true_strehl()]
    diversity = []
    previous = np.array(loop.applied)
    for _ in range(iterations):
        loop.step()
        strehl.append(loop.bench.true_strehl())
        applied = np.asarray(loop.applied)
        diversity.append(even_rms(applied - previous, pupil))
        previous = applied.copy()
    limit = loop.reach()["fitting_limit_strehl"]
    s = np.array(strehl)
    return {
        "case": case_name,
        "seed": seed,
        "iterations": iterations,
        "overrides": overrides,
        "held": float(s[HELD_FROM + 1 :].mean() / limit),
        "held_last_100": float(s[-TAIL:].mean() / limit),
        "even_diversity_rad": float(np.median(diversity[HELD_FROM // 2 :])),
    }


def dips(engine: str, snr: float, seeds: list[int], iterations: int, overrides: list[str]) -> dict:
    runs = []
    for seed in seeds:
        cfg = load_config(
            MITHIC_CONFIG,
            [
                *fig5_overrides("adaptive", snr),
                f'ff.algorithm="{engine}"',
                f"bench.seed={seed}",
                *overrides,
            ],
        )
        runs.append([r.strehl for r in ClosedLoop(cfg).run(iterations)])
    s = np.array(runs)
    fall = s[:, 1:].min(axis=1) - s[:, 0]
    final = s[:, -5:].mean(axis=1)
    return {
        "engine": engine,
        "snr": snr,
        "overrides": overrides,
        "dips": int((fall < 0).sum()),
        "seeds": len(seeds),
        "deepest": float(fall.min()),
        "final_mean": float(final.mean()),
        "final_worst": float(final.min()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("sphere", "dips"))
    parser.add_argument("--cases", default="all,ideal", help="sphere: robustness.py cases")
    parser.add_argument("--engine", default="ff-gs", help="dips: ff.algorithm")
    parser.add_argument("--snr", type=float, default=100.0, help="dips: bench.snr")
    parser.add_argument("--seeds", type=parse_seeds, default=None, help="e.g. 0-2")
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--probe-nm", default="0,10,20", help="ff.probe_rms_nm values")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    sizes = [float(x) for x in args.probe_nm.split(",")]
    if args.what == "sphere":
        seeds = args.seeds if args.seeds is not None else [0, 1, 2]
        for case in args.cases.split(","):
            for size in sizes:
                for seed in seeds:
                    # The fast loop alone, as docs/robustness.md's probe table (`--set
                    # ff.slow_stack_frames=50`: with the configuration's slow path).
                    overrides = [f"ff.probe_rms_nm={size:g}", *NO_SLOW, *args.overrides]
                    run = sphere_run(case, seed, args.iterations or 600, overrides)
                    print(json.dumps(run), flush=True)
    else:
        seeds = args.seeds if args.seeds is not None else list(range(7))
        for size in sizes:
            overrides = [f"ff.probe_rms_nm={size:g}", *args.overrides]
            result = dips(args.engine, args.snr, seeds, args.iterations or 25, overrides)
            print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
