"""FF-GS's step on the DTTS case: another checkout's FF-GS against this one's, in one process.

Usage: NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/ffgs_ab.py OTHER_CHECKOUT [--rounds 16]

The other checkout's ``ffloop/ff/ffgs.py`` and ``ffloop/ff/gs_kernels.py`` are loaded beside
this one's (the rest of ffloop, F&F included, is this checkout's), and the three steps (F&F,
the other FF-GS, this FF-GS) are timed interleaved, 500 steps a round, so that all three see
the same load: on a shared host the median per-round ratio of the two FF-GS steps resolves a
change that separate runs of ``benchmarks/step.py`` do not. A fresh NUMBA_CACHE_DIR keeps the
other checkout's kernels from writing their cache into its tree.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
from step import CASES, inputs, time_steps
from threadpoolctl import threadpool_limits

from ffloop.ff import ffgs
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    threadpool_limits(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", type=Path, help="the other checkout's root")
    parser.add_argument("--rounds", type=int, default=16)
    args = parser.parse_args()
    other_kernels = _load("other_gs_kernels", args.other / "ffloop/ff/gs_kernels.py")
    other = _load("other_ffgs", args.other / "ffloop/ff/ffgs.py")
    other.gs_kernels = other_kernels  # its step calls its own kernels

    pupil, frames, commands = inputs(CASES["dtts-ffgs"])
    geometry = FFGeometry(pupil=pupil, fov_px=32, sampling_px_per_lod=3.5, basis="ptt+zernike")
    steps = {
        "F&F": FastAndFurious(geometry, FFSettings()).step,
        "other FF-GS": other.FFGS(geometry, FFSettings(), other.GSSettings()).step,
        "this FF-GS": ffgs.FFGS(geometry, FFSettings(), ffgs.GSSettings()).step,
    }
    rounds: dict[str, list[np.ndarray]] = {label: [] for label in steps}
    for _ in range(args.rounds):
        for label, step in steps.items():
            rounds[label].append(time_steps(step, frames, commands, 500))
    median = {label: float(np.median(np.concatenate(t))) for label, t in rounds.items()}
    per_round = np.median(
        [
            np.median(a) / np.median(b)
            for a, b in zip(rounds["this FF-GS"], rounds["other FF-GS"], strict=True)
        ]
    )
    print(", ".join(f"{label} {m:.1f} us" for label, m in median.items()))
    print(
        f"x F&F: other {median['other FF-GS'] / median['F&F']:.2f}, "
        f"this {median['this FF-GS'] / median['F&F']:.2f}; "
        f"this / other, median over rounds: {per_round:.3f}"
    )


if __name__ == "__main__":
    main()
