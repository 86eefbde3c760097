"""Compiled per-command checks and limits of the actuator drivers (numba).

A command comes once per settling time in the closed loop, and code that runs that rarely
runs cold: the handful of numpy calls that checked and limited a command, and scipy's sparse
product for the SAXO slopes, were many times slower than back to back. One compiled pass
each touches far less code (``docs/performance.md``, third pass). Arrays are flat, C-contiguous
float64 (float32 for the SAXO offsets); the callers reshape and raise.

The kernels keep the GIL. They take microseconds, and the actuator shares its process with
the camera node (the simulated bench is theirs): a release hands the GIL to the camera
thread for its frame's Python work, and the apply to acceptance took longer released than
held (``docs/performance.md``, figures moved from the code).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def copy_finite_peak(src: np.ndarray, dst: np.ndarray) -> tuple[int, float]:
    """dst = src; returns (number of NaN/inf values, max |finite value|)."""
    n_bad = 0
    peak = 0.0
    for k in range(src.size):
        x = src[k]
        dst[k] = x
        if np.isfinite(x):
            a = abs(x)
            peak = max(peak, a)
        else:
            n_bad += 1
    return n_bad, peak


@njit(cache=True)
def clip_step(
    command: np.ndarray, current: np.ndarray, stroke: float, max_step: float, clip: bool
) -> tuple[float, bool]:
    """The largest |command - current|; above ``max_step`` with ``clip``, command becomes
    current + the clipped difference, kept inside +-stroke (current may sit a quantisation
    step outside it). Returns (step before clipping, whether it clipped)."""
    step = 0.0
    for k in range(command.size):
        d = abs(command[k] - current[k])
        step = max(step, d)
    if step <= max_step or not clip:
        return step, False
    for k in range(command.size):
        c = current[k]
        x = min(max(command[k] - c, -max_step), max_step) + c
        command[k] = min(max(x, -stroke), stroke)
    return step, True


@njit(cache=True)
def limited_product(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    scale: float,
    x: np.ndarray,
    limit: float,
    clip: bool,
    out: np.ndarray,
) -> float:
    """out = clip(scale * (A @ x), +-limit) for the CSR matrix A, rounded to ``out``'s type;
    returns max |scale * (A @ x)| before clipping. Above ``limit`` without ``clip``, ``out``
    is left as it was (the caller refuses the command)."""
    rows = indptr.size - 1
    work = np.empty(rows)
    peak = 0.0
    for i in range(rows):
        s = 0.0
        for j in range(indptr[i], indptr[i + 1]):
            s += data[j] * x[indices[j]]
        s *= scale
        work[i] = s
        a = abs(s)
        peak = max(peak, a)
    if peak > limit and not clip:
        return peak
    for i in range(rows):
        out[i] = min(max(work[i], -limit), limit)
    return peak


def warm_up() -> None:
    """Compile (or load from numba's cache) each kernel for the arrays it will get, so that
    the first command costs what every command costs: commands decoded off the bus are
    read-only, those handed in by a caller writable, and each is its own compilation."""
    writable = np.zeros(4)
    readonly = np.zeros(4)
    readonly.flags.writeable = False
    for src in (writable, readonly):
        copy_finite_peak(src, np.empty(4))
        clip_step(np.zeros(4), src, 1.0, 1.0, True)
    indptr, indices = np.zeros(2, dtype=np.int32), np.zeros(0, dtype=np.int32)
    limited_product(indptr, indices, np.zeros(0), 1.0, writable, 1.0, True, np.empty(1, np.float32))
