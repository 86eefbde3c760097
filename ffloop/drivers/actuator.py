"""Actuator interface: one abstract base class, small hardware hooks.

:meth:`Actuator.apply` takes a pupil-plane phase map in radians at the F&F resolution (square
``(N, N)`` float array, pupil diameter spanning the N pixels, centre at ``(N-1)/2``, indexed
``[row=y, col=x]``), checks it, enforces the stroke and per-step limits, converts it to device
units through a hook, sends it through another hook and returns :class:`Applied`: what the device
really holds at the F&F resolution, after clipping, wrapping and quantisation. The F&F worker uses
``Applied.command_rad`` as its next phase diversity, so drivers must report the truth.

Writing a driver
----------------
Implement ``_open_hw``, ``_close_hw`` and ``_apply_hw``; override ``_to_device_units`` when the
device does not reproduce the phase exactly. A simulated actuator can keep the default conversion
and implement ``_apply_hw`` as ``self._bench.set_corrector(device_command, command_id)``, so that
the simulated camera can stamp its frames with the command id.

Timing
------
``Applied.timestamp_ns`` is taken when the device has accepted the command. A driver whose
reproduction of the command is a model computation rather than a device reading (SAXO: the DM
shape reconstructed from the slope offsets sent) returns ``Conversion.applied_rad=None`` and
implements ``_reproduce``, which runs after the send: the command does not wait for the
bookkeeping. Should that computation fail, the device holds a command whose reproduction is
unknown: ``apply`` raises :class:`~ffloop.drivers.errors.ActuatorError` saying so.

Limits
------
``stroke_rad`` bounds ``max |command|`` and ``max_step_rad`` bounds ``max |command - current|``
(``current`` being the last applied truth). With ``limit_policy="clip"`` values beyond a limit
are clipped and ``Applied.clipped`` is set; with ``"refuse"`` the command raises
:class:`~ffloop.drivers.errors.CommandRejected` and nothing is sent. :meth:`Actuator.flat` is the safe
state and is reachable from anywhere: it ignores the step limit.

``open()`` applies the flat (command id ``-1``) so that ``current`` is always known.
``settle_time_s`` is reported, not slept: the core waits before exposing.
"""

from __future__ import annotations

import abc
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar, NamedTuple, Self

import numpy as np
import structlog

from ffloop.drivers._limits import clip_step, copy_finite_peak
from ffloop.drivers._limits import warm_up as warm_up_limits
from ffloop.drivers._validate import as_int, non_negative, positive
from ffloop.drivers.errors import ActuatorError, CommandRejected
from ffloop.drivers.options import ActuatorOptions, DriverOptions, LimitPolicy

__all__ = ["Actuator", "Applied", "Conversion", "LimitPolicy"]

_POLICIES = ("clip", "refuse")


@dataclass(frozen=True, slots=True, eq=False)
class Applied:
    """What an actuator really applied.

    Attributes
    ----------
    command_rad : numpy.ndarray
        Read-only ``(N, N)`` float64 phase in radians at the F&F resolution, as reproduced by
        the device: after clipping, wrapping and quantisation (or projection onto what the
        device can do).
    command_id : int
        The id given to :meth:`Actuator.apply` (``-1`` for the flat applied on open).
    timestamp_ns : int
        ``time.monotonic_ns()`` right after the device accepted the command.
    clipped : bool
        True when a stroke, step or device limit changed the command.
    """

    command_rad: np.ndarray
    command_id: int
    timestamp_ns: int
    clipped: bool


class Conversion(NamedTuple):
    """Result of :meth:`Actuator._to_device_units`.

    ``device`` is what ``_apply_hw`` sends; ``applied_rad`` is the ``(N, N)`` phase in radians
    the device will reproduce, or ``None`` when ``_reproduce`` works it out after the send;
    ``clipped`` is True when a device-level limit changed it.
    """

    device: Any
    applied_rad: np.ndarray | None
    clipped: bool = False


class Actuator(abc.ABC):
    """Base class of every wavefront actuator (template methods around small hooks).

    Parameters
    ----------
    n_pupil : int
        F&F pupil resolution N; commands have shape ``(N, N)``.
    stroke_rad : float
        Largest accepted ``|command|`` in radians (``inf`` for none).
    max_step_rad : float
        Largest accepted ``|command - current|`` in radians (``inf`` for none).
    limit_policy : {"clip", "refuse"}
        What to do with a command beyond a limit.
    settle_time_s : float
        Time the device needs after :meth:`apply` before it holds the new shape.
    """

    Options: ClassVar[type[DriverOptions]] = ActuatorOptions  # what a configuration may give

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        stroke_rad: float,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.0,
    ) -> None:
        self._n_pupil = as_int("n_pupil", n_pupil, minimum=2)
        self._stroke_rad = positive("stroke_rad", stroke_rad, allow_inf=True)
        self._max_step_rad = positive("max_step_rad", max_step_rad, allow_inf=True)
        if limit_policy not in _POLICIES:
            raise ValueError(f"limit_policy must be one of {_POLICIES}, got {limit_policy!r}")
        self._limit_policy: LimitPolicy = limit_policy
        self._settle_time_s = non_negative("settle_time_s", settle_time_s)
        self._is_open = False
        self._current: Applied | None = None
        # apply() may be called from the worker thread while a command handler calls flat().
        self._lock = threading.Lock()
        self._log = structlog.get_logger("ffloop.drivers").bind(actuator=type(self).__name__)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Connect to the device and apply the flat. Calling it again does nothing."""
        with self._lock:
            if self._is_open:
                return
            warm_up_limits()
            self._open_hw()
            self._is_open = True
            try:
                self._convert_and_apply(np.zeros(self.shape), -1, clipped=False)
            except BaseException:
                self._is_open = False
                self._close_hw()
                raise
        self._log.info("actuator opened")

    def close(self) -> None:
        """Release the device (its last shape stays applied). Calling it again does nothing."""
        with self._lock:
            if not self._is_open:
                return
            try:
                self._close_hw()
            finally:
                self._is_open = False
        self._log.info("actuator closed")

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._is_open

    # ------------------------------------------------------------------ commands
    def apply(self, command_rad: np.ndarray, command_id: int) -> Applied:
        """Check, limit, convert and send a phase command.

        Parameters
        ----------
        command_rad : array_like
            ``(N, N)`` real phase map in radians. It is copied; the caller may reuse it.
        command_id : int
            Echoed in the returned :class:`Applied`.

        Raises
        ------
        CommandRejected
            Wrong shape or dtype, NaN/inf, or a limit exceeded under ``limit_policy="refuse"``.
            Nothing was sent and ``current`` is unchanged.
        ActuatorError
            The actuator is closed or the device failed; ``current`` is unchanged.
        """
        try:
            cid = as_int("command_id", command_id)
        except (TypeError, ValueError) as exc:
            raise CommandRejected(str(exc)) from None
        command, peak = self._checked(command_rad)
        with self._lock:
            self._require_open()
            command, clipped = self._limit(command, peak)
            return self._convert_and_apply(command, cid, clipped=clipped)

    def flat(self, command_id: int = -1) -> Applied:
        """Apply the zero phase (the device's flat/calibration state), ignoring the step limit."""
        cid = as_int("command_id", command_id)
        with self._lock:
            self._require_open()
            return self._convert_and_apply(np.zeros(self.shape), cid, clipped=False)

    @property
    def current(self) -> Applied | None:
        """The last :class:`Applied` (``None`` only before the first ``open``)."""
        return self._current

    # ------------------------------------------------------------------ properties
    @property
    def shape(self) -> tuple[int, int]:
        """Command shape ``(N, N)``."""
        return (self._n_pupil, self._n_pupil)

    @property
    def n_pupil(self) -> int:
        return self._n_pupil

    @property
    def stroke_rad(self) -> float:
        return self._stroke_rad

    @property
    def max_step_rad(self) -> float:
        return self._max_step_rad

    @property
    def limit_policy(self) -> LimitPolicy:
        return self._limit_policy

    @property
    def settle_time_s(self) -> float:
        """Seconds the device needs to settle after a command (>= 0)."""
        return self._settle_time_s

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _open_hw(self) -> None:
        """Connect to the device; raise ``ActuatorError`` or ``MissingExtra`` on failure."""

    @abc.abstractmethod
    def _close_hw(self) -> None:
        """Release the device."""

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        """Convert a checked, limited ``(N, N)`` float64 command (owned by the callee).

        Default: the device reproduces the phase exactly. May raise ``CommandRejected`` for
        device-level limits (nothing is sent then).
        """
        return Conversion(device=command_rad, applied_rad=command_rad)

    def _reproduce(self, device_command: Any) -> tuple[np.ndarray, bool]:
        """The ``(N, N)`` phase the device reproduces from ``device_command`` (just accepted),
        and whether a device limit changed it; for conversions with ``applied_rad=None``.
        A driver that returns such conversions overrides it (checked before each send)."""
        raise ActuatorError(f"{type(self).__name__} has no model of what its device reproduces")

    @abc.abstractmethod
    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        """Send ``Conversion.device`` to the device; raise ``ActuatorError`` on failure.

        Raise ``CommandRejected`` only when the device refused the command and holds the
        previous one (``current`` then stays unchanged).
        """

    # ------------------------------------------------------------------ internals
    def _require_open(self) -> None:
        if not self._is_open:
            raise ActuatorError(f"{type(self).__name__} is not open")

    def _checked(self, command_rad: object) -> tuple[np.ndarray, float]:
        """A float64 copy of the command, and its largest |value|."""
        try:
            array = np.asarray(command_rad)
        except (TypeError, ValueError) as exc:  # ragged nested sequences
            raise CommandRejected(f"command is not an array: {exc}") from None
        if array.dtype.kind not in "fiu":
            raise CommandRejected(f"command must be a real numeric array, got dtype {array.dtype}")
        if array.shape != self.shape:
            raise CommandRejected(f"command has shape {array.shape}, expected {self.shape}")
        if array.dtype != np.float64 or not array.flags.c_contiguous:
            array = np.ascontiguousarray(array, dtype=np.float64)
        command = np.empty(self.shape)
        bad, peak = copy_finite_peak(array.reshape(-1), command.reshape(-1))
        if bad:
            raise CommandRejected(f"command has {bad} non-finite value(s) (NaN or inf)")
        return command, peak

    def _limit(self, command: np.ndarray, peak: float) -> tuple[np.ndarray, bool]:
        """Apply the stroke, then the step from the current command, to the fresh array and
        peak from :meth:`_checked`."""
        assert self._current is not None  # set by open()
        clip = self._limit_policy != "refuse"
        clipped = False
        stroke = self._stroke_rad
        if peak > stroke:
            if not clip:
                raise CommandRejected(f"max |command| = {peak:.4g} rad exceeds stroke {stroke} rad")
            np.clip(command, -stroke, stroke, out=command)
            clipped = True
        step, step_clipped = clip_step(
            command.reshape(-1),
            self._current.command_rad.reshape(-1),
            stroke,
            self._max_step_rad,
            clip,
        )
        if step > self._max_step_rad and not clip:
            raise CommandRejected(
                f"max |command - current| = {step:.4g} rad exceeds max_step "
                f"{self._max_step_rad} rad"
            )
        return command, clipped or step_clipped

    def _convert_and_apply(self, command: np.ndarray, command_id: int, *, clipped: bool) -> Applied:
        conversion = self._to_device_units(command)
        clipped = clipped or bool(conversion.clipped)
        applied = None
        if conversion.applied_rad is not None:  # checked before anything is sent
            applied = self._valid_applied(conversion.applied_rad, "conversion produced")
        elif type(self)._reproduce is Actuator._reproduce:
            # a driver bug, found before the device holds a command nobody can report
            raise ActuatorError(
                f"{type(self).__name__} gave no applied_rad and has no _reproduce: nothing sent"
            )
        try:
            self._apply_hw(conversion.device, command_id)
        except (CommandRejected, ActuatorError):
            raise
        except Exception as exc:  # the hardware boundary: report any device failure uniformly
            raise ActuatorError(f"{type(self).__name__} failed to apply: {exc}") from exc
        accepted_ns = time.monotonic_ns()
        if applied is None:
            what = f"accepted command {command_id}, but its reproduction"
            try:
                reproduced, device_clipped = self._reproduce(conversion.device)
            except Exception as exc:  # the device holds it: say so, whatever went wrong
                raise ActuatorError(f"{type(self).__name__} {what} failed: {exc}") from exc
            applied = self._valid_applied(reproduced, f"{what} is")
            clipped = clipped or bool(device_clipped)
        applied.setflags(write=False)
        result = Applied(
            command_rad=applied, command_id=command_id, timestamp_ns=accepted_ns, clipped=clipped
        )
        self._current = result
        return result

    def _valid_applied(self, phase_rad: np.ndarray, what: str) -> np.ndarray:
        applied = np.array(phase_rad, dtype=np.float64, copy=True)
        if applied.shape != self.shape or not np.isfinite(applied).all():
            raise ActuatorError(
                f"{type(self).__name__} {what} an invalid applied phase (shape {applied.shape})"
            )
        return applied
