"""The simulated cameras and actuators: contracts, fault knobs, and what the bench sees.

Every simulated driver passes the same contract as the real ones (``contract.py``). The rest
checks what only a simulator can show: the frame a camera delivers carries the id of the command
that had settled when it was exposed, the bench holds exactly what ``Applied`` reports, and each
fault knob does what it says.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from contract import ActuatorContract, CameraContract, smooth_pattern

from ffloop.config import load_config
from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera, FrameMeta
from ffloop.drivers.errors import ActuatorError, CameraError, CommandRejected, FrameTimeout
from ffloop.drivers.factory import build_camera
from ffloop.drivers.sim.actuators import SimSaxoActuator, SimSlmActuator
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.cameras import READOUT_TIMER_SLACK_NS, SimHawaiiCamera
from ffloop.drivers.sim.coolsnap import (
    COOLSNAP_FULL_FRAME_RATE_HZ,
    SimCoolsnapCamera,
    coolsnap_readout_s,
)
from ffloop.drivers.sim.correctors import grid_coordinates
from ffloop.drivers.sim.shared import SimulatedBench

MITHIC = Path(__file__).resolve().parents[2] / "configs" / "mithic-sim.toml"

TWO_PI = 2 * math.pi
N = 48
PANEL = (300, 320)  # a small SLM panel around the 273-px beam: quicker than the full 1024x1272


def hawaii_bench(**changes: Any) -> SimulatedBench:
    """Aberration-free DTTS bench (VLT pupil, DM, Hawaii 32x32 at 3.5, 100 Hz nominal)."""
    spec = BenchSpec.dtts(lwe_pv_nm=0.0, ff_pupil_px=N, frame_rate_hz=100.0, snr=200.0)
    for key, value in changes.items():
        setattr(spec, key, value)
    return SimulatedBench.of(OpticalBench.from_spec(spec))


def coolsnap_bench(native: bool = False, **changes: Any) -> SimulatedBench:
    """Aberration-free MITHIC bench; ``native``: the detector delivers 9.6 px per lambda/D."""
    spec = BenchSpec.mithic(lwe_pv_nm=0.0, ff_pupil_px=N, snr=300.0)
    if native:
        spec.sampling_px_per_lod = 9.6
        spec.fov_px = 99
    for key, value in changes.items():
        setattr(spec, key, value)
    return SimulatedBench.of(OpticalBench.from_spec(spec))


# Benches shared by the contract tests of one driver (cheaper than one per test). Each camera
# sets its exposure and rate on the bench it is built on; nothing is applied to camera benches.
@pytest.fixture(scope="module")
def hawaii_camera_bench() -> SimulatedBench:
    return hawaii_bench()


@pytest.fixture(scope="module")
def coolsnap_camera_bench() -> SimulatedBench:
    return coolsnap_bench()


@pytest.fixture(scope="module")
def native_camera_bench() -> SimulatedBench:
    return coolsnap_bench(native=True)


@pytest.fixture(scope="module")
def slm_bench() -> SimulatedBench:
    return coolsnap_bench()


@pytest.fixture(scope="module")
def dm_bench() -> SimulatedBench:
    return hawaii_bench()


def peak_yx(frame: np.ndarray) -> tuple[int, int]:
    y, x = np.unravel_index(np.nanargmax(frame), frame.shape)
    return int(y), int(x)


@contextlib.contextmanager
def replayed_renders(camera: Camera, count: int) -> Iterator[None]:
    """Render ``count`` frames first, then let the camera copy them: the bench (the simulated
    device, which allocates for its photon noise) is then out of the traced reads."""
    frames = []
    for _ in range(count):
        frame = np.empty(camera.shape, camera.dtype)
        camera._render(frame)  # type: ignore[attr-defined]
        frames.append(frame)
    queue = iter(frames)

    def replay(out: np.ndarray) -> bool:
        np.copyto(out, next(queue))
        return False

    camera._render = replay  # type: ignore[attr-defined]
    try:
        yield
    finally:
        del camera._render  # type: ignore[attr-defined]


class SimCameraContract(CameraContract):
    """What the contract needs from a simulated camera: a stall and the PSF at the centre."""

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        camera.stall_after_frames = camera.frames_delivered  # type: ignore[attr-defined]
        try:
            yield
        finally:
            camera.stall_after_frames = None  # type: ignore[attr-defined]

    @contextlib.contextmanager
    def prepared_frames(self, camera: Camera, count: int) -> Iterator[None]:
        with replayed_renders(camera, count):
            yield

    def check_frame(self, out: np.ndarray, meta: FrameMeta) -> None:
        assert np.isfinite(out).all()
        assert meta.exposure_s == pytest.approx(self.exposure_s)
        assert meta.command_id == self.sim.command_id == -1  # nothing applied in these tests
        assert not meta.saturated
        self.check_psf(out)

    def check_psf(self, out: np.ndarray) -> None:
        centre = out.shape[0] // 2, out.shape[1] // 2
        assert np.hypot(*np.subtract(peak_yx(out), centre)) <= 1.5


class TestSimHawaiiCamera(SimCameraContract):
    rate_hz = 100.0

    @pytest.fixture
    def camera(self, hawaii_camera_bench: SimulatedBench) -> Iterator[SimHawaiiCamera]:
        self.sim = hawaii_camera_bench
        self.exposure_s = 0.01
        camera = SimHawaiiCamera(bench=self.sim, exposure_s=0.01)
        yield camera
        camera.close()


class TestSimCoolsnapCamera(SimCameraContract):
    """Frames binned by the camera to 3.3 px per lambda/D and cropped to 32x32."""

    rate_hz = 100.0

    @pytest.fixture
    def camera(self, coolsnap_camera_bench: SimulatedBench) -> Iterator[SimCoolsnapCamera]:
        self.sim = coolsnap_camera_bench
        self.exposure_s = 2e-3
        camera = SimCoolsnapCamera(bench=self.sim, exposure_s=2e-3)
        yield camera
        camera.close()


class TestSimCoolsnapCameraNativeFrames(SimCameraContract):
    """The CCD's own pixels, a window binned 2x2 on chip, for the worker to bin further."""

    rate_hz = 50.0
    psf_xy = (700, 500)
    roi = (600, 420, 160, 128)

    @pytest.fixture
    def camera(self, native_camera_bench: SimulatedBench) -> Iterator[SimCoolsnapCamera]:
        self.sim = native_camera_bench
        self.exposure_s = 1e-3
        camera = SimCoolsnapCamera(
            bench=self.sim,
            numerical_binning="worker",
            exposure_s=1e-3,
            roi=self.roi,
            binning=(2, 2),
            psf_xy_px=self.psf_xy,
        )
        yield camera
        camera.close()

    def check_psf(self, out: np.ndarray) -> None:
        x0, y0 = self.roi[0], self.roi[1]
        expected = ((self.psf_xy[1] - y0) / 2, (self.psf_xy[0] - x0) / 2)
        assert np.hypot(*np.subtract(peak_yx(out), expected)) <= 1.0


# ---------------------------------------------------------------------- actuator contracts
class TestSimSlmActuator(ActuatorContract):
    @pytest.fixture
    def make_actuator(self, slm_bench: SimulatedBench) -> Iterator[Callable[..., Actuator]]:
        sim = slm_bench
        made: list[SimSlmActuator] = []

        def make(**limits: Any) -> SimSlmActuator:
            made.append(
                SimSlmActuator(
                    panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.0, **limits
                )
            )
            return made[-1]

        yield make
        for actuator in made:
            actuator.close()

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        return np.rint(command_rad * 256 / TWO_PI) * (TWO_PI / 256)


def dm_surface_ff(actuator: SimSaxoActuator) -> np.ndarray:
    """The bench DM's surface at the F&F pixel centres, from its actuators (the truth)."""
    actuator.simulated_bench.settle()
    dm = actuator.bench.corrector
    x = grid_coordinates(actuator.n_pupil)
    g = np.exp(-0.5 * ((x[:, None] - dm.actuator_positions_d[None, :]) / dm.sigma_d) ** 2)
    return g @ dm.actuators_rad @ g.T


class TestSimSaxoActuator(ActuatorContract):
    @pytest.fixture
    def make_actuator(self, dm_bench: SimulatedBench) -> Iterator[Callable[..., Actuator]]:
        sim = dm_bench
        made: list[SimSaxoActuator] = []

        def make(**limits: Any) -> SimSaxoActuator:
            made.append(SimSaxoActuator(bench=sim, settle_time_s=0.0, **limits))
            return made[-1]

        yield make
        for actuator in made:
            actuator.close()

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        assert isinstance(actuator, SimSaxoActuator)
        return dm_surface_ff(actuator)


# ---------------------------------------------------------------------- the shared bench
def test_a_frame_carries_the_command_that_had_settled_when_it_was_exposed() -> None:
    sim = coolsnap_bench()
    camera = SimCoolsnapCamera(bench=sim.bench)  # the raw bench: the same holder is found
    actuator = SimSlmActuator(panel_shape=PANEL, bench=sim.bench, grey_2pi=256, settle_time_s=0.2)
    assert camera.simulated_bench is actuator.simulated_bench is sim
    out = np.empty(camera.shape)
    with camera, actuator:
        camera.start(100.0)
        flat_strehl = sim.true_strehl()  # settles the flat of open()
        before = camera.read_into(out, 1.0)
        assert before.command_id == -1
        reference = out.copy()
        tilt = 3.0 * (np.arange(N)[None, :] - (N - 1) / 2) / N * np.ones((N, 1))
        start = time.monotonic()
        applied = actuator.apply(tilt, 7)
        assert time.monotonic() - start < 0.1  # apply does not wait for the LCOS
        stale = camera.read_into(out, 1.0)
        assert stale.command_id == -1 and time.monotonic() - start < 0.2
        assert peak_yx(out) == peak_yx(reference)
        while (meta := camera.read_into(out, 1.0)).command_id != 7:
            assert meta.timestamp_ns - round(meta.exposure_s * 1e9) < applied.timestamp_ns + 2e8
        assert time.monotonic() - start >= 0.2
        assert meta.timestamp_ns - round(meta.exposure_s * 1e9) >= applied.timestamp_ns + 2e8 - 1e6
        # a tilt of 3 rad PV across the pupil moves the PSF by 3 / (2 pi) lambda/D in x
        shift_px = 3.0 / TWO_PI * camera.sampling_px_per_lod
        dy, dx = np.subtract(peak_yx(out), peak_yx(reference))
        assert dy == 0 and abs(dx - shift_px) <= 1.0
        assert sim.true_strehl() < flat_strehl


def test_blocking_apply_returns_once_settled() -> None:
    sim = coolsnap_bench()
    camera = SimCoolsnapCamera(bench=sim)
    actuator = SimSlmActuator(
        panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.15, block_until_settled=True
    )
    out = np.empty(camera.shape)
    with camera, actuator:
        camera.start(100.0)
        start = time.monotonic()
        actuator.apply(0.5 * smooth_pattern(N, 3), 4)
        assert time.monotonic() - start >= 0.15
        assert sim.pending == 0 and sim.command_id == 4
        camera.read_into(out, 1.0)  # exposure may have begun before apply returned
        assert camera.read_into(out, 1.0).command_id == 4


def test_a_slower_settle_set_at_run_time_is_honoured() -> None:
    sim = coolsnap_bench()
    actuator = SimSlmActuator(panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.0)
    with actuator:
        actuator.settle_time_s = 0.3
        assert actuator.settle_time_s == 0.3
        actuator.apply(0.5 * smooth_pattern(N, 1), 1)
        assert sim.settle() == -1 and sim.pending == 1
        time.sleep(0.3)
        assert sim.settle() == 1
        with pytest.raises(ValueError):
            actuator.settle_time_s = -1.0


def test_a_newer_command_that_settles_first_supersedes_the_pending_one() -> None:
    sim = coolsnap_bench()
    actuator = SimSlmActuator(panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.5)
    with actuator:
        actuator.apply(0.5 * smooth_pattern(N, 1), 1)
        actuator.settle_time_s = 0.0
        actuator.apply(0.3 * smooth_pattern(N, 2), 2)
        assert sim.settle() == 2 and sim.pending == 0


def test_the_registry_of_benches_shares_one_bench_per_bench() -> None:
    bench = OpticalBench.from_spec(BenchSpec.mithic(lwe_pv_nm=0.0, ff_pupil_px=N))
    assert SimulatedBench.of(bench) is SimulatedBench.of(bench)
    assert SimulatedBench.of(SimulatedBench.of(bench)) is SimulatedBench.of(bench)
    with pytest.raises(TypeError):
        SimulatedBench(object())  # type: ignore[arg-type]


# ---------------------------------------------------------------------- camera fault knobs
def test_a_stalled_camera_times_out_then_resumes_after_stall_s() -> None:
    camera = SimHawaiiCamera(bench=hawaii_bench(), stall_after_frames=3, stall_s=0.25)
    out = np.empty(camera.shape)
    with camera:
        camera.start(100.0)
        numbers = [camera.read_into(out, 1.0).frame_number for _ in range(3)]
        assert numbers == [0, 1, 2]
        start = time.monotonic()
        with pytest.raises(FrameTimeout):
            camera.read_into(out, 0.1)
        assert 0.09 <= time.monotonic() - start < 0.2
        meta = camera.read_into(out, 1.0)
        assert time.monotonic() - start >= 0.24
        assert meta.frame_number >= 3 + 24  # frames due during the stall never came
        assert camera.stalled_frames == meta.frame_number - 3
        assert camera.dropped_frames == 0
        assert camera.read_into(out, 1.0).frame_number == meta.frame_number + 1  # one-shot


def test_a_stall_without_end_lasts_until_the_knob_is_cleared() -> None:
    camera = SimHawaiiCamera(bench=hawaii_bench(), stall_after_frames=0)
    out = np.empty(camera.shape)
    with camera:
        camera.start(100.0)
        for _ in range(2):
            with pytest.raises(FrameTimeout):
                camera.read_into(out, 0.05)
        camera.stall_after_frames = None
        meta = camera.read_into(out, 1.0)
        assert meta.frame_number >= 9 and camera.stalled_frames >= 9
        assert camera.dropped_frames == 0


def test_nan_and_saturated_pixels_appear_and_set_the_flag() -> None:
    camera = SimCoolsnapCamera(
        bench=coolsnap_bench(), nan_pixels=[(1, 2)], saturated_pixels=[(30, 4)]
    )
    out = np.empty(camera.shape)
    with camera:
        camera.start(100.0)
        meta = camera.read_into(out, 1.0)
        assert np.isnan(out[1, 2]) and np.isnan(out).sum() == 1
        assert out[30, 4] == camera.saturation_level_e == camera.bench.detector.saturation_e
        assert meta.saturated
        camera.nan_pixels, camera.saturated_pixels = [], []
        meta = camera.read_into(out, 1.0)
        assert np.isfinite(out).all() and not meta.saturated
        with pytest.raises(ValueError):
            camera.nan_pixels = [(32, 0)]


def test_a_long_exposure_saturates_the_14_bit_camera() -> None:
    camera = SimCoolsnapCamera(bench=coolsnap_bench(), exposure_s=1e-3)
    out = np.empty(camera.shape)
    with camera:
        camera.start(20.0)
        dim = camera.read_into(out, 1.0)
        peak = out.max()
        assert not dim.saturated
        camera.stop()
        camera.exposure_s = 0.045  # 45x the flux: the brightest native pixels pass 16 ke-
        camera.start(20.0)
        bright = camera.read_into(out, 1.0)
        assert bright.saturated and bright.exposure_s == 0.045
        assert out.max() > 10 * peak
        with pytest.raises(ValueError, match="frame period"):
            camera.exposure_s = 0.06  # longer than a frame at 20 Hz


def test_a_driver_error_every_n_frames() -> None:
    camera = SimHawaiiCamera(bench=hawaii_bench(), error_every_n_frames=3)
    out = np.empty(camera.shape)
    outcomes = []
    with camera:
        camera.start(100.0)
        for _ in range(7):
            try:
                outcomes.append(camera.read_into(out, 1.0).frame_number)
            except FrameTimeout:
                raise
            except CameraError:
                outcomes.append("error")
    assert outcomes == [0, 1, "error", 3, 4, "error", 6]
    assert camera.errors_raised == 2


def test_a_late_reader_gets_the_buffered_frames_and_older_ones_are_counted_dropped() -> None:
    camera = SimHawaiiCamera(bench=hawaii_bench())
    out = np.empty(camera.shape)
    with camera:
        camera.start(100.0)
        first = camera.read_into(out, 1.0)
        time.sleep(0.255)  # about 25 frames late: the camera buffer holds the last 16
        late = camera.read_into(out, 1.0)
        assert late.frame_number - first.frame_number - 1 == camera.dropped_frames >= 8
        assert late.timestamp_ns <= time.monotonic_ns()
        following = [camera.read_into(out, 1.0).frame_number for _ in range(3)]
        assert following == [late.frame_number + 1, late.frame_number + 2, late.frame_number + 3]


def test_frames_follow_the_clock_without_drift() -> None:
    camera = SimCoolsnapCamera(bench=coolsnap_bench())
    out = np.empty(camera.shape)
    with camera:
        camera.start(200.0)
        metas = [camera.read_into(out, 1.0) for _ in range(40)]
    periods = np.diff([m.timestamp_ns for m in metas])
    assert np.all(periods == 5_000_000)
    assert [m.frame_number for m in metas] == list(range(40))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl timer slack is Linux's")
def test_the_thread_that_reads_frames_wakes_on_time_and_no_other_is_changed() -> None:
    pr_set_timerslack, pr_get_timerslack, linux_default_ns = 29, 30, 50_000
    libc = ctypes.CDLL(None, use_errno=True)
    camera = SimHawaiiCamera(bench=hawaii_bench())
    out = np.empty(camera.shape)
    slack_ns: dict[str, int] = {}

    def read(name: str, frames: int) -> None:
        for _ in range(frames):
            camera.read_into(out, 1.0)
        slack_ns[name] = libc.prctl(pr_get_timerslack, 0, 0, 0, 0)

    def parent() -> None:
        # threads start with their creator's slack: start both from a thread with Linux's
        # default, whatever this test's thread read before
        libc.prctl(pr_set_timerslack, linux_default_ns, 0, 0, 0)
        for name, frames in (("reader", 2), ("bystander", 0)):
            thread = threading.Thread(target=read, args=(name, frames))
            thread.start()
            thread.join()

    with camera:
        camera.start(100.0)
        thread = threading.Thread(target=parent)
        thread.start()
        thread.join()
    assert slack_ns == {"reader": READOUT_TIMER_SLACK_NS, "bystander": linux_default_ns}


# ---------------------------------------------------------------------- camera specifics
def test_hawaii_rates_and_exposure() -> None:
    camera = SimHawaiiCamera(bench=hawaii_bench(), exposure_s=1e-3)
    with camera:
        assert camera.max_rate_hz == 1000.0
        with pytest.raises(ValueError):
            camera.start(0.5)  # the DTTS runs at 1 Hz to 1 kHz
        camera.exposure_s = 0.004
        assert camera.max_rate_hz == 250.0
        assert camera.shape == (32, 32) and camera.sampling_px_per_lod == 3.5
        assert camera.wavelength_nm == 1536.0


def test_coolsnap_frame_rate_model() -> None:
    assert 1.0 / coolsnap_readout_s(1392, 1040) == pytest.approx(COOLSNAP_FULL_FRAME_RATE_HZ)
    assert 1.0 / coolsnap_readout_s(1392, 1040, 2) > 2 * COOLSNAP_FULL_FRAME_RATE_HZ
    assert 1.0 / coolsnap_readout_s(99, 99) > 200.0  # the 32-px F&F field at 3.3, binned
    full = SimCoolsnapCamera(bench=coolsnap_bench(native=True), numerical_binning="worker")
    with full:
        assert full.shape == (1040, 1392) and full.sampling_px_per_lod == 9.6
        assert full.max_rate_hz == pytest.approx(11.0)
        with pytest.raises(ValueError):
            full.start(12.0)
        full.binning = (2, 2)
        assert full.shape == (520, 696) and full.sampling_px_per_lod == 4.8
        assert full.max_rate_hz > 22.0
        with pytest.raises(ValueError):
            full.binning = (2, 1)  # F&F needs square pixels


def test_native_full_frame_holds_the_psf_at_its_sensor_position() -> None:
    """Native frames (the worker bins them) carry the light of the F&F frames: the S/N of
    ``bench.snr`` is the paper's, on the binned frame."""
    overrides = ["bench.lwe_pv_nm=0", "bench.low_order_rms_nm=0", 'bench.apodiser="none"']
    native_cfg = load_config(
        MITHIC, [*overrides, 'camera.numerical_binning="worker"', "camera.psf_xy_px=[300, 700]"]
    )
    binned_cfg = load_config(MITHIC, overrides)
    camera = build_camera(native_cfg)
    binned = build_camera(binned_cfg)
    assert camera.simulated_bench is not binned.simulated_bench  # type: ignore[attr-defined]
    out = np.empty(camera.shape)
    with camera:
        camera.start(10.0)
        camera.read_into(out, 1.0)
    assert out.shape == (1040, 1392) and camera.sampling_px_per_lod == 9.6
    assert np.hypot(*np.subtract(peak_yx(out), (700, 300))) <= 1.5  # a flat-topped peak
    half = camera.bench.detector.native_fov_px // 2
    patch = out[700 - half : 700 + half + 1, 300 - half : 300 + half + 1]
    core = patch[half - 10 : half + 11, half - 10 : half + 11]
    yy, xx = np.mgrid[-10:11, -10:11]
    assert abs((core * yy).sum() / core.sum()) < 0.1 and abs((core * xx).sum() / core.sum()) < 0.1
    outside = np.concatenate([out[:600].ravel(), out[800:].ravel()])
    detector = camera.bench.detector
    assert abs(outside.mean()) < 0.05
    assert outside.std() == pytest.approx(math.sqrt(detector.native_noise_var_e2()), rel=0.02)
    # flux-conserving binning: the light in the native patch is the light of the F&F frame
    expected_flux = binned.bench.noiseless_image().sum()  # type: ignore[attr-defined]
    assert patch.sum() == pytest.approx(expected_flux, rel=0.03)


def test_coolsnap_options_match_its_bench() -> None:
    with pytest.raises(ValueError, match="native"):
        SimCoolsnapCamera(bench=coolsnap_bench(), numerical_binning="worker")
    with pytest.raises(ValueError, match="worker"):
        SimCoolsnapCamera(bench=coolsnap_bench(), binning=(2, 2))
    with pytest.raises(TypeError, match="Hawaii"):
        SimHawaiiCamera(bench=coolsnap_bench())
    with pytest.raises(ValueError, match="sensor"):
        SimCoolsnapCamera(
            bench=coolsnap_bench(native=True), numerical_binning="worker", psf_xy_px=(10, 10)
        )


# ---------------------------------------------------------------------- sim-slm
def test_sim_slm_shows_what_the_real_slm_would() -> None:
    sim = coolsnap_bench()
    actuator = SimSlmActuator(bench=sim, grey_2pi=256, settle_time_s=0.0)
    with actuator:
        command = 5.0 * smooth_pattern(N, 4)  # wraps on the panel
        applied = actuator.apply(command, 1)
        sim.settle()
        grey = actuator.grey_image
        assert grey.shape == (1024, 1272) and grey.dtype == np.uint8
        n = sim.bench.n_px
        r0, c0 = (1024 - n) // 2, (1272 - n) // 2
        np.testing.assert_array_equal(sim.bench.corrector.grey, grey[r0 : r0 + n, c0 : c0 + n])
        real = actuator.mapping.map(command)  # the real driver's mapping, independently
        np.testing.assert_array_equal(real.grey, grey)
        np.testing.assert_array_equal(real.applied_rad, applied.command_rad)
        assert np.abs(applied.command_rad - command).max() <= TWO_PI / 256 / 2 + 1e-12
        # the panel wraps, yet the bench's unwrapped residual (rms_nm) is the command's
        pupil = sim.bench.pupil
        intended = actuator._up @ command @ actuator._up.T
        intended -= (pupil * intended).sum() / pupil.sum()
        expected_rad = math.sqrt((pupil * intended**2).sum() / pupil.sum())
        rms_rad = sim.bench.rms_nm() * TWO_PI / sim.bench.wavelength_nm
        assert expected_rad > 0.5
        assert rms_rad == pytest.approx(expected_rad, rel=0.01)


def test_a_misregistered_sim_slm_puts_the_command_in_the_wrong_place() -> None:
    sim = coolsnap_bench()
    good = SimSlmActuator(panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.0)
    cx, cy = good.true_pupil_center_xy_px
    shifted = SimSlmActuator(
        panel_shape=PANEL,
        bench=sim,
        grey_2pi=256,
        settle_time_s=0.0,
        pupil_center_xy_px=(cx + 20.0, cy),
    )
    command = 2.0 * smooth_pattern(N, 5)
    residuals = []
    for actuator in (good, shifted):
        with actuator:
            actuator.apply(command, 1)
            sim.settle()
            # less the flat the actuator adds (its mid-range offset), the command as intended
            surface = sim.bench.corrector.surface_unwrapped_rad - good.mapping.flat_rad[good._beam]
            residuals.append(np.abs(surface - good._up @ command @ good._up_t).max())
    assert residuals[0] < 0.05
    assert residuals[1] > 0.5


def test_sim_slm_needs_the_benchs_calibration() -> None:
    with pytest.raises(ValueError, match="grey level"):
        SimSlmActuator(panel_shape=PANEL, bench=coolsnap_bench(), grey_2pi=213)
    with pytest.raises(TypeError, match="SlmCorrector"):
        SimSlmActuator(panel_shape=PANEL, bench=hawaii_bench(), grey_2pi=256)


# ---------------------------------------------------------------------- sim-saxo
@pytest.fixture(scope="module")
def saxo() -> Iterator[SimSaxoActuator]:
    actuator = SimSaxoActuator(bench=hawaii_bench(), settle_time_s=0.0)
    with actuator:
        yield actuator


def pupil_mask(actuator: SimSaxoActuator) -> np.ndarray:
    x = grid_coordinates(actuator.n_pupil)
    r = np.hypot(x[:, None], x[None, :])
    return (r < 0.45) & (r > 0.1)


def test_sim_saxo_reproduces_smooth_shapes(saxo: SimSaxoActuator) -> None:
    command = 1.5 * smooth_pattern(N, 6)
    applied = saxo.apply(command, 1)
    mask = pupil_mask(saxo)
    error = (applied.command_rad - command)[mask]
    error -= error.mean()
    assert error.std() < 0.03 * command[mask].std()
    np.testing.assert_allclose(applied.command_rad, dm_surface_ff(saxo), atol=1e-12)
    assert not applied.clipped


def test_sim_saxo_sends_the_real_drivers_slopes(saxo: SimSaxoActuator) -> None:
    command = 0.7 * smooth_pattern(N, 7)
    saxo.apply(command, 2)
    assert saxo.last_slopes_px is not None and saxo.last_slopes_px.dtype == np.float32
    np.testing.assert_array_equal(
        saxo.last_slopes_px, saxo.model.slopes(command).astype(np.float32)
    )


def test_piston_offsets_leave_the_dm_flat(saxo: SimSaxoActuator) -> None:
    applied = saxo.apply(np.full((N, N), 1.2), 3)
    saxo.simulated_bench.settle()
    assert np.abs(applied.command_rad).max() < 1e-9
    assert np.abs(saxo.bench.corrector.actuators_rad).max() < 1e-9


def test_waffle_is_invisible_to_the_shack_hartmann() -> None:
    """At one F&F pixel per subaperture (the DTTS case) a checkerboard has no mean gradient
    in any subaperture but the few at the pupil edge, so SAXO leaves it out."""
    actuator = SimSaxoActuator(bench=hawaii_bench(ff_pupil_px=40), n_pupil=40, settle_time_s=0.0)
    with actuator:
        waffle = 0.5 * (-1.0) ** np.add.outer(np.arange(40), np.arange(40))
        seen = np.abs(actuator.model.slopes(waffle)) > 1e-9
        assert seen.mean() < 0.03
        applied = actuator.apply(waffle, 1).command_rad
        assert applied.std() < 0.15 * waffle.std()


def test_a_differential_piston_becomes_a_smooth_ramp(saxo: SimSaxoActuator) -> None:
    """A step (two pupil halves at +-0.5 rad) is seen by the subapertures that straddle it;
    the continuous facesheet reproduces the halves and makes a ramp (with some ringing) of
    about one actuator pitch across the step."""
    x = grid_coordinates(N)
    step = np.where(x[None, :] > 0, 0.5, -0.5) * np.ones((N, 1))
    applied = saxo.apply(step, 4).command_rad
    mask = pupil_mask(saxo)
    error = np.abs(applied - step)
    assert error[mask & (np.abs(x)[None, :] > 0.1)].max() < 0.02
    assert 0.1 < error[mask].max() < 0.35
    assert np.abs(np.diff(applied, axis=1))[mask[:, 1:]].max() < 0.6  # the command jumps 1 rad


def test_stuck_and_clipping_actuators_are_reported(saxo: SimSaxoActuator) -> None:
    command = 1.0 * smooth_pattern(N, 8)
    free = saxo.apply(command, 5).command_rad.copy()
    saxo.stuck_actuators = [(20, 20, 0.8)]
    stuck = saxo.apply(command, 6)
    saxo.simulated_bench.settle()
    assert stuck.clipped
    assert saxo.bench.corrector.requested_actuators_rad[20, 20] == 0.8
    np.testing.assert_allclose(stuck.command_rad, dm_surface_ff(saxo), atol=1e-12)
    assert np.abs(stuck.command_rad - free).max() > 0.1
    saxo.stuck_actuators = []
    saxo.actuator_stroke_rad = 0.2
    clipped = saxo.apply(command, 7)
    saxo.simulated_bench.settle()
    assert clipped.clipped
    assert np.abs(saxo.bench.corrector.requested_actuators_rad).max() <= 0.2 + 1e-12
    saxo.actuator_stroke_rad = None
    assert not saxo.apply(command, 8).clipped
    with pytest.raises(ValueError):
        saxo.stuck_actuators = [(41, 0, 0.0)]


def test_slope_limits_follow_the_limit_policy() -> None:
    actuator = SimSaxoActuator(
        bench=hawaii_bench(), settle_time_s=0.0, max_slope_px=0.01, limit_policy="refuse"
    )
    with actuator, pytest.raises(CommandRejected, match="max_slope_px"):
        actuator.apply(1.0 * smooth_pattern(N, 9), 1)


def test_the_precomputed_saxo_map_equals_the_slope_by_slope_loop(saxo: SimSaxoActuator) -> None:
    """apply() goes phase -> actuators by one precomputed matrix; it must give what the
    model does step by step (float32 slopes, then the regularised least-squares solve)."""
    rng = np.random.default_rng(5)
    loop, scale = saxo.loop, saxo.model.pixel_scale_arcsec_per_px
    for command in (1.5 * smooth_pattern(N, 11), 0.3 * rng.standard_normal((N, N)) + 0.7):
        slow = loop.equilibrium(saxo.model.slopes(command).astype(np.float32) * scale)
        fast = loop.command_equilibrium(command)
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-4 * np.abs(slow).max())
        applied = saxo.apply(command, 7)
        saxo.simulated_bench.settle()
        np.testing.assert_allclose(
            saxo.bench.corrector.requested_actuators_rad, slow, atol=1e-4 * np.abs(slow).max()
        )
        assert not applied.clipped


def test_clipped_slopes_take_the_slope_by_slope_loop() -> None:
    """Clipped offsets are no longer linear in the command: the DM settles on the clipped ones."""
    actuator = SimSaxoActuator(bench=hawaii_bench(), settle_time_s=0.0, max_slope_px=0.01)
    with actuator:
        command = 1.0 * smooth_pattern(N, 9)
        applied = actuator.apply(command, 1)
        assert applied.clipped
        slopes = np.clip(actuator.model.slopes(command), -0.01, 0.01).astype(np.float32)
        expected = actuator.loop.equilibrium(slopes * actuator.model.pixel_scale_arcsec_per_px)
        np.testing.assert_allclose(actuator.last_actuators_rad, expected, atol=1e-12)


# ---------------------------------------------------------------------- actuator faults
@pytest.mark.parametrize("kind", ["sim-slm", "sim-saxo"])
def test_an_actuator_that_fails_every_n_commands(kind: str) -> None:
    if kind == "sim-slm":
        sim = coolsnap_bench()
        actuator: Actuator = SimSlmActuator(
            panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=0.0, fail_every_n=2
        )
    else:
        sim = hawaii_bench()
        actuator = SimSaxoActuator(bench=sim, settle_time_s=0.0, fail_every_n=2)
    with actuator:
        first = actuator.apply(0.3 * smooth_pattern(N, 1), 1)
        sim.settle()
        surface = sim.bench.corrector.surface_rad.copy()
        with pytest.raises(ActuatorError, match="simulated failure") as info:
            actuator.apply(0.6 * smooth_pattern(N, 2), 2)
        assert not isinstance(info.value, CommandRejected)
        assert actuator.current is first
        assert sim.settle() == 1
        np.testing.assert_array_equal(sim.bench.corrector.surface_rad, surface)
        assert actuator.apply(0.6 * smooth_pattern(N, 2), 3).command_id == 3
        with pytest.raises(ActuatorError):
            actuator.flat(4)
    assert actuator.failures == 2  # type: ignore[attr-defined]


def test_an_actuator_that_fails_after_n_commands() -> None:
    actuator = SimSlmActuator(
        panel_shape=PANEL, bench=coolsnap_bench(), grey_2pi=256, settle_time_s=0.0, fail_after_n=2
    )
    with actuator:
        actuator.apply(np.zeros((N, N)), 1)
        actuator.apply(np.zeros((N, N)), 2)
        for command_id in (3, 4):
            with pytest.raises(ActuatorError):
                actuator.apply(np.zeros((N, N)), command_id)
        actuator.fail_after_n = None
        assert actuator.apply(np.zeros((N, N)), 5).command_id == 5
        actuator.close()
        actuator.open()  # the count restarts with the device
        actuator.fail_after_n = 0
        with pytest.raises(ActuatorError):
            actuator.apply(np.zeros((N, N)), 6)


@pytest.mark.parametrize("make", [SimCoolsnapCamera, SimHawaiiCamera])
def test_start_warms_the_bench_so_the_first_read_loses_no_frame(make, monkeypatch) -> None:
    sim = coolsnap_bench() if make is SimCoolsnapCamera else hawaii_bench()
    camera = make(bench=sim)
    imaged = []
    noiseless = sim.bench.noiseless_image
    monkeypatch.setattr(sim.bench, "noiseless_image", lambda: imaged.append(1) or noiseless())
    out = np.empty(camera.shape)
    with camera:
        assert not imaged  # not on open
        camera.start(50.0)
        assert imaged == [1]  # imaged once, before the frame clock started
        meta = camera.read_into(out, 1.0)
        assert meta.frame_number == camera.read_into(out, 1.0).frame_number - 1
    assert camera.dropped_frames == 0


@pytest.mark.parametrize(("settle_s", "shown"), [(0.02, [5, 5]), (0.1, [-1, 5])])
def test_a_frame_is_rendered_once_its_exposure_started_and_delivered_at_readout(
    settle_s: float, shown: list[int]
) -> None:
    # 10 Hz with 10 ms exposures: the next frame's exposure starts 90 ms after a readout. A
    # command applied right after that readout and settling 20 ms later is in the next frame
    # (70 ms to spare for a loaded machine); one settling 100 ms later only in the one after,
    # however late it is applied. No frame comes before its readout time.
    sim = coolsnap_bench()
    camera = SimCoolsnapCamera(bench=sim, exposure_s=0.01)
    actuator = SimSlmActuator(panel_shape=PANEL, bench=sim, grey_2pi=256, settle_time_s=settle_s)
    out = np.empty(camera.shape)
    with camera, actuator:
        camera.start(10.0)
        camera.read_into(out, 1.0)
        actuator.apply(0.5 * smooth_pattern(N, 3), 5)
        ids = []
        for _ in range(2):
            meta = camera.read_into(out, 1.0)
            assert time.monotonic_ns() >= meta.timestamp_ns
            ids.append(meta.command_id)
    assert ids == shown


def test_the_shared_bench_truth_is_that_of_the_command_it_holds():
    from ffloop.drivers.sim.bench import OpticalBench
    from ffloop.drivers.sim.benchspec import BenchSpec
    from ffloop.drivers.sim.shared import SimulatedBench

    sim = SimulatedBench.of(OpticalBench.from_spec(BenchSpec.dtts(lwe_pattern="random", seed=2)))
    n = sim.bench.corrector.ff_px
    command = np.full((n, n), 0.1)
    sim.schedule(4, time.monotonic_ns(), lambda: sim.bench.apply(command))
    held = sim.truth(settle=False)  # the camera has not committed it yet
    assert held.command_id == -1 and sim.pending == 1
    settled = sim.truth()
    assert settled.command_id == 4 and sim.pending == 0
    assert (settled.true_strehl, settled.rms_nm) == (sim.bench.true_strehl(), sim.bench.rms_nm())
    assert settled.true_strehl != held.true_strehl
    assert held.at_ns <= settled.at_ns <= time.monotonic_ns()
