"""FF-GS (ffloop.ff.ffgs): what its Gerchberg-Saxton steps add to F&F, on the simulated bench.

The engine contract (tests/ff/test_engine_contract.py) runs against it as against F&F.
"""

from pathlib import Path

import numpy as np
import pytest
import test_engine_contract as contract

from ffloop.config import load_config
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.ffgs import FFGS, GSSettings
from ffloop.ff.reference import ReferenceFFGS
from ffloop.optics.fourier import mft_matrix
from ffloop.optics.pupils import make_pupil
from ffloop.simulate import ClosedLoop, simulate

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SPHERE = CONFIGS / "sphere-dtts-sim.toml"
N, FOV, Q = contract.N, contract.FOV, contract.Q
images = contract.images  # the contract's frames, a fixture here too


def sphere_loop(n_gs_iterations: int, overrides: tuple[str, ...] = ()) -> ClosedLoop:
    # Leak 0, as measured for the thresholds below: with the SPHERE configuration's 0.01 the
    # amplitude estimate moves more slowly (a dimmed-quadrant ratio of 0.98 after 40 frames).
    cfg = load_config(
        SPHERE, ['ff.algorithm="ff-gs"', "ff.leak=0", "ff.slow_stack_frames=0", *overrides]
    )
    loop = ClosedLoop(cfg)
    loop.engine.update(n_gs_iterations=n_gs_iterations)
    return loop


def dim_quadrant(loop: ClosedLoop) -> None:
    """One quadrant of the bench pupil reflects 30 % less light (amplitude 0.7)."""
    n = loop.bench.n_px
    y, x = np.mgrid[:n, :n] / n - 0.5
    loop.bench.set_apodisation(np.where((x > 0) & (y > 0), 0.7, 1.0))


def seen_amplitude(loop: ClosedLoop) -> np.ndarray:
    """The bench's amplitude on the F&F grid, as the camera's field of view can resolve it:
    averaged onto the grid (240 bench pixels = 6 x 40), then through the same forward and
    inverse focal-plane transform the engine uses."""
    e, amplitude = loop.engine, loop.bench.amplitude
    m, f = e.n_pupil_px, amplitude.shape[0] // e.n_pupil_px
    truth = amplitude.reshape(m, f, m, f).mean(axis=(1, 3))
    q = e.geometry.sampling_px_per_lod
    fwd, inv = mft_matrix(m, e.fov_px, q), mft_matrix(m, e.fov_px, q, inverse=True)
    return (inv @ (fwd @ truth @ fwd.T) @ inv.T).real


def test_it_recovers_a_dimmed_quadrant_of_the_pupil():
    """The amplitude estimate finds the quadrant that reflects 30 % less, where it is.

    Thresholds: the estimate is compared with the truth as the 32-pixel field of view can
    see it (9 lambda/D across: the pupil resolved to ~4 px of 40), inside 3/4 of the pupil
    radius (the edge is blurred alike in both). The assumed pupil, flat there, correlates
    with nothing and reads the quadrant as bright as the rest (ratio 1). After 40 frames
    this bench gives a correlation of 0.74 and a ratio of 0.93 (the running average goes on
    towards the truth's 0.70 over the next frames): we ask more than 0.6 and less than 0.96,
    many times the scatter between runs away from the flat start.
    """
    loop = sphere_loop(GSSettings().n_gs_iterations)
    dim_quadrant(loop)
    list(loop.run(40))
    e = loop.engine
    truth = seen_amplitude(loop)
    m = e.n_pupil_px
    yy, xx = np.mgrid[:m, :m] - (m - 1) / 2
    core = (e.pupil > 0.999) & (np.hypot(xx, yy) < 0.75 * m / 2)
    estimate = e.amplitude_estimate
    assert np.corrcoef(estimate[core], truth[core])[0, 1] > 0.6
    quadrant, opposite = core & (xx > 2) & (yy > 2), core & (xx < -2) & (yy < -2)
    assert estimate[quadrant].mean() / estimate[opposite].mean() < 0.96
    assert np.all((estimate >= 0) & (estimate <= 1)) and not estimate[e.pupil == 0].any()


def test_without_gs_steps_the_amplitude_stays_the_assumed_pupil():
    loop = sphere_loop(0)
    dim_quadrant(loop)
    list(loop.run(5))
    np.testing.assert_array_equal(loop.engine.amplitude_estimate, np.clip(loop.engine.pupil, 0, 1))
    assert not loop.engine.last_used_gs


def test_the_gs_steps_lift_the_extreme_low_wind_effect_where_ff_stalls():
    """600 nm of piston on two opposite quadrants at 1536 nm (S/N 500): far from F&F's small
    phase. After 10 corrections F&F alone (no GS step) is at ~0.77 true Strehl, FF-GS at
    ~0.89 on this bench; 0.05 apart is many times the frame-to-frame scatter (~0.01)."""
    overrides = ('bench.lwe_pattern="extreme"', "bench.snr=500")
    strehl = {}
    for n_gs in (0, GSSettings().n_gs_iterations):
        records = list(sphere_loop(n_gs, overrides).run(10))
        strehl[n_gs] = records[-1].strehl
    assert strehl[GSSettings().n_gs_iterations] > strehl[0] + 0.05


@pytest.mark.parametrize("filt", ["adaptive", "none"])
def test_at_low_s_n_it_leaves_the_estimate_to_ff(filt):
    """S/N 10: the adaptive filter trusts only the PSF core, too little to retrieve a field
    from; GS would fit the noise (at S/N 20 without this rule the loop fell from 0.75 to
    0.67 before converging), so every step is F&F's. With the filter off the same reach is
    read from F&F's noise estimate (without it, GS ran at every S/N: Fig. 5 without the
    filter at S/N 20 ended 2.5 points below F&F, docs/paper-results.md)."""
    cfg = load_config(
        CONFIGS / "mithic-sim.toml",
        ['ff.algorithm="ff-gs"', "bench.snr=10", f'ff.filter="{filt}"'],
    )
    loop = ClosedLoop(cfg)
    used = []
    for _ in loop.run(6):
        used.append(loop.engine.last_used_gs)
    e = loop.engine
    assert e.last_trusted_radius_px / e.geometry.sampling_px_per_lod < e.gs.min_trusted_radius_lod
    assert not any(used)


@pytest.mark.parametrize(
    "ratio, dips", [(GSSettings().min_even_diversity_ratio, False), (0.0, True)]
)
def test_a_pair_with_too_little_even_diversity_leaves_the_step_to_ff(ratio, dips):
    """Fig. 5 at S/N 100 (PTT basis, 32 px: the filter trusts 1.5 lambda/D), bench seed 3. The
    first pair's diversity (F&F's first correction) has an even part of 0.03 rad against an even
    GS change of 0.18 rad: GS cannot tell that change from its twin and, used, takes the loop
    from 0.79 to 0.68, below its start of 0.75; refused, the loop never falls below its start.
    The rule removes this dip on 5 of 7 seeds, not all (docs/paper-results.md)."""
    cfg = load_config(
        CONFIGS / "mithic-sim.toml",
        [
            'ff.algorithm="ff-gs"',
            "bench.seed=3",
            "bench.snr=100",
            "bench.low_order_rms_nm=0",
            'bench.apodiser="none"',
            'ff.basis="ptt"',
            f"ff.gs.min_even_diversity_ratio={ratio}",
        ],
    )
    strehl = [r.strehl for r in ClosedLoop(cfg).run(4)]
    assert (min(strehl[1:]) < strehl[0] - 0.03) == dips


@pytest.mark.parametrize("config", ["sphere-dtts-sim", "mithic-sim"])
def test_the_closed_loop_converges_with_ff_gs(config):
    cfg = load_config(CONFIGS / f"{config}.toml", ['ff.algorithm="ff-gs"'])
    records, summary = simulate(cfg, 25)
    assert summary["iterations_to_90"] is not None and summary["iterations_to_90"] <= 10
    assert min(r.strehl for r in records[10:]) > 0.9


# -- the step's own rules, on a small synthetic pupil ------------------------------------


def engines(**gs):
    geometry = FFGeometry(
        pupil=make_pupil("vlt", N), fov_px=FOV, sampling_px_per_lod=Q, n_zernike=20
    )
    return FastAndFurious(geometry, FFSettings()), FFGS(geometry, FFSettings(), GSSettings(**gs))


def run(engine, images) -> np.ndarray:
    applied = np.zeros((N, N))
    for image in images:
        applied = engine.step(image, applied).copy()
    return applied


@pytest.mark.parametrize(
    "gs", [{"n_gs_iterations": 0}, {"max_misfit_ratio": 1e-9}, {"min_even_diversity_ratio": 10.0}]
)
def test_without_a_reliable_gs_result_it_is_ff(images, gs):
    """No GS step, or a GS result that never explains the images well enough: F&F's own
    estimate, integrated the same way."""
    ff, ffgs = engines(**gs)
    np.testing.assert_allclose(run(ffgs, images), run(ff, images), rtol=0, atol=1e-9)
    assert not ffgs.last_used_gs


def test_the_first_step_after_a_reset_is_ffs_and_the_next_use_the_image_pair(images):
    ff, ffgs = engines()
    first = ffgs.step(images[0], np.zeros((N, N))).copy()
    np.testing.assert_allclose(first, ff.step(images[0], np.zeros((N, N))), atol=1e-9)
    assert not ffgs.last_used_gs and np.isnan(ffgs.last_misfit_gs)
    ffgs.step(images[1], first)
    assert ffgs.last_used_gs and ffgs.last_misfit_gs <= ffgs.last_misfit_ff
    ffgs.reset()
    ffgs.step(images[2], first)
    assert not ffgs.last_used_gs


@pytest.mark.parametrize("ops", [("transpose",), ("flip_y", "flip_x")])
def test_a_camera_it_is_told_is_turned_reads_as_an_unturned_one(images, ops):
    """GS reads the camera frame through F&F's orientation (its own table of it): a turned
    camera it is told of gives the commands and GS choices of an unturned one."""

    def camera(img):  # the camera's view of the F&F-frame image
        for op in reversed(ops):
            img = {"flip_x": img[:, ::-1], "flip_y": img[::-1, :], "transpose": img.T}[op]
        return np.ascontiguousarray(img)

    pupil = make_pupil("vlt", N)
    told, plain = (
        FFGS(FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=Q, n_zernike=20, **kw))
        for kw in ({"orientation": ops}, {})
    )
    applied = np.zeros((N, N))
    for image in images:
        command = told.step(camera(image), applied).copy()
        np.testing.assert_allclose(command, plain.step(image, applied), rtol=0, atol=1e-9)
        assert told.last_used_gs == plain.last_used_gs
        applied = command
    assert plain.last_used_gs


def converged_commands(images, **gs) -> tuple[dict, FFGS]:
    """The second step's command on the contract frames by F&F alone (``ff``), by FF-GS
    keeping all of GS's change (``whole``) and by FF-GS with the converged gate always on
    and ``gs`` (``weighted``, returned)."""
    _, ff = engines(n_gs_iterations=0)
    _, whole = engines(converged_strehl=2.0)
    _, weighted = engines(converged_strehl=0.0, **gs)
    first = engines()[0].step(images[0], np.zeros((N, N))).copy()
    commands = {}
    for name, engine in (("ff", ff), ("whole", whole), ("weighted", weighted)):
        engine.step(images[0], np.zeros((N, N)))
        commands[name] = engine.step(images[1], first).copy()
    assert whole.last_used_gs and whole.last_gs_weight == 1.0
    assert weighted.last_used_gs and weighted.last_strehl >= GSSettings().converged_strehl
    gs_change = commands["whole"] - commands["ff"]
    assert np.abs(gs_change).max() > 1e-3
    # the control law is linear in the estimate: the command lies as far from F&F's
    # towards the whole GS one as the weight says
    np.testing.assert_allclose(
        commands["weighted"] - commands["ff"],
        weighted.last_gs_weight * gs_change,
        rtol=0,
        atol=1e-9,
    )
    return commands, weighted


def test_once_converged_it_keeps_of_gs_change_its_misfit_gain(images):
    """These frames (0.1 rad per pixel) read as converged (F&F's Strehl estimate ~0.99): GS's
    change to F&F's estimate is kept in proportion 1 - misfit_gs / misfit_ff when the image's
    S/N is below ``converged_snr`` (here set above the frames' ~6000). Turned off
    (converged_strehl above 1), all of it is kept."""
    _, weighted = converged_commands(images, converged_snr=1e5)
    assert weighted._image_snr() < 1e5
    weight = 1.0 - weighted.last_misfit_gs / weighted.last_misfit_ff
    assert 0.0 < weight < 0.9
    assert weighted.last_gs_weight == pytest.approx(weight, rel=1e-9)


def test_once_converged_at_a_high_snr_it_keeps_less_of_gs_change(images):
    """At the frames' S/N (~6000 as F&F reads it, Table 1 row 9's) the converged misfit GS
    removes is mostly the model's own error: the misfit-gain weight is scaled down by
    converged_snr / S/N (the gate before kept the whole misfit gain, ~0.3 here)."""
    _, weighted = converged_commands(images)
    weight = 1.0 - weighted.last_misfit_gs / weighted.last_misfit_ff
    assert 0.0 < weighted.last_gs_weight < 0.1 * weight
    snr = weighted._image_snr()
    assert 1000 < snr < 1e5
    expected = weight * GSSettings().converged_snr / snr
    assert weighted.last_gs_weight == pytest.approx(expected, rel=1e-9)


def test_without_the_filter_gs_trusts_the_image_as_the_filter_would(images):
    """The filter off for F&F: GS still reads each pixel through the window the adaptive
    filter would have used, its reach from F&F's noise estimate of the same frame (unfiltered,
    at Fig. 5's S/N 500 GS fitted the outer rings' noise and ended 0.4 point below F&F)."""
    geometry = FFGeometry(
        pupil=make_pupil("vlt", N), fov_px=FOV, sampling_px_per_lod=Q, n_zernike=20
    )
    adaptive, off = (FFGS(geometry, FFSettings(filter=f)) for f in ("adaptive", "none"))
    noisy = images[0] + np.random.default_rng(1).normal(0, 30, images[0].shape)
    for engine in (adaptive, off):
        engine.step(noisy, np.zeros((N, N)))
    assert off.last_trusted_radius_px == pytest.approx(adaptive.last_cutoff_px, rel=1e-9)
    assert 0.0 < off.last_trusted_radius_px < FOV / 2
    # the step's image as GS reads it, [w I, w] (now the next step's previous one)
    read_off, read_adaptive = off._prev_focal, adaptive._prev_focal
    np.testing.assert_allclose(read_off[1], read_adaptive[1], rtol=0, atol=1e-7)
    np.testing.assert_allclose(
        read_off[0], read_adaptive[0], rtol=0, atol=1e-6 * read_adaptive[0].max()
    )
    assert read_off[1].min() < 0.01


def test_its_settings_are_validated_and_named(images):
    _, ffgs = engines()
    ffgs.update(n_gs_iterations=3, gain=0.5)
    assert ffgs.gs.n_gs_iterations == 3 and ffgs.settings.gain == 0.5
    for bad in (
        {"n_gs_iterations": -1},
        {"amplitude_weight": 0.0},
        {"max_misfit_ratio": 2.0},
        {"amplitude_smoothing_px": -1.0},
        {"min_trusted_radius_lod": -1.0},
        {"converged_strehl": -0.1},
        {"converged_snr": 0.0},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ffgs.update(**bad, gain=0.25)
        assert ffgs.settings.gain == 0.5 and ffgs.gs.n_gs_iterations == 3


# -- the fast GS iterations against the straightforward ones -----------------------------


@pytest.mark.parametrize(
    ("n", "fov", "basis", "tip_tilt"),
    [
        (32, 32, "ptt+zernike", "control"),  # even grids: the focal row without a mirror
        (32, 31, "zernike", "ignore"),  # an odd focal grid: its centre row is its own mirror
        (33, 31, "ptt+zernike", "control"),  # an odd pupil grid: so is its centre row
        (24, 21, "none", "control"),  # the zonal estimate
    ],
)
def test_the_folded_float32_iterations_agree_with_the_plain_ones(n, fov, basis, tip_tilt):
    """gs_kernels' folded transforms and fused passes against ReferenceFFGS's full complex
    double-precision products, step by step on the same frames (a quadrant dimmed to 0.7,
    0.1 rad of phase per pixel).

    Tolerance: the fast path computes in float32 (resolution 6e-8) over sums of ~10^3
    terms, through two GS iterations; the two agree to ~3e-7 rad on the commands and 3e-8
    on the amplitude. We allow 1e-5 rad and 1e-6: a wrong sign, mirror or index moves them
    by the size of the correction (1e-2 rad or more) or of the amplitude change (1e-3)."""
    pupil = make_pupil("vlt", n)
    geometry = FFGeometry(pupil=pupil, fov_px=fov, sampling_px_per_lod=Q, basis=basis, n_zernike=15)
    settings = FFSettings(global_tip_tilt=tip_tilt)
    fast = FFGS(geometry, settings)
    plain = ReferenceFFGS(geometry, FFSettings(**settings.__dict__))
    mft = mft_matrix(n, fov, Q)
    y, x = np.mgrid[:n, :n] / n - 0.5
    amplitude = pupil * np.where((x > 0) & (y > 0), 0.7, 1.0)
    rng = np.random.default_rng(5)
    applied = np.zeros((n, n))
    used = []
    for _ in range(6):
        phase = rng.normal(0, 0.1, (n, n)) * (pupil > 0)
        image = np.abs(mft @ (amplitude * np.exp(1j * phase)) @ mft.T) ** 2 * 1e5
        image += rng.normal(0, 1, image.shape)
        command = fast.step(image, applied).copy()
        np.testing.assert_allclose(command, plain.step(image, applied), rtol=0, atol=1e-5)
        np.testing.assert_allclose(fast.amplitude_estimate, plain.amplitude_estimate, atol=1e-6)
        np.testing.assert_allclose(fast.coefficients, plain.coefficients, rtol=0, atol=1e-5)
        assert fast.last_used_gs == plain.last_used_gs
        for name in ("last_misfit_ff", "last_misfit_gs"):
            np.testing.assert_allclose(getattr(fast, name), getattr(plain, name), rtol=1e-4)
        used.append(fast.last_used_gs)
        applied = command
    assert sum(used) >= 3
