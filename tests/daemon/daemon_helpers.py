"""Test doubles and helpers for the daemon tests (imported by name: no package here)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zmq

from ffloop import bus
from ffloop.drivers.actuator import Actuator
from ffloop.drivers.camera import Camera, FrameMeta
from ffloop.drivers.errors import ActuatorError, FrameTimeout


class PacedCamera(Camera):
    """A camera whose frame k is due at ``t0 + (k + 1) / rate`` and holds the value k.

    ``gap_after`` skips frame numbers (a driver losing frames); ``block`` makes reads time out.
    """

    def __init__(
        self,
        shape: tuple[int, int] = (32, 32),
        dtype: Any = np.float64,
        max_rate_hz: float = 2000.0,
        gap_after: int | None = None,
        gap: int = 0,
    ) -> None:
        super().__init__(sampling_px_per_lod=3.3, wavelength_nm=677.0)
        self._shape = shape
        self._dtype = np.dtype(dtype)
        self._max_rate_hz = max_rate_hz
        self._gap_after, self._gap = gap_after, gap
        self._next = 0
        self._t0_ns = 0
        self._period_ns = 1
        self.block = False

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    def _open_hw(self) -> None:
        """A test double: there is no device to open."""

    def _close_hw(self) -> None:
        """A test double: there is no device to release."""

    def _start_hw(self, rate_hz: float) -> None:
        self._period_ns = round(1e9 / rate_hz)
        self._t0_ns = time.monotonic_ns()
        self._index = 0

    def _get_exposure_s(self) -> float:
        return 1e-3

    def _read_into(self, out: np.ndarray, timeout_s: float) -> FrameMeta:
        if self.block:
            time.sleep(timeout_s)
            raise FrameTimeout("blocked")
        due = self._t0_ns + (self._index + 1) * self._period_ns
        self._index += 1
        delay = due - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        number = self._next
        self._next += 1
        if self._gap_after is not None and number == self._gap_after:
            self._next += self._gap
        out.fill(number)
        return FrameMeta(
            frame_number=number, timestamp_ns=due, exposure_s=1e-3, saturated=False, command_id=-1
        )


class ClippingActuator(Actuator):
    """An actuator that reproduces commands exactly within a stroke of 1 rad (then clips)."""

    def __init__(self, n_pupil: int = 16, settle_time_s: float = 0.0) -> None:
        super().__init__(n_pupil=n_pupil, stroke_rad=1.0, settle_time_s=settle_time_s)
        self.sent: list[int] = []
        self.fail = False

    def _open_hw(self) -> None:
        """A test double: there is no device to open."""

    def _close_hw(self) -> None:
        """A test double: there is no device to release."""

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        if self.fail:
            raise ActuatorError("simulated device failure")
        self.sent.append(command_id)


class SpyEngine:
    """Wraps an engine (``wrapped``) and records what each step was given (copies)."""

    def __init__(self, engine: Any, step_delay_s: float = 0.0) -> None:
        self.wrapped = engine
        self.step_delay_s = step_delay_s
        self.calls: list[dict[str, Any]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.wrapped, name)

    def step(self, image: np.ndarray, applied_rad: np.ndarray) -> np.ndarray:
        if self.step_delay_s:
            time.sleep(self.step_delay_s)
        self.calls.append(
            {
                "image": np.array(image),
                "applied": np.array(applied_rad),
                "gain": self.wrapped.settings.gain,
            }
        )
        return self.wrapped.step(image, applied_rad)

    def update(self, **changes: Any) -> None:
        self.wrapped.update(**changes)

    def reset(self) -> None:
        self.wrapped.reset()


class Subscriber:
    """A SUB socket read with a deadline (one thread)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, topics: Any) -> None:
        self.sock = bus.make_sub(ctx, endpoint, topics, 10000)

    def recv(self, timeout_s: float = 2.0) -> bus.Message:
        if not self.sock.poll(round(timeout_s * 1000)):
            raise AssertionError(f"nothing received within {timeout_s} s")
        return bus.recv(self.sock)

    def recv_topic(
        self, topic: str, timeout_s: float = 2.0, where: Callable[[bus.Message], bool] | None = None
    ) -> bus.Message:
        deadline = time.monotonic() + timeout_s
        while True:
            message = self.recv(max(0.001, deadline - time.monotonic()))
            if message.topic == topic and (where is None or where(message)):
                return message

    def nothing_within(self, topic: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if self.sock.poll(round(left * 1000)) and bus.recv(self.sock).topic == topic:
                return False
        return True

    def close(self) -> None:
        self.sock.close(linger=0)
