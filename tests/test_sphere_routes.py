"""The mode response (ffloop.ff.slow_stack.mode_response, which benchmarks/mode_split.py
prints) and the modal integrator the SPHERE routes use (docs/robustness.md, "SPHERE at S/N 50")."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ffloop.config import load_config
from ffloop.ff.configure import ff_engine
from ffloop.ff.slow_stack import mode_response
from ffloop.optics.fourier import mft_matrix

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
try:
    import robustness
    import sphere_routes
finally:
    sys.path.pop(0)


def fast_only_engine():
    """The SPHERE engine the routes change: the fast loop, without the slow path."""
    overrides = ["ff.leak=0.01", *sphere_routes.NO_SLOW_STACK]
    return ff_engine(load_config(robustness.CONFIGS["sphere"], overrides))


@pytest.fixture(scope="module")
def sphere_engine():
    return fast_only_engine()


def test_the_s_n_50_filter_hides_the_fine_modes_and_keeps_the_first(sphere_engine):
    g, settings = sphere_engine.geometry, sphere_engine.settings
    free, _ = mode_response(g, settings, None)
    filtered, cutoff_px = mode_response(g, settings, 50.0)
    q = sphere_engine.geometry.sampling_px_per_lod
    assert cutoff_px / q < 2.0  # the core and the first ring at most
    assert filtered[:3].min() > 0.4  # tip, tilt and the largest segment mode
    assert np.count_nonzero(filtered < 0.1) > np.count_nonzero(free < 0.1) + 10


def model_images(engine, steps):
    pupil = engine.pupil
    n = pupil.shape[0]
    fy = mft_matrix(n, engine.fov_px, engine.geometry.sampling_px_per_lod)
    rng = np.random.default_rng(3)
    assert engine.basis is not None
    phase = np.tensordot(rng.normal(0, 0.5, len(engine.basis)), engine.basis, 1)
    return [
        np.abs(fy @ (pupil * np.exp(1j * phase * (1 + 0.1 * k))) @ fy.T) ** 2 for k in range(steps)
    ]


def test_the_modal_law_with_unit_gains_and_the_engine_leak_is_the_engine(sphere_engine):
    plain = fast_only_engine()
    wrapped = sphere_routes.ModalLaw(
        fast_only_engine(),
        np.ones(len(sphere_engine.basis)),
        np.full(len(sphere_engine.basis), 0.01),
    )
    applied = np.zeros((plain.n_pupil_px,) * 2)
    for image in model_images(plain, 4):
        a = plain.step(image, applied).copy()
        b = wrapped.step(image, applied).copy()
        np.testing.assert_allclose(b, a, atol=1e-5 * np.abs(a).max())
        applied = a


def test_the_modal_law_with_gain_zero_only_leaks_the_command(sphere_engine):
    n_modes = len(sphere_engine.basis)
    wrapped = sphere_routes.ModalLaw(
        fast_only_engine(),
        np.zeros(n_modes),
        np.full(n_modes, 0.2),
    )
    start = np.tensordot(np.linspace(-1, 1, n_modes), wrapped.synth.reshape(-1, 40, 40), 1)
    wrapped.resync(start)
    images = model_images(sphere_engine, 2)
    command = wrapped.step(images[0], start).copy()
    u_start = wrapped.to_modes @ start.ravel()
    u_after = wrapped.to_modes @ command.ravel()
    np.testing.assert_allclose(u_after, 0.8 * u_start, atol=1e-4 * np.abs(u_start).max())
