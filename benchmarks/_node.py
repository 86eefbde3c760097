"""``ffloop`` with OS thread names: ``python benchmarks/_node.py run CONFIG [--node ...]``.

Runs ``ffloop.cli.main`` after making every Python thread give its name to the kernel
(``prctl(PR_SET_NAME)``, 15 characters, the ``ffloop-`` prefix dropped), so a benchmark in
another process can read each daemon thread's CPU time by name from
``/proc/<pid>/task/<tid>/{comm,stat}``. Benchmark instrumentation only: the daemon is unchanged.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading

# Before numpy loads, as `ffloop run` does: idle OpenBLAS threads spin on a core otherwise.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

_PR_SET_NAME = 15


def _name_os_thread(name: str) -> None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return
    short = name.removeprefix("ffloop-")[:15].encode("ascii", "replace")
    libc.prctl(_PR_SET_NAME, ctypes.c_char_p(short), 0, 0, 0)


def _install() -> None:
    inner = threading.Thread._bootstrap_inner  # type: ignore[attr-defined]

    def named_inner(self: threading.Thread) -> None:
        _name_os_thread(self.name)
        inner(self)

    threading.Thread._bootstrap_inner = named_inner  # type: ignore[attr-defined]


if __name__ == "__main__":
    _install()
    import ffloop.cli
    from ffloop.cli import main

    # experiment knob: the GIL switch interval `ffloop run` sets (ffloop.cli)
    if "FFLOOP_BENCH_SWITCH_S" in os.environ:
        ffloop.cli.GIL_SWITCH_INTERVAL_S = float(os.environ["FFLOOP_BENCH_SWITCH_S"])

    sys.exit(main(sys.argv[1:]))
