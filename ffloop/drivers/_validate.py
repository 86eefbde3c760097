"""Small argument checks shared by the drivers (numbers with units, integers, flags)."""

from __future__ import annotations

import math
import numbers
import operator

import numpy as np

__all__ = ["as_bool", "as_int", "as_real", "non_negative", "positive"]


def as_real(name: str, value: object) -> float:
    """``value`` as a finite float; bools, strings and NaN/inf are refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return result


def positive(name: str, value: object, *, allow_inf: bool = False) -> float:
    """``value`` as a float > 0 (``inf`` accepted only when ``allow_inf``)."""
    if (
        allow_inf
        and isinstance(value, numbers.Real)
        and not isinstance(value, bool)
        and float(value) == math.inf
    ):
        return math.inf
    result = as_real(name, value)
    if result <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return result


def non_negative(name: str, value: object) -> float:
    """``value`` as a finite float >= 0."""
    result = as_real(name, value)
    if result < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return result


def as_int(name: str, value: object, *, minimum: int | None = None) -> int:
    """``value`` as an int (numpy integers accepted; bools and floats refused)."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    try:
        result = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {value!r}") from None
    if minimum is not None and result < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {result}")
    return result


def as_bool(name: str, value: object) -> bool:
    """``value`` as a bool (Python or numpy bool only)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be a bool, got {value!r}")
