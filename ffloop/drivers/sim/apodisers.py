"""Pupil amplitude apodisers of the simulated bench (Wilby et al. 2018, Fig. 3).

Each profile is an *amplitude* transmission on the bench pupil grid (the
``ffloop.optics.pupils`` convention: ``n_px`` pixels across one pupil diameter, arrays
``[y, x]``). The bench multiplies it into its pupil; F&F is never told about it, as on
MITHIC where the reference field was computed for a uniform circular aperture.

* ``none``: uniform transmission.
* ``weak-on-axis``: the weak MITHIC apodiser, a smooth symmetric radial profile, 1 at the
  centre falling to ~0.83 at the pupil edge.
* ``off-axis``: the same apodiser decentred by 10% of D, plus the edge of its mount
  vignetting a thin crescent of the pupil on the far side: asymmetric, so it breaks the
  even-pupil assumption of F&F.
* ``aplc``: a SPHERE APLC-like profile (our own smooth polynomial, not the Guerri et al.
  2011 design): ~0.8 at the centre, a slight rise, then falling to ~0.35 at the edge.
"""

from __future__ import annotations

import numpy as np

from ffloop.optics.pupils import pupil_coordinates

APODISER_NAMES = ("none", "weak-on-axis", "off-axis", "aplc")

# Weak MITHIC apodiser: t(rho) = 1 - WEAK_DEPTH * rho^2, rho = r / (D/2).
WEAK_DEPTH = 0.17
# Off-axis position: 10% of D, mostly along +x.
OFF_AXIS_SHIFT_D = (0.06, 0.08)  # (y, x)
# Clear aperture of the apodiser mount, in pupil diameters; decentred with the apodiser it
# clips the pupil edge on the side opposite to the shift.
OFF_AXIS_MOUNT_DIAMETER_D = 1.13
# APLC-like profile: t(rho) = c0 + c2 rho^2 + c4 rho^4 (0.8 centre, 0.35 edge).
APLC_COEFFS = (0.80, 0.15, -0.60)


def _weak_profile(rho: np.ndarray) -> np.ndarray:
    profile: np.ndarray = 1.0 - WEAK_DEPTH * rho**2
    return profile


def _aplc_profile(rho: np.ndarray) -> np.ndarray:
    c0, c2, c4 = APLC_COEFFS
    r2 = rho**2
    profile: np.ndarray = c0 + c2 * r2 + c4 * r2**2
    return profile


def apodiser(kind: str, n_px: int, supersample: int = 4) -> np.ndarray:
    """Amplitude transmission of apodiser ``kind`` on an ``n_px`` pupil grid.

    Parameters
    ----------
    kind : one of ``APODISER_NAMES``
    n_px : pupil grid size (pixels across one pupil diameter)
    supersample : anti-aliasing factor for the vignetting edge of ``off-axis``

    Returns
    -------
    (n_px, n_px) float array in [0, 1]. Defined over the whole grid; multiply by the
    pupil to get the apodised aperture.
    """
    if kind not in APODISER_NAMES:
        raise ValueError(f"unknown apodiser {kind!r}; allowed: {', '.join(APODISER_NAMES)}")
    if kind == "none":
        return np.ones((n_px, n_px))
    if kind == "weak-on-axis":
        y, x = pupil_coordinates(n_px)
        weak: np.ndarray = np.clip(_weak_profile(2.0 * np.hypot(x, y)), 0.0, 1.0)
        return weak
    if kind == "aplc":
        y, x = pupil_coordinates(n_px)
        aplc: np.ndarray = np.clip(_aplc_profile(2.0 * np.hypot(x, y)), 0.0, 1.0)
        return aplc
    # off-axis: decentred weak profile, times the (anti-aliased) decentred mount aperture.
    dy, dx = OFF_AXIS_SHIFT_D
    y, x = pupil_coordinates(n_px, supersample)
    r = np.hypot(x - dx, y - dy)
    inside_mount = (r <= OFF_AXIS_MOUNT_DIAMETER_D / 2).astype(float)
    t = np.clip(_weak_profile(2.0 * r), 0.0, 1.0) * inside_mount
    binned: np.ndarray = t.reshape(n_px, supersample, n_px, supersample).mean(axis=(1, 3))
    return binned
