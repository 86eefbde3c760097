"""What the daemon's start-up imports: heavy modules only some paths need stay out of it."""

import subprocess
import sys

# The daemon, the engine and every simulated driver module of the SPHERE/DTTS bench.
STARTUP_MODULES = (
    "ffloop.daemon.runner",
    "ffloop.ff.engine",
    "ffloop.drivers.sim.shared",
    "ffloop.drivers.sim.cameras",
    "ffloop.drivers.sim.coolsnap",
    "ffloop.drivers.sim.actuators",
    "ffloop.drivers.sim.correctors",
    "ffloop.drivers.slm",
)


def test_the_daemon_and_the_simulated_drivers_do_not_import_scipy_ndimage():
    # scipy.ndimage (a tenth of a second or more) is imported where it is used: the SLM
    # resampling, and never by the engine (ffloop.ff.smoothing has its gaussian_filter).
    code = (
        f"import sys\nfor m in {STARTUP_MODULES!r}:\n    __import__(m)\n"
        "print(sorted(m for m in sys.modules if m.startswith('scipy.ndimage')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]"


def test_the_configuration_the_parameters_and_the_command_table_load_neither_numpy_nor_zeromq():
    # `ffloop ctl` and the configuration checks read them; the engine and the optics read
    # ffloop.params, which must not pull pydantic into them either. The driver registry (its
    # interfaces load numpy and numba) is imported only when a driver section is validated.
    code = (
        "import sys\nimport ffloop.params\nassert 'pydantic' not in sys.modules\n"
        "import ffloop.config, ffloop.commands, ffloop.ctl\n"
        "print(sorted(m for m in ('numpy', 'zmq', 'numba', 'ffloop.drivers.registry') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]"
