"""The slow path on stacked frames (ffloop.ff.slow_stack): blocks of usable frames only, reset
with the engine, and the modes the fast loop's filter hides corrected by it alone."""

from pathlib import Path

import numpy as np
import pytest

from ffloop.config import ConfigError, load_config
from ffloop.ff.configure import ff_engine
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.frame import SubPixelShift
from ffloop.ff.slow_stack import (
    FrameRegistration,
    SlowStackedEngine,
    SlowStackSettings,
    mode_response,
)
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.pupils import make_pupil

N, FOV, Q = 40, 32, 3.5
DTTS = Path(__file__).resolve().parents[2] / "configs" / "sphere-dtts-sim.toml"
FAST_ONLY = "ff.slow_stack_frames=0"
# An odd Zernike combination whose focal field lies outside the core: behind a filter set
# for S/N 20 F&F reads about 1% of it per step, behind one for S/N 3000 half.
HIDDEN_MODE = 11
VISIBLE_MODE = 2  # read at half or more per step behind the same filter
FAST_SNR = 20.0  # what the fast engine's filter is told (noise_sigma)
IMAGE_SNR = 2000.0  # what the images have: a block's mean shows the mode


def _geometry() -> FFGeometry:
    return FFGeometry(pupil=make_pupil("vlt", N), fov_px=FOV, sampling_px_per_lod=Q)


def _fast(leak: float = 0.0) -> FastAndFurious:
    return FastAndFurious(_geometry(), FFSettings(leak=leak, noise_sigma=1.0 / FAST_SNR))


class _Bench:
    """F&F's own optics with a static aberration, images of peak 1 and seeded noise."""

    def __init__(self, engine, aberration: np.ndarray):
        self.pupil = engine.pupil
        self.mft = mft_matrix(N, FOV, Q)
        self.peak = float(np.abs(self.mft @ self.pupil @ self.mft.T).max() ** 2)
        self.aberration = aberration
        self.rng = np.random.default_rng(5)

    def image(self, applied: np.ndarray) -> np.ndarray:
        field = self.mft @ (self.pupil * np.exp(1j * (self.aberration + applied))) @ self.mft.T
        image = np.abs(field) ** 2 / self.peak
        return image + self.rng.normal(0.0, 1.0 / IMAGE_SNR, image.shape)


def _hidden_aberration(engine) -> np.ndarray:
    per_rad = np.sqrt(engine.pupil.sum())  # a unit coefficient is 1 / sqrt(sum A) rad RMS
    return 0.2 * per_rad * engine.basis[HIDDEN_MODE]


def _residual_in_hidden_mode(engine, aberration: np.ndarray, frames: int) -> float:
    """The loop's residual along the hidden mode after ``frames`` frames, as a share of
    the aberration's."""
    bench = _Bench(engine, aberration)
    applied = np.zeros((N, N))
    for _ in range(frames):
        applied = engine.step(bench.image(applied), applied).copy()
    mode = engine.basis[HIDDEN_MODE] * engine.pupil
    return float(np.vdot(mode, aberration + applied) / np.vdot(mode, aberration))


def test_the_hidden_mode_is_hidden_from_the_fast_filter():
    response, _ = mode_response(_geometry(), FFSettings(), FAST_SNR)
    assert response[HIDDEN_MODE] < 0.05
    response, _ = mode_response(_geometry(), FFSettings(), IMAGE_SNR)
    assert response[HIDDEN_MODE] > 0.3


def test_a_mode_the_fast_filter_hides_is_corrected_by_the_slow_path_alone():
    # A leak holds what a loop does not read: the fast loop alone keeps most of the mode.
    leak = 0.05
    aberration = _hidden_aberration(_fast())
    alone = _residual_in_hidden_mode(_fast(leak), aberration, 400)
    slow = SlowStackedEngine(_fast(leak), SlowStackSettings(frames=20, gain=0.5))
    with_slow = _residual_in_hidden_mode(slow, aberration, 400)
    assert slow.slow_modes is not None and slow.slow_modes[HIDDEN_MODE]
    assert alone > 0.6
    assert with_slow < 0.3


def test_the_fast_engine_is_kept_out_of_the_slow_modes():
    """Every mode slow (a threshold above any response): the fast engine's part of the
    command does not move, though the aberration is in a mode it reads well; the slow path
    corrects it."""
    engine = SlowStackedEngine(_fast(), SlowStackSettings(frames=4, response_below=1.0))
    per_rad = np.sqrt(engine.pupil.sum())
    bench = _Bench(engine, 0.2 * per_rad * engine.basis[VISIBLE_MODE])
    applied = np.zeros((N, N))
    own = []  # the fast engine's part of each command
    for _ in range(12):
        applied = engine.step(bench.image(applied), applied).copy()
        own.append(applied - engine.offset)
    assert engine.slow_modes is not None and engine.slow_modes.all()
    assert np.abs(engine.offset).max() > 0.1  # the slow path's correction
    assert np.abs(own[-1] - own[0]).max() < 1e-6


def test_refused_frames_are_not_stacked_and_a_reset_empties_the_stack():
    engine = SlowStackedEngine(_fast(), SlowStackSettings(frames=4))
    bench = _Bench(engine, _hidden_aberration(engine))
    applied = np.zeros((N, N))
    for _ in range(3):
        applied = engine.step(bench.image(applied), applied).copy()
    assert engine.stacked == 3
    with pytest.raises(ValueError, match="flux"):
        engine.step(np.zeros((FOV, FOV)), applied)
    assert engine.stacked == 3  # the refused frame is not in the block
    applied = engine.step(bench.image(applied), applied).copy()
    assert (engine.stacked, engine.blocks) == (0, 1)
    engine.step(bench.image(applied), applied)
    engine.reset()
    assert (engine.stacked, engine.blocks) == (0, 0)
    assert engine.slow_modes is None and not engine.offset.any()
    assert engine.slow.iteration == 0
    engine.step(bench.image(applied), applied)
    engine.resync()  # a limit clipped the command: the frame was still taken with it
    assert engine.stacked == 1


@pytest.mark.parametrize(
    "other", ["ff.probe_rms_nm=10", "ff.target_modes_nm.4=20", "ff.target_file=target.fits"]
)
def test_a_probe_or_a_target_runs_with_the_slow_path(other):
    # They were refused together (each added the engine's estimate back where the slow path
    # does): the target now tells the slow path the direction it holds
    # (SlowStackedEngine.hold_out), and the probe adds back only outside the slow path's
    # modes (EngineWrapper.kept_out).
    load_config(DTTS, ["ff.slow_stack_frames=50", other])


def test_a_held_direction_is_left_to_whoever_holds_it():
    """Every mode slow, and the one the aberration is in held outside (as the target holds
    its direction): the slow path corrects nothing along it and does not keep the fast
    engine out of it, so the fast engine corrects it, and the slow path still holds the
    other modes (the fast engine's part of the command stays out of them)."""
    engine = SlowStackedEngine(_fast(), SlowStackSettings(frames=4, response_below=1.0))
    held = np.zeros(len(engine.basis))
    held[VISIBLE_MODE] = 2.0  # any size: a direction
    engine.hold_out(held)
    per_rad = np.sqrt(engine.pupil.sum())
    bench = _Bench(engine, 0.2 * per_rad * engine.basis[VISIBLE_MODE])
    applied = np.zeros((N, N))
    for _ in range(12):
        applied = engine.step(bench.image(applied), applied).copy()
    assert engine.blocks == 3
    assert abs(engine.u[VISIBLE_MODE]) < 1e-12
    assert len(engine._directions) == len(engine.basis) - 1
    mode = engine.basis[VISIBLE_MODE] * engine.pupil
    own = applied - engine.offset  # the fast engine's part
    assert float(np.vdot(mode, own)) / (0.2 * per_rad) < -0.5  # it corrects the aberration
    others = np.delete(engine.basis, VISIBLE_MODE, axis=0) * engine.pupil
    assert np.abs(others.reshape(len(others), -1) @ own.ravel()).max() < 0.05 * per_rad


def test_a_reset_keeps_the_slow_correction_on_the_corrector():
    """After a reset the fast engine integrates from the applied command, offset included:
    the next command holds what the corrector held (nothing lost at a restart), and the
    slow modes of it are the slow path's again."""
    engine = SlowStackedEngine(_fast(), SlowStackSettings(frames=2, gain=1.0))
    bench = _Bench(engine, _hidden_aberration(engine))
    applied = np.zeros((N, N))
    for _ in range(8):
        applied = engine.step(bench.image(applied), applied).copy()
    held = engine.offset.copy()
    assert held.any()
    engine.reset()
    command = engine.step(bench.image(applied), applied)
    assert np.abs(command - applied).max() < 0.5 * np.abs(applied).max()
    # The slow path takes its modes back from the corrector's command at once, not from zero.
    assert np.abs(engine.offset - held).max() < 0.2 * np.abs(held).max()


def test_the_configuration_turns_it_on():
    engine = ff_engine(load_config(DTTS, ["ff.slow_stack_frames=32", "ff.slow_gain=0.3"]))
    assert isinstance(engine, SlowStackedEngine)
    assert engine.slow_settings == SlowStackSettings(frames=32, gain=0.3)
    assert ff_engine(load_config(DTTS, [])).slow_settings.frames == 50  # SPHERE's own
    assert not isinstance(ff_engine(load_config(DTTS, [FAST_ONLY])), SlowStackedEngine)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["ff.slow_stack_frames=1"], "slow_stack_frames.*>= 2"),
        (["ff.slow_stack_frames=-1"], "slow_stack_frames"),
        (["ff.slow_gain=0"], "slow_gain"),
        (["ff.slow_response_below=1.5"], "slow_response_below"),
        (['ff.slow_filter="wide"'], "slow_filter"),
        (["ff.slow_stack_frames=16", 'ff.basis="none"'], "modal basis"),
    ],
)
def test_bad_slow_settings_are_refused_with_their_reason(overrides, match):
    with pytest.raises(ConfigError, match=match):
        ff_engine(load_config(DTTS, overrides))


def test_an_ff_gs_engine_under_the_slow_path_takes_its_own_settings_at_run_time():
    # The slow engine is an F&F: a change only FF-GS knows goes to the fast engine alone,
    # and one both know reaches both.
    engine = ff_engine(load_config(DTTS, ['ff.algorithm="ff-gs"']))
    assert isinstance(engine, SlowStackedEngine)
    engine.update(n_gs_iterations=1, gain=0.2)
    assert engine.engine.gs.n_gs_iterations == 1
    assert engine.settings.gain == 0.2
    assert engine.slow.settings.gain == 0.2
    with pytest.raises(ValueError):
        engine.update(gain=-1.0)


def _jittered_loop(engine, jitter_px: float, frames: int) -> None:
    """A flat wavefront whose image moves by a fresh tilt every frame (a telescope's
    vibration that another loop chases), stepped ``frames`` times."""
    mft, pupil = mft_matrix(N, FOV, Q), engine.pupil
    x = (np.arange(N) - N / 2 + 0.5) / N
    rng = np.random.default_rng(1)
    applied = np.zeros((N, N))
    for _ in range(frames):
        ty, tx = rng.normal(0.0, jitter_px / Q, 2)  # lambda/D
        tilt = 2 * np.pi * (ty * x[:, None] + tx * x[None, :])
        image = np.abs(mft @ (pupil * np.exp(1j * (applied + tilt))) @ mft.T) ** 2
        image = image / image.max() + rng.normal(0.0, 1.0 / IMAGE_SNR, image.shape)
        applied = engine.step(image, applied).copy()


def test_frame_to_frame_tilt_left_to_another_loop_does_not_blur_the_block():
    # Summed as they come, the moving frames give a blurred mean, which the slow engine
    # reads as even aberration and corrects: 0.021 rad in the slow modes from a flat
    # wavefront. Registered first, the block is sharp.
    fast = FastAndFurious(
        _geometry(), FFSettings(global_tip_tilt="ignore", noise_sigma=1.0 / FAST_SNR)
    )
    engine = SlowStackedEngine(fast, SlowStackSettings(frames=20, gain=0.5))
    _jittered_loop(engine, jitter_px=0.3, frames=200)
    slow = engine.slow_modes.astype(bool)
    per_rad = np.sqrt(engine.pupil.sum())
    assert np.linalg.norm(engine.u[slow]) / per_rad < 0.012


def test_the_registration_moves_a_frame_back_onto_the_model():
    fast = FastAndFurious(_geometry(), FFSettings(global_tip_tilt="ignore"))
    registration = FrameRegistration(fast)
    reference = fast.reference_image
    shift = SubPixelShift(FOV)
    moved = shift.into(0.6, np.empty_like(reference)) @ reference
    moved = moved @ shift.into(-0.4, np.empty_like(reference)).T
    back = registration(moved)
    assert np.abs(back - reference).max() < 0.02 * reference.max()
    assert np.allclose(registration.last_shift_px, (-0.6, 0.4), atol=0.05)
