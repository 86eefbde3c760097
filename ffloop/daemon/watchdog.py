"""The divergence watchdog: opens the loop when F&F makes the wavefront worse.

Step ``k`` estimates the Strehl ratio (and the residual wavefront) of the image exposed under
applied command ``A_k``, so each estimate belongs to the command the frames were exposed under.
The watchdog keeps the last ``window_iterations + 1`` estimates with copies of their commands (a
preallocated ring: one array copy per step, no allocation) and calls the loop diverged when,
within that window,

* the Strehl estimate fell by more than ``strehl_drop`` (absolute, 0 to 1) from the best in the
  window, or
* the residual estimate grew by more than ``residual_growth`` times the smallest in the window,
  counting only residuals above ``residual_floor_rad`` (near convergence the residual is noise,
  whose ratios mean nothing).

The last good command is the one with the best Strehl estimate in the window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Divergence", "DivergenceWatchdog", "WatchdogSettings"]

INF = float("inf")


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    n = len(ordered)
    middle = n // 2
    return ordered[middle] if n % 2 else 0.5 * (ordered[middle - 1] + ordered[middle])


@dataclass(frozen=True)
class WatchdogSettings:
    """``[worker.watchdog]``; ``residual_growth = 0`` turns the residual test off."""

    enabled: bool = True
    strehl_drop: float = 0.2
    window_iterations: int = 5
    residual_growth: float = 3.0
    residual_floor_rad: float = 0.3
    smoothing_iterations: int = 3

    def __post_init__(self) -> None:
        if not 0.0 < self.strehl_drop <= 1.0:
            raise ValueError(f"strehl_drop must be in (0, 1], got {self.strehl_drop}")
        if self.window_iterations < 1:
            raise ValueError(f"window_iterations must be >= 1, got {self.window_iterations}")
        if self.residual_growth != 0.0 and not self.residual_growth > 1.0:
            raise ValueError(f"residual_growth must be 0 (off) or > 1, got {self.residual_growth}")
        if not self.residual_floor_rad >= 0.0:
            raise ValueError(f"residual_floor_rad must be >= 0, got {self.residual_floor_rad}")
        if self.smoothing_iterations < 1:
            raise ValueError(f"smoothing_iterations must be >= 1, got {self.smoothing_iterations}")


@dataclass(frozen=True)
class Divergence:
    """Why the watchdog fired, with the figures (the ``diverged`` event's fields)."""

    test: str  # "strehl_drop" or "residual_growth"
    strehl_estimate: float
    best_strehl_estimate: float
    best_iteration: int  # the step whose applied command is restored
    residual_estimate_rad: float
    least_residual_rad: float
    window_iterations: int

    def fields(self) -> dict[str, Any]:
        return {
            "test": self.test,
            "strehl_estimate": self.strehl_estimate,
            "best_strehl_estimate": self.best_strehl_estimate,
            "best_iteration": self.best_iteration,
            "strehl_drop": self.best_strehl_estimate - self.strehl_estimate,
            "residual_estimate_rad": self.residual_estimate_rad,
            "least_residual_rad": self.least_residual_rad,
            "window_iterations": self.window_iterations,
        }


class DivergenceWatchdog:
    """Watch the per-step estimates; remember the recent commands.

    Parameters
    ----------
    settings : WatchdogSettings
    command_shape : tuple of int
        Shape of the applied command.
    """

    def __init__(self, settings: WatchdogSettings, command_shape: tuple[int, int]) -> None:
        self.settings = settings
        size = settings.window_iterations + 1
        # Plain lists of floats: for a handful of values they are several times faster than
        # numpy's nan-aware reductions, and this runs once per step.
        self._commands = np.zeros((size, *command_shape))
        self._iteration = [0] * size
        # Empty or not a full median: -inf Strehl and +inf residual, which max and min skip.
        self._raw: list[float] = [-INF] * size  # Strehl estimates as they came
        self._strehl: list[float] = [-INF] * size  # running medians
        self._residual: list[float] = [INF] * size
        m = settings.smoothing_iterations
        self._recent_strehl = [0.0] * m
        self._recent_residual = [0.0] * m
        self._count = 0
        self._best = 0

    def reset(self) -> None:
        """Forget the history (the loop closed afresh, a new engine, a new reference)."""
        size = len(self._raw)
        self._raw = [-INF] * size
        self._strehl = [-INF] * size
        self._residual = [INF] * size
        self._count = 0  # the recent values are overwritten before a median is taken

    def observe(
        self, iteration: int, strehl: float, residual_rad: float, applied: np.ndarray
    ) -> Divergence | None:
        """Record step ``iteration``'s estimates of the image exposed under ``applied``.

        Returns the divergence if the window shows one (the history is then cleared, so that
        it fires once).
        """
        s = self.settings
        if not s.enabled or not (math.isfinite(strehl) and math.isfinite(residual_rad)):
            return None  # an estimate the engine could not make says nothing either way
        m = s.smoothing_iterations
        self._recent_strehl[self._count % m] = strehl
        self._recent_residual[self._count % m] = residual_rad
        slot = self._count % len(self._raw)
        self._count += 1
        self._raw[slot] = strehl
        self._iteration[slot] = iteration
        np.copyto(self._commands[slot], applied)
        if self._count < m:
            # A median of fewer is left out of the comparisons.
            self._strehl[slot], self._residual[slot] = -INF, INF
            return None
        # A median of the last m: one noisy estimate neither fires nor hides a divergence.
        smooth_strehl = _median(self._recent_strehl)
        smooth_residual = _median(self._recent_residual)
        self._strehl[slot] = smooth_strehl
        self._residual[slot] = smooth_residual
        best_strehl = max(self._strehl)
        least_residual = min(self._residual)
        if best_strehl - smooth_strehl > s.strehl_drop:
            test = "strehl_drop"
        elif (
            s.residual_growth > 0.0
            and smooth_residual > s.residual_floor_rad
            and smooth_residual > s.residual_growth * least_residual
        ):
            test = "residual_growth"
        else:
            return None
        # The last good command: the one whose own image looked best.
        self._best = max(range(len(self._raw)), key=self._raw.__getitem__)
        divergence = Divergence(
            test=test,
            strehl_estimate=smooth_strehl,
            best_strehl_estimate=best_strehl,
            best_iteration=self._iteration[self._best],
            residual_estimate_rad=smooth_residual,
            least_residual_rad=least_residual,
            window_iterations=s.window_iterations,
        )
        self.reset()
        return divergence

    def last_good_command(self) -> np.ndarray:
        """The command exposed in the best image of the window that just diverged (a view,
        valid until the next ``observe``)."""
        return self._commands[self._best]
