"""The compiled command checks and limits against the numpy they replace."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import scipy.sparse as sp

from ffloop.drivers._limits import clip_step, copy_finite_peak, limited_product


def test_copy_finite_peak_counts_every_nan_and_inf_and_peaks_on_the_rest() -> None:
    src = np.array([0.5, -3.0, np.nan, np.inf, -np.inf, 2.0])
    dst = np.zeros_like(src)
    bad, peak = copy_finite_peak(src, dst)
    assert (bad, peak) == (3, 3.0)
    np.testing.assert_array_equal(dst, src)  # NaN == NaN for assert_array_equal


def test_clip_step_matches_the_numpy_limit_and_stays_inside_the_stroke() -> None:
    rng = np.random.default_rng(1)
    stroke, max_step = 1.0, 0.1
    current = rng.uniform(-1.0, 1.0, 500)
    current[:3] = [1.0 + 1e-9, -1.0 - 1e-9, 0.0]  # a quantisation step outside the stroke
    command = np.clip(current + rng.normal(0.0, 0.3, 500), -stroke, stroke)
    expected = np.clip(current + np.clip(command - current, -max_step, max_step), -stroke, stroke)
    step_before = np.abs(command - current).max()

    refused = command.copy()
    assert clip_step(refused, current, stroke, max_step, False) == (step_before, False)
    np.testing.assert_array_equal(refused, command)  # refusing changes nothing

    step, clipped = clip_step(command, current, stroke, max_step, True)
    assert (step, clipped) == (step_before, True)
    np.testing.assert_array_equal(command, expected)
    assert np.abs(command).max() <= stroke

    small = current + 0.5 * max_step
    assert clip_step(small.copy(), current, stroke, max_step, True)[1] is False


def test_limited_product_is_the_scaled_sparse_product_clipped_or_left_alone() -> None:
    rng = np.random.default_rng(2)
    a = sp.random(300, 400, density=0.02, random_state=3, format="csr")
    x = rng.normal(size=400)
    exact = 2.5 * (a @ x)
    limit = 0.5 * np.abs(exact).max()
    out = np.zeros(300, dtype=np.float32)
    peak = limited_product(a.indptr, a.indices, a.data, 2.5, x, np.inf, False, out)
    assert np.isclose(peak, np.abs(exact).max(), rtol=1e-14, atol=0.0)
    np.testing.assert_allclose(out, exact.astype(np.float32), rtol=1e-6)
    limited_product(a.indptr, a.indices, a.data, 2.5, x, limit, True, out)
    np.testing.assert_allclose(out, np.clip(exact, -limit, limit).astype(np.float32), rtol=1e-6)
    kept = np.full(300, 9.0, dtype=np.float32)
    assert limited_product(a.indptr, a.indices, a.data, 2.5, x, limit, False, kept) > limit
    assert np.all(kept == 9.0)


def test_after_open_no_command_compiles_anything() -> None:
    # A fresh interpreter: in this one other tests may have compiled the kernels already.
    script = textwrap.dedent(
        """
        import numpy as np
        from ffloop.drivers import _limits
        from ffloop.drivers.actuator import Actuator, Conversion

        class Plain(Actuator):
            def _open_hw(self): pass
            def _close_hw(self): pass
            def _apply_hw(self, device_command, command_id): pass

        kernels = (_limits.copy_finite_peak, _limits.clip_step, _limits.limited_product)
        actuator = Plain(n_pupil=8, stroke_rad=10.0)
        actuator.open()
        compiled = [len(k.signatures) for k in kernels]
        decoded = np.full((8, 8), 0.1)
        decoded.flags.writeable = False  # as bus.decode hands it over
        actuator.apply(decoded, 1)
        actuator.apply(np.full((8, 8), 0.2), 2)
        actuator.apply(np.full((8, 8), 0.3, dtype=np.float32), 3)
        assert [len(k.signatures) for k in kernels] == compiled, compiled
        print("ok")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], check=False, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr


def test_the_kernels_keep_the_gil() -> None:
    # Released, the GIL would go to the camera thread of the actuator's process for up to a
    # frame's Python work in the middle of a command. Another thread's counter must not move
    # while a (long) kernel runs; with the GIL released it runs along.
    n = 2_000_000
    src, dst = np.full(n, 0.5), np.empty(n)
    indptr = np.arange(n + 1, dtype=np.int32)
    indices = np.zeros(n, dtype=np.int32)
    data, x, out = np.ones(n), np.ones(1), np.empty(n, dtype=np.float32)
    calls = {
        "copy_finite_peak": lambda: copy_finite_peak(src, dst),
        "clip_step": lambda: clip_step(dst, src, 1.0, 0.1, True),
        "limited_product": lambda: limited_product(indptr, indices, data, 1.0, x, 2.0, True, out),
    }
    for call in calls.values():
        call()  # compiled or loaded outside the measured window
    count = [0]
    stop = threading.Event()

    def counter() -> None:
        while not stop.is_set():
            count[0] += 1

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1.0)  # no forced switch during a kernel of a few ms
    thread = threading.Thread(target=counter, daemon=True)
    try:
        thread.start()
        while count[0] == 0:
            time.sleep(0.001)
        moved = {}
        for name, call in calls.items():
            before = count[0]
            call()
            moved[name] = count[0] - before
    finally:
        stop.set()
        sys.setswitchinterval(interval)
        thread.join()
    assert moved == dict.fromkeys(calls, 0)
