"""The bench's pupil at any angle, quickly enough to turn it while the bench runs.

Field tracking turns the telescope pupil (its spiders) against the instrument. Building the
VLT pupil (``ffloop.optics.pupils.vlt_pupil``, 4x4 supersampled) takes a large part of a
second on the 240-px bench grid; only the pixels near the four vanes depend on the angle,
so :func:`turned_pupil` takes the unobstructed annulus (built once per grid) and
supersamples only those pixels, with the same formulas on the same sub-pixel coordinates:
the array is bit for bit ``make_pupil(kind, n_px, rotation_deg)``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ffloop.optics.pupils import (
    VLT_OBSCURATION_RATIO,
    VLT_SPIDER_WIDTH_D,
    make_pupil,
    pupil_axis,
    vlt_pupil,
    vlt_spider_legs,
)

__all__ = ["pupil_rotation_step_deg", "turned_pupil"]

SUPERSAMPLE = 4  # as make_pupil


def pupil_rotation_step_deg(n_px: int) -> float:
    """Smallest turn a rotating bench rebuilds its pupil for: the rim moves 1/10 pixel."""
    return math.degrees(0.1 / (n_px / 2))


@functools.lru_cache(maxsize=16)
def turned_pupil(kind: str, n_px: int, rotation_deg: float) -> np.ndarray:
    """``make_pupil(kind, n_px, rotation_deg)``, read-only, cached by angle (a bench turning
    back and forth, or one run after another, asks for the same angles)."""
    pupil = _vlt_near_vanes(n_px, rotation_deg) if kind == "vlt" else make_pupil(kind, n_px)
    pupil.setflags(write=False)
    return pupil


@functools.lru_cache(maxsize=4)
def _annulus(n_px: int) -> np.ndarray:
    return vlt_pupil(n_px, spiders=False, supersample=SUPERSAMPLE)


def _vlt_near_vanes(n_px: int, rotation_deg: float) -> np.ndarray:
    pupil = _annulus(n_px).copy()
    legs = vlt_spider_legs(rotation_deg)
    # A pixel can touch a vane only if its centre is within half the vane's width plus half
    # a pixel diagonal of it (the distance to a vane's line changes at unit rate).
    reach = VLT_SPIDER_WIDTH_D / 2 + 0.75 / n_px
    centres = pupil_axis(n_px)
    yc, xc = centres[:, None], centres[None, :]
    near = np.zeros((n_px, n_px), dtype=bool)
    for leg in legs:
        near |= (np.abs(leg.signed_distance(yc, xc)) <= reach) & (leg.along(yc, xc) > -reach)
    rows, cols = np.nonzero(near & (pupil > 0))
    s = SUPERSAMPLE
    sub = pupil_axis(n_px, s)
    offsets = np.arange(s)
    y = sub[rows[:, None] * s + offsets][:, :, None]  # (pixels, s, 1)
    x = sub[cols[:, None] * s + offsets][:, None, :]  # (pixels, 1, s)
    r = np.hypot(x, y)
    clear = (r <= 0.5) & (r >= VLT_OBSCURATION_RATIO / 2)
    vane = np.zeros(clear.shape, dtype=bool)
    for leg in legs:
        vane |= (np.abs(leg.signed_distance(y, x)) <= leg.width_d / 2) & (leg.along(y, x) > 0)
    # counts of sub-pixels over s^2: exact, so the difference is the full build's mean
    pupil[rows, cols] -= (clear & vane).sum(axis=(1, 2)) / s**2
    return pupil
