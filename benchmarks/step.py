"""Time one F&F step: the engine (MFT, fused kernels) against the plain numpy.fft step.

Usage: python benchmarks/step.py [--repeats N] [--case NAME ...] [--json]

Cases: DTTS (VLT pupil, 32x32 at 3.5 px per lambda/D, segmented PTT + 50 Zernike,
adaptive filter) and MITHIC (clear pupil, 100x100 at 3.3 px per lambda/D). All three
implementations run in this process on the same inputs; figures are medians. The case
dtts-ffgs times FF-GS (ffloop.ff.ffgs) on the DTTS case beside the F&F engine.
"""

from __future__ import annotations

import os

# Before numpy loads: one BLAS thread in every BLAS library. threadpool_limits in main() only
# reaches the libraries loaded by then, and numba's products load SciPy's at their first call:
# it ran with two threads until FF-GS's kernels imported it earlier (docs/performance.md).
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import json
import platform
import time

import numpy as np

from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.ffgs import FFGS, GSSettings
from ffloop.ff.reference import FftwReferenceFF, ReferenceFF
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.pupils import clear_pupil, vlt_pupil

CASES = {
    "dtts": {"pupil": "vlt", "fov_px": 32, "sampling": 3.5},
    "mithic": {"pupil": "clear", "fov_px": 100, "sampling": 3.3},
    # FF-GS on the DTTS case, against the F&F engine timed beside it
    "dtts-ffgs": {"pupil": "vlt", "fov_px": 32, "sampling": 3.5, "algorithm": "ff-gs"},
}
FFGS_ITERATIONS = (2, 1)  # the default, and the fewest that still retrieves
N_PUPIL_PX = 40


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass  # not Linux, or no model line: platform's name will do
    import numba
    import pyfftw
    import scipy

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "pyfftw": pyfftw.__version__,
    }


def inputs(case: dict, n_frames: int = 16, seed: int = 0, n_pupil_px: int = N_PUPIL_PX):
    n = n_pupil_px
    pupil = vlt_pupil(n) if case["pupil"] == "vlt" else clear_pupil(n)
    w = mft_matrix(n, case["fov_px"], case["sampling"])
    rng = np.random.default_rng(seed)
    frames, commands = [], []
    for _ in range(n_frames):
        phase = rng.standard_normal((n, n)) * 0.1
        img = np.abs(w @ (pupil * np.exp(1j * phase)) @ w.T) ** 2 * 1e4
        frames.append(img + rng.normal(0, 1, img.shape))
        commands.append(rng.standard_normal((n, n)) * 0.01)
    return pupil, frames, commands


def time_steps(step, frames, commands, repeats: int, clock=time.perf_counter_ns) -> np.ndarray:
    """Each step's time (us) by ``clock`` (ns): the wall clock, or the thread's CPU time."""
    step(frames[0], commands[0])  # first iteration (no diversity) and compilation
    out = np.empty(repeats)
    for i in range(repeats):
        k = i % len(frames)
        t0 = clock()
        step(frames[k], commands[k])
        out[i] = clock() - t0
    return out / 1e3


def stage_times(engine: FastAndFurious, frames, commands, repeats: int) -> dict:
    """Median time of each stage kernel of the engine's step, called one by one from Python.

    The step runs them all in one compiled call (modal_kernels.step_modal), so each figure here
    also carries one kernel dispatch (a cost per call and per argument) that the step pays
    once in all.
    """
    from math import log

    from ffloop.ff import kernels, modal_kernels

    e = engine
    e.step(frames[0], commands[0])
    e.step(frames[1], commands[1])
    f = e.filter
    applied = commands[1].ravel()
    inv_scale = 1.0 / e._image_scale
    cells = e._cell_place.size > 0

    def project(k: int) -> None:
        x, n_v = e._folded, e._folded.size - e._n_pairs
        if cells:
            modal_kernels.quadrant_transforms(e._inv, e._iwork, e._pquad)
            x = e._pquad.ravel()
            n_v = x.size // 2
        modal_kernels.modal_correction(
            x,
            n_v,
            e._proj_v,
            e._proj_y,
            e._lift,
            e._synth_e,
            e._synth_o,
            e._synth_cols,
            e._fwork,
            e.coefficients,
            e._correction,
        )

    # The pupil-plane step (a field wider than the pupil grid) writes the cells' parity
    # blocks from its cell layout; the focal one writes the folded fields.
    fields_kernel, tables, fields_out = (
        (kernels.fields_cells, (e._cell_src, e._cell_const), e._iwork[: 4 * e._quad[0].size])
        if cells
        else (kernels.fields, (e._slot_idx, e._slot_const), e._folded)
    )

    def fields(k: int) -> None:
        fields_kernel(
            frames[k].ravel(),
            inv_scale,
            f.table,
            *tables,
            e._core,
            e._core_ref,
            e._core_norm,
            e._quad,
            True,
            e._pstate,
            e._swork,
            fields_out,
        )

    stages = {
        # The flux and the noise; the fields normalise the pixels as they read them.
        "normalise + noise": lambda k: kernels.flux_noise(
            frames[k].ravel(), e.a2_sum, e._corner_src
        ),
        # r_c moves with the flux from frame to frame: the sigmoid table is recomputed
        # whenever its 0.05 px step changes, as in the loop.
        "filter cut-off + window": lambda k: kernels.window_table(
            kernels.cutoff_radius(
                log(2.5 * e.last_noise_sigma / (1e3 + k)),
                f.peak_radii_px,
                f.log_heights,
                f.max_rc_px,
            ),
            1.0,
            0.05,
            f.max_rc_px,
            f.radii_px,
            f.table,
            f.table_key,
        ),
        "diversity MFT": lambda k: kernels.diversity_transform_t(
            applied, e._applied_prev_flat, e._pupil_flat, e._fwd_t, e._dwork, e._quad
        ),
        "fields (Eqs. 4-8)": fields,
        # In the pupil plane it includes the fields' inverse transform.
        "projection + synthesis": project,
        # From the controller's own last command: the loop's steady state.
        "integrate": lambda k: modal_kernels.integrate(
            applied, e._correction, 1.0, 0.0, False, e._command_flat, e._applied_prev_flat
        ),
    }
    out = {}
    for name, fn in stages.items():
        t = np.empty(repeats)
        for i in range(repeats):
            k = i % len(frames)
            t0 = time.perf_counter_ns()
            fn(k)
            t[i] = time.perf_counter_ns() - t0
        out[name] = float(np.median(t) / 1e3)
    return out


def run(repeats: int, names: list[str] | None = None) -> dict:
    results = {"machine": machine(), "cases": {}}
    for name, case in CASES.items():
        if names and name not in names:
            continue
        pupil, frames, commands = inputs(case)
        geometry = FFGeometry(
            pupil=pupil,
            fov_px=case["fov_px"],
            sampling_px_per_lod=case["sampling"],
            basis="ptt+zernike",
        )
        if case.get("algorithm") == "ff-gs":
            results["cases"][name] = ffgs_case(case, geometry, frames, commands, repeats)
            continue
        impls = {
            "engine (MFT, numba)": FastAndFurious(geometry, FFSettings()),
            "padded FFT, pyFFTW": FftwReferenceFF(geometry, FFSettings()),
            "padded FFT, numpy.fft (baseline)": ReferenceFF(geometry, FFSettings()),
        }
        rows = {}
        for label, impl in impls.items():
            n = repeats if "engine" in label else max(repeats // 10, 200)
            t = time_steps(impl.step, frames, commands, n)
            rows[label] = {
                "median_us": float(np.median(t)),
                "p90_us": float(np.percentile(t, 90)),
                "runs": n,
            }
        stages = stage_times(
            FastAndFurious(geometry, FFSettings()), frames, commands, max(repeats // 4, 500)
        )
        base = rows["padded FFT, numpy.fft (baseline)"]["median_us"]
        for r in rows.values():
            r["speedup_vs_numpy"] = base / r["median_us"]
        results["cases"][name] = {
            **case,
            "n_pupil_px": N_PUPIL_PX,
            "results": rows,
            "engine_stages_us": stages,
            "fastest": min(rows, key=lambda k: rows[k]["median_us"]),
        }
    return results


def ffgs_case(case: dict, geometry: FFGeometry, frames, commands, repeats: int) -> dict:
    """FF-GS's step beside F&F's, interleaved so both see the same machine load."""
    impls = {"F&F engine (baseline)": FastAndFurious(geometry, FFSettings())}
    for n_gs in FFGS_ITERATIONS:
        impls[f"FF-GS, {n_gs} GS iteration(s)"] = FFGS(
            geometry, FFSettings(), GSSettings(n_gs_iterations=n_gs)
        )
    times: dict[str, list[np.ndarray]] = {label: [] for label in impls}
    for _ in range(4):
        for label, impl in impls.items():
            times[label].append(time_steps(impl.step, frames, commands, max(repeats // 8, 200)))
    rows = {}
    for label, chunks in times.items():
        t = np.concatenate(chunks)
        rows[label] = {
            "median_us": float(np.median(t)),
            "p90_us": float(np.percentile(t, 90)),
            "runs": t.size,
        }
    base = rows["F&F engine (baseline)"]["median_us"]
    for r in rows.values():
        r["times_ff"] = r["median_us"] / base
    return {
        **case,
        "n_pupil_px": N_PUPIL_PX,
        "results": rows,
        "engine_stages_us": {},
        "fastest": min(rows, key=lambda k: rows[k]["median_us"]),
    }


def main() -> None:
    # One BLAS thread: on two shared cores, threaded small products only contend.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20000)
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--case",
        action="append",
        choices=list(CASES),
        help="run only this case (repeatable; default: all)",
    )
    args = parser.parse_args()
    res = run(args.repeats, args.case)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    m = res["machine"]
    print(
        f"machine: {m['cpu']}, {m['cores']} cores; python {m['python']}, numpy {m['numpy']}, "
        f"scipy {m['scipy']}, numba {m['numba']}, pyfftw {m['pyfftw']}"
    )
    for name, c in res["cases"].items():
        print(
            f"\n{name}: {c['pupil']} pupil, {c['fov_px']}x{c['fov_px']} px at {c['sampling']} px "
            f"per lambda/D, F&F pupil {c['n_pupil_px']} px, PTT + 50 Zernike, adaptive filter"
        )
        for label, r in c["results"].items():
            ratio = (
                f"x{r['speedup_vs_numpy']:5.1f} vs numpy"
                if "speedup_vs_numpy" in r
                else f"{r['times_ff']:5.1f} x F&F"
            )
            print(
                f"  {label:34s} median {r['median_us']:8.1f} us   p90 {r['p90_us']:8.1f} us   "
                f"{ratio}   ({r['runs']} runs)"
            )
        print(f"  fastest: {c['fastest']}")
        if c["engine_stages_us"]:
            print(
                "  engine stages (median us): "
                + ", ".join(f"{k} {v:.1f}" for k, v in c["engine_stages_us"].items())
            )


if __name__ == "__main__":
    main()
