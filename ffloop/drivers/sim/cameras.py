"""Simulated cameras on the shared bench: their frame clock and faults, and the SPHERE DTTS Hawaii-I.

The MITHIC CoolSnap HQ2 adds its sensor window and read-out timing in
:mod:`ffloop.drivers.sim.coolsnap`.

Both are :class:`~ffloop.drivers.camera.Camera` drivers whose "device" is the simulated optical bench
of :mod:`ffloop.drivers.sim.bench`, shared with the simulated actuator through
:class:`~ffloop.drivers.sim.shared.SimulatedBench`: what the actuator applies is in the next frame.

Timing
------
``start(rate_hz)`` sets a frame clock: frame ``k`` of a run is read out at
``t0 + (k + 1) / rate_hz`` on ``time.monotonic_ns()`` (a fixed grid, so nothing drifts) and was
exposed during the ``exposure_s`` before. :meth:`read_into` sleeps until the next frame's
exposure has started (what it shows is fixed then), renders the bench, and returns at the
frame's readout (``time.sleep``, no polling; the reading thread's timer slack is set to
1 us, as Linux's default lets a sleeper wake up to 50 us late). A reader that comes back
later than one frame period finds the latest frame, as on a camera with a one-frame buffer;
the frames it missed are counted in :attr:`dropped_frames` and leave a gap in
``frame_number``.

Each frame is exposed with the actuator command that had settled when its exposure started
(see :class:`~ffloop.drivers.sim.shared.SimulatedBench`), and ``FrameMeta.command_id`` is that
command's id: a frame whose exposure began before a command settled shows the previous
command and carries the previous id. ``timestamp_ns`` is the readout time.

Frames are float64, in electrons, bias and mean dark removed (the bench detector's output).

Fault knobs (constructor options, and attributes that can be changed at run time)
-------------------------------------------------------------------------------
``stall_after_frames`` / ``stall_s``
    Once ``stall_after_frames`` frames have been delivered since ``open()``, no frame comes for
    ``stall_s`` seconds (``None``: until the knob is changed); reads time out with
    :class:`~ffloop.drivers.errors.FrameTimeout`. Frames due during the stall are lost (counted in
    :attr:`stalled_frames`). Setting either knob re-arms it.
``nan_pixels`` / ``saturated_pixels``
    Frame pixels ``(y, x)`` that read NaN, or the saturation level (which sets
    ``FrameMeta.saturated``).
``error_every_n_frames``
    Every n-th frame fails with :class:`~ffloop.drivers.errors.CameraError` (the frame is lost, the
    camera stays usable).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import threading
import time
from collections.abc import Iterable
from typing import Self

import numpy as np
from pydantic import Field, model_validator

from ffloop.drivers._validate import as_int, positive
from ffloop.drivers.camera import Camera, FrameMeta
from ffloop.drivers.errors import CameraError, FrameTimeout
from ffloop.drivers.options import DriverOptions, PixelYX
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.detectors import Hawaii1Detector
from ffloop.drivers.sim.shared import OnSharedBench, SimulatedBench

__all__ = [
    "READOUT_TIMER_SLACK_NS",
    "SimCamera",
    "SimCameraOptions",
    "SimHawaiiCamera",
    "SimHawaiiOptions",
]

_NS = 1_000_000_000
_FLOAT64 = np.dtype(np.float64)
_PR_SET_TIMERSLACK = 29  # linux/prctl.h
READOUT_TIMER_SLACK_NS = 1_000


def _pixel_set(name: str, pixels: Iterable[Iterable[int]] | None) -> frozenset[tuple[int, int]]:
    result = set()
    for item in pixels or ():
        pair = tuple(item)
        if len(pair) != 2:
            raise ValueError(f"{name} entries must be (y, x) pairs, got {item!r}")
        result.add(
            (as_int(f"{name} y", pair[0], minimum=0), as_int(f"{name} x", pair[1], minimum=0))
        )
    return frozenset(result)


class SimCameraOptions(DriverOptions):
    """What both simulated cameras take: the F&F frame the bench renders, and fault knobs."""

    BENCH_FIELDS = ("fov_px", "sampling_px_per_lod", "frame_rate_hz", "read_noise_e")
    SIMULATED = True

    fov_px: int = Field(32, ge=8, le=512)
    sampling_px_per_lod: float
    frame_rate_hz: float
    read_noise_e: float | None = Field(None, ge=0)
    stall_after_frames: int | None = Field(None, ge=0)
    stall_s: float | None = Field(None, gt=0)  # None: the stall lasts until changed at run time
    nan_pixels: list[PixelYX] | None = None
    saturated_pixels: list[PixelYX] | None = None
    error_every_n_frames: int | None = Field(None, ge=1)

    def ff_frame(self) -> tuple[int, float]:
        return self.fov_px, self.sampling_px_per_lod

    @model_validator(mode="after")
    def _exposure_fits_a_frame(self) -> Self:
        exposure = getattr(self, "exposure_s", None)
        rate = self.frame_rate_hz
        if exposure is not None and exposure * rate > 1.0 + 1e-9:
            raise ValueError(
                f"exposure_s={exposure} is longer than a frame at frame_rate_hz={rate}"
            )
        return self


class SimHawaiiOptions(SimCameraOptions):
    """``sim-hawaii``: the SPHERE DTTS (Hawaii-I), simulated."""

    sampling_px_per_lod: float = Field(3.5, gt=1.0, le=20.0)
    # up to 4 kHz, beyond the real DTTS (1 kHz, ffloop/drivers/dtts.py), to measure the loop's margin
    frame_rate_hz: float = Field(100.0, ge=1.0, le=4000.0)  # nominal: bench clock, exposure
    exposure_s: float | None = Field(None, ge=2.5e-4, le=1.0)  # None: 1 / frame_rate_hz


class SimCamera(OnSharedBench, Camera):
    """Frame clock, command stamping and fault knobs common to the simulated cameras."""

    _exposure_range_s: tuple[float, float] = (1e-5, 60.0)
    # on-camera/grabber frame ring: a reader late by fewer frames loses none (16: 8 ms at
    # 2 kHz, enough for a reader held up by the other threads of its process)
    BUFFER_FRAMES = 16

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        exposure_s: float | None,
        sampling_px_per_lod: float,
        stall_after_frames: int | None,
        stall_s: float | None,
        nan_pixels: Iterable[Iterable[int]] | None,
        saturated_pixels: Iterable[Iterable[int]] | None,
        error_every_n_frames: int | None,
    ) -> None:
        self._sim = SimulatedBench.of(bench)
        self._sim.claim("camera", self)
        detector = self._sim.bench.detector
        super().__init__(
            sampling_px_per_lod=sampling_px_per_lod, wavelength_nm=self._sim.bench.wavelength_nm
        )
        exposure = detector.exposure_s if exposure_s is None else positive("exposure_s", exposure_s)
        low, high = self._exposure_range_s
        if not low <= exposure <= high:
            raise ValueError(f"exposure_s={exposure} outside [{low}, {high}] s")
        self._exposure_s = exposure
        self._apply_exposure(exposure)
        self._stall_from_ns: int | None = None
        self._stall_done = False
        self._stall_first = self._stall_resume = 0
        self.stall_after_frames = stall_after_frames
        self.stall_s = stall_s
        self.error_every_n_frames = error_every_n_frames
        self._nan_pixels: frozenset[tuple[int, int]] = frozenset()
        self._saturated_pixels: frozenset[tuple[int, int]] = frozenset()
        self._pending_nan = nan_pixels
        self._pending_saturated = saturated_pixels
        self.frames_delivered = 0  # since open()
        self.dropped_frames = 0
        self.stalled_frames = 0
        self.errors_raised = 0
        self._next_frame_number = 0
        self._t0_ns = 0
        self._period_ns = 1
        self._next_index = 0
        self._run_base = 0
        self._reads = 0

    def _init_pixel_faults(self) -> None:
        """Validate the configured fault pixels (needs ``shape``, so after the subclass init)."""
        self.nan_pixels = self._pending_nan
        self.saturated_pixels = self._pending_saturated

    # ------------------------------------------------------------------ fault knobs
    @property
    def stall_after_frames(self) -> int | None:
        return self._stall_after

    @stall_after_frames.setter
    def stall_after_frames(self, value: int | None) -> None:
        self._stall_after = (
            None if value is None else as_int("stall_after_frames", value, minimum=0)
        )
        self._rearm_stall()

    @property
    def stall_s(self) -> float | None:
        return self._stall_s

    @stall_s.setter
    def stall_s(self, value: float | None) -> None:
        self._stall_s = None if value is None else positive("stall_s", value, allow_inf=True)
        self._rearm_stall()

    @property
    def error_every_n_frames(self) -> int | None:
        return self._error_every

    @error_every_n_frames.setter
    def error_every_n_frames(self, value: int | None) -> None:
        self._error_every = (
            None if value is None else as_int("error_every_n_frames", value, minimum=1)
        )

    @property
    def nan_pixels(self) -> frozenset[tuple[int, int]]:
        return self._nan_pixels

    @nan_pixels.setter
    def nan_pixels(self, pixels: Iterable[Iterable[int]] | None) -> None:
        self._nan_pixels = self._checked_pixels("nan_pixels", pixels)

    @property
    def saturated_pixels(self) -> frozenset[tuple[int, int]]:
        return self._saturated_pixels

    @saturated_pixels.setter
    def saturated_pixels(self, pixels: Iterable[Iterable[int]] | None) -> None:
        self._saturated_pixels = self._checked_pixels("saturated_pixels", pixels)

    def _checked_pixels(
        self, name: str, pixels: Iterable[Iterable[int]] | None
    ) -> frozenset[tuple[int, int]]:
        result = _pixel_set(name, pixels)
        ny, nx = self.shape
        for y, x in result:
            if y >= ny or x >= nx:
                raise ValueError(f"{name}: pixel {(y, x)} outside the {ny}x{nx} frame")
        return result

    @property
    def saturation_level_e(self) -> float:
        """Value of a saturated pixel in delivered frames, in electrons."""
        return self._sim.bench.detector.saturation_e

    # ------------------------------------------------------------------ format
    @property
    def dtype(self) -> np.dtype:
        return _FLOAT64

    # ------------------------------------------------------------------ exposure
    @property
    def exposure_settable(self) -> bool:
        return True

    @property
    def exposure_range_s(self) -> tuple[float, float]:
        return self._exposure_range_s

    def _get_exposure_s(self) -> float:
        return self._exposure_s

    def _set_exposure_hw(self, exposure_s: float) -> None:
        if self.is_running and exposure_s * _NS > self._period_ns:
            raise ValueError(
                f"exposure_s={exposure_s} is longer than the frame period at {self.rate_hz} Hz; "
                "lower the rate first"
            )
        self._exposure_s = exposure_s
        self._apply_exposure(exposure_s)

    def _apply_exposure(self, exposure_s: float) -> None:
        # The source flux is set by bench.snr at the nominal exposure: scale it with exposure.
        sim = self._sim
        with sim.lock:
            sim.bench.detector.exposure_s = exposure_s
            sim.bench.electrons_scale = (
                sim.nominal_electrons_scale * exposure_s / sim.nominal_exposure_s
            )

    # ------------------------------------------------------------------ lifecycle
    def _open_hw(self) -> None:
        self.frames_delivered = 0
        self._stall_from_ns = None
        self._stall_done = False

    def _close_hw(self) -> None:
        """Nothing to release: the shared bench outlives its drivers."""

    def _start_hw(self, rate_hz: float) -> None:
        if self._exposure_s > 1.0 / rate_hz * (1 + 1e-9):
            raise ValueError(
                f"rate_hz={rate_hz}: the exposure of {self._exposure_s} s does not fit in a frame"
            )
        self._period_ns = round(_NS / rate_hz)
        with self._sim.lock:
            self._sim.bench.detector.frame_rate_hz = rate_hz  # the bench clock steps per frame
            # A cold bench renders its first frame slowly (first use of the imaging path, tens
            # of ms), long enough for the first read to miss frames: image it once now, before
            # the frame clock starts. The bench's state and clock are unchanged.
            self._sim.bench.noiseless_image()
            self._sim.bench.detector.warm_up()
        self._run_base = self._next_frame_number
        self._next_index = 0
        self._t0_ns = time.monotonic_ns()

    # ------------------------------------------------------------------ frames
    def _deadline_ns(self, index: int) -> int:
        return self._t0_ns + (index + 1) * self._period_ns

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        # The per-frame path (2 kHz on the DTTS): the fault knobs cost one test each when off.
        if not _reader.slack_set:
            _set_timer_slack()
        now = time.monotonic_ns()
        limit = now + round(timeout_s * _NS)
        next_index = index = self._next_index
        if self._stall_after is not None and not self._stall_done:
            resumed = self._after_stall(index)
            if resumed is None:
                _sleep_until(limit)
                raise FrameTimeout(
                    f"{type(self).__name__}: no frame within {timeout_s} s (stalled)"
                )
            index = resumed
        t0, period = self._t0_ns, self._period_ns
        latest = (now - t0) // period - 1  # newest frame already read out
        # Like a real camera's FIFO, the last BUFFER_FRAMES frames wait for a late reader;
        # older ones are overwritten and counted as dropped.
        oldest_kept = latest - self.BUFFER_FRAMES + 1
        if oldest_kept > index:
            self.dropped_frames += oldest_kept - index
            index = oldest_kept
        deadline = t0 + (index + 1) * period  # _deadline_ns(index)
        if deadline > limit:
            _sleep_until(limit)
            raise FrameTimeout(f"{type(self).__name__}: no frame within {timeout_s} s")
        # What the frame shows is fixed once its exposure has started (the command settled by
        # then): render it from that moment and hand it over at its readout, so the rendering
        # time is not added to the frame's latency, as on a camera that reads out as it goes.
        exposure_start_ns = deadline - round(self._exposure_s * _NS)
        if exposure_start_ns > now:
            _sleep_until(exposure_start_ns)
        skipped = index - next_index
        self._next_index = index + 1
        frame_number = self._run_base + index
        self._next_frame_number = frame_number + 1
        self._reads += 1
        error_every = self._error_every
        failed = error_every is not None and self._reads % error_every == 0
        sim = self._sim
        with sim.lock:
            if skipped:
                sim.bench.advance(skipped * period / _NS)
            if failed:
                sim.bench.advance(period / _NS)
            else:
                command_id = sim.settle(exposure_start_ns)
                saturated = self._render(out)
        _sleep_until(deadline)
        if self._stall_from_ns is not None and not self._stall_done:
            self.stalled_frames += self._stall_resume - self._stall_first
            self._stall_done = True
        if failed:
            self.errors_raised += 1
            raise CameraError(
                f"{type(self).__name__}: simulated driver error on frame {frame_number} "
                f"(error_every_n_frames={self._error_every})"
            )
        if self._nan_pixels:
            for y, x in self._nan_pixels:
                out[y, x] = np.nan
        if self._saturated_pixels:
            level = self.saturation_level_e
            for y, x in self._saturated_pixels:
                out[y, x] = level
            saturated = True
        self.frames_delivered += 1
        return FrameMeta(
            frame_number=frame_number,
            timestamp_ns=deadline,
            exposure_s=self._exposure_s,
            saturated=saturated,
            command_id=command_id,
        )

    def _after_stall(self, index: int) -> int | None:
        """First frame index from ``index`` not lost to a stall (``None``: stalled for good)."""
        if self._stall_after is None or self._stall_done:
            return index
        if self._stall_from_ns is None:
            if self.frames_delivered < self._stall_after:
                return index
            self._stall_from_ns = self._deadline_ns(index)  # this frame never comes
            self._stall_first = index
        if self._stall_s is None or math.isinf(self._stall_s):
            return None
        end_ns = self._stall_from_ns + round(self._stall_s * _NS)
        # first frame read out at or after the end of the stall
        self._stall_resume = max(index, -(-(end_ns - self._t0_ns) // self._period_ns) - 1)
        return self._stall_resume

    def _rearm_stall(self) -> None:
        """A knob changed: frames lost to a stall in progress so far are counted as stalled."""
        stalling = self._stall_from_ns is not None and not self._stall_done
        if stalling and self.is_running:
            latest = (time.monotonic_ns() - self._t0_ns) // self._period_ns - 1
            lost = max(0, latest + 1 - self._next_index)
            self.stalled_frames += lost
            self._next_index += lost
        self._stall_from_ns = None
        self._stall_done = False

    def _render(self, out: np.ndarray) -> bool:
        """Expose the bench into ``out``; return the saturation flag. Called under the lock."""
        bench = self._sim.bench
        bench.expose(out)
        return bench.detector.last_saturated


class _ReaderThread(threading.local):
    slack_set = False


_reader = _ReaderThread()


def _set_timer_slack() -> None:
    """Let this thread's sleeps end on time: the default timer slack (50 us, for batching
    wake-ups) made frames come late after their readout (docs/performance.md, third pass)."""
    _reader.slack_set = True
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the platform's own precision
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, READOUT_TIMER_SLACK_NS, 0, 0, 0)


def _sleep_until(deadline_ns: int) -> None:
    delay = deadline_ns - time.monotonic_ns()
    if delay > 0:
        time.sleep(delay / _NS)


class SimHawaiiCamera(SimCamera):
    """The SPHERE DTTS camera (Hawaii-I, 32x32 window, 3.5 px per lambda/D at 1536 nm), simulated.

    Geometry, noise (12 e- read noise: low S/N) and bandwidth come from the bench's
    :class:`~ffloop.drivers.sim.detectors.Hawaii1Detector`; the window is fixed (no ROI, no binning).
    Frame rates 1 Hz to 4 kHz (the real DTTS stops at 1 kHz; the simulation goes beyond to
    measure the loop's margin); the exposure (``None``: one frame period at the bench's nominal
    rate) is at most a frame period, so ``max_rate_hz = min(4000, 1 / exposure_s)``.

    Parameters
    ----------
    bench : OpticalBench or SimulatedBench
        A bench with a ``Hawaii1Detector``, shared with the simulated actuator.
    exposure_s : float, optional
        Integration time, 0.25 ms to 1 s (default: the bench detector's, one frame period at the
        configured rate).
    stall_after_frames, stall_s, nan_pixels, saturated_pixels, error_every_n_frames
        Fault knobs (module docstring).
    """

    Options = SimHawaiiOptions

    MIN_RATE_HZ = 1.0
    MAX_RATE_HZ = 4000.0
    _exposure_range_s = (2.5e-4, 1.0)

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        exposure_s: float | None = None,
        stall_after_frames: int | None = None,
        stall_s: float | None = None,
        nan_pixels: Iterable[Iterable[int]] | None = None,
        saturated_pixels: Iterable[Iterable[int]] | None = None,
        error_every_n_frames: int | None = None,
    ) -> None:
        detector = SimulatedBench.of(bench).bench.detector
        if not isinstance(detector, Hawaii1Detector):
            raise TypeError(f"sim-hawaii needs a bench with a Hawaii1Detector, got {detector!r}")
        super().__init__(
            bench=bench,
            exposure_s=exposure_s,
            sampling_px_per_lod=detector.sampling_px_per_lod,
            stall_after_frames=stall_after_frames,
            stall_s=stall_s,
            nan_pixels=nan_pixels,
            saturated_pixels=saturated_pixels,
            error_every_n_frames=error_every_n_frames,
        )
        self._shape = (detector.fov_px, detector.fov_px)
        self._init_pixel_faults()

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    @property
    def max_rate_hz(self) -> float:
        return min(self.MAX_RATE_HZ, 1.0 / self._exposure_s)

    def _start_hw(self, rate_hz: float) -> None:
        if rate_hz < self.MIN_RATE_HZ:
            raise ValueError(f"the simulated DTTS runs at 1 Hz to 4 kHz, got rate_hz={rate_hz}")
        super()._start_hw(rate_hz)
