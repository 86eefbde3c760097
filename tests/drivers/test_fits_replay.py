"""FitsReplayCamera: pacing without drift, end of data, looping, header keys, pixel types."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ffloop.drivers.errors import CameraError, EndOfData, FrameTimeout, NotSupported
from ffloop.drivers.fits_replay import FitsReplayCamera


def write(path: Path, data: np.ndarray, **header: object) -> Path:
    hdu = fits.PrimaryHDU(data)
    for key, value in header.items():
        hdu.header[key] = value
    hdu.writeto(path)
    return path


@pytest.fixture
def cube() -> np.ndarray:
    return np.random.default_rng(0).normal(100.0, 5.0, (5, 16, 24)).astype(np.float32)


@pytest.fixture
def path(tmp_path: Path, cube: np.ndarray) -> Path:
    return write(tmp_path / "cube.fits", cube, PIXLOD=3.3, WAVELEN=677.0, EXPTIME=0.001)


def test_frames_are_paced_on_an_absolute_schedule(path: Path) -> None:
    rate = 100.0
    with FitsReplayCamera(path=path, loop=True) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(rate)
        start = time.monotonic_ns()
        stamps = []
        for index in range(15):
            meta = camera.read_into(out, 1.0)
            stamps.append(meta.timestamp_ns)
            assert meta.frame_number == index
            if index == 5:
                time.sleep(0.035)  # a late reader does not shift later frames
        elapsed = (time.monotonic_ns() - start) / 1e9
    period_ns = round(1e9 / rate)
    assert np.all(np.diff(stamps) == period_ns)  # due times, no accumulated drift
    assert 14 / rate - 0.005 <= elapsed < 14 / rate + 0.05


def test_end_of_data_without_loop(path: Path, cube: np.ndarray) -> None:
    with FitsReplayCamera(path=path) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(1000.0)
        for index in range(len(cube)):
            camera.read_into(out, 1.0)
            np.testing.assert_array_equal(out, cube[index])
        start = time.monotonic()
        with pytest.raises(EndOfData, match="all 5 frames"):
            camera.read_into(out, 1.0)
        assert time.monotonic() - start < 0.1  # at once, not after the timeout
        assert not isinstance(EndOfData("x"), FrameTimeout)
        camera.stop()
        with pytest.raises(EndOfData):
            camera.start(1000.0)


def test_loop_wraps_with_increasing_frame_numbers(path: Path, cube: np.ndarray) -> None:
    with FitsReplayCamera(path=path, loop=True) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(2000.0)
        numbers = []
        for index in range(12):
            meta = camera.read_into(out, 1.0)
            numbers.append(meta.frame_number)
            np.testing.assert_array_equal(out, cube[index % 5])
    assert numbers == list(range(12))


def test_timeout_waits_once_then_raises(path: Path) -> None:
    with FitsReplayCamera(path=path) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(2.0)
        camera.read_into(out, 0.1)
        start = time.monotonic()
        with pytest.raises(FrameTimeout):
            camera.read_into(out, 0.1)
        assert 0.09 <= time.monotonic() - start < 0.3
        meta = camera.read_into(out, 1.0)  # the frame due at 0.5 s still comes
        assert meta.frame_number == 1


def test_drop_late_skips_to_the_newest_due_frame(path: Path, cube: np.ndarray) -> None:
    with FitsReplayCamera(path=path, loop=True, drop_late=True) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(100.0)
        camera.read_into(out, 1.0)
        time.sleep(0.055)
        meta = camera.read_into(out, 1.0)
        assert meta.frame_number >= 5
        assert camera.dropped == meta.frame_number - 1
        np.testing.assert_array_equal(out, cube[meta.frame_number % 5])


def test_header_keys_win_over_the_config(path: Path) -> None:
    camera = FitsReplayCamera(path=path, sampling_px_per_lod=9.9, wavelength_nm=1.0, exposure_s=5.0)
    with camera:
        assert camera.sampling_px_per_lod == 3.3
        assert camera.wavelength_nm == 677.0
        assert camera.exposure_s == 0.001
        assert camera.shape == (16, 24) and camera.dtype == np.float32 and camera.n_frames == 5
        with pytest.raises(NotSupported):
            camera.exposure_s = 0.002
        with pytest.raises(NotSupported):
            camera.roi = (0, 0, 4, 4)


def test_config_fills_in_missing_header_keys(tmp_path: Path, cube: np.ndarray) -> None:
    bare = write(tmp_path / "bare.fits", cube)
    with FitsReplayCamera(
        path=bare, sampling_px_per_lod=3.5, wavelength_nm=1536.0, exposure_s=0.01
    ) as camera:
        assert (camera.sampling_px_per_lod, camera.wavelength_nm, camera.exposure_s) == (
            3.5,
            1536.0,
            0.01,
        )
    camera = FitsReplayCamera(path=bare, exposure_s=0.01)
    with pytest.raises(CameraError, match="PIXLOD"):
        camera.open()
    assert not camera.is_open
    with pytest.raises(CameraError, match="EXPTIME"):
        FitsReplayCamera(path=bare, sampling_px_per_lod=3.5, wavelength_nm=1536.0).open()


def test_scaled_uint16_and_big_endian_data(tmp_path: Path) -> None:
    frames = np.random.default_rng(1).integers(0, 65535, (3, 8, 8)).astype(np.uint16)
    path = tmp_path / "u16.fits"
    fits.PrimaryHDU(frames).writeto(path)  # stored as int16 with BZERO=32768
    assert fits.getheader(path)["BZERO"] == 32768
    with FitsReplayCamera(
        path=path, sampling_px_per_lod=3.5, wavelength_nm=1536.0, exposure_s=1e-3
    ) as camera:
        assert camera.dtype == np.uint16 and camera.dtype.isnative
        out = np.empty(camera.shape, camera.dtype)
        camera.start(1000.0)
        for index in range(3):
            camera.read_into(out, 1.0)
            np.testing.assert_array_equal(out, frames[index])


def test_saturation_from_the_header(tmp_path: Path) -> None:
    frames = np.full((2, 4, 4), 100, dtype=np.int16)
    frames[1, 2, 2] = 16000
    path = write(
        tmp_path / "sat.fits", frames, PIXLOD=3.5, WAVELEN=1536.0, EXPTIME=1e-3, SATURATE=15000
    )
    with FitsReplayCamera(path=path) as camera:
        out = np.empty(camera.shape, camera.dtype)
        camera.start(1000.0)
        assert [camera.read_into(out, 1.0).saturated for _ in range(2)] == [False, True]


def test_image_extension_and_single_image(tmp_path: Path) -> None:
    image = np.arange(12, dtype=np.float64).reshape(3, 4)
    path = tmp_path / "ext.fits"
    primary = fits.PrimaryHDU()
    primary.header["PIXLOD"] = 3.5
    primary.header["WAVELEN"] = 1536.0
    primary.header["EXPTIME"] = 0.5
    fits.HDUList([primary, fits.ImageHDU(image, name="FRAMES")]).writeto(path)
    for hdu in (None, "FRAMES", 1):
        with FitsReplayCamera(path=path, hdu=hdu) as camera:
            out = np.empty(camera.shape, camera.dtype)
            camera.start(10.0)
            camera.read_into(out, 1.0)
            np.testing.assert_array_equal(out, image)
            assert camera.sampling_px_per_lod == 3.5  # primary header keys apply too
    with pytest.raises(CameraError, match="no HDU"):
        FitsReplayCamera(path=path, hdu="NOPE").open()


@pytest.mark.parametrize("content", [b"", b"not a fits file" * 300])
def test_unreadable_files_raise_camera_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.fits"
    path.write_bytes(content)
    with pytest.raises(CameraError):
        FitsReplayCamera(path=path, sampling_px_per_lod=3.5, wavelength_nm=1.0).open()
    with pytest.raises(CameraError):
        FitsReplayCamera(path=tmp_path / "missing.fits").open()
