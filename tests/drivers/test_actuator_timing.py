"""When ``Applied.timestamp_ns`` is taken, and what a failed after-send reproduction does.

A driver whose reproduction of a command is a model computation (``Conversion.applied_rad``
is None) works it out after the send: the command's timestamp is the device's acceptance,
not the end of the bookkeeping.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from ffloop.drivers.actuator import Actuator, Conversion
from ffloop.drivers.errors import ActuatorError

N = 8
REPRODUCE_S = 0.05


class ModelActuator(Actuator):
    """Sends the command as it is; reproduces it (slowly, or badly) after the send."""

    def __init__(self, *, reproduce_after_send: bool) -> None:
        super().__init__(n_pupil=N, stroke_rad=10.0)
        self.reproduce_after_send = reproduce_after_send
        self.reproduction: Any = None  # None: the command itself
        self.sent_ns: list[int] = []
        self.reproduced_ns: list[int] = []

    def _open_hw(self) -> None:
        """A test double: there is no device to open."""

    def _close_hw(self) -> None:
        """A test double: there is no device to release."""

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        if self.reproduce_after_send:
            return Conversion(device=command_rad, applied_rad=None)
        return Conversion(device=command_rad, applied_rad=self._slow_model(command_rad))

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        self.sent_ns.append(time.monotonic_ns())

    def _reproduce(self, device_command: Any) -> tuple[np.ndarray, bool]:
        return self._slow_model(device_command), True

    def _slow_model(self, command: np.ndarray) -> np.ndarray:
        time.sleep(REPRODUCE_S)
        self.reproduced_ns.append(time.monotonic_ns())
        if isinstance(self.reproduction, Exception):
            raise self.reproduction
        return command if self.reproduction is None else self.reproduction


def test_the_timestamp_is_the_send_not_the_reproduction_after_it() -> None:
    with ModelActuator(reproduce_after_send=True) as actuator:
        command = np.full((N, N), 0.5)
        applied = actuator.apply(command, 1)
    assert actuator.sent_ns[-1] <= applied.timestamp_ns < actuator.reproduced_ns[-1]
    assert actuator.reproduced_ns[-1] - applied.timestamp_ns >= REPRODUCE_S * 1e9 * 0.9
    np.testing.assert_array_equal(applied.command_rad, command)
    assert applied.clipped  # the device limit flag of _reproduce is kept
    assert not applied.command_rad.flags.writeable


def test_a_reproduction_before_the_send_is_still_checked_before_it() -> None:
    with ModelActuator(reproduce_after_send=False) as actuator:
        actuator.reproduction = np.full((N, N), np.nan)
        sent = len(actuator.sent_ns)
        with pytest.raises(ActuatorError, match="conversion produced an invalid applied phase"):
            actuator.apply(np.zeros((N, N)), 1)
        assert len(actuator.sent_ns) == sent  # nothing reached the device
        assert actuator.current is not None and actuator.current.command_id == -1


@pytest.mark.parametrize(
    "reproduction, message",
    [
        (np.full((N, N), np.inf), "accepted command 1, but its reproduction is an invalid"),
        (np.zeros((N + 1, N)), "accepted command 1, but its reproduction is an invalid"),
        (RuntimeError("model blew up"), "accepted command 1, but its reproduction failed"),
    ],
)
def test_a_failed_reproduction_after_the_send_says_the_device_holds_it(
    reproduction: Any, message: str
) -> None:
    with ModelActuator(reproduce_after_send=True) as actuator:
        actuator.reproduction = reproduction
        with pytest.raises(ActuatorError, match=message):
            actuator.apply(np.zeros((N, N)), 1)
        # what the device does with it is unknown: current is not replaced by a guess
        assert actuator.current is not None and actuator.current.command_id == -1


class NoModelActuator(ModelActuator):
    """Defers the reproduction but never says how (a driver bug)."""

    _reproduce = Actuator._reproduce


def test_a_deferred_reproduction_without_a_model_is_refused_before_the_send() -> None:
    actuator = NoModelActuator(reproduce_after_send=False)
    actuator.open()  # the flat of open() reproduces itself
    actuator.reproduce_after_send = True
    sent = len(actuator.sent_ns)
    with pytest.raises(ActuatorError, match="no applied_rad and has no _reproduce: nothing sent"):
        actuator.apply(np.zeros((N, N)), 1)
    assert len(actuator.sent_ns) == sent
    assert actuator.current is not None and actuator.current.command_id == -1
