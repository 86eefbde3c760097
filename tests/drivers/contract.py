"""Contract tests written once for every camera and actuator, simulated or real.

As in python-microscope's ``testsuite/test_devices.py``, a driver's test class inherits a mixin
and only supplies the device::

    from contract import CameraContract        # or tests.drivers.contract

    class TestMyCamera(CameraContract):
        rate_hz = 100.0

        @pytest.fixture
        def camera(self):
            cam = MyCamera(...)          # configured, not opened
            yield cam
            cam.close()

        @contextlib.contextmanager
        def no_frames(self, camera):     # called on a started camera
            ...                          # make sure no frame comes for >= 0.3 s
            yield
            ...                          # let frames flow again

    class TestMyActuator(ActuatorContract):
        @pytest.fixture
        def make_actuator(self):
            made = []
            def make(**limits):          # stroke_rad, max_step_rad, limit_policy
                made.append(MyActuator(**limits))
                return made[-1]
            yield make
            for actuator in made:
                actuator.close()

Optional overrides: ``CameraContract.check_frame`` (compare a frame with what the source
sent), ``CameraContract.prepared_frames`` (queue frames so an in-process source is idle while
allocations are traced), ``ActuatorContract.expected_applied`` (the truth the device reproduces for an in-limits
command; default: the command itself), ``ActuatorContract.sink_count`` (commands the device or
its sink received; default: calls of ``_apply_hw``), ``ActuatorContract.atol_rad``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
import tracemalloc
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from ffloop.drivers.actuator import Actuator, Applied
from ffloop.drivers.camera import Camera, FrameMeta, Roi
from ffloop.drivers.errors import (
    ActuatorError,
    CameraError,
    CommandRejected,
    FrameTimeout,
    NotSupported,
)

__all__ = ["ActuatorContract", "CameraContract", "smooth_pattern"]


def smooth_pattern(n: int, seed: int) -> np.ndarray:
    """A smooth low-order phase pattern on an ``(n, n)`` grid, peak ``|value|`` exactly 1."""
    rng = np.random.default_rng(seed)
    c = (n - 1) / 2.0
    yy, xx = np.mgrid[0:n, 0:n]
    x, y = (xx - c) / (n / 2.0), (yy - c) / (n / 2.0)
    terms = [x, y, x * x + y * y, x * x - y * y, x * y, x * (x * x + y * y), y * (x * x + y * y)]
    pattern = sum(rng.normal() * t for t in terms)
    pattern = pattern - pattern.mean()
    return pattern / np.abs(pattern).max()


class CameraContract:
    """Tests every camera must pass. Subclasses supply ``camera`` and ``no_frames``."""

    rate_hz: float = 100.0
    timeout_s: float = 2.0

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        """Inside the block no frame reaches the (started) camera for at least 0.3 s."""
        pytest.skip(f"{type(self).__name__} does not implement no_frames")
        yield

    def check_frame(self, out: np.ndarray, meta: FrameMeta) -> None:
        """Compare a received frame with what the source sent (default: nothing to compare)."""

    @contextlib.contextmanager
    def prepared_frames(self, camera: Camera, count: int) -> Iterator[None]:
        """Inside the block ``count`` frames can be read while the source (a test stand-in
        running in this process) allocates nothing, so that allocation tracing sees the driver
        alone. Default: the source needs no preparation."""
        yield

    # ------------------------------------------------------------------ helpers
    def _buffer(self, camera: Camera) -> np.ndarray:
        out = np.empty(camera.shape, dtype=camera.dtype)
        if out.dtype.kind == "f":
            out.fill(np.nan)
        else:
            out.fill(np.iinfo(out.dtype).max)
        return out

    def _started(self, camera: Camera) -> Camera:
        camera.open()
        camera.start(self.rate_hz)
        return camera

    # ------------------------------------------------------------------ lifecycle
    def test_open_and_close_are_idempotent(self, camera: Camera) -> None:
        assert not camera.is_open
        camera.open()
        camera.open()
        assert camera.is_open
        camera.close()
        camera.close()
        assert not camera.is_open

    def test_context_manager_opens_and_closes(self, camera: Camera) -> None:
        with camera as entered:
            assert entered is camera
            assert camera.is_open
        assert not camera.is_open

    def test_reading_needs_a_started_camera(self, camera: Camera) -> None:
        camera.open()
        out = self._buffer(camera)
        with pytest.raises(CameraError):
            camera.read_into(out, self.timeout_s)
        camera.start(self.rate_hz)
        camera.read_into(out, self.timeout_s)
        camera.stop()
        assert not camera.is_running
        with pytest.raises(CameraError):
            camera.read_into(out, 0.01)
        camera.close()
        with pytest.raises(CameraError):
            camera.start(self.rate_hz)

    @pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
    def test_start_rejects_bad_rates(self, camera: Camera, bad: float) -> None:
        camera.open()
        with pytest.raises(ValueError):
            camera.start(bad)
        with pytest.raises(ValueError):
            camera.start(camera.max_rate_hz * 2.0)
        assert not camera.is_running

    def test_stop_then_start_resumes(self, camera: Camera) -> None:
        self._started(camera)
        out = self._buffer(camera)
        camera.read_into(out, self.timeout_s)
        camera.stop()
        camera.start(self.rate_hz)
        assert camera.is_running
        assert camera.rate_hz == self.rate_hz
        meta = camera.read_into(out, self.timeout_s)
        self.check_frame(out, meta)

    # ------------------------------------------------------------------ frames
    def test_read_into_fills_the_callers_buffer(self, camera: Camera) -> None:
        self._started(camera)
        out = self._buffer(camera)
        before = out.copy()
        address = out.ctypes.data
        meta = camera.read_into(out, self.timeout_s)
        assert isinstance(meta, FrameMeta)
        assert out.ctypes.data == address
        assert out.shape == camera.shape and out.dtype == camera.dtype
        assert not np.array_equal(out, before, equal_nan=True), "the frame was not written"
        self.check_frame(out, meta)

    def test_read_into_allocates_no_frame(self, camera: Camera) -> None:
        self._started(camera)
        out = self._buffer(camera)
        if out.nbytes < 8192:
            pytest.skip("frames too small to tell a frame allocation from overhead")
        camera.read_into(out, self.timeout_s)  # warm up lazy state
        with self.prepared_frames(camera, 3):
            tracemalloc.start()
            try:
                self._trace_reads(camera, out, 3)
            finally:
                tracemalloc.stop()

    def _trace_reads(self, camera: Camera, out: np.ndarray, count: int) -> None:
        for _ in range(count):
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            camera.read_into(out, self.timeout_s)
            _, peak = tracemalloc.get_traced_memory()
            assert peak - base < out.nbytes // 2, (
                f"read_into allocated {peak - base} bytes for a {out.nbytes}-byte frame"
            )

    @pytest.mark.parametrize("problem", ["shape", "dtype", "strided", "readonly", "list"])
    def test_unsuitable_buffers_are_refused(self, camera: Camera, problem: str) -> None:
        self._started(camera)
        ny, nx = camera.shape
        if problem == "shape":
            out: Any = np.empty((ny + 1, nx), dtype=camera.dtype)
        elif problem == "dtype":
            other = np.float64 if camera.dtype != np.float64 else np.float32
            out = np.empty((ny, nx), dtype=other)
        elif problem == "strided":
            out = np.empty((ny, 2 * nx), dtype=camera.dtype)[:, ::2]
        elif problem == "readonly":
            out = np.empty((ny, nx), dtype=camera.dtype)
            out.setflags(write=False)
        else:
            out = [[0] * nx for _ in range(ny)]
        with pytest.raises((TypeError, ValueError)):
            camera.read_into(out, self.timeout_s)

    def test_negative_timeout_is_refused(self, camera: Camera) -> None:
        self._started(camera)
        with pytest.raises(ValueError):
            camera.read_into(self._buffer(camera), -0.1)

    def test_metadata_is_monotonic(self, camera: Camera) -> None:
        self._started(camera)
        out = self._buffer(camera)
        metas = []
        for _ in range(5):
            meta = camera.read_into(out, self.timeout_s)
            self.check_frame(out, meta)
            metas.append(meta)
        for meta in metas:
            assert isinstance(meta.frame_number, int)
            assert isinstance(meta.timestamp_ns, int)
            assert isinstance(meta.saturated, bool)
            assert isinstance(meta.command_id, int)
            assert math.isfinite(meta.exposure_s) and meta.exposure_s > 0
        for earlier, later in itertools.pairwise(metas):
            assert later.frame_number > earlier.frame_number
            assert later.timestamp_ns >= earlier.timestamp_ns

    def test_timeout_raises_frame_timeout_and_camera_recovers(self, camera: Camera) -> None:
        self._started(camera)
        out = self._buffer(camera)
        timeout = 0.15
        with self.no_frames(camera):
            start = time.monotonic()
            with pytest.raises(FrameTimeout) as info:
                camera.read_into(out, timeout)
            elapsed = time.monotonic() - start
        assert isinstance(info.value, CameraError) and isinstance(info.value, TimeoutError)
        assert 0.8 * timeout <= elapsed < timeout + 0.5
        meta = camera.read_into(out, self.timeout_s)
        self.check_frame(out, meta)

    # ------------------------------------------------------------------ properties
    def test_format_properties(self, camera: Camera) -> None:
        camera.open()
        shape = camera.shape
        assert isinstance(shape, tuple) and len(shape) == 2
        assert all(isinstance(n, int) and n > 0 for n in shape)
        assert isinstance(camera.dtype, np.dtype)
        assert camera.sampling_px_per_lod > 0
        assert camera.wavelength_nm > 0
        assert camera.max_rate_hz > 0

    def test_exposure_setter_is_validated(self, camera: Camera) -> None:
        camera.open()
        exposure = camera.exposure_s
        assert math.isfinite(exposure) and exposure > 0
        if not camera.exposure_settable:
            with pytest.raises(NotSupported):
                camera.exposure_s = exposure
            assert camera.exposure_s == exposure
            return
        low, high = camera.exposure_range_s
        assert 0 < low <= exposure <= high
        for bad in (math.nan, math.inf, -1.0, low / 2.0 if low > 0 else -1.0, high * 2.0):
            with pytest.raises(ValueError):
                camera.exposure_s = bad
        with pytest.raises(TypeError):
            camera.exposure_s = "1e-3"  # type: ignore[assignment]
        assert camera.exposure_s == exposure
        target = min(high, max(low, exposure * 2.0))
        camera.exposure_s = target
        assert camera.exposure_s == pytest.approx(target, rel=0.01, abs=low)

    def test_roi_and_binning_are_supported_or_say_so(self, camera: Camera) -> None:
        camera.open()
        for name in ("roi", "binning"):
            try:
                value = getattr(camera, name)
            except NotSupported:
                with pytest.raises(NotSupported):
                    setattr(camera, name, (0, 0, 1, 1) if name == "roi" else (1, 1))
                continue
            if name == "roi":
                assert isinstance(value, Roi)
            else:
                assert isinstance(value, tuple) and len(value) == 2
            setattr(camera, name, value)
            assert getattr(camera, name) == value
            camera.start(self.rate_hz)
            with pytest.raises(CameraError):
                setattr(camera, name, value)
            camera.stop()


class ActuatorContract:
    """Tests every actuator must pass. Subclasses supply the ``make_actuator`` fixture."""

    n_pupil: int = 48
    stroke_rad: float = 2.0
    step_rad: float = 0.5
    atol_rad: float = 1e-9

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        """What the device reproduces for an in-limits command (default: exactly the command)."""
        return command_rad

    def sink_count(self, actuator: Actuator) -> int:
        """Commands the device (or its sink) has received."""
        return actuator.__dict__.get("_contract_calls", 0)

    # ------------------------------------------------------------------ helpers
    @pytest.fixture
    def actuator_factory(self, make_actuator: Callable[..., Actuator]) -> Callable[..., Actuator]:
        def factory(**limits: Any) -> Actuator:
            params = {
                "stroke_rad": self.stroke_rad,
                "max_step_rad": math.inf,
                "limit_policy": "clip",
            }
            params.update(limits)
            actuator = make_actuator(**params)
            hook = actuator._apply_hw

            def counting(device_command: Any, command_id: int) -> None:
                hook(device_command, command_id)
                calls = actuator.__dict__.get("_contract_calls", 0)
                actuator.__dict__["_contract_calls"] = calls + 1

            actuator.__dict__["_apply_hw"] = counting
            return actuator

        return factory

    def _opened(self, factory: Callable[..., Actuator], **limits: Any) -> Actuator:
        actuator = factory(**limits)
        actuator.open()
        return actuator

    def _pattern(self, seed: int = 1) -> np.ndarray:
        return smooth_pattern(self.n_pupil, seed)

    def _assert_truth(self, applied: Applied, actuator: Actuator, command: np.ndarray) -> None:
        expected = self.expected_applied(actuator, command)
        np.testing.assert_allclose(applied.command_rad, expected, rtol=0, atol=self.atol_rad)

    def _snapshot(self, actuator: Actuator) -> tuple[Applied | None, int, int]:
        calls = actuator.__dict__.get("_contract_calls", 0)
        return actuator.current, self.sink_count(actuator), calls

    def _assert_nothing_sent(
        self, actuator: Actuator, snapshot: tuple[Applied | None, int, int]
    ) -> None:
        assert self._snapshot(actuator) == snapshot
        assert actuator.current is snapshot[0]

    # ------------------------------------------------------------------ lifecycle
    def test_open_and_close_are_idempotent(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = actuator_factory()
        assert not actuator.is_open and actuator.current is None
        actuator.open()
        actuator.open()
        assert actuator.is_open
        actuator.close()
        actuator.close()
        assert not actuator.is_open
        with pytest.raises(ActuatorError):
            actuator.apply(np.zeros(actuator.shape), 1)
        with pytest.raises(ActuatorError):
            actuator.flat()

    def test_context_manager_opens_and_closes(
        self, actuator_factory: Callable[..., Actuator]
    ) -> None:
        actuator = actuator_factory()
        with actuator as entered:
            assert entered is actuator and actuator.is_open
        assert not actuator.is_open

    def test_open_applies_the_flat(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory)
        current = actuator.current
        assert current is not None
        assert current.command_id == -1 and not current.clipped
        np.testing.assert_allclose(current.command_rad, 0.0, atol=self.atol_rad)
        assert self.sink_count(actuator) == 1

    def test_properties(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = actuator_factory(max_step_rad=self.step_rad, limit_policy="refuse")
        assert actuator.shape == (self.n_pupil, self.n_pupil)
        assert actuator.stroke_rad == self.stroke_rad
        assert actuator.max_step_rad == self.step_rad
        assert actuator.limit_policy == "refuse"
        assert isinstance(actuator.settle_time_s, float) and actuator.settle_time_s >= 0

    @pytest.mark.parametrize(
        "limits",
        [
            {"limit_policy": "wrap"},
            {"stroke_rad": -1.0},
            {"stroke_rad": math.nan},
            {"max_step_rad": 0.0},
        ],
    )
    def test_bad_limits_are_refused(
        self, actuator_factory: Callable[..., Actuator], limits: dict[str, Any]
    ) -> None:
        with pytest.raises(ValueError):
            actuator_factory(**limits)

    # ------------------------------------------------------------------ commands
    def test_apply_reports_the_truth_and_echoes_the_id(
        self, actuator_factory: Callable[..., Actuator]
    ) -> None:
        actuator = self._opened(actuator_factory)
        previous = actuator.current
        assert previous is not None
        command = 0.8 * self.stroke_rad * self._pattern()
        applied = actuator.apply(command, 17)
        assert isinstance(applied, Applied)
        assert applied.command_id == 17 and not applied.clipped
        assert applied.command_rad.shape == actuator.shape
        assert applied.command_rad.dtype == np.float64
        assert not applied.command_rad.flags.writeable
        assert applied.timestamp_ns >= previous.timestamp_ns
        assert actuator.current is applied
        self._assert_truth(applied, actuator, command)
        assert self.sink_count(actuator) == 2

    def test_the_command_is_copied(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory)
        command = 0.5 * self.stroke_rad * self._pattern()
        applied = actuator.apply(command, 3)
        truth = applied.command_rad.copy()
        command[...] = 0.0
        np.testing.assert_array_equal(actuator.current.command_rad, truth)  # type: ignore[union-attr]

    def test_ids_are_echoed(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory)
        command = 0.1 * self._pattern()
        for command_id in (0, 5, 2**40, -3, np.int64(9)):
            assert actuator.apply(command, command_id).command_id == int(command_id)

    @pytest.mark.parametrize("command_id", [1.5, "3", True, None])
    def test_non_integer_ids_are_rejected(
        self, actuator_factory: Callable[..., Actuator], command_id: Any
    ) -> None:
        actuator = self._opened(actuator_factory)
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply(np.zeros(actuator.shape), command_id)
        self._assert_nothing_sent(actuator, snapshot)

    @pytest.mark.parametrize("shape", [(48, 49), (2304,), (48, 48, 1), (), (47, 47)])
    def test_wrong_shapes_are_rejected(
        self, actuator_factory: Callable[..., Actuator], shape: tuple[int, ...]
    ) -> None:
        actuator = self._opened(actuator_factory)
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply(np.zeros(shape), 1)
        self._assert_nothing_sent(actuator, snapshot)

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_commands_are_rejected(
        self, actuator_factory: Callable[..., Actuator], bad: float
    ) -> None:
        actuator = self._opened(actuator_factory)
        snapshot = self._snapshot(actuator)
        command = 0.1 * self._pattern()
        command[self.n_pupil // 3, self.n_pupil // 2] = bad
        with pytest.raises(CommandRejected):
            actuator.apply(command, 1)
        self._assert_nothing_sent(actuator, snapshot)

    @pytest.mark.parametrize("dtype", [np.complex128, object, bool])
    def test_non_real_commands_are_rejected(
        self, actuator_factory: Callable[..., Actuator], dtype: Any
    ) -> None:
        actuator = self._opened(actuator_factory)
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply(np.zeros(actuator.shape, dtype=dtype), 1)
        self._assert_nothing_sent(actuator, snapshot)

    def test_ragged_commands_are_rejected(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory)
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply([[0.0, 1.0], [2.0]], 1)
        self._assert_nothing_sent(actuator, snapshot)

    def test_integer_commands_are_accepted(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory)
        command = np.zeros(actuator.shape, dtype=np.int32)
        command[10:20, 10:20] = 1
        applied = actuator.apply(command, 4)
        self._assert_truth(applied, actuator, command.astype(np.float64))

    # ------------------------------------------------------------------ limits
    def test_stroke_is_clipped_and_reported(
        self, actuator_factory: Callable[..., Actuator]
    ) -> None:
        actuator = self._opened(actuator_factory, limit_policy="clip")
        command = 2.0 * self.stroke_rad * self._pattern()
        applied = actuator.apply(command, 8)
        assert applied.clipped
        limited = np.clip(command, -self.stroke_rad, self.stroke_rad)
        self._assert_truth(applied, actuator, limited)
        assert self.sink_count(actuator) == 2

    def test_stroke_is_refused(self, actuator_factory: Callable[..., Actuator]) -> None:
        actuator = self._opened(actuator_factory, limit_policy="refuse")
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply(1.01 * self.stroke_rad * self._pattern(), 8)
        self._assert_nothing_sent(actuator, snapshot)
        applied = actuator.apply(0.99 * self.stroke_rad * self._pattern(), 9)
        assert not applied.clipped

    def test_step_is_clipped_from_the_current_truth(
        self, actuator_factory: Callable[..., Actuator]
    ) -> None:
        step = self.step_rad
        actuator = self._opened(
            actuator_factory, stroke_rad=10.0, max_step_rad=step, limit_policy="clip"
        )
        first = actuator.apply(0.8 * step * self._pattern(1), 1)
        assert not first.clipped
        command = first.command_rad + 3.0 * step * self._pattern(2)
        applied = actuator.apply(command, 2)
        assert applied.clipped
        limited = first.command_rad + np.clip(command - first.command_rad, -step, step)
        self._assert_truth(applied, actuator, limited)

    def test_step_is_refused(self, actuator_factory: Callable[..., Actuator]) -> None:
        step = self.step_rad
        actuator = self._opened(
            actuator_factory, stroke_rad=10.0, max_step_rad=step, limit_policy="refuse"
        )
        snapshot = self._snapshot(actuator)
        with pytest.raises(CommandRejected):
            actuator.apply(1.5 * step * self._pattern(), 1)
        self._assert_nothing_sent(actuator, snapshot)

    def test_flat_ignores_the_step_limit(self, actuator_factory: Callable[..., Actuator]) -> None:
        step = self.step_rad
        actuator = self._opened(
            actuator_factory, stroke_rad=10.0, max_step_rad=step, limit_policy="refuse"
        )
        pattern = self._pattern()
        actuator.apply(0.9 * step * pattern, 1)
        far = actuator.apply(actuator.current.command_rad + 0.9 * step * pattern, 2)  # type: ignore[union-attr]
        assert np.abs(far.command_rad).max() > step
        flat = actuator.flat(command_id=5)
        assert flat.command_id == 5 and not flat.clipped
        np.testing.assert_allclose(flat.command_rad, 0.0, atol=self.atol_rad)
        assert actuator.current is flat
