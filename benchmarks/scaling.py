"""How the step time of each engine grows with the field of view, the pupil grid and the modes.

Usage: python benchmarks/scaling.py [--repeats N] [--axis NAME ...] [--json]

One axis varies at a time around the DTTS case of benchmarks/step.py (VLT pupil, 32x32 frame
at 3.5 px per lambda/D, 40 px pupil grid, PTT + 50 Zernike, adaptive filter); the sampling
stays fixed. The modes axis runs on a 128 px pupil grid (MODES_PUPIL_PX): 1000 Zernikes
reach radial order 44, more distinct modes than a 40 px VLT pupil (1292 pixels) can hold
(docs/performance.md, "Step scaling"). Each engine is built once per point (the 1000-mode
basis takes seconds) and only its steps are timed, both engines interleaved in rounds so
that they see the same machine load. The growth law of an axis is the log-log slope of the median
step time against it. With --cpu-time each step is timed by its thread's CPU time instead of the
wall clock: on a shared host a step longer than the scheduler's time slice is often preempted,
and its wall time then measures the other jobs (the clock costs ~1 us a reading there).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from step import inputs, machine, time_steps

from ffloop.ff.engine import FFGeometry, FFSettings
from ffloop.ff.engines import ALGORITHMS, build_engine

ENGINE_LABELS = {"ff": "F&F", "ff-gs": "FF-GS"}
DTTS = {"fov_px": 32, "n_pupil_px": 40, "n_zernike": 50}
SAMPLING = 3.5
MODES_PUPIL_PX = 128
AXES = {"fov_px": (32, 64, 100, 128), "n_pupil_px": (40, 64, 128), "n_zernike": (50, 200, 1000)}
# What grows along each axis, to read the fitted exponent against.
GROWS = {
    "fov_px": "focal pixels ~ fov^2, transforms ~ fov x pupil^2 + fov^2 x pupil",
    "n_pupil_px": "pupil pixels ~ pupil^2, transforms ~ fov x pupil^2",
    "n_zernike": "projection and synthesis ~ modes x pupil pixels",
}
ROUNDS = 4


def point(
    fov_px: int,
    n_pupil_px: int,
    n_zernike: int,
    repeats: int,
    engines: tuple[str, ...] = ALGORITHMS,
    clock=time.perf_counter_ns,
) -> dict:
    """Median step time (us) of each engine at one geometry; each built once, steps timed
    by ``clock`` (ns)."""
    case = {"pupil": "vlt", "fov_px": fov_px, "sampling": SAMPLING}
    pupil, frames, commands = inputs(case, n_pupil_px=n_pupil_px)
    geometry = FFGeometry(
        pupil=pupil,
        fov_px=fov_px,
        sampling_px_per_lod=SAMPLING,
        basis="ptt+zernike",
        n_zernike=n_zernike,
    )
    built, build_s = {}, {}
    for name in engines:
        t0 = time.perf_counter()
        built[name] = build_engine(name, geometry, FFSettings())
        build_s[name] = time.perf_counter() - t0
    chunks: dict[str, list[np.ndarray]] = {name: [] for name in engines}
    load_before = os.getloadavg()[0]
    for _ in range(ROUNDS):
        for name, engine in built.items():
            chunks[name].append(
                time_steps(engine.step, frames, commands, max(repeats // ROUNDS, 1), clock)
            )
    out = {}
    for name, engine in built.items():
        t = np.concatenate(chunks[name])
        basis = engine.basis
        out[name] = {
            "median_us": float(np.median(t)),
            "p90_us": float(np.percentile(t, 90)),
            "runs": t.size,
            "build_s": build_s[name],
            "n_modes": 0 if basis is None else int(basis.shape[0]),
        }
    return {
        "fov_px": fov_px,
        "n_pupil_px": n_pupil_px,
        "n_zernike": n_zernike,
        "load_1min": [load_before, os.getloadavg()[0]],
        "engines": out,
    }


def growth_exponent(xs, times_us) -> float:
    """Log-log slope of the step time against the axis: t ~ x^slope."""
    return float(np.polyfit(np.log(xs), np.log(times_us), 1)[0])


def scaling(
    repeats: int,
    axes: dict[str, tuple[int, ...]] | None = None,
    base: dict[str, int] | None = None,
    modes_pupil_px: int = MODES_PUPIL_PX,
    engines: tuple[str, ...] = ALGORITHMS,
    clock=time.perf_counter_ns,
) -> dict:
    """Every point of every axis, and each engine's growth exponent along each axis.

    ``base`` is the point the axes vary around (default the DTTS case); the modes axis runs
    on a ``modes_pupil_px`` grid.
    """
    axes = AXES if axes is None else axes
    base = DTTS if base is None else base
    results: dict = {
        "machine": machine(),
        "base": base,
        "sampling": SAMPLING,
        "modes_pupil_px": modes_pupil_px,
        "axes": {},
    }
    measured: dict[tuple[int, int, int], dict] = {}
    for axis, values in axes.items():
        around = {**base, "n_pupil_px": modes_pupil_px} if axis == "n_zernike" else base
        points = []
        for v in values:
            at = {**around, axis: v}
            key = (at["fov_px"], at["n_pupil_px"], at["n_zernike"])
            if key not in measured:  # the axes share their base: measured once
                measured[key] = point(**at, repeats=repeats, engines=engines, clock=clock)
            points.append(measured[key])
        exponents = {}
        for name in engines:
            # The modes axis is read against the modes kept (PTT and Zernike overlap).
            xs = [p["engines"][name]["n_modes"] if axis == "n_zernike" else p[axis] for p in points]
            exponents[name] = growth_exponent(xs, [p["engines"][name]["median_us"] for p in points])
        results["axes"][axis] = {"points": points, "exponents": exponents}
    return results


def main() -> None:
    # One BLAS thread: on two shared cores, threaded small products only contend.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="steps timed per point")
    parser.add_argument(
        "--axis",
        action="append",
        choices=list(AXES),
        help="run only this axis (repeatable; default: all)",
    )
    parser.add_argument(
        "--cpu-time", action="store_true", help="time the thread's CPU time, not the wall clock"
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    axes = {a: AXES[a] for a in args.axis} if args.axis else AXES
    clock = time.thread_time_ns if args.cpu_time else time.perf_counter_ns
    res = scaling(args.repeats, axes, clock=clock)
    res["clock"] = "thread CPU time" if args.cpu_time else "wall clock"
    if args.json:
        print(json.dumps(res, indent=2))
        return
    m = res["machine"]
    print(
        f"machine: {m['cpu']}, {m['cores']} cores; numpy {m['numpy']}, numba {m['numba']}; "
        f"base {res['base']}, sampling {res['sampling']} px per lambda/D, modes axis on a "
        f"{res['modes_pupil_px']} px pupil grid; {res['clock']}"
    )
    for axis, a in res["axes"].items():
        print(f"\n{axis}:")
        for p in a["points"]:
            cells = "   ".join(
                f"{ENGINE_LABELS.get(n, n)} {r['median_us']:8.1f} us (p90 {r['p90_us']:.0f}, "
                f"{r['n_modes']} modes, built in {r['build_s']:.1f} s)"
                for n, r in p["engines"].items()
            )
            print(
                f"  fov {p['fov_px']:3d}  pupil {p['n_pupil_px']:3d}  zernike {p['n_zernike']:4d}"
                f"   {cells}   load {p['load_1min'][0]:.1f}-{p['load_1min'][1]:.1f}"
            )
        for name, slope in a["exponents"].items():
            x = "modes" if axis == "n_zernike" else axis.removesuffix("_px").removeprefix("n_")
            print(f"  {ENGINE_LABELS.get(name, name)} ~ {x}^{slope:.2f}: {GROWS[axis]}")


if __name__ == "__main__":
    main()
