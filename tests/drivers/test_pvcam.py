"""PvcamCamera: the missing-extra message, and its use of the pyvcam API (on a stand-in)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import fake_pyvcam
import numpy as np
import pytest

from ffloop.drivers.camera import Roi
from ffloop.drivers.errors import CameraError, FrameTimeout, MissingExtra
from ffloop.drivers.pvcam import PVCAM_EXTRA_MESSAGE, PvcamCamera


def test_without_pyvcam_open_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyvcam", None)  # import pyvcam -> ImportError
    camera = PvcamCamera()
    with pytest.raises(MissingExtra) as info:
        camera.open()
    assert str(info.value) == "pvcam driver needs the 'pvcam' extra: pip install 'ffloop[pvcam]'"
    assert str(info.value) == PVCAM_EXTRA_MESSAGE
    assert isinstance(info.value, ImportError)
    assert not camera.is_open


def test_importing_the_driver_does_not_import_pyvcam() -> None:
    code = (
        "import sys; sys.modules['pyvcam'] = None\n"
        "import ffloop.drivers.pvcam\n"
        "assert 'pyvcam.camera' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.fixture
def sdk(monkeypatch: pytest.MonkeyPatch) -> fake_pyvcam.FakePvc:
    return fake_pyvcam.install(monkeypatch)


@pytest.fixture
def camera(sdk: fake_pyvcam.FakePvc) -> Iterator[PvcamCamera]:
    camera = PvcamCamera(exposure_s=2e-3, roi=(100, 200, 128, 96), max_rate_hz=500.0)
    yield camera
    camera.close()


def test_open_configures_the_sdk(sdk: fake_pyvcam.FakePvc, camera: PvcamCamera) -> None:
    camera.open()
    cam = sdk.cameras[-1]
    assert sdk.initialised and cam.is_open
    assert cam.exp_res == fake_pyvcam.EXP_RES_ONE_MICROSEC  # finest resolution available
    assert cam.exp_time == 2000  # microseconds
    assert camera.exposure_s == pytest.approx(2e-3)
    assert camera.exposure_range_s == pytest.approx((1e-3, 10.0))
    assert camera.shape == (96, 128) and camera.dtype == np.uint16
    assert camera.roi == Roi(100, 200, 128, 96)
    camera.close()
    assert not sdk.initialised and not cam.is_open


def test_binning_scales_shape_and_sampling(sdk: fake_pyvcam.FakePvc, camera: PvcamCamera) -> None:
    camera.open()
    assert camera.sampling_px_per_lod == pytest.approx(9.6)
    camera.binning = (2, 2)
    assert camera.shape == (48, 64)
    assert camera.sampling_px_per_lod == pytest.approx(4.8)
    assert sdk.cameras[-1].binning == (2, 2)
    with pytest.raises(ValueError, match="square"):
        camera.binning = (2, 1)
    camera.roi = Roi(0, 0, 1392, 1040)
    assert camera.shape == (520, 696)
    with pytest.raises(ValueError):
        camera.roi = Roi(1300, 0, 200, 10)


def test_frames_are_copied_from_the_sdk_buffer(
    sdk: fake_pyvcam.FakePvc, camera: PvcamCamera
) -> None:
    camera.open()
    camera.start(100.0)
    cam = sdk.cameras[-1]
    assert cam.live and cam.live_exp_time == 2000
    out = np.empty(camera.shape, camera.dtype)
    meta = camera.read_into(out, 1.0)
    np.testing.assert_array_equal(out, fake_pyvcam.frame_pixels(meta.frame_number, out.shape))
    cam.skip_counts = 3  # PVCAM delivered three frames we never polled
    meta2 = camera.read_into(out, 1.0)
    assert meta2.frame_number == meta.frame_number + 4
    assert camera.dropped == 3
    camera.stop()
    assert not cam.live


def test_saturation_uses_the_bit_depth(sdk: fake_pyvcam.FakePvc) -> None:
    with PvcamCamera(exposure_s=1e-3, roi=(0, 0, 700, 600)) as camera:
        camera.start(10.0)
        out = np.empty(camera.shape, camera.dtype)
        meta = camera.read_into(out, 1.0)
        assert out.max() == 4095 and meta.saturated  # 12-bit ramp reaches 2**12 - 1
    with PvcamCamera(exposure_s=1e-3, roi=(0, 0, 8, 8)) as camera:
        camera.start(10.0)
        out = np.empty(camera.shape, camera.dtype)
        assert not camera.read_into(out, 1.0).saturated


def test_exposure_change_restarts_live_mode(sdk: fake_pyvcam.FakePvc, camera: PvcamCamera) -> None:
    camera.open()
    camera.start(100.0)
    camera.exposure_s = 5e-3
    cam = sdk.cameras[-1]
    assert cam.live and cam.live_exp_time == 5000
    out = np.empty(camera.shape, camera.dtype)
    assert camera.read_into(out, 1.0).exposure_s == pytest.approx(5e-3)


def test_sdk_timeouts_and_errors_are_mapped(sdk: fake_pyvcam.FakePvc, camera: PvcamCamera) -> None:
    camera.open()
    camera.start(100.0)
    cam = sdk.cameras[-1]
    out = np.empty(camera.shape, camera.dtype)
    cam.stalled = True
    with pytest.raises(FrameTimeout):
        camera.read_into(out, 0.05)
    cam.stalled = False
    cam.live = False  # the SDK lost the acquisition
    with pytest.raises(CameraError, match="readout failed") as info:
        camera.read_into(out, 0.05)
    assert not isinstance(info.value, FrameTimeout)


def test_camera_selection(sdk: fake_pyvcam.FakePvc) -> None:
    with PvcamCamera(camera_name="FakeCoolSnapHQ2", roi=(0, 0, 16, 16)) as camera:
        assert camera.shape == (16, 16)
    with pytest.raises(CameraError, match="lookup failed"):
        PvcamCamera(camera_name="Nope").open()
    assert not sdk.initialised  # released after the failure
    sdk.detect = False
    with pytest.raises(CameraError, match="no PVCAM camera"):
        PvcamCamera().open()
    assert not sdk.initialised


def test_out_of_range_exposure_is_refused_at_open(sdk: fake_pyvcam.FakePvc) -> None:
    with pytest.raises(CameraError, match="outside"):
        PvcamCamera(exposure_s=20.0).open()
    assert not sdk.initialised
