"""The camera and actuator contracts, run against every real (non-simulated) driver.

Loopback only: the DTTS gateway and the SAXO RTC gateway are stand-ins on 127.0.0.1, the FITS
cube is written to ``tmp_path``, the SLM and SAXO file sinks write to ``tmp_path``. PVCAM runs
against a stand-in of the ``pyvcam`` API and, with ``FFLOOP_HARDWARE=1``, against the camera.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import fake_pyvcam
import numpy as np
import pytest
from astropy.io import fits
from contract import ActuatorContract, CameraContract
from dtts_publisher import DttsTestPublisher
from saxo_gateway import PIXEL_SCALE, SaxoGateway

from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera, FrameMeta
from ffloop.drivers.dtts import DttsStreamCamera
from ffloop.drivers.errors import CameraError, MissingExtra
from ffloop.drivers.fits_replay import FitsReplayCamera
from ffloop.drivers.pvcam import PvcamCamera
from ffloop.drivers.saxo import SaxoActuator
from ffloop.drivers.slm import SlmActuator


# ---------------------------------------------------------------------- cameras
class TestDttsStreamCamera(CameraContract):
    rate_hz = 400.0

    @pytest.fixture
    def publisher(self) -> Iterator[DttsTestPublisher]:
        publisher = DttsTestPublisher(shape=(64, 64), dtype="<f4", rate_hz=400.0)
        yield publisher
        publisher.close()

    @pytest.fixture
    def camera(self, publisher: DttsTestPublisher) -> Iterator[DttsStreamCamera]:
        self.publisher = publisher
        camera = DttsStreamCamera(endpoint=publisher.endpoint, shape=(64, 64), dtype="<f4")
        yield camera
        camera.close()

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        self.publisher.streaming.clear()
        out = np.empty(camera.shape, camera.dtype)
        with contextlib.suppress(CameraError):
            while True:  # drain what is already queued
                camera.read_into(out, 0.05)
        try:
            yield
        finally:
            self.publisher.streaming.set()

    @contextlib.contextmanager
    def prepared_frames(self, camera: Camera, count: int) -> Iterator[None]:
        with self.no_frames(camera):
            messages = [self.publisher.prepare_frame() for _ in range(count)]
            for parts in messages:
                self.publisher.send_raw(parts)
            yield

    def check_frame(self, out: np.ndarray, meta: FrameMeta) -> None:
        np.testing.assert_array_equal(out, self.publisher.frame(meta.frame_number))
        assert meta.exposure_s == self.publisher.exposure_s


def write_cube(path: Path, cube: np.ndarray, **header: Any) -> Path:
    hdu = fits.PrimaryHDU(cube)
    for key, value in header.items():
        hdu.header[key] = value
    hdu.writeto(path)
    return path


class TestFitsReplayCamera(CameraContract):
    rate_hz = 200.0

    @pytest.fixture
    def camera(self, tmp_path: Path) -> Iterator[FitsReplayCamera]:
        rng = np.random.default_rng(3)
        self.cube = rng.integers(0, 60000, (12, 64, 64)).astype(np.uint16)
        path = write_cube(
            tmp_path / "cube.fits", self.cube, PIXLOD=3.5, WAVELEN=1536.0, EXPTIME=0.01
        )
        camera = FitsReplayCamera(path=path, loop=True)
        yield camera
        camera.close()

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        camera.stop()
        camera.start(0.2)  # next frame due 5 s after the first
        camera.read_into(np.empty(camera.shape, camera.dtype), 1.0)
        try:
            yield
        finally:
            camera.stop()
            camera.start(self.rate_hz)

    def check_frame(self, out: np.ndarray, meta: FrameMeta) -> None:
        np.testing.assert_array_equal(out, self.cube[meta.frame_number % len(self.cube)])


class TestPvcamCameraOnFakeSdk(CameraContract):
    """The PVCAM driver against a stand-in of pyvcam's API (the real SDK needs the camera)."""

    rate_hz = 100.0

    @pytest.fixture
    def camera(self, monkeypatch: pytest.MonkeyPatch) -> Iterator[PvcamCamera]:
        self.pvc = fake_pyvcam.install(monkeypatch)
        camera = PvcamCamera(exposure_s=1e-3, roi=(100, 200, 128, 96), max_rate_hz=500.0)
        yield camera
        camera.close()
        assert not self.pvc.initialised

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        sdk_camera = self.pvc.cameras[-1]
        sdk_camera.stalled = True
        try:
            yield
        finally:
            sdk_camera.stalled = False

    def check_frame(self, out: np.ndarray, meta: FrameMeta) -> None:
        np.testing.assert_array_equal(out, fake_pyvcam.frame_pixels(meta.frame_number, out.shape))


@pytest.mark.hardware
class TestPvcamCameraHardware(CameraContract):
    """The CoolSnap HQ2 itself (``FFLOOP_HARDWARE=1``; camera name in FFLOOP_PVCAM_CAMERA)."""

    rate_hz = 5.0
    timeout_s = 5.0

    @pytest.fixture
    def camera(self) -> Iterator[PvcamCamera]:
        pytest.importorskip("pyvcam", reason="pyvcam is not installed (extra 'pvcam')")
        camera = PvcamCamera(
            camera_name=os.environ.get("FFLOOP_PVCAM_CAMERA"),
            exposure_s=1e-3,
            roi=(0, 0, 256, 256),
        )
        try:
            camera.open()
        except (MissingExtra, CameraError) as exc:
            pytest.skip(f"no PVCAM camera: {exc}")
        camera.close()
        yield camera
        camera.close()

    @contextlib.contextmanager
    def no_frames(self, camera: Camera) -> Iterator[None]:
        exposure = camera.exposure_s
        camera.exposure_s = min(camera.exposure_range_s[1], 3.0)
        try:
            yield
        finally:
            camera.exposure_s = exposure


# ---------------------------------------------------------------------- actuators
class TestSlmActuatorFileSink(ActuatorContract):
    @pytest.fixture
    def make_actuator(self, tmp_path: Path) -> Iterator[Callable[..., Actuator]]:
        made: list[SlmActuator] = []
        self.sink_dir = tmp_path / "slm"

        def make(**limits: Any) -> SlmActuator:
            actuator = SlmActuator(
                sink="file", sink_dir=self.sink_dir, history=True, file_format="png", **limits
            )
            made.append(actuator)
            return actuator

        yield make
        for actuator in made:
            actuator.close()

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        assert isinstance(actuator, SlmActuator)
        levels = actuator.mapping.grey_2pi
        assert levels is not None
        return np.rint(command_rad * levels / (2 * math.pi)) * (2 * math.pi / levels)

    def sink_count(self, actuator: Actuator) -> int:
        return len(list(self.sink_dir.glob("slm_*.png"))) if self.sink_dir.exists() else 0


def saxo_expected(actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
    assert isinstance(actuator, SaxoActuator)
    model = actuator.model
    return model.reconstruct(model.slopes(command_rad).astype(np.float32))


class TestSaxoActuatorFileSink(ActuatorContract):
    @pytest.fixture
    def make_actuator(self, tmp_path: Path) -> Iterator[Callable[..., Actuator]]:
        made: list[SaxoActuator] = []
        self.sink_dir = tmp_path / "saxo"

        def make(**limits: Any) -> SaxoActuator:
            actuator = SaxoActuator(
                sink="file",
                sink_dir=self.sink_dir,
                history=True,
                pixel_scale_arcsec_per_px=PIXEL_SCALE,
                **limits,
            )
            made.append(actuator)
            return actuator

        yield make
        for actuator in made:
            actuator.close()

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        return saxo_expected(actuator, command_rad)

    def sink_count(self, actuator: Actuator) -> int:
        return (
            len(list(self.sink_dir.glob("saxo_refslopes_*.fits"))) if self.sink_dir.exists() else 0
        )


class TestSaxoActuatorGateway(ActuatorContract):
    @pytest.fixture
    def make_actuator(self) -> Iterator[Callable[..., Actuator]]:
        self.gateway = SaxoGateway()
        made: list[SaxoActuator] = []

        def make(**limits: Any) -> SaxoActuator:
            actuator = SaxoActuator(
                sink="req",
                endpoint=self.gateway.endpoint,
                request_timeout_s=2.0,
                pixel_scale_arcsec_per_px=PIXEL_SCALE,
                **limits,
            )
            made.append(actuator)
            return actuator

        yield make
        for actuator in made:
            actuator.close()
        self.gateway.close()

    def expected_applied(self, actuator: Actuator, command_rad: np.ndarray) -> np.ndarray:
        return saxo_expected(actuator, command_rad)

    def sink_count(self, actuator: Actuator) -> int:
        return len(self.gateway.received)
