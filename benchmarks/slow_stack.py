"""One closed-loop run of a robustness case with overrides, read as the SPHERE criterion reads
it: the fraction of the fitting limit with global tip-tilt out, over the last 100 iterations
and over blocks (docs/robustness.md, "A slow second estimator on stacked frames").

Usage: python benchmarks/slow_stack.py [--case all] [--seed 4] [--iterations 2000]
           [--block 250] [--set ff.slow_stack_frames=50 ...]
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness

from ffloop.config import load_config
from ffloop.simulate import ClosedLoop

# The tip-tilt-free Strehl costs a residual per call: read it on every few iterations outside
# the last 100 (the blocks are means over many iterations).
EVERY = 5


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="all", choices=robustness.CASE_NAMES)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--block", type=int, default=250)
    parser.add_argument(
        "--set", action="append", default=[], help="KEY=VALUE, as ffloop simulate's"
    )
    args = parser.parse_args(argv)
    case = robustness.CASES[robustness.CASE_NAMES.index(args.case)]
    sets = [*robustness.case_overrides(case, "sphere"), *args.set, f"bench.seed={args.seed}"]
    loop = ClosedLoop(load_config(robustness.CONFIGS["sphere"], sets), seed=args.seed)
    n = args.iterations
    tilt_free = np.full(n, np.nan)
    for k in range(n):
        loop.step()
        if k >= n - robustness.TAIL or k % EVERY == 0:
            tilt_free[k] = robustness.tilt_free_strehl(loop.bench)
    limit = loop.reach()["fitting_limit_strehl"]
    blocks = [np.nanmean(tilt_free[a : a + args.block]) / limit for a in range(0, n, args.block)]
    slow_modes = getattr(loop.engine, "slow_modes", None)
    print(
        json.dumps(
            {
                "case": args.case,
                "seed": args.seed,
                "iterations": n,
                "set": args.set,
                "last100_tilt_free_of_limit": round(
                    float(np.nanmean(tilt_free[-robustness.TAIL :]) / limit), 4
                ),
                "blocks_tilt_free_of_limit": [round(float(b), 3) for b in blocks],
                "slow_modes": None if slow_modes is None else int(slow_modes.sum()),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
