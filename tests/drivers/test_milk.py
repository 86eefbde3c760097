"""milk / CACAO streams: the ImageStreamIO 2.x layout, the milk camera and DM-channel actuator.

Streams are made by the tests in a temporary directory (never /milk/shm), in the layout of
milk-org/ImageStreamIO's ImageStruct.h; a second mapping of the same file plays the other
process. With the ImageStreamIO Python binding installed, the last test checks both ways
against the C library itself.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from contract import ActuatorContract, CameraContract
from polling import wait_until

from ffloop.config import load_config
from ffloop.drivers.errors import ActuatorError, CameraError, FrameTimeout
from ffloop.drivers.milk import MilkActuator, MilkCamera
from ffloop.drivers.milk_stream import (
    METADATA,
    MilkStream,
    create_stream,
    semaphores_available,
    shm_directory,
)

SHAPE = (64, 64)  # 8 KiB of uint16: large enough for the contract's allocation test
PATTERNS = 4

pytestmark = pytest.mark.skipif(not semaphores_available(), reason="needs Linux libc semaphores")


class StreamWriter:
    """A camera process: writes a known frame for each cnt0 every ``period_s``."""

    def __init__(self, path: Path, period_s: float = 0.004) -> None:
        self.stream = MilkStream(path)
        ramp = np.arange(math.prod(SHAPE), dtype=np.uint16).reshape(SHAPE) % 1000
        self.patterns = [ramp + 1000 * (k + 1) for k in range(PATTERNS)]
        self._period_s = period_s
        self._running = threading.Event()
        self._running.set()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def expected(self, cnt0: int) -> np.ndarray:
        return self.patterns[cnt0 % PATTERNS]

    def _loop(self) -> None:
        while not self._stop.wait(self._period_s):  # the camera's frame clock
            with self._lock:
                if self._running.is_set():
                    self.stream.write(self.expected(self.stream.cnt0 + 1))

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        self._running.clear()
        with self._lock:  # a write under way has finished
            pass
        try:
            yield
        finally:
            self._running.set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self.stream.close()


@pytest.fixture
def camera_stream(tmp_path: Path) -> Iterator[MilkStream]:
    stream = create_stream("ffcam", SHAPE, np.uint16, tmp_path)
    yield stream
    stream.close()


@pytest.fixture
def writer(camera_stream: MilkStream) -> Iterator[StreamWriter]:
    writer = StreamWriter(camera_stream.path)
    yield writer
    writer.close()


def milk_camera(directory: Path, **options: Any) -> MilkCamera:
    options = {
        "stream": "ffcam",
        "shm_dir": str(directory),
        "sampling_px_per_lod": 3.5,
        "wavelength_nm": 1550.0,
        "saturation_level": 65535.0,
        **options,
    }
    return MilkCamera(**options)


class TestMilkCamera(CameraContract):
    rate_hz = 100.0
    wake = "semaphore"

    @pytest.fixture
    def camera(self, tmp_path: Path, writer: StreamWriter) -> Iterator[MilkCamera]:
        self.writer = writer
        camera = milk_camera(tmp_path, wake=self.wake)
        yield camera
        camera.close()

    @contextlib.contextmanager
    def no_frames(self, camera: Any) -> Iterator[None]:
        with self.writer.paused():
            # a frame written before the pause and not read yet (a loaded machine reads late)
            # would answer the next read: take it first
            out = np.empty(camera.shape, camera.dtype)
            with contextlib.suppress(FrameTimeout):
                while True:
                    camera.read_into(out, 0.05)
            yield

    def check_frame(self, out: np.ndarray, meta: Any) -> None:
        np.testing.assert_array_equal(out, self.writer.expected(meta.frame_number))


class TestMilkCameraPolling(TestMilkCamera):
    wake = "poll"


# ------------------------------------------------------------------ the layout
def test_metadata_has_the_offsets_of_imagestruct_h() -> None:
    # Worked out by hand from IMAGE_METADATA (ImageStruct.h, 2.x, x86-64, not packed).
    offsets = {
        "version": 0,
        "name": 32,
        "naxis": 112,
        "size": 116,
        "nelement": 128,
        "datatype": 136,
        "imagetype": 144,
        "creationtime": 152,
        "atime": 184,
        "writetime": 200,
        "creatorPID": 216,
        "shared": 224,
        "inode": 232,
        "location": 240,
        "flag": 248,
        "sem": 258,
        "NBproctrace": 260,
        "cnt0": 264,
        "cnt1": 272,
        "write": 288,
        "NBkw": 290,
        "CBsize": 292,
        "CBcycle": 304,
        "imdatamemsize": 312,
        "cudaMemHandle": 320,
    }
    assert {name: METADATA.fields[name][1] for name in offsets} == offsets
    assert METADATA.itemsize == 384


def test_a_created_stream_has_the_size_imagestreamio_computes(camera_stream: MilkStream) -> None:
    pixels, n_sem, traces = 2 * math.prod(SHAPE), 10, 10
    # metadata, pixels, semaphores (sem_t: 32 bytes), log semaphore, read and write PIDs,
    # semaphore control and status words, process traces (64 bytes each)
    expected = 384 + pixels + 32 * n_sem + 32 + 4 * 40 + 64 * traces
    assert os.path.getsize(camera_stream.path) == expected
    md = camera_stream.metadata
    assert bytes(md["version"]).rstrip(b"\0") == b"2.01"
    assert list(md["size"]) == [SHAPE[1], SHAPE[0], 0] and md["naxis"] == 2
    assert md["datatype"] == 3 and md["sem"] == n_sem and md["cnt0"] == 0
    assert list(camera_stream.read_pids) == [-1] * n_sem


def test_pixels_are_y_rows_of_x(tmp_path: Path) -> None:
    stream = create_stream("wide", (3, 5), np.float32, tmp_path)  # 3 rows of 5
    assert stream.metadata["size"][0] == 5 and stream.shape == (3, 5)
    values = np.arange(15, dtype=np.float32).reshape(3, 5)
    stream.write(values)
    raw = np.fromfile(stream.path, dtype="<f4", count=15, offset=384)
    np.testing.assert_array_equal(raw, values.ravel())  # x fastest
    stream.close()


def test_shm_directory_follows_imagestreamio(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    assert shm_directory(tmp_path) == tmp_path
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    assert shm_directory() == tmp_path
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "absent"))
    assert shm_directory() in (Path("/milk/shm"), Path("/tmp"))


# ------------------------------------------------------------------ the camera
def written(stream: MilkStream, value: int) -> None:
    stream.write(np.full(stream.shape, value, stream.dtype))


def test_frame_numbers_are_cnt0_and_overwritten_frames_are_counted(
    tmp_path: Path, camera_stream: MilkStream
) -> None:
    writer = MilkStream(camera_stream.path)
    camera = milk_camera(tmp_path)
    with camera:
        camera.start(100.0)
        out = np.zeros(SHAPE, np.uint16)
        written(writer, 1)
        assert camera.read_into(out, 2.0).frame_number == 1
        written(writer, 2)
        written(writer, 3)  # frame 2 is gone before it is read
        meta = camera.read_into(out, 2.0)
        assert meta.frame_number == 3 and np.all(out == 3) and camera.dropped == 1
        with pytest.raises(FrameTimeout):
            camera.read_into(out, 0.05)  # no frame is delivered twice
    writer.close()


def test_a_frame_being_written_is_not_read(tmp_path: Path, camera_stream: MilkStream) -> None:
    write_flag = np.memmap(
        camera_stream.path, dtype="u1", mode="r+", offset=METADATA.fields["write"][1], shape=(1,)
    )
    cnt0 = np.memmap(
        camera_stream.path, dtype="<u8", mode="r+", offset=METADATA.fields["cnt0"][1], shape=(1,)
    )
    with milk_camera(tmp_path, wake="poll") as camera:
        camera.start(100.0)
        out = np.zeros(SHAPE, np.uint16)
        write_flag[0] = 1
        cnt0[0] += 1  # a writer that has moved the counter but not finished
        with pytest.raises(FrameTimeout, match="write flag is set"):
            camera.read_into(out, 0.05)
        write_flag[0] = 0
        assert camera.read_into(out, 2.0).frame_number == 1
    del write_flag, cnt0


def test_the_camera_waits_on_its_own_semaphore(tmp_path: Path, camera_stream: MilkStream) -> None:
    camera_stream.read_pids[0] = 1  # init: alive, so semaphore 0 is taken
    camera = milk_camera(tmp_path)
    camera.open()
    assert camera.semaphore_index == 1 and camera_stream.read_pids[1] == os.getpid()
    camera.close()
    assert camera_stream.read_pids[1] == -1 and camera.semaphore_index is None
    preferred = milk_camera(tmp_path, semaphore_index=4)
    preferred.open()
    assert preferred.semaphore_index == 4
    preferred.close()


def test_a_stream_without_semaphores_needs_polling(tmp_path: Path) -> None:
    create_stream("ffcam", SHAPE, np.uint16, tmp_path, n_semaphores=0).close()
    with pytest.raises(CameraError, match="wake = 'poll'"):
        milk_camera(tmp_path).open()
    with milk_camera(tmp_path, wake="poll") as camera:
        camera.start(100.0)
        writer = MilkStream(tmp_path / "ffcam.im.shm")
        written(writer, 7)
        out = np.zeros(SHAPE, np.uint16)
        assert camera.read_into(out, 2.0).frame_number == 1 and np.all(out == 7)
        writer.close()


def test_a_recreated_stream_is_reported(tmp_path: Path, camera_stream: MilkStream) -> None:
    with milk_camera(tmp_path) as camera:
        camera.start(100.0)
        create_stream("ffcam", SHAPE, np.uint16, tmp_path).close()
        with pytest.raises(CameraError, match="re-created"):
            camera.read_into(np.zeros(SHAPE, np.uint16), 0.05)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (None, "no milk stream"),
        (lambda d: create_stream("ffcam", (8,), np.float32, d), "must be 2-D"),
        (lambda d: create_stream("ffcam", (32, 16), np.uint16, d), r"\(32, 16\) images"),
    ],
)
def test_unusable_camera_streams_are_refused_clearly(
    tmp_path: Path, make: Callable[[Path], MilkStream] | None, message: str
) -> None:
    if make is not None:
        make(tmp_path).close()
    with pytest.raises(CameraError, match=message):
        milk_camera(tmp_path, shape=SHAPE).open()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("version", b"0.0.01", "structure version '0.0.01'"),
        ("datatype", 11, "datatype code 11"),  # complex float
        ("sem", 12, "layout needs"),  # a file that does not match its own header
    ],
)
def test_foreign_or_damaged_streams_are_refused(
    tmp_path: Path, camera_stream: MilkStream, field: str, value: Any, message: str
) -> None:
    header = np.memmap(camera_stream.path, dtype=METADATA, mode="r+", shape=())
    header[field] = value
    header.flush()
    del header
    with pytest.raises(CameraError, match=message):
        milk_camera(tmp_path).open()


# ------------------------------------------------------------------ the actuator
N = ActuatorContract.n_pupil
WAVELENGTH_NM = 1550.0
NM_PER_UNIT = 2000.0  # a channel in um of DM surface
UNITS_PER_RAD = WAVELENGTH_NM / (2 * math.pi) / NM_PER_UNIT


def milk_actuator(directory: Path, **options: Any) -> MilkActuator:
    options = {
        "stream": "dm00disp05",
        "shm_dir": str(directory),
        "wavelength_nm": WAVELENGTH_NM,
        "wavefront_nm_per_unit": NM_PER_UNIT,
        "pupil_diameter_act": float(N),
        "n_pupil": N,
        "stroke_rad": 2.0,
        **options,
    }
    return MilkActuator(**options)


class TestMilkActuator(ActuatorContract):
    atol_rad = 1e-5  # the channel holds float32

    @pytest.fixture
    def make_actuator(self, tmp_path: Path) -> Iterator[Callable[..., MilkActuator]]:
        # One actuator per F&F pixel: the registration is the identity.
        self.channel = create_stream("dm00disp05", (N, N), np.float32, tmp_path)
        made: list[MilkActuator] = []

        def make(**limits: Any) -> MilkActuator:
            made.append(milk_actuator(tmp_path, **limits))
            return made[-1]

        yield make
        for actuator in made:
            actuator.close()
        self.channel.close()

    def sink_count(self, actuator: Any) -> int:
        return self.channel.cnt0


@pytest.fixture
def channel(tmp_path: Path) -> Iterator[MilkStream]:
    stream = create_stream("dm00disp05", (12, 12), np.float32, tmp_path)
    yield stream
    stream.close()


def tilt_x(n: int, rad_per_pupil: float) -> np.ndarray:
    col = np.arange(n) - (n - 1) / 2
    return np.tile(col / n * rad_per_pupil, (n, 1))


def test_the_channel_gets_the_command_in_its_units_and_its_readers_are_woken(
    tmp_path: Path, channel: MilkStream
) -> None:
    actuator = milk_actuator(tmp_path, n_pupil=16, pupil_diameter_act=10.0)
    with actuator:
        before = channel.cnt0
        applied = actuator.apply(tilt_x(16, 2.0), 5)
        assert channel.cnt0 == before + 1
        # Actuator columns 1 apart are 1/10 of a pupil apart: 0.2 rad of this tilt.
        steps = np.diff(channel.data[6, 2:10]) / UNITS_PER_RAD
        np.testing.assert_allclose(steps, 0.2, rtol=1e-5)
        np.testing.assert_allclose(applied.command_rad, tilt_x(16, 2.0), atol=1e-5)
    for index in range(channel.n_semaphores):  # posted twice: the flat on open, the tilt
        assert channel.wait(index, 0.0) and channel.wait(index, 0.0)
        assert not channel.wait(index, 0.0)
    assert list(channel.write_pids) == [os.getpid()] * channel.n_semaphores


def test_rotation_and_flips_register_the_pupil_on_the_dm(
    tmp_path: Path, channel: MilkStream
) -> None:
    # Turned by 90 degrees (+x towards +y), an x tilt runs along the DM's rows.
    with milk_actuator(tmp_path, n_pupil=16, pupil_diameter_act=10.0, rotation_deg=90.0) as act:
        act.apply(tilt_x(16, 2.0), 1)
        column = channel.data[2:10, 6] / UNITS_PER_RAD
        np.testing.assert_allclose(np.diff(column), 0.2, rtol=1e-5)
        np.testing.assert_allclose(channel.data[6, 2:10] - channel.data[6, 2], 0.0, atol=1e-6)
    with milk_actuator(tmp_path, n_pupil=16, pupil_diameter_act=10.0, flip_x=True) as act:
        act.apply(tilt_x(16, 2.0), 2)
        np.testing.assert_allclose(np.diff(channel.data[6, 2:10]) / UNITS_PER_RAD, -0.2, rtol=1e-5)


def test_a_channel_must_be_a_2d_float_stream(tmp_path: Path) -> None:
    create_stream("dm00disp05", (12, 12), np.int16, tmp_path).close()
    with pytest.raises(ActuatorError, match="2-D float stream"):
        milk_actuator(tmp_path).open()
    with pytest.raises(ActuatorError, match="no milk stream"):
        milk_actuator(tmp_path, stream="absent").open()


def test_the_shipped_configuration_builds_milk_drivers() -> None:
    from ffloop.drivers.factory import build_actuator, build_camera

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "milk.toml")
    assert isinstance(build_camera(cfg), MilkCamera)
    assert isinstance(build_actuator(cfg), MilkActuator)


# ------------------------------------------------------------------ against ImageStreamIO
INTEROP = """
import sys
import numpy as np
import ImageStreamIOWrap as ISIO
from ffloop.drivers.milk_stream import MilkStream, create_stream

directory = sys.argv[1]
cam = ISIO.Image()
size_xy = np.array([5, 3], dtype=np.uint32)
assert cam.create("isio_cam", size_xy, int(ISIO.ImageStreamIODataType.UINT16), 1, 0) == 0
frame = np.arange(15, dtype=np.uint16).reshape(3, 5)
cam.write(frame.T)  # ImageStreamIO's buffer view is [x, y]
ours = MilkStream(directory + "/isio_cam.im.shm")
out = np.zeros((3, 5), np.uint16)
assert ours.shape == (3, 5) and ours.read_into(out) == cam.md.cnt0 == 1
assert np.array_equal(out, frame)
ours.close()

dm = create_stream("ours_dm", (3, 5), np.float32, directory)
values = np.arange(15, dtype=np.float32).reshape(3, 5) / 7
dm.write(values)
theirs = ISIO.Image()
assert theirs.open("ours_dm") == 0
assert theirs.md.cnt0 == 1 and np.array_equal(theirs.copy().T, values)
assert theirs.semwait(theirs.getsemwaitindex(0)) == 0  # our post woke ImageStreamIO's reader
print("ok")
"""


@pytest.mark.skipif(
    importlib.util.find_spec("ImageStreamIOWrap") is None,
    reason="needs ImageStreamIO's Python binding (ImageStreamIOWrap)",
)
def test_imagestreamio_reads_what_we_write_and_we_read_what_it_writes(tmp_path: Path) -> None:
    env = {**os.environ, "MILK_SHM_DIR": str(tmp_path)}  # ImageStreamIO reads it once
    result = subprocess.run(
        [sys.executable, "-c", INTEROP, str(tmp_path)],
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


def test_a_reader_in_another_process_is_woken_by_a_write(
    tmp_path: Path, channel: MilkStream
) -> None:
    code = (
        "import sys\nfrom ffloop.drivers.milk_stream import MilkStream\n"
        "s = MilkStream(sys.argv[1])\ni = s.claim_semaphore(2)\ns.flush(i)\n"
        "print('ready', flush=True)\nok = s.wait(i, 30.0)\nprint(ok, s.cnt0)\n"
    )
    reader = subprocess.Popen(
        [sys.executable, "-c", code, str(channel.path)],
        text=True,
        stdout=subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        assert reader.stdout is not None
        assert reader.stdout.readline().strip() == "ready"
        wait_until(lambda: channel.read_pids[2] == reader.pid, 30, "the reader's claim")
        written(channel, 3)
        out, _ = reader.communicate(timeout=60)
        assert out.split() == ["True", "1"]
    finally:
        reader.kill()
        reader.wait()


def test_the_loop_closes_through_a_camera_stream_and_a_dm_channel(tmp_path: Path) -> None:
    """F&F on a bench seen only through milk streams: a 50x50 DM channel in um of surface
    under a 45-actuator pupil, and a camera stream of the resulting PSF."""
    from scipy.ndimage import map_coordinates

    from ffloop.api import build_engine
    from ffloop.optics.fourier import mft_matrix
    from ffloop.optics.modes import segment_ptt_modes
    from ffloop.optics.pupils import vlt_pupil

    n, fov, sampling, across = 40, 32, 3.5, 45.0
    pupil = vlt_pupil(n)
    rng = np.random.default_rng(4)
    aberration = np.tensordot(rng.standard_normal(12), segment_ptt_modes(n), axes=1)
    aberration *= 3.0 / np.ptp(aberration[pupil > 0.5])
    transform = mft_matrix(n, fov, sampling)
    centre = (np.arange(n) - (n - 1) / 2) / n * across + 24.5  # F&F pixels on the DM grid
    rows, cols = np.meshgrid(centre, centre, indexing="ij")

    dm = create_stream("dm00disp05", (50, 50), np.float32, tmp_path)
    camera_out = create_stream("ffcam", (fov, fov), np.float32, tmp_path)

    def expose() -> float:
        surface_um = map_coordinates(dm.data.astype(float), [rows, cols], order=1)
        phase = aberration + surface_um * 2000.0 * 2 * np.pi / WAVELENGTH_NM
        field = transform @ (pupil * np.exp(1j * phase)) @ transform.T
        camera_out.write((np.abs(field) ** 2 * 1e6).astype(np.float32))
        return float(abs((pupil * np.exp(1j * phase)).sum() / pupil.sum()) ** 2)

    engine = build_engine(pupil, fov, sampling, basis="ptt+zernike")
    camera = milk_camera(tmp_path, shape=(fov, fov))
    actuator = milk_actuator(tmp_path, n_pupil=n, pupil_diameter_act=across, stroke_rad=10.0)
    with camera, actuator:
        camera.start(100.0)
        image = np.zeros((fov, fov), np.float32)
        strehl = [expose()]
        for step in range(12):
            camera.read_into(image, 5.0)
            actuator.apply(engine.step(image, actuator.current.command_rad), step)  # type: ignore[union-attr]
            strehl.append(expose())
    dm.close()
    camera_out.close()
    assert strehl[0] < 0.5 and strehl[-1] > 0.93, strehl
