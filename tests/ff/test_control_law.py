"""The control law: what the engine integrates, and the loop it keeps on an imperfect bench."""

from pathlib import Path

import numpy as np
import pytest

from ffloop.config import load_config
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.modes import segment_ptt_modes
from ffloop.optics.pupils import make_pupil, pupil_coordinates
from ffloop.simulate import ClosedLoop

N, FOV, Q = 40, 32, 3.5
DTTS = Path(__file__).resolve().parents[2] / "configs" / "sphere-dtts-sim.toml"


@pytest.fixture(scope="module")
def vlt():
    pupil = make_pupil("vlt", N)
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q, pupil_kind="vlt")
    mft = mft_matrix(N, FOV, Q)
    return geometry, lambda phase: np.abs(mft @ (pupil * np.exp(1j * phase)) @ mft.T) ** 2 * 1e6


def test_the_engine_integrates_its_own_command_not_what_the_device_did(vlt):
    """Told that the device made twice the command, the engine's next command is still its
    own plus the new correction: the device's error is not fed back into the integrator."""
    geometry, image_of = vlt
    rng = np.random.default_rng(1)
    images = [image_of(rng.normal(0, 0.05, (N, N))) for _ in range(3)]
    honest, doubled = FastAndFurious(geometry), FastAndFurious(geometry)
    applied = np.zeros((N, N))
    first = honest.step(images[0], applied).copy()
    doubled.step(images[0], applied)
    second = honest.step(images[1], first).copy()
    second_doubled = doubled.step(images[1], 2 * first).copy()
    # Same diversity magnitude aside, both integrate from ``first``: the difference of their
    # outputs is the difference of their corrections, never the device's extra ``first``.
    assert np.abs(second_doubled - 2 * first).max() > 0.5 * np.abs(first).max()
    assert np.abs(second - first).max() < np.abs(first).max() * 2
    assert np.abs((second_doubled - first) - (second - first)).max() < np.abs(first).max()


def test_resync_integrates_from_what_was_applied_or_a_given_command(vlt):
    geometry, image_of = vlt
    rng = np.random.default_rng(2)
    images = [image_of(rng.normal(0, 0.05, (N, N))) for _ in range(2)]
    e = FastAndFurious(geometry)
    first = e.step(images[0], np.zeros((N, N))).copy()
    limited = 0.5 * first  # what a clipping device let through
    reference = FastAndFurious(geometry)
    reference.step(images[0], np.zeros((N, N)))
    own = reference.step(images[1], limited).copy()
    e.resync()
    from_applied = e.step(images[1], limited).copy()
    np.testing.assert_allclose(from_applied - limited, own - first, atol=1e-12)
    seed = rng.normal(0, 0.1, (N, N))
    e.resync(seed)
    correction = e.step(images[1], limited).copy() - seed
    assert np.abs(correction).max() < np.abs(seed).max()
    with pytest.raises(ValueError, match="shape"):
        e.resync(np.zeros((3, 3)))


@pytest.mark.parametrize("gain_error", [0.1, 0.2])
def test_a_gain_mismatched_dm_does_not_diverge(gain_error):
    """DM actuator gains wrong by 10-20 % RMS: the loop integrating what the DM did went from
    0.79 to 0.009 in 60 iterations at 10 %; integrating its own command it holds."""
    cfg = load_config(DTTS, [f"bench.actuator_gain_error_rms={gain_error}"])
    loop = ClosedLoop(cfg)
    strehls = [r.strehl for r in loop.run(120)]
    assert min(strehls[25:]) > 0.8
    assert np.mean(strehls[-40:]) > 0.85


def _differential_residual(residual, pupil):
    y, x = pupil_coordinates(N)
    inside = pupil > 0
    r = np.where(inside, residual - residual[inside].mean(), 0.0)
    for ramp in (x, y):
        r = r - (r * ramp)[inside].sum() / (ramp * ramp)[inside].sum() * ramp * inside
    return float(np.sqrt((r[inside] ** 2).mean()))


def _run_with_a_tip_tilt_loop(geometry, image_of, mode, iterations, seed=3):
    """F&F beside a centroid loop whose zero point sits 0.15 lambda/D off F&F's, with 0.05
    lambda/D RMS of jitter per frame. Returns the residual less global tip-tilt by iteration."""
    pupil = geometry.pupil
    y, x = pupil_coordinates(N)
    rng = np.random.default_rng(seed)
    aberration = np.tensordot(rng.normal(0, 0.3, 12), segment_ptt_modes(N), axes=1) * (pupil > 0)
    engine = FastAndFurious(geometry, FFSettings(global_tip_tilt=mode))
    command, tilt = np.zeros((N, N)), np.zeros(2)
    lod = 2 * np.pi  # rad across the pupil per lambda/D of image motion
    centre = np.arange(FOV) - FOV // 2
    history = []
    for _ in range(iterations):
        ty, tx = tilt + rng.normal(0, 0.05, 2)
        image = image_of(aberration + command + lod * (tx * x + ty * y))
        image += rng.normal(0, 3.0, image.shape)
        w = np.clip(image, 0, None)
        cy, cx = w.sum(axis=1) @ centre / w.sum(), w.sum(axis=0) @ centre / w.sum()
        tilt -= 0.5 * np.array([cy / Q, cx / Q - 0.15])
        command = engine.step(image, command).copy()
        history.append(_differential_residual(aberration + command, pupil))
    return np.array(history)


def test_tip_tilt_left_to_another_loop_builds_up_no_differential_tilt(vlt):
    """The paper's Sect. 4: subtracting global tip-tilt built up differential tip-tilt
    between segments. Recentred images and global tip-tilt taken out of the estimate hold."""
    geometry, image_of = vlt
    history = _run_with_a_tip_tilt_loop(geometry, image_of, "ignore", 1000)
    early, late = history[100:300].mean(), history[-200:].mean()
    assert late < 0.1
    assert late < 1.3 * early


def test_fighting_the_tip_tilt_loop_builds_up(vlt):
    """The failure the mode exists for, so the test above can tell the two apart."""
    geometry, image_of = vlt
    history = _run_with_a_tip_tilt_loop(geometry, image_of, "control", 300)
    assert history[-50:].mean() > 3 * history[50:100].mean()


def test_a_rotated_geometry_turns_the_pupil_and_its_segments(vlt):
    geometry, _ = vlt
    turned = geometry.rotated(30.0)
    assert turned.pupil_rotation_deg == 30.0
    assert not np.array_equal(turned.pupil, geometry.pupil)
    np.testing.assert_allclose(turned.rotated(0.0).pupil, geometry.pupil)
    fixed = FFGeometry(pupil=geometry.pupil, fov_px=FOV, sampling_px_per_lod=Q)
    with pytest.raises(ValueError, match="cannot be rotated"):
        fixed.rotated(10.0)


def test_global_tip_tilt_is_validated():
    with pytest.raises(ValueError, match="global_tip_tilt"):
        FFSettings(global_tip_tilt="sometimes").validate()


def test_an_image_left_to_another_loop_is_recentred_to_a_twentieth_of_a_pixel(vlt):
    """Recentring by the centroid over the whole inscribed disc, with the noise clipped,
    left 0.146 px RMS of each frame's tilt at S/N 50 (the SPHERE case): a tilt F&F does not
    correct, but whose cross terms bias every other mode. Inside what the filter trusts
    (the core at S/N 50): 0.046 px."""
    geometry, image_of = vlt
    engine = FastAndFurious(geometry, FFSettings(global_tip_tilt="ignore"))
    y, x = pupil_coordinates(N)
    lod = 2 * np.pi * (x.max() - x.min() + 1.0 / N)  # phase of a 1 lambda/D tilt, per unit x
    rng = np.random.default_rng(3)
    sigma = image_of(np.zeros((N, N))).max() / 50
    errors = []
    for ty, tx in rng.normal(0.0, 0.25 / Q, (300, 2)):  # lambda/D
        image = image_of(lod * (tx * x + ty * y)) + rng.normal(0.0, sigma, (FOV, FOV))
        engine.step(image, np.zeros((N, N)))  # the step's filter sets the next disc
        errors.append(np.array(engine.last_recentre_px) + np.array([ty, tx]) * Q)
    assert np.sqrt(np.mean(np.square(errors[1:]))) < 0.07


def test_an_image_far_off_the_axis_is_still_recentred(vlt):
    # Its core is outside the core's disc: the whole disc's centroid reads it.
    geometry, image_of = vlt
    engine = FastAndFurious(geometry, FFSettings(global_tip_tilt="ignore"))
    _, x = pupil_coordinates(N)
    lod = 2 * np.pi * (x.max() - x.min() + 1.0 / N)
    flat = image_of(np.zeros((N, N)))
    noise = np.random.default_rng(4).normal(0.0, flat.max() / 50, (2, FOV, FOV))
    engine.step(flat + noise[0], np.zeros((N, N)))  # at S/N 50 the filter trusts the core
    engine.normalise(image_of(lod * (5.0 / Q) * x) + noise[1])
    dy, dx = engine.last_recentre_px
    assert abs(dx + 5.0) < 0.5 and abs(dy) < 0.5
