"""Routes tried against SPHERE's S/N-50 floor (issue 14; docs/robustness.md, "SPHERE at S/N 50").

Usage: python benchmarks/sphere_routes.py ROUTE [--case all] [--seeds 0,1,2,4]
           [--iterations 600] [--jobs 2]

Each run is a robustness case (``benchmarks/robustness.py``) with one route: per seed, the
fraction of the fitting limit held over the last 100 iterations and over iterations 101 to
the end. The routes are experiments, not loop parameters: the modal ones wrap the engine
(:class:`ModalLaw`, built through ``ffloop.ff.configure.engine_factory``); ``even-clip``
swaps F&F's even-size kernel for ``sqrt(max(x, 0))`` and so compiles the step afresh in a
numba cache of its own (set here, before numba loads).
"""

from __future__ import annotations

import os
import sys
import tempfile

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
if "even-clip" in sys.argv[1:2]:  # the compiled callers bind the kernel they were built with
    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="ffloop-even-clip-")

import argparse
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness

import ffloop.ff.configure as configure
import ffloop.simulate as simulate
from ffloop.config import Config, load_config
from ffloop.ff.engine import FastAndFurious
from ffloop.ff.probe import smoothed_modes
from ffloop.ff.slow_stack import mode_response
from ffloop.ff.tiptilt import modal_tip_tilt
from ffloop.ff.wrapper import EngineWrapper

NO_SLOW_STACK = ("ff.slow_stack_frames=0",)
WEAK_RESPONSE = 0.1  # a mode F&F sees less than this per step at S/N 50 (mode_split response)


class ModalLaw(EngineWrapper):
    """An F&F engine whose integrator has a gain multiplier and a leak per mode.

    The wrapped engine steps as usual (``command = (1 - leak) command - gain * estimate``);
    this adds ``-gain * (m_i - 1) c_i`` and ``(leak - leak_i) u_i`` along each mode's smoothed
    map (c: the step's estimate, u: the last command in the smoothed modes) and hands the
    result back to the engine as the command it integrates from.
    """

    def __init__(self, engine: FastAndFurious, gain_mult: np.ndarray, leak: np.ndarray):
        self.engine = engine
        basis = engine.basis
        assert basis is not None
        n_modes, n = basis.shape[0], basis.shape[1]
        self.synth = smoothed_modes(engine).reshape(n_modes, -1)
        self.free_q, _ = modal_tip_tilt(basis, engine.pupil, self.synth)
        self.to_modes = np.linalg.pinv(self.synth.T)
        self.gain_mult, self.leak = gain_mult, leak
        self._base: np.ndarray | None = None
        self._out = np.zeros((n, n))

    def reset(self) -> None:
        self._base = None
        self.engine.reset()

    def resync(self, command_rad: np.ndarray | None = None) -> None:
        self._base = None if command_rad is None else np.array(command_rad, dtype=float)
        self.engine.resync(command_rad)

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        e = self.engine
        s = e.settings
        base = np.array(applied_rad, dtype=float) if self._base is None else self._base
        out = e.step(image, applied_rad)
        extra = (self.gain_mult - 1.0) * e.coefficients.astype(float)
        if s.global_tip_tilt == "ignore":
            extra -= self.free_q.T @ (self.free_q @ extra)
        u = self.to_modes @ base.ravel()
        change = ((s.leak - self.leak) * u - s.gain * extra) @ self.synth
        self._out[:] = (out.ravel() + change).reshape(self._out.shape)
        e.resync(self._out)
        self._base = self._out.copy()
        return self._out


def parity_even(basis: np.ndarray) -> np.ndarray:
    flipped = basis[:, ::-1, ::-1]
    return np.array(
        [np.allclose(b, f, atol=1e-6 * abs(b).max()) for b, f in zip(basis, flipped, strict=True)]
    )


def modal(rule: Callable[[FastAndFurious], tuple[np.ndarray, np.ndarray]]) -> Callable[[], None]:
    """A route that wraps every engine the loop builds in :class:`ModalLaw` with ``rule``'s
    (gain multipliers, leaks)."""

    def install() -> None:
        plain = configure.engine_factory

        def factory(cfg: Config) -> Callable[..., Any]:
            build = plain(cfg)

            def wrapped(algorithm: str, geometry: Any, settings: Any) -> Any:
                engine = build(algorithm, geometry, settings)
                if not isinstance(engine, FastAndFurious):
                    raise ValueError("the modal routes wrap F&F (ff.algorithm = 'ff')")
                return ModalLaw(engine, *rule(engine))

            return wrapped

        configure.engine_factory = factory  # type: ignore[assignment]
        simulate.engine_factory = factory  # type: ignore[assignment]

    return install


def by_parity(even_mult: float, odd_mult: float) -> Callable[[], None]:
    def rule(e: FastAndFurious) -> tuple[np.ndarray, np.ndarray]:
        assert e.basis is not None
        even = parity_even(e.basis)
        return np.where(even, even_mult, odd_mult), np.full(even.size, e.settings.leak)

    return modal(rule)


def by_response(
    weak_leak: float | None,
    weak_gain: float,
    leak_floor: float | None,
    weak_below: float = WEAK_RESPONSE,
) -> Callable[[], None]:
    """Leak and gain from each mode's response at S/N 50: ``leak_floor`` scales each mode's
    leak by its response (relative to the best, at least the floor); ``weak_leak`` and
    ``weak_gain`` apply to the modes whose response is below ``weak_below``."""

    def rule(e: FastAndFurious) -> tuple[np.ndarray, np.ndarray]:
        response, _ = mode_response(e.geometry, e.settings, 50.0)
        response = np.clip(response, 0.0, None)
        weak = response < weak_below
        leak = np.full(response.size, e.settings.leak)
        if leak_floor is not None:
            leak *= np.clip(response / response.max(), leak_floor, 1.0)
        if weak_leak is not None:
            leak[weak] = weak_leak
        return np.where(weak, weak_gain, 1.0), leak

    return modal(rule)


def even_clip() -> None:
    """|v| = sqrt(max(x, 0)) instead of sqrt(|x|): a negative x (noise, or the noise's bias in
    y^2) gives no even field instead of a rectified one."""
    from numba import njit

    from ffloop.ff import kernels

    if not hasattr(kernels, "_signed_even_field"):
        raise SystemExit("even-clip: ffloop.ff.kernels has no _signed_even_field to replace")

    @njit(cache=True, nogil=True, error_model="numpy", inline="never")
    def signed(pe, y, vd, yd, a2, pe_prev, v_prev, s, v):  # type: ignore[no-untyped-def]
        for j in range(v.size):
            x = pe[j] - (s * a2[j] + y[j] * y[j])
            size = np.sqrt(x) if x > 0.0 else 0.0
            d = vd[j]
            num = (pe[j] - pe_prev[j] + d * d + yd[j] * yd[j] - 2.0 * y[j] * yd[j]) * d
            num = num if abs(d) > 1e-9 else v_prev[j] + d
            v[j] = size if num > 0.0 else (-size if num < 0.0 else 0.0)

    @njit(cache=True, nogil=True, error_model="numpy", inline="never")
    def first(pe, y, a, a2, s, v):  # type: ignore[no-untyped-def]
        for j in range(v.size):
            x = pe[j] - (s * a2[j] + y[j] * y[j])
            size = np.sqrt(x) if x > 0.0 else 0.0
            v[j] = size if a[j] > 0.0 else (-size if a[j] < 0.0 else 0.0)

    kernels._signed_even_field = signed
    kernels._signed_even_field_first = first


# route: (overrides, what to install before the runs)
ROUTES: dict[str, tuple[tuple[str, ...], Callable[[], None] | None]] = {
    "none": ((), None),
    "ff-gs": (('ff.algorithm="ff-gs"',), None),
    "even-gain-0.5": ((), by_parity(0.5, 1.0)),
    "odd-gain-0.5": ((), by_parity(1.0, 0.5)),
    "even-clip": ((), even_clip),
    "snr-threshold-1.5": (("ff.snr_threshold=1.5",), None),
    "leak-by-response": ((), by_response(None, 1.0, 0.2)),
    "weak-leak-0.05": ((), by_response(0.05, 1.0, None)),
    "weak-gain-0": ((), by_response(None, 0.0, None, weak_below=0.05)),
}


def run(case: str, seed: int, iterations: int, overrides: tuple[str, ...]) -> dict:
    c = robustness.CASES[robustness.CASE_NAMES.index(case)]
    # The routes change the fast loop, measured before the slow path (docs/robustness.md).
    sets = [*robustness.case_overrides(c, "sphere"), *NO_SLOW_STACK, f"bench.seed={seed}"]
    sets += overrides
    loop = simulate.ClosedLoop(load_config(robustness.CONFIGS["sphere"], sets), seed=seed)
    strehl = np.empty(iterations)
    for k in range(iterations):
        loop.step()
        strehl[k] = loop.bench.true_strehl()
    limit = loop.reach()["fitting_limit_strehl"]
    return {
        "seed": seed,
        "last100": float(strehl[-100:].mean() / limit),
        "from101": float(strehl[100:].mean() / limit),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("route", choices=ROUTES)
    parser.add_argument("--case", default="all", choices=robustness.CASE_NAMES)
    parser.add_argument("--seeds", default="0,1,2,4")
    parser.add_argument("--iterations", type=int, default=600)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    if args.iterations <= 100:
        parser.error("--iterations must be above 100")
    overrides, install = ROUTES[args.route]
    if install is not None:
        install()  # before the pool forks: its processes inherit it
    seeds = [int(s) for s in args.seeds.split(",")]
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run, args.case, s, args.iterations, overrides) for s in seeds]
        runs = [f.result() for f in futures]
    print(
        f"{args.route}, {args.case}, {args.iterations} iterations: of the fitting limit, "
        "last 100 (iterations 101 on)"
    )
    for r in runs:
        print(f"seed {r['seed']}: {r['last100']:.3f} ({r['from101']:.3f})")
    print(
        f"mean: {np.mean([r['last100'] for r in runs]):.3f} "
        f"({np.mean([r['from101'] for r in runs]):.3f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
