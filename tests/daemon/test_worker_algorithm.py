"""``set algorithm``: the worker swaps engines at a frame boundary and the loop goes on."""

from __future__ import annotations

import time

import numpy as np
import pytest
from polling import wait_until
from test_worker import Loop

from ffloop.commands import SetArgs
from ffloop.ff.ffgs import FFGS
from ffloop.optics.fourier import mft_matrix


@pytest.fixture
def loop(tmp_path):
    harness = Loop(tmp_path)
    yield harness
    harness.close()


def defocused_image(loop: Loop) -> np.ndarray:
    g = loop.worker.geometry
    n, fov = g.pupil.shape[0], loop.image.shape[0]
    mft = mft_matrix(n, fov, g.sampling_px_per_lod)
    r2 = ((np.arange(n) - (n - 1) / 2) / (n / 2)) ** 2
    phase = 0.4 * (2 * (r2[:, None] + r2[None, :]) - 1) * (g.pupil > 0)
    psf = np.abs(mft @ (g.pupil * np.exp(1j * phase)) @ mft.T) ** 2
    peak = np.abs(mft @ g.pupil @ mft.T).max() ** 2
    return psf / peak * 1e4


def test_set_algorithm_goes_on_from_the_old_engines_command(loop):
    """The new engine integrates from the command the old one had reached, not from what
    the device made of it (here half): switching estimators does not jump the corrector."""
    loop.call("start")
    loop.frame(command_id=0, host_ns=time.monotonic_ns(), image=defocused_image(loop))
    first = loop.correction()
    requested = np.array(first.arrays[0])
    assert np.abs(requested).max() > 0.1
    applied_ns = time.monotonic_ns()
    loop.applied(first.header["command_id"], 0.5 * requested, applied_ns)
    reply = loop.call("set", algorithm="ff-gs")
    assert reply["changed"] == {"algorithm": "ff-gs"}
    wait_until(lambda: loop.call("get")["algorithm"] == "ff-gs", 5.0, "the new engine")
    assert isinstance(loop.worker.engine, FFGS)
    # A perfect image: the new engine's estimate is ~0, so its command is where it started.
    loop.frame(command_id=first.header["command_id"], host_ns=applied_ns + 10**6)
    second = np.array(loop.correction().arrays[0])
    scale = np.abs(requested).max()
    assert np.abs(second - requested).max() < 0.1 * scale
    with pytest.raises(ValueError, match="'ff' or 'ff-gs'"):
        SetArgs.model_validate({"algorithm": "gerchberg"})


def test_an_engine_set_at_run_time_gets_the_configurations_own_settings(tmp_path):
    """``[ff.gs]`` reaches an FF-GS engine built by ``set algorithm``, not only the first
    engine: the worker builds every engine through the configuration's factory."""
    from ffloop.config import Config
    from ffloop.ff.configure import engine_factory

    cfg = Config.model_validate({"ff": {"gs": {"n_gs_iterations": 5, "amplitude_weight": 0.2}}})
    harness = Loop(tmp_path, engine_factory=engine_factory(cfg))
    try:
        harness.call("set", algorithm="ff-gs")
        wait_until(lambda: isinstance(harness.worker.engine, FFGS), 5.0, "the new engine")
        gs = harness.worker.engine.gs
        assert (gs.n_gs_iterations, gs.amplitude_weight) == (5, 0.2)
    finally:
        harness.close()
