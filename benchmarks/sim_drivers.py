"""Time the simulated drivers' per-frame and per-command work, each against its plain path.

Usage: python benchmarks/sim_drivers.py [--config configs/sphere-dtts-sim.toml] [--repeats N]
[--node-seconds S] [--json]

* ``sim-saxo`` apply: the precomputed phase -> actuators matrix (what ``apply`` does) against
  the slope-by-slope model (float32 slopes, then the Cholesky solve of SAXO's equilibrium);
* image formation of one changed wavefront: the float32 MFT against the same in float64;
* one camera frame of an unchanged bench (``expose``: cached intensity, noise chain) and the
  noise chain alone, compiled against the numpy steps it replaced;
* the bench truth (true Strehl and RMS): the state copied under the bench's lock, and the
  computation done outside it;
* with ``--node-seconds S``: the camera node itself on the simulated camera at
  ``--node-rate-hz`` (default 2000) for S seconds, publishing over ipc:// to a subscriber in
  another process: its loop thread's CPU per frame (``/proc/.../schedstat``; Linux), the
  figure that decides whether a 2 kHz camera keeps up. Sleeps and cold caches included.

Medians over ``--repeats`` calls, in this process, on one BLAS thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np

from ffloop.config import load_config
from ffloop.drivers.factory import build_actuator, build_camera, simulated_bench

ROOT = Path(__file__).resolve().parents[1]
# A subscriber process that receives and drops every frame (a worker stand-in).
DRAIN_SCRIPT = """import sys, zmq
s = zmq.Context().socket(zmq.SUB)
s.setsockopt(zmq.SUBSCRIBE, b"")
s.connect(sys.argv[1])
while True:
    s.recv_multipart()
"""


def median_us(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t)
    return float(np.median(times)) / 1e3


def numpy_readout(det, expected_e: np.ndarray) -> np.ndarray:
    """The detector noise chain as numpy steps (the code the compiled pass replaced)."""
    e = np.maximum(expected_e + det.dark_mean_e, 0.0)
    e = det.rng.poisson(e).astype(float)
    if det.full_well_e is not None:
        int((e >= det.full_well_e).sum())
        np.minimum(e, det.full_well_e, out=e)
    if det.read_noise_e > 0:
        e += det.rng.standard_normal(e.shape) * det.read_noise_e
    raw = e * (1.0 / det.gain_e_per_adu) + det.bias_adu
    if det.adc_bits is not None:
        np.rint(raw, out=raw)
        int((raw >= det.adc_max_adu).sum())
        np.clip(raw, 0.0, det.adc_max_adu, out=raw)
    return (raw - det.bias_adu) * det.gain_e_per_adu - det.dark_mean_e


def run(config: Path, repeats: int) -> dict[str, dict[str, float]]:
    cfg = load_config(config, ["actuator.settle_time_s=0"])
    sim = simulated_bench(cfg)
    camera, actuator = build_camera(cfg, sim), build_actuator(cfg, sim)
    actuator.open()
    bench = sim.bench
    rng = np.random.default_rng(0)
    n = cfg.ff.pupil_px
    command = 0.1 * rng.standard_normal((n, n))
    out: dict[str, dict[str, float]] = {}

    loop, scale = actuator.loop, actuator.model.pixel_scale_arcsec_per_px
    slopes = actuator.model.slopes(command).astype(np.float32)
    fast = median_us(lambda: loop.command_equilibrium(command), repeats)
    slow = median_us(lambda: loop.equilibrium(slopes * scale), repeats)
    out["saxo_phase_to_actuators"] = {"fast_us": fast, "plain_us": slow}
    out["saxo_apply"] = {"fast_us": median_us(lambda: actuator.apply(command, 1), repeats)}

    phase = bench._exposure_phase(include_halo=False).copy()

    def changed_wavefront() -> None:
        bench._cached_phase = None
        bench._native_intensity(phase)

    f32 = median_us(changed_wavefront, repeats)
    # the same image formation in float64 (the former buffers and matrices)
    bench._channels = [
        (m.astype(complex), t.astype(complex), s, w) for m, t, s, w in bench._channels
    ]
    nf, npx = bench._half.shape
    bench._scaled, bench._field = np.empty((npx, npx)), np.empty((npx, npx), complex)
    bench._half, bench._focal = np.empty((nf, npx), complex), np.empty((nf, nf), complex)
    bench._sq, bench._amplitude32 = np.empty((nf, nf)), bench._amplitude
    f64 = median_us(changed_wavefront, repeats)
    out["image_of_a_changed_wavefront"] = {"fast_us": f32, "plain_us": f64}

    frame = np.empty(camera.shape, camera.dtype)
    bench._cached_phase = None
    bench.expose(frame)
    out["camera_frame_unchanged_bench"] = {
        "fast_us": median_us(lambda: bench.expose(frame), repeats)
    }
    det, expected = bench.detector, bench._expected
    out["detector_noise_chain"] = {
        "fast_us": median_us(lambda: det.readout(expected), repeats),
        "plain_us": median_us(lambda: numpy_readout(det, expected), repeats),
    }

    def truth_state() -> object:
        bench._truth_cache = None  # a changed bench: the state is copied
        return bench.truth_state()

    out["bench_truth_under_lock"] = {"fast_us": median_us(truth_state, repeats)}
    out["bench_truth_computation"] = {
        "fast_us": median_us(lambda: truth_state().strehl_and_rms_nm(), max(repeats // 10, 5))
    }
    actuator.close()
    return out


def camera_node_cpu(config: Path, rate_hz: float, seconds: float) -> dict[str, float]:
    """The camera node's loop-thread CPU per frame on the simulated camera (see the module
    docstring), with its frames drained by a subscriber process."""
    import zmq

    from ffloop.daemon.camera import CameraNode

    cfg = load_config(config, [f"camera.frame_rate_hz={rate_hz}"])
    sim = simulated_bench(cfg)
    camera = build_camera(cfg, sim)
    camera.open()
    tmp = tempfile.TemporaryDirectory(prefix="ffsim-")
    endpoint = f"ipc://{tmp.name}/frames"
    drain = subprocess.Popen([sys.executable, "-c", DRAIN_SCRIPT, endpoint])
    ctx = zmq.Context()
    node = CameraNode(
        ctx, camera, publish=endpoint, frame_rate_hz=rate_hz, bench=sim, summary_interval_s=1e9
    )
    node.start()
    try:
        assert node._thread is not None
        schedstat = Path(f"/proc/self/task/{node._thread.native_id}/schedstat")

        def sample() -> tuple[int, int, int]:
            cpu_ns = int(schedstat.read_text().split()[0])
            return cpu_ns, node.frames_published, node.frames_missed

        time.sleep(1.0)  # connected, warm
        cpu0, frames0, missed0 = sample()
        time.sleep(seconds)
        cpu1, frames1, missed1 = sample()
    finally:
        node.stop()
        drain.kill()
        drain.wait()
        ctx.destroy(linger=0)
        camera.close()
        tmp.cleanup()
    frames = max(frames1 - frames0, 1)
    return {
        "fast_us": (cpu1 - cpu0) / frames / 1e3,
        "core_percent": 100.0 * (cpu1 - cpu0) / (seconds * 1e9),
        "frames": float(frames),
        "missed": float(missed1 - missed0),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "sphere-dtts-sim.toml")
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--node-seconds", type=float, default=0.0)
    p.add_argument("--node-rate-hz", type=float, default=2000.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    res = run(args.config, args.repeats)
    if args.node_seconds > 0:
        res["camera_node_cpu_per_frame"] = camera_node_cpu(
            args.config, args.node_rate_hz, args.node_seconds
        )
    if args.json:
        json.dump({"config": str(args.config), "results": res}, sys.stdout, indent=2)
        print()
        return 0
    print(f"config: {args.config}; medians of {args.repeats} calls, us")
    for name, r in res.items():
        line = f"  {name:<32s} {r['fast_us']:9.1f}"
        if "plain_us" in r:
            line += f"   plain {r['plain_us']:9.1f}   x{r['plain_us'] / r['fast_us']:.1f}"
        if "core_percent" in r:
            line += (
                f"   {r['core_percent']:.1f} % of a core, {r['frames']:.0f} frames,"
                f" {r['missed']:.0f} missed"
            )
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
