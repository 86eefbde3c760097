"""A non-flat target on the simulated bench: the residual to it and the true focus, against the
same run with the target ignored (docs/control.md, "A non-flat target").

Usage: python benchmarks/target_hold.py [--config configs/sphere-dtts-sim.toml] [--snr 50]
       [--seeds 3 4 5] [--cases held flat] [--focus-nm 20] [--iterations 2000] [--skip 200]
       [--set KEY=VALUE ...] [--json]

Each seed (``bench.seed``: the aberration and its noise) runs the loop with
``ff.target_modes_nm.4`` set (``held``: the engine holds it) and without it (``flat``: the
residual is still measured against the target). Figures are over the iterations after
``--skip``. The slopes (residual to the target, focus) are linear fits to the means of
200-iteration blocks, nm per 1000 iterations, with their standard error: the loop's residual
is correlated over tens of iterations, so a fit to single iterations would understate it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ffloop.config import load_config
from ffloop.optics.modes import zernike
from ffloop.simulate import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
BLOCK = 200  # iterations per block mean


def run(
    config: Path, overrides: list[str], focus_nm: float, iterations: int, held: bool
) -> np.ndarray:
    """Per iteration: residual to the target (nm), true RMS (nm), true focus (nm), Strehl."""
    target = [f"ff.target_modes_nm.4={focus_nm}"]
    loop = ClosedLoop(load_config(config, [*overrides, *target]))
    if not held:
        # Measure against the same target, with an engine that ignores it.
        target_rad = loop.target_rad
        loop = ClosedLoop(load_config(config, overrides))
        loop.target_rad = target_rad
    b = loop.bench
    nm_to_rad = 2 * np.pi / loop.cfg.bench.wavelength_nm
    z4 = zernike(4, b.n_px) * (b.pupil > 0)
    rows = []
    for _ in range(iterations):
        loop.step()
        phi = b.residual_phase_rad()
        focus = float((b.pupil * z4 * phi).sum() / (b.pupil * z4 * z4).sum()) / nm_to_rad
        rows.append((loop.rms_to_target_nm(), b.rms_nm(), focus, b.true_strehl()))
    return np.array(rows)


def block_slope(values: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Slope of the block means (per 1000 iterations), its standard error, the means."""
    n = len(values) // BLOCK
    means = values[: n * BLOCK].reshape(n, BLOCK).mean(axis=1)
    x = (np.arange(n) + 0.5) * BLOCK / 1000.0
    if n < 4:  # too few blocks for a slope and its error
        return float("nan"), float("nan"), means
    coefficients, cov = np.polyfit(x, means, 1, cov=True)
    return float(coefficients[0]), float(np.sqrt(cov[0, 0])), means


def summary(rows: np.ndarray, skip: int) -> dict[str, float | list[float]]:
    r = rows[skip:]
    half = len(r) // 2
    slope, slope_error, _ = block_slope(r[:, 0])
    focus_slope, focus_slope_error, focus_blocks = block_slope(r[:, 2])
    return {
        "residual_to_target_nm": float(r[:, 0].mean()),
        "first_half_nm": float(r[:half, 0].mean()),
        "second_half_nm": float(r[half:, 0].mean()),
        "slope_nm_per_1000": slope,
        "slope_error_nm_per_1000": slope_error,
        "rms_nm": float(r[:, 1].mean()),
        "focus_nm": float(r[:, 2].mean()),
        "focus_block_means_nm": [float(m) for m in focus_blocks],
        "focus_block_spread_nm": float(np.std(focus_blocks, ddof=1)),
        "focus_slope_nm_per_1000": focus_slope,
        "focus_slope_error_nm_per_1000": focus_slope_error,
        "strehl": float(r[:, 3].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "sphere-dtts-sim.toml")
    parser.add_argument("--snr", type=float, default=50.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[3])
    parser.add_argument("--cases", nargs="+", choices=("held", "flat"), default=["flat", "held"])
    parser.add_argument("--focus-nm", type=float, default=20.0)
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--skip", type=int, default=200)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = []
    for seed in args.seeds:
        overrides = [f"bench.snr={args.snr}", f"bench.seed={seed}", *args.overrides]
        for case in args.cases:
            rows = run(args.config, overrides, args.focus_nm, args.iterations, case == "held")
            results.append(
                {"snr": args.snr, "seed": seed, "case": case, **summary(rows, args.skip)}
            )
            if args.json:
                print(json.dumps(results[-1]), flush=True)
    if args.json:
        return
    print(
        f"{args.focus_nm:g} nm focus target, S/N {args.snr:g}, its {args.skip + 1}-{args.iterations}"
    )
    for r in results:
        print(
            f"seed {r['seed']} {r['case']:4} to target {r['residual_to_target_nm']:6.1f} nm "
            f"({r['first_half_nm']:.1f} / {r['second_half_nm']:.1f}, slope "
            f"{r['slope_nm_per_1000']:+.1f} +- {r['slope_error_nm_per_1000']:.1f} /1000)  "
            f"focus {r['focus_nm']:6.1f} nm (blocks spread {r['focus_block_spread_nm']:.1f}, "
            f"slope {r['focus_slope_nm_per_1000']:+.1f} +- "
            f"{r['focus_slope_error_nm_per_1000']:.1f})  Strehl {r['strehl']:.3f}"
        )


if __name__ == "__main__":
    main()
