"""A deliberate even probe (ffloop.ff.probe): known, cycled, never integrated, in the diversity."""

from pathlib import Path

import numpy as np
import pytest

from ffloop.config import ConfigError, load_config
from ffloop.ff.configure import ff_engine
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.engines import build_engine
from ffloop.ff.probe import ProbedEngine
from ffloop.ff.slow_stack import SlowStackedEngine, SlowStackSettings
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.modes import zernike
from ffloop.optics.pupils import make_pupil

N, FOV, Q = 40, 32, 3.5
NM = 2 * np.pi / 1536.0  # rad per nm
PROBE_RAD = 20 * NM
DTTS = Path(__file__).resolve().parents[2] / "configs" / "sphere-dtts-sim.toml"
# The SPHERE configuration's fast loop alone; with its slow path: the tests that say so.
FAST_ONLY = "ff.slow_stack_frames=0"


def _engine(basis: str = "ptt+zernike", gain: float = 1.0) -> FastAndFurious:
    pupil = make_pupil("vlt", N)
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q, basis=basis)
    return FastAndFurious(geometry, FFSettings(gain=gain))


def _pupil_rms(phase: np.ndarray, pupil: np.ndarray) -> float:
    inside = pupil > 0
    w = pupil[inside]
    p = phase[inside] - float(phase[inside] @ w) / float(w.sum())
    return float(np.sqrt((p**2) @ w / w.sum()))


def _image(phase: np.ndarray, pupil: np.ndarray, rng: np.random.Generator, snr: float):
    mft = mft_matrix(N, FOV, Q)
    peak = float(np.abs(mft @ pupil @ mft.T).max() ** 2)
    image = np.abs(mft @ (pupil * np.exp(1j * phase)) @ mft.T) ** 2 / peak
    return image + rng.normal(0, 1 / snr, image.shape)


def _loop(engine, aberration: np.ndarray, iterations: int, snr: float = 200.0, resync_every=0):
    """The loop on F&F's own optics; per step the controller's part of the command (the
    command less the probe it carries) and the probe."""
    rng = np.random.default_rng(1)
    pupil = engine.pupil
    applied = np.zeros((N, N))
    held, probes = [], []
    for k in range(iterations):
        applied = engine.step(_image(aberration + applied, pupil, rng, snr), applied).copy()
        probe = engine.probe if isinstance(engine, ProbedEngine) else np.zeros((N, N))
        held.append(applied - probe)
        probes.append(probe.copy())
        if resync_every and k % resync_every == resync_every - 1:
            engine.resync()  # as the worker does after a limit clipped the command
    return np.array(held), np.array(probes)


@pytest.fixture(scope="module")
def aberration():
    pupil = make_pupil("vlt", N)
    rng = np.random.default_rng(3)
    phase = sum(rng.normal(0, 15.0) * zernike(j, N) for j in range(4, 16))
    return phase * NM * (pupil > 0)


def test_the_probe_cycles_through_two_even_orthogonal_patterns_of_its_size():
    engine = ProbedEngine(_engine(), PROBE_RAD)
    pupil = engine.pupil
    p1, p2 = engine.cycle[0], engine.cycle[1]
    np.testing.assert_allclose(engine.cycle[2:], -engine.cycle[:2])
    for p in (p1, p2):
        assert _pupil_rms(p, pupil) == pytest.approx(PROBE_RAD, rel=1e-6)
        np.testing.assert_allclose(p, p[::-1, ::-1], atol=1e-12)  # even
    # orthogonal in the modes; the smoothing leaves them so to 1e-5
    assert abs(float((pupil * p1 * p2).sum())) < 1e-3 * float((pupil * p1 * p1).sum())
    one = ProbedEngine(_engine(), PROBE_RAD, n_patterns=1)
    assert len(one.cycle) == 2
    np.testing.assert_allclose(one.cycle[1], -one.cycle[0])


def test_each_command_carries_the_next_probe_of_the_cycle(aberration):
    engine = ProbedEngine(_engine(), PROBE_RAD)
    np.testing.assert_array_equal(engine.probe, 0.0)  # nothing applied yet
    _, probes = _loop(engine, aberration, 9)
    for k, probe in enumerate(probes):
        np.testing.assert_array_equal(probe, engine.cycle[k % 4])


def test_a_probe_of_the_first_steps_stops_and_starts_again_at_a_reset(aberration):
    engine = ProbedEngine(_engine(), PROBE_RAD, steps=3)
    _, probes = _loop(engine, aberration, 5)
    for k in range(3):
        np.testing.assert_array_equal(probes[k], engine.cycle[k])
    np.testing.assert_array_equal(probes[3:], 0.0)
    engine.reset()
    _, probes = _loop(engine, aberration, 1)
    assert np.any(probes[0])


def test_the_probe_is_not_integrated(aberration):
    """The controller's command (without the probe) converges as the plain engine's does,
    and does not answer the probe: its change along each probe it saw averages out. Without
    the add-back that average is 0.26 of the probe here; adding back the whole probe (as if
    F&F read all of it) makes it 0.69. A resync every 7 steps (a clip) must not let the probe
    in either."""
    pupil = make_pupil("vlt", N)
    plain, _ = _loop(_engine(), aberration, 150)
    for resync_every in (0, 7):
        held, probes = _loop(
            ProbedEngine(_engine(), PROBE_RAD), aberration, 150, resync_every=resync_every
        )
        plain_residual = np.mean([_pupil_rms(aberration + c, pupil) for c in plain[-50:]])
        residual = np.mean([_pupil_rms(aberration + c, pupil) for c in held[-50:]])
        assert residual < 1.3 * plain_residual + 2 * NM
        # The controller's answer to the probe: its change after each step along the
        # probe that step saw, as a share of the probe.
        answer = [
            float((pupil * (held[k + 1] - held[k]) * probes[k]).sum())
            / float((pupil * probes[k] ** 2).sum())
            for k in range(50, 149)
        ]
        assert abs(np.mean(answer)) < 0.15


def test_a_resync_lets_no_probe_into_the_command(aberration):
    """After a limit clipped a command the worker resyncs, and the engine integrates from what
    was applied, which holds the probe; after ``set algorithm`` a new engine is resynced to
    the old command, probe included. Neither may keep it. At a gain of 1e-3 the engine's
    command barely moves in a step, so what it holds of the probe shows as it is."""
    engine = ProbedEngine(_engine(gain=1e-3), PROBE_RAD)
    pupil = engine.pupil
    rng = np.random.default_rng(4)
    applied = np.zeros((N, N))

    def held_share_of(probe: np.ndarray) -> float:
        held = applied - engine.probe
        return float((pupil * held * probe).sum()) / float((pupil * probe**2).sum())

    for _ in range(3):
        applied = engine.step(_image(aberration + applied, pupil, rng, 200.0), applied).copy()
    engine.resync()
    last_probe = engine.probe.copy()
    applied = engine.step(_image(aberration + applied, pupil, rng, 200.0), applied).copy()
    assert abs(held_share_of(last_probe)) < 0.05
    engine.resync(applied)
    last_probe = engine.probe.copy()
    applied = engine.step(_image(aberration + applied, pupil, rng, 200.0), applied).copy()
    assert abs(held_share_of(last_probe)) < 0.05


def _twin_readings(wrap) -> list[float]:
    """F&F's reading of +20 nm and -20 nm of focus, as a share of each, at a gain that makes
    the loop's own diversity nothing (1e-3); ``wrap`` gives the engine its probe."""
    readings = []
    for sign in (1.0, -1.0):
        engine = wrap(_engine(basis="zernike", gain=1e-3))
        pupil = engine.pupil
        focus = sign * 20 * NM * zernike(4, N) * (pupil > 0)
        coefficients = engine.basis.reshape(len(engine.basis), -1) @ (pupil * focus).ravel()
        rng = np.random.default_rng(2)
        applied = np.zeros((N, N))
        read = []
        for _ in range(20):
            applied = engine.step(_image(focus + applied, pupil, rng, 1e4), applied).copy()
            read.append(
                float(coefficients @ engine.coefficients) / float(coefficients @ coefficients)
            )
        readings.append(float(np.mean(read[4:])))  # four whole cycles: the probe averages out
    return readings


def test_the_diversity_includes_the_probe():
    """An even aberration and its opposite give the same image (the twin image): only a
    diversity tells them apart. At a gain that makes the loop's own diversity nothing, the
    probe's must: the engine told the applied command, probe included, reads +focus and
    -focus each with its sign (0.6 of it). Without a probe in the diversity (an engine given
    the command less the probe reads the same as the plain one here) both read near 0."""
    for reading in _twin_readings(lambda e: ProbedEngine(e, 20 * NM)):
        assert reading > 0.3
    for reading in _twin_readings(lambda e: e):
        assert abs(reading) < 0.1


def test_the_configuration_turns_it_on_at_the_f_and_f_wavelength():
    engine = ff_engine(load_config(DTTS, [FAST_ONLY, "ff.probe_rms_nm=10", "ff.probe_patterns=1"]))
    assert isinstance(engine, ProbedEngine)
    assert engine.probe_rad == pytest.approx(10 * NM)
    assert len(engine.cycle) == 2
    assert (
        ff_engine(load_config(DTTS, [FAST_ONLY, "ff.probe_rms_nm=10", "ff.probe_steps=8"])).steps
        == 8
    )
    assert not isinstance(
        ff_engine(load_config(DTTS, [FAST_ONLY, "ff.probe_rms_nm=0"])), ProbedEngine
    )


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["ff.probe_rms_nm=-1"], "probe_rms_nm"),
        (["ff.probe_patterns=3"], "probe_patterns"),
        (["ff.probe_steps=-1"], "probe_steps"),
        (["ff.probe_rms_nm=10", 'ff.basis="none"'], "modal basis"),
    ],
)
def test_a_bad_probe_is_refused_with_its_reason(overrides, match):
    with pytest.raises(ConfigError, match=match):
        ff_engine(load_config(DTTS, [FAST_ONLY, *overrides]))


def test_the_wrapped_engines_extras_show_through_it():
    """The daemon publishes FF-GS's pupil amplitude when the engine has one
    (``getattr(engine, "amplitude_estimate", None)``): a probe around FF-GS must not hide it,
    nor invent one around F&F."""
    pupil = make_pupil("vlt", N)
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q)
    ffgs = build_engine("ff-gs", geometry, FFSettings())
    assert (
        getattr(ProbedEngine(ffgs, PROBE_RAD), "amplitude_estimate", None)
        is ffgs.amplitude_estimate
    )
    assert getattr(ProbedEngine(_engine(), PROBE_RAD), "amplitude_estimate", None) is None


def test_around_the_slow_path_the_probe_is_added_back_once(aberration):
    """Every mode the slow path's (a threshold above any response): the slow path adds the
    fast engine's whole estimate back each step, the probe's reading included, so the
    probe adds back only its response outside the slow path's modes (none here), and the
    fast engine's part of the command does not move. When the probe added back its whole
    response as well, that part moved each step by the gain times the response, with the
    probe's sign."""
    slow = SlowStackedEngine(_engine(), SlowStackSettings(frames=8, response_below=1.0))
    engine = ProbedEngine(slow, PROBE_RAD)
    pupil = engine.pupil
    rng = np.random.default_rng(1)
    applied = np.zeros((N, N))
    own = []  # the fast engine's part of each command: less the probe and the slow part
    for _ in range(40):
        applied = engine.step(_image(aberration + applied, pupil, rng, 200.0), applied).copy()
        own.append(applied - engine.probe - slow.offset)
    assert slow.slow_modes is not None and slow.slow_modes.all()
    assert slow.blocks == 5 and np.abs(engine.response).max() > 0.01  # the probe is read
    assert max(_pupil_rms(o - own[0], pupil) for o in own) < 1e-3 * PROBE_RAD


def test_the_probe_runs_with_the_slow_path():
    engine = ff_engine(load_config(DTTS, ["ff.probe_rms_nm=10"]))
    assert isinstance(engine, ProbedEngine) and isinstance(engine.engine, SlowStackedEngine)
