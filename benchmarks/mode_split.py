"""Which of F&F's modes hold the residual, and which ones F&F can see (docs/robustness.md,
"SPHERE at S/N 50").

Usage: python benchmarks/mode_split.py response [--snr 50]
       python benchmarks/mode_split.py split [--case all] [--seed 4] [--iterations 1200]
           [--drop dtts-tip-tilt,...] [--block 100] [--modes 50,2,10] [--set KEY=VALUE ...]

``response``: each mode's one-step response of the SPHERE configuration's engine on noiseless
model images (0.1 rad RMS of the mode, then 0.15 rad after a 0.05 rad diversity along it),
with no focal filter and with the adaptive filter set by the noise of S/N ``--snr``.

``split``: a closed-loop run of a robustness case (``benchmarks/robustness.py``; ``--drop``
takes imperfections out of ``all``), the bench's true residual block-averaged onto the F&F grid
each iteration and projected on F&F's modes: per block of iterations the Strehl over the
fitting limit, the residual's even and odd parts and what lies outside the basis (nm RMS),
and the mean of the residual and of the aberration (static + drift) in the modes named.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness

from ffloop.config import load_config
from ffloop.ff.configure import ff_engine
from ffloop.ff.slow_stack import mode_response
from ffloop.simulate import ClosedLoop


def response(args: argparse.Namespace) -> None:
    engine = ff_engine(load_config(robustness.CONFIGS["sphere"], []))
    free, _ = mode_response(engine.geometry, engine.settings, None)
    filtered, cutoff_px = mode_response(engine.geometry, engine.settings, args.snr)
    weak = np.flatnonzero(filtered < 0.1)
    q = engine.geometry.sampling_px_per_lod
    print(
        f"adaptive filter's cut-off at S/N {args.snr:g}: {cutoff_px:.2f} px, {cutoff_px / q:.2f} lambda/D"
    )
    print("mode | no filter | adaptive filter")
    for i, (a, b) in enumerate(zip(free, filtered, strict=True)):
        print(f"{i} | {a:.2f} | {b:.2f}")
    print(f"{weak.size} of {free.size} modes respond below 0.1 with the filter: {weak.tolist()}")


def split(args: argparse.Namespace) -> None:
    drop = {d for d in args.drop.split(",") if d}
    case = robustness.CASES[robustness.CASE_NAMES.index(args.case)]
    overrides = [
        o
        for c in robustness.CASES
        if c.in_all and "sphere" in c.benches and c.name not in drop
        for o in c.overrides
    ]
    if not case.combined:
        overrides = list(case.overrides)
    cfg = load_config(
        robustness.CONFIGS["sphere"], [*overrides, *args.set, f"bench.seed={args.seed}"]
    )
    loop = ClosedLoop(cfg, seed=args.seed)
    basis = loop.engine.basis
    assert basis is not None
    n_modes, m = basis.shape[0], basis.shape[1]
    flat_basis = basis.reshape(n_modes, -1)
    w = loop.engine.pupil.ravel()
    k = loop.bench.n_px // m
    nm_per_rad = cfg.bench.wavelength_nm / (2 * np.pi)
    per_coefficient = nm_per_rad / np.sqrt(w.sum())
    modes = [int(x) for x in args.modes.split(",") if x]

    def on_grid(phase: np.ndarray) -> np.ndarray:
        r = phase.reshape(m, k, m, k).mean(axis=(1, 3))
        return r - (r.ravel() @ w) / w.sum()

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt((x * x) @ w / w.sum())) * nm_per_rad

    n = args.iterations
    strehl = np.empty(n)
    parts = np.empty((n, 3))
    coef = np.empty((n, len(modes)))
    aberration = np.empty((n, len(modes)))
    for i in range(n):
        loop.step()
        strehl[i] = loop.bench.true_strehl()
        r = on_grid(loop.bench.residual_phase_rad())
        even = 0.5 * (r + r[::-1, ::-1]).ravel()
        c = flat_basis @ (w * r.ravel())
        parts[i] = rms(even), rms(r.ravel() - even), rms(r.ravel() - c @ flat_basis)
        coef[i] = c[modes] * per_coefficient
        aberration[i] = (flat_basis @ (w * on_grid(loop.bench.aberration_rad()).ravel()))[
            modes
        ] * per_coefficient
    limit = loop.reach()["fitting_limit_strehl"]
    print(f"{args.case} seed {args.seed}, dropped: {', '.join(sorted(drop)) or 'none'}")
    heads = " | ".join(f"mode {j}: residual / aberration nm" for j in modes)
    print(f"iterations | S / limit | even nm | odd nm | outside nm | {heads}")
    for a in range(0, n, args.block):
        b = slice(a, a + args.block)
        cells = " | ".join(
            f"{coef[b, j].mean():+.1f} / {aberration[b, j].mean():+.1f}" for j in range(len(modes))
        )
        e, o, out = np.sqrt((parts[b] ** 2).mean(axis=0))
        print(
            f"{a + 1}-{min(a + args.block, n)} | {strehl[b].mean() / limit:.3f} | {e:.1f} | "
            f"{o:.1f} | {out:.1f} | {cells}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("response", help="each mode's one-step response, with and without filter")
    r.add_argument("--snr", type=float, default=50.0)
    s = sub.add_parser("split", help="the residual per block, by parity and in chosen modes")
    s.add_argument("--case", default="all", choices=robustness.CASE_NAMES)
    s.add_argument("--seed", type=int, default=4)
    s.add_argument("--iterations", type=int, default=1200)
    s.add_argument("--drop", default="", help="imperfections taken out of 'all' (case names)")
    s.add_argument("--block", type=int, default=100)
    s.add_argument("--modes", default="50,2,10")
    s.add_argument("--set", action="append", default=[], help="KEY=VALUE, as ffloop simulate's")
    args = parser.parse_args(argv)
    (response if args.command == "response" else split)(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
