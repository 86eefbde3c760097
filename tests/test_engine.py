"""The F&F engine on a minimal optical model (the MFT at the engine's own resolution).

Each convention that breaks F&F silently has a test here that fails when it is broken:
the reflection centre on even grids, the image orientation against the transform, and
the normalisation window.
"""

import contextlib

import numpy as np
import pytest

from ffloop.ff import engine as engine_module
from ffloop.ff.engine import FastAndFurious, FFGeometry, FFSettings
from ffloop.ff.reference import FftwReferenceFF, ReferenceFF
from ffloop.optics.fourier import mft_matrix, point_reflect, point_reflect_index
from ffloop.optics.modes import segment_ptt_modes, zernike_modes
from ffloop.optics.pupils import clear_pupil, vlt_pupil

N_PX, FOV, SAMPLING = 40, 32, 3.5


class TinyBench:
    """Phase screen + command -> noiseless or noisy image, on the engine's grid."""

    def __init__(self, pupil, aberration_rad, snr=None, seed=0, transform=None):
        self.pupil, self.aberration = pupil, aberration_rad
        self.w = mft_matrix(pupil.shape[0], FOV, SAMPLING)
        self.snr = snr
        self.rng = np.random.default_rng(seed)
        self.transform = transform or (lambda img: img)
        e0 = self.w @ pupil @ self.w.T
        self.peak = abs(e0[FOV // 2, FOV // 2]) ** 2

    def image(self, command):
        field = self.w @ (self.pupil * np.exp(1j * (self.aberration + command))) @ self.w.T
        img = np.abs(field) ** 2 / self.peak
        if self.snr is not None:
            img = self.rng.poisson(img * self.snr * 10.0) + self.rng.normal(0, 10.0, img.shape)
        return self.transform(img)

    def strehl(self, command):
        e = (self.pupil * np.exp(1j * (self.aberration + command))).sum() / self.pupil.sum()
        return abs(e) ** 2


def lwe_like(pupil, pv_rad, seed=0, rotation_deg=0.0):
    rng = np.random.default_rng(seed)
    modes = segment_ptt_modes(pupil.shape[0], rotation_deg)
    phase = np.tensordot(rng.standard_normal(12), modes, axes=1)
    inside = pupil > 0.5
    return phase * pv_rad / (phase[inside].max() - phase[inside].min())


def low_order(pupil, rms_rad, seed=1):
    rng = np.random.default_rng(seed)
    z = np.tensordot(rng.standard_normal(19), zernike_modes(19, pupil.shape[0], first=4), axes=1)
    return z * rms_rad / z[pupil > 0.5].std()


def run_loop(engine, bench, iterations):
    cmd = np.zeros((N_PX, N_PX))
    strehls = [bench.strehl(cmd)]
    for _ in range(iterations):
        # A frame without positive flux (very low S/N) is rejected: hold.
        with contextlib.suppress(ValueError):
            cmd = engine.step(bench.image(cmd), cmd).copy()
        strehls.append(bench.strehl(cmd))
    return np.array(strehls)


def make_engine(pupil, basis="ptt+zernike", **kw):
    settings = {k: kw.pop(k) for k in list(kw) if k in FFSettings.__dataclass_fields__}
    geometry = FFGeometry(pupil=pupil, fov_px=FOV, sampling_px_per_lod=SAMPLING, basis=basis, **kw)
    return FastAndFurious(geometry, FFSettings(**settings))


@pytest.fixture(scope="module")
def vlt():
    return vlt_pupil(N_PX)


@pytest.mark.parametrize("basis", ["ptt", "zernike", "ptt+zernike", "none"])
def test_converges_on_lwe_and_low_order(vlt, basis):
    aberration = lwe_like(vlt, 2.0) + (low_order(vlt, 0.3) if basis != "ptt" else 0.0)
    strehls = run_loop(make_engine(vlt, basis), TinyBench(vlt, aberration), 15)
    assert strehls[0] < 0.75
    assert strehls[-1] > 0.9
    assert strehls[-1] > strehls[0] + 0.15


def test_optimised_step_matches_reference_step(vlt):
    """The fused, folded, float32 engine computes what the plain padded-FFT step does."""
    for basis in ("ptt+zernike", "none"):
        engine = make_engine(vlt, basis)
        ref = ReferenceFF(engine.geometry, FFSettings())
        fftw = FftwReferenceFF(engine.geometry, FFSettings())
        bench = TinyBench(vlt, lwe_like(vlt, 2.0) + low_order(vlt, 0.3), snr=200)
        cmd = np.zeros((N_PX, N_PX))
        for _ in range(4):
            img = bench.image(cmd)
            c_ref = ref.step(img, cmd)
            np.testing.assert_allclose(fftw.step(img, cmd), c_ref, atol=1e-12)
            c_engine = engine.step(img, cmd).copy()
            np.testing.assert_allclose(c_engine, c_ref, atol=2e-5 * np.abs(c_ref).max())
            cmd = c_engine


def test_optimised_step_matches_reference_step_on_an_odd_grid(vlt):
    """On an odd grid every pixel has a mirror and the axis is the array centre."""
    fov = FOV + 1
    w = mft_matrix(N_PX, fov, SAMPLING)
    aberration = lwe_like(vlt, 2.0) + low_order(vlt, 0.3)
    rng = np.random.default_rng(6)
    for basis in ("ptt+zernike", "none"):
        geometry = FFGeometry(pupil=vlt, fov_px=fov, sampling_px_per_lod=SAMPLING, basis=basis)
        engine, ref = FastAndFurious(geometry), ReferenceFF(geometry)
        cmd = np.zeros((N_PX, N_PX))
        for _ in range(4):
            img = np.abs(w @ (vlt * np.exp(1j * (aberration + cmd))) @ w.T) ** 2 / engine.a0**2
            img = img * 2e3 + rng.normal(0, 1.0, img.shape)
            c_ref = ref.step(img, cmd)
            c_engine = engine.step(img, cmd).copy()
            np.testing.assert_allclose(c_engine, c_ref, atol=2e-5 * np.abs(c_ref).max())
            cmd = c_engine


def test_even_aberration_improves_from_the_first_iteration():
    """sign(v0) = sign(a) with no diversity yet; the diversity then resolves the sign."""
    pupil = clear_pupil(N_PX)
    focus = zernike_modes(3, N_PX, first=4)[0] * 0.3  # even: invisible to the odd part
    strehls = run_loop(make_engine(pupil, "zernike", gain=1.0), TinyBench(pupil, focus), 5)
    assert strehls[1] > strehls[0]
    assert strehls[-1] > 0.99


def test_reflection_is_about_the_zero_frequency_pixel(vlt):
    engine = make_engine(vlt)
    a = engine.a
    np.testing.assert_allclose(point_reflect(a)[1:, 1:], a[1:, 1:], atol=1e-12)
    # The plain flip reflects about the array centre, half a pixel off the axis.
    assert np.abs(a[::-1, ::-1] - a).max() > 0.1
    idx = point_reflect_index(a.shape)
    np.testing.assert_array_equal(a.ravel()[idx].reshape(a.shape), point_reflect(a))


def test_wrong_reflection_centre_breaks_the_loop(vlt, monkeypatch):
    """Failing case: reflecting with x[::-1, ::-1] on an even grid stalls the loop.

    The plain flip reflects about a point half a pixel off the axis, so F&F converges to
    a wrong tip-tilt zero point and plateaus well below the diffraction limit.
    """
    aberration = lwe_like(vlt, 2.0) + low_order(vlt, 0.3)
    good = run_loop(make_engine(vlt), TinyBench(vlt, aberration), 15)
    # The engine builds its pixel pairs (kernels.fields' slots) from this index.
    monkeypatch.setattr(
        engine_module,
        "point_reflect_index",
        lambda shape: np.arange(shape[0] * shape[1])[::-1].copy(),
    )
    bad = run_loop(make_engine(vlt), TinyBench(vlt, aberration), 15)
    assert good[-1] > 0.97
    assert bad[-1] < 0.92


@pytest.mark.parametrize("ops", [("flip_x",), ("transpose",), ("flip_y", "flip_x")])
def test_image_orientation_must_match_the_transform(vlt, ops):
    """A camera that flips or transposes the image diverges unless F&F is told."""
    aberration = lwe_like(vlt, 2.0) + low_order(vlt, 0.3)

    def camera(img):  # the camera's view of the F&F-frame image
        for op in reversed(ops):
            img = {"flip_x": img[:, ::-1], "flip_y": img[::-1, :], "transpose": img.T}[op]
        return np.ascontiguousarray(img)

    told = run_loop(
        make_engine(vlt, orientation=ops), TinyBench(vlt, aberration, transform=camera), 12
    )
    untold = run_loop(make_engine(vlt), TinyBench(vlt, aberration, transform=camera), 12)
    assert told[-1] > 0.9
    assert untold[-1] < told[-1] - 0.2


def test_perfect_psf_gives_no_correction_only_with_matching_normalisation(vlt):
    """Image and reference normalised on the same window: a perfect PSF asks for nothing.

    Failing case: normalising the reference on a larger window (its total energy) than
    the image (the FOV) makes F&F see a Strehl deficit and inject a spurious even phase.
    """
    bench = TinyBench(vlt, np.zeros((N_PX, N_PX)))
    zero = np.zeros((N_PX, N_PX))
    engine = make_engine(vlt, filter="none")
    assert np.abs(engine.step(bench.image(zero), zero)).max() < 1e-3

    broken = make_engine(vlt, filter="none")
    w_big = mft_matrix(N_PX, 4 * FOV, SAMPLING)
    a_big = (w_big @ broken.pupil @ w_big.T).real / broken.a0
    assert (a_big**2).sum() > 1.01 * broken.a2_sum
    broken.a2_sum = float((a_big**2).sum())  # reference normalised on a 4x larger window
    assert np.abs(broken.step(bench.image(zero), zero)).max() > 0.05


def test_diversity_is_the_applied_command_not_the_requested_one(vlt):
    """Clipping on the corrector: feeding back what was applied keeps the loop converging."""
    aberration = lwe_like(vlt, 2.0)
    engine = make_engine(vlt, "ptt")
    bench = TinyBench(vlt, aberration)
    applied = np.zeros((N_PX, N_PX))
    for _ in range(15):
        requested = engine.step(bench.image(applied), applied)
        applied = np.clip(requested, -0.9, 0.9)  # a corrector with limited stroke
    assert bench.strehl(applied) > 0.8


def test_adaptive_filter_keeps_low_snr_loop_stable(vlt):
    aberration = lwe_like(vlt, 1.5)
    for seed in range(3):
        strehls = run_loop(
            make_engine(vlt, "ptt"), TinyBench(vlt, aberration, snr=5, seed=seed), 50
        )
        assert strehls[-1] >= strehls[0]
        assert strehls.min() >= strehls[0] - 0.05


def test_reference_offset_moves_the_tip_tilt_zero_point():
    """A sub-pixel reference centre: F&F converges to a PSF centred there, not on the pixel."""
    pupil = clear_pupil(N_PX)
    offset = (0.3, -0.4)  # px (y, x)
    engine = make_engine(pupil, "zernike", reference_offset_px=offset)
    bench = TinyBench(pupil, low_order(pupil, 0.3))
    cmd = np.zeros((N_PX, N_PX))
    for _ in range(15):
        cmd = engine.step(bench.image(cmd), cmd).copy()
    img = bench.image(cmd)
    yy, xx = np.mgrid[:FOV, :FOV]
    core = np.hypot(yy - FOV // 2, xx - FOV // 2) < 4
    cy = (img * yy)[core].sum() / img[core].sum() - FOV // 2
    cx = (img * xx)[core].sum() / img[core].sum() - FOV // 2
    assert abs(cy - offset[0]) < 0.1 and abs(cx - offset[1]) < 0.1


def test_settings_validate_and_update():
    engine = make_engine(clear_pupil(N_PX))
    with pytest.raises(ValueError, match="gain"):
        engine.update(gain=1.5)
    with pytest.raises(ValueError, match="filter"):
        engine.update(filter="median")
    engine.update(gain=0.3, epsilon=1e-2)
    assert engine.settings.gain == 0.3
    with pytest.raises(ValueError, match="basis"):
        FFGeometry(pupil=clear_pupil(N_PX), fov_px=FOV, sampling_px_per_lod=SAMPLING, basis="pt")


def test_step_rejects_an_image_without_flux():
    engine = make_engine(clear_pupil(N_PX))
    with pytest.raises(ValueError, match="flux"):
        engine.step(np.zeros((FOV, FOV)), np.zeros((N_PX, N_PX)))


@pytest.mark.parametrize("basis", ["ptt+zernike", "none"])
def test_step_allocates_no_arrays(vlt, basis):
    """Work arrays are made once: 200 steps allocate less than one focal-plane array."""
    import tracemalloc

    engine = make_engine(vlt, basis)
    bench = TinyBench(vlt, lwe_like(vlt, 1.0), snr=100)
    images = [bench.image(np.zeros((N_PX, N_PX))) for _ in range(4)]
    cmd = np.zeros((N_PX, N_PX))
    for img in images:
        engine.step(img, cmd)
    tracemalloc.start()
    try:
        for i in range(200):
            engine.step(images[i % 4], cmd)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < FOV * FOV * 8


def test_fftw_wisdom_is_kept_on_disk(vlt, tmp_path, monkeypatch):
    monkeypatch.setenv("FFLOOP_CACHE", str(tmp_path))
    geometry = FFGeometry(pupil=vlt, fov_px=FOV, sampling_px_per_lod=SAMPLING)
    FftwReferenceFF(geometry)
    wisdom = tmp_path / "fftw_wisdom.npy"
    assert wisdom.exists() and wisdom.stat().st_size > 0
    FftwReferenceFF(geometry)  # loads it back
    assert wisdom.exists()


def test_leak_pulls_an_invisible_command_back_to_zero(vlt):
    """A piston command leaves the image perfect: only the leak acts, halving it per step."""
    bench = TinyBench(vlt, np.zeros((N_PX, N_PX)))
    engine = make_engine(vlt, leak=0.5)
    applied = np.full((N_PX, N_PX), 0.4)
    for k in range(1, 4):
        applied = engine.step(bench.image(applied), applied).copy()
        assert np.abs(applied[vlt > 0.5] - 0.4 * 0.5**k).max() < 0.01


def test_priming_runs_the_step_and_changes_nothing(vlt, monkeypatch):
    """Two engines in lockstep, one primed before every step: the same commands, bit for bit,
    and the primed one's state is untouched by each priming; the step did run."""
    primed, plain = make_engine(vlt), make_engine(vlt)
    bench = TinyBench(vlt, lwe_like(vlt, 2.0) + low_order(vlt, 0.3), snr=200)
    calls = []
    original = engine_module.modal_kernels.step_modal
    monkeypatch.setattr(
        engine_module.modal_kernels, "step_modal", lambda *a: calls.append(1) or original(*a)
    )
    cmd = np.zeros((N_PX, N_PX))
    for i in range(4):
        state = [primed._f64.copy(), primed._f32.copy(), primed.coefficients.copy()]
        estimates = (primed.iteration, primed.last_strehl, primed.last_cutoff_px)
        primed.prime(0.5 * cmd)
        assert len(calls) == 3 * i + 1  # each earlier iteration: a priming and two steps
        np.testing.assert_array_equal(primed._f64, state[0])
        np.testing.assert_array_equal(primed._f32, state[1])
        np.testing.assert_array_equal(primed.coefficients, state[2])
        assert (primed.iteration, primed.last_strehl, primed.last_cutoff_px) == pytest.approx(
            estimates, nan_ok=True
        )
        img = bench.image(cmd)
        command = primed.step(img, cmd).copy()
        np.testing.assert_array_equal(command, plain.step(img, cmd))
        cmd = command
