"""A non-flat target on the simulated bench: the residual to it and the true focus, against the
same run with the target ignored (docs/control.md, "A non-flat target").

Usage: python benchmarks/target_hold.py [--config configs/sphere-dtts-sim.toml] [--snr 50]
       [--focus-nm 20] [--iterations 2000] [--skip 200] [--json]

Each case runs the loop twice on the same aberration and noise seed: with
``ff.target_modes_nm.4`` set (the engine holds it), and flat (the residual is still measured
against the target). Figures are means over the iterations after ``--skip``; the slope is a
linear fit of the residual to the target over the same iterations, nm per 1000 iterations.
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


def run(config: Path, snr: float, focus_nm: float, iterations: int, held: bool) -> np.ndarray:
    """Per iteration: residual to the target (nm), true RMS (nm), true focus (nm), Strehl."""
    target = [f"ff.target_modes_nm.4={focus_nm}"]
    loop = ClosedLoop(load_config(config, [f"bench.snr={snr}", *target]))
    if not held:
        # Measure against the same target, with an engine that ignores it.
        target_rad = loop.target_rad
        loop = ClosedLoop(load_config(config, [f"bench.snr={snr}"]))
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


def summary(rows: np.ndarray, skip: int) -> dict[str, float]:
    r = rows[skip:]
    half = len(r) // 2
    its = np.arange(len(r))
    blocks = [r[i : i + 200, 2].mean() for i in range(0, len(r), 200)]
    return {
        "residual_to_target_nm": float(r[:, 0].mean()),
        "first_half_nm": float(r[:half, 0].mean()),
        "second_half_nm": float(r[half:, 0].mean()),
        "slope_nm_per_1000": float(np.polyfit(its, r[:, 0], 1)[0] * 1000),
        "rms_nm": float(r[:, 1].mean()),
        "focus_nm": float(r[:, 2].mean()),
        "focus_spread_nm": float(np.std(blocks)),
        "strehl": float(r[:, 3].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "sphere-dtts-sim.toml")
    parser.add_argument("--snr", type=float, nargs="+", default=[50.0])
    parser.add_argument("--focus-nm", type=float, default=20.0)
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--skip", type=int, default=200)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = []
    for snr in args.snr:
        for held in (False, True):
            rows = run(args.config, snr, args.focus_nm, args.iterations, held)
            results.append({"snr": snr, "held": held, **summary(rows, args.skip)})
    if args.json:
        print(json.dumps(results))
        return
    print(f"{args.focus_nm:g} nm focus target, iterations {args.skip + 1}-{args.iterations}")
    for r in results:
        print(
            f"S/N {r['snr']:<6g} {'held   ' if r['held'] else 'ignored'} "
            f"to target {r['residual_to_target_nm']:6.1f} nm "
            f"({r['first_half_nm']:.1f} / {r['second_half_nm']:.1f}, "
            f"slope {r['slope_nm_per_1000']:+.1f}/1000)  focus {r['focus_nm']:6.1f} nm "
            f"(spread {r['focus_spread_nm']:.1f})  Strehl {r['strehl']:.3f}"
        )


if __name__ == "__main__":
    main()
