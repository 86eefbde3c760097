"""A non-flat target (ffloop.ff.target): the loop converges to it, and bad input is refused."""

import contextlib
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ffloop.config import ConfigError, load_config
from ffloop.ff.configure import engine_factory, ff_engine, ff_geometry, ff_settings
from ffloop.ff.engine import FastAndFurious, FFGeometry
from ffloop.ff.slow_stack import SlowStackedEngine
from ffloop.ff.target import TargetedEngine, TargetSettings, load_target_file, target_map_rad
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.modes import zernike
from ffloop.optics.pupils import make_pupil

N, FOV, Q = 40, 32, 3.5
WAVELENGTH_NM = 1536.0
NM = 2 * np.pi / WAVELENGTH_NM  # rad per nm
DTTS = Path(__file__).resolve().parents[2] / "configs" / "sphere-dtts-sim.toml"
# The SPHERE configuration's fast loop alone; with its slow path: the tests that say so.
FAST_ONLY = "ff.slow_stack_frames=0"
SNR = 200.0


def _focus_nm(phase: np.ndarray, pupil: np.ndarray) -> float:
    z = zernike(4, N) * (pupil > 0)
    return float((pupil * z * phase).sum() / (pupil * z * z).sum()) / NM


def _run(engine, pupil, iterations: int, seed: int = 0) -> np.ndarray:
    """The loop on F&F's own optics, S/N 200 on the peak, a static aberration of 30 nm
    over Zernike 4-11 with -15 nm of focus; the true focus (nm) after each step."""
    rng = np.random.default_rng(seed)
    mft = mft_matrix(N, FOV, Q)
    inside = pupil > 0
    aberration = sum(rng.normal(0, 10.0) * zernike(j, N) for j in range(5, 12))
    aberration = (aberration - 15.0 * zernike(4, N)) * NM * inside
    peak = float(np.abs(mft @ pupil @ mft.T).max() ** 2)
    applied = np.zeros((N, N))
    focus = []
    for _ in range(iterations):
        field = mft @ (pupil * np.exp(1j * (aberration + applied))) @ mft.T
        image = np.abs(field) ** 2 / peak + rng.normal(0, 1 / SNR, (FOV, FOV))
        applied = engine.step(image, applied).copy()
        focus.append(_focus_nm(aberration + applied, pupil))
    return np.array(focus)


@pytest.fixture(scope="module")
def configured():
    """The SPHERE configuration asking for 20 nm of focus: its engine and pupil."""
    cfg = load_config(DTTS, [FAST_ONLY, "ff.target_modes_nm.4=20"])
    engine = ff_engine(cfg)
    return engine, engine.pupil


def test_the_configured_focus_target_is_reached_and_held(configured):
    """``ff.target_modes_nm.4 = 20`` builds an engine whose loop takes the focus from -15 nm
    to 20 nm and holds it. Tolerance 4 nm on the mean over iterations 100-300: the means of
    frame pairs (one + and one - dither) scatter by 1.6 nm there, and the focus still rises
    from 15 nm (iterations 50-100) to 21.5 nm (250-300) on this seed. An engine that ignores
    the target holds the focus near 0 nm, 20 nm off: five times the tolerance."""
    engine, pupil = configured
    assert isinstance(engine, TargetedEngine)
    focus = _run(engine, pupil, 300)
    assert abs(focus[100:].mean() - 20.0) < 4.0


def test_an_engine_ignoring_the_target_fails_the_same_check():
    """The check above on a plain engine: the focus sits at the flat loop's 0 nm."""
    pupil = make_pupil("vlt", N)
    plain = FastAndFurious(FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q))
    focus = _run(plain, pupil, 200)
    assert abs(focus[-100:].mean() - 20.0) > 10.0


def _block_means(focus: np.ndarray, block: int = 100) -> np.ndarray:
    return focus[: len(focus) // block * block].reshape(-1, block).mean(axis=1)


def test_the_slow_path_holds_the_target_without_ramping_past_it():
    """The SPHERE configuration as it is (its slow path on) with ``ff.target_modes_nm.4 =
    20``: the focus reaches 20 nm and stays there over 1000 iterations. The slow path leaves
    the target's direction to the target (SlowStackedEngine.hold_out); when both added the
    fast engine's estimate back where the slow modes overlap it, the fast engine integrated
    the focus it saw, and the focus ramped to 62 nm by iteration 600 (100-iteration means
    33 44 47 52 62 60 54 44 32 nm). With the slow path leaving t alone the means are 19.5
    to 22 nm: tolerance 4 nm on the mean, 6 nm on each block after the first."""
    engine = ff_engine(load_config(DTTS, ["ff.target_modes_nm.4=20"]))
    assert isinstance(engine, TargetedEngine) and isinstance(engine.engine, SlowStackedEngine)
    focus = _run(engine, engine.pupil, 1000)
    slow = engine.engine
    assert slow.blocks > 0 and slow.slow_modes is not None
    # The overlap that was added back twice is there: t has a part in the slow modes.
    assert np.linalg.norm(engine.t * slow.slow_modes) > 0.1
    assert abs(focus[100:].mean() - 20.0) < 4.0
    assert np.abs(_block_means(focus)[1:] - 20.0).max() < 6.0


def test_the_slow_path_without_the_target_fails_the_same_check():
    """The slow-path engine the configuration builds without a target holds the focus
    near the flat loop's 0 nm: the check above sees a target that is silently ignored."""
    engine = ff_engine(load_config(DTTS, []))
    assert isinstance(engine, SlowStackedEngine)
    focus = _run(engine, engine.pupil, 300)
    assert abs(focus[100:].mean() - 20.0) > 10.0


def test_an_odd_target_is_refused_not_ramped():
    """F&F's odd reading levels off below 15 nm of coma (docs/control.md): subtracting it
    would ramp, so a target with an odd part is refused with its reason."""
    pupil = make_pupil("vlt", N)
    engine = FastAndFurious(FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q))
    with pytest.raises(ValueError, match="odd part"):
        TargetedEngine(engine, 15.0 * NM * zernike(7, N) * (pupil > 0))
    with pytest.raises(ConfigError, match="odd part"):
        ff_engine(load_config(DTTS, [FAST_ONLY, "ff.target_modes_nm.7=15"]))


def test_the_papers_subtraction_diverges_where_the_lock_in_holds():
    """Table 1 row 15: 43 nm of focus subtracted from each estimate before projection on the
    PTT basis diverged within ten iterations. Here that subtraction runs away (the estimate
    reads the focus low, and the shortfall is integrated at every step); the lock-in holds."""
    pupil = make_pupil("vlt", N)
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q, basis="ptt")
    target = 43.0 * 2 * np.pi / 677.0 * zernike(4, N) * (pupil > 0)  # 43 nm at MITHIC's 677 nm
    lock_in = TargetedEngine(FastAndFurious(geometry), target)
    subtracting = _SubtractingEngine(FastAndFurious(geometry), target)
    for engine in (lock_in, subtracting):
        rng = np.random.default_rng(5)
        mft = mft_matrix(N, FOV, Q)
        peak = float(np.abs(mft @ pupil @ mft.T).max() ** 2)
        applied = np.zeros((N, N))
        residual = []
        inside = pupil > 0
        for _ in range(40):
            image = np.abs(mft @ (pupil * np.exp(1j * applied)) @ mft.T) ** 2 / peak
            with contextlib.suppress(ValueError):  # an image with no usable flux: hold
                applied = engine.step(image + rng.normal(0, 1 / SNR, image.shape), applied).copy()
            residual.append(float(np.sqrt(np.mean((applied - target)[inside] ** 2))))
        engine.residual = residual
    assert max(subtracting.residual[10:]) > 3 * max(lock_in.residual[10:])
    assert max(lock_in.residual) < 2 * float(np.sqrt(np.mean(target[pupil > 0] ** 2)))


class _SubtractingEngine:
    """The paper's row 15: the target's modal coefficients subtracted from each estimate."""

    def __init__(self, engine: FastAndFurious, target_rad: np.ndarray):
        self.engine = engine
        basis = engine.basis.reshape(len(engine.basis), -1)
        self._target_synth = engine._synth.T.astype(float) @ (
            basis @ (engine.pupil * target_rad).ravel()
        )

    def step(self, image, applied):
        command = self.engine.step(image, applied).copy()
        command += self.engine.settings.gain * self._target_synth.reshape(command.shape)
        self.engine.resync(command)
        return command


# -- configuration ----------------------------------------------------------------------


def test_target_modes_and_file_add_up_in_rad(tmp_path):
    pupil = make_pupil("vlt", N)
    map_nm = 10.0 * zernike(5, N)
    path = tmp_path / "ncpe.npz"
    np.savez(path, phase=map_nm, unit="nm")
    target = target_map_rad({4: 20.0}, path, WAVELENGTH_NM, pupil)
    inside = pupil > 0
    expected = (20.0 * zernike(4, N) + map_nm) * NM
    expected -= (expected[inside] @ pupil[inside]) / pupil[inside].sum()  # piston, as weighted
    np.testing.assert_allclose(target[inside], expected[inside], atol=1e-9)
    assert not target[~inside].any()
    assert target_map_rad({}, None, WAVELENGTH_NM, pupil) is None


def test_a_fits_target_in_rad_or_nm(tmp_path):
    phase = 0.05 * zernike(6, N)
    for unit, data in (("rad", phase), ("nm", phase / NM)):
        hdu = fits.PrimaryHDU(data)
        hdu.header["BUNIT"] = unit
        path = tmp_path / f"t_{unit}.fits"
        hdu.writeto(path)
        np.testing.assert_allclose(load_target_file(path, WAVELENGTH_NM, N), phase, atol=1e-12)


def test_a_target_file_is_read_once_for_every_engine_the_loop_builds(tmp_path):
    """A turning pupil rebuilds the engine as the loop runs: the target it holds is the file
    as it was at start, put on each new pupil, not the file read again."""
    path = tmp_path / "ncpe.npz"
    np.savez(path, phase=20.0 * zernike(4, N), unit="nm")
    cfg = load_config(DTTS, [FAST_ONLY, f"ff.target_file={path}"])
    build = engine_factory(cfg)
    geometry, settings = ff_geometry(cfg), ff_settings(cfg)
    first = build("ff", geometry, settings)
    path.unlink()  # gone, or changed, while the loop runs
    turned = build("ff", geometry.rotated(10.0), settings)
    assert isinstance(turned, TargetedEngine) and isinstance(first, TargetedEngine)
    assert turned.c_target == pytest.approx(first.c_target, rel=1e-3)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: fits.PrimaryHDU(np.zeros((N, N))).writeto(p / "t.fits"), "BUNIT"),
        (lambda p: np.savez(p / "t.npz", phase=np.zeros((N, N))), "'unit'"),
        (lambda p: np.savez(p / "t.npz", phase=np.zeros((N, N)), unit="um"), "unit 'um'"),
        (lambda p: np.savez(p / "t.npz", phase_nm=np.zeros((8, 8))), "F&F grid"),
        (lambda p: np.savez(p / "t.npz", phase_rad=np.full((N, N), np.nan)), "non-finite"),
        (lambda p: np.savez(p / "t.npz", other=np.zeros((N, N))), "expected arrays"),
        (lambda p: (p / "t.npz").write_bytes(b"not a zip"), "not a readable"),
        (lambda p: (p / "t.txt").write_text("0"), ".fits or .npz"),
    ],
)
def test_a_bad_target_file_is_refused_with_its_reason(tmp_path, make, message):
    make(tmp_path)
    (path,) = tmp_path.iterdir()
    cfg = load_config(DTTS, [FAST_ONLY, f"ff.target_file={path}"])
    with pytest.raises(ConfigError, match=message):
        ff_engine(cfg)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("ff.target_modes_nm.1=20", "greater than or equal to 2"),
        ("ff.target_modes_nm.focus=20", "valid integer"),
        ("ff.target_modes_nm.4=nan", "finite"),
        ("ff.target_modes_nm.4=2000", "holds targets up to"),
        ("ff.target_file=/nonexistent/target.fits", "does not exist"),
        ("ff.target_dither_nm=0", "greater than 0"),
        ("ff.target_gain=1.5", "less than or equal to 1"),
    ],
)
def test_bad_target_settings_are_refused(override, message):
    with pytest.raises(ConfigError, match=message):
        ff_engine(load_config(DTTS, [FAST_ONLY, override]))


def test_the_lock_in_settings_come_from_the_configuration():
    engine = ff_engine(
        load_config(
            DTTS,
            [FAST_ONLY, "ff.target_modes_nm.4=20", "ff.target_dither_nm=8", "ff.target_gain=0.01"],
        )
    )
    assert engine.target_settings.dither_rad == pytest.approx(8.0 * NM)
    assert engine.target_settings.gain == 0.01


def test_a_target_needs_a_modal_basis():
    with pytest.raises(ConfigError, match="modal basis"):
        ff_engine(load_config(DTTS, [FAST_ONLY, "ff.target_modes_nm.4=20", "ff.basis=none"]))


def test_lock_in_settings_are_validated():
    with pytest.raises(ValueError, match="dither"):
        TargetSettings(dither_rad=0.0).validate()


def _lock_in_reading_nm(engine: TargetedEngine, pupil: np.ndarray, other: np.ndarray) -> float:
    """The lock-in's reading of the focus from a + and a - dither frame, noiseless, the
    residual being the target plus ``other`` (rad)."""
    mft = mft_matrix(N, FOV, Q)
    peak = float(np.abs(mft @ pupil @ mft.T).max() ** 2)
    target = engine.c_target * engine._t_synth
    applied = np.zeros((N, N))
    for sign in (1.0, -1.0):  # the dither of the command before the first step is +d
        phase = target + other + sign * engine.target_settings.dither_rad * engine._t_synth
        image = np.abs(mft @ (pupil * np.exp(1j * phase)) @ mft.T) ** 2 / peak
        applied = engine.step(image, applied).copy()
    return engine.c_estimate / NM


@pytest.mark.parametrize("noll", [6, 11, 12, 22])
def test_the_lock_in_is_blind_to_the_other_even_modes(noll):
    """At the 20 nm focus target, another even mode (astigmatism, spherical...) must not
    move the lock-in's reading of the focus to first order. Through the cross term of the
    dither with that mode, +-15 nm of spherical (Noll 11) moved it by -+2.7 nm with the plain
    signature weight, and the loop's even residual then held the focus off the target (the
    reading's zero at 7 nm of focus on the SPHERE bench, docs/control.md). The first-order
    part is the half difference of the readings with +a and -a (the a^2 parts cancel)."""
    pupil = make_pupil("vlt", N)
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q)
    target = 20.0 * NM * zernike(4, N) * (pupil > 0)
    engines = [TargetedEngine(FastAndFurious(geometry), target) for _ in range(2)]
    # The mode in the engine's modes, without its part along the focus (on the obstructed
    # pupil spherical has one): that part is focus, which the reading should see.
    basis = engines[0].basis.reshape(len(engines[0].basis), -1)
    coefficients = basis @ (pupil * 15.0 * NM * zernike(noll, N)).ravel()
    coefficients -= engines[0].t * (engines[0].t @ coefficients)
    other = (coefficients @ basis).reshape(N, N)
    readings = [
        _lock_in_reading_nm(engine, pupil, sign * other)
        for engine, sign in zip(engines, (1.0, -1.0), strict=True)
    ]
    assert abs(readings[0] - readings[1]) / 2 < 0.2


def test_the_lock_in_gain_of_an_engine_built_alone_is_the_configuration_s():
    # ffloop.ff does not import the configuration model: the default is held equal here
    from ffloop.config import FFConfig

    assert TargetSettings().gain == FFConfig.model_fields["target_gain"].default
