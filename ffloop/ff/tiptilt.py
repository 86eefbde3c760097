"""Global tip and tilt over the pupil, for the loops that leave them to another
(``global_tip_tilt = "ignore"``): the directions every engine takes out of its estimate.
"""

from __future__ import annotations

import numpy as np

from ffloop.optics.pupils import pupil_coordinates

__all__ = ["modal_tip_tilt", "zonal_tip_tilt"]


def modal_tip_tilt(
    basis: np.ndarray, pupil: np.ndarray, synthesis: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global tip and tilt over the pupil as orthonormal rows of mode coefficients (the
    basis is pupil-orthonormal) and their synthesis maps (``synthesis``: each mode's map,
    (n_modes, n*n)): (2, n_modes), (2, n*n). Rows the basis cannot make (no component)
    are zero."""
    n = pupil.shape[0]
    y, x = pupil_coordinates(n)
    w = pupil.ravel()
    rows = []
    for ramp in (x.ravel(), y.ravel()):
        ramp = ramp - (ramp @ w) / w.sum()
        rows.append(basis.reshape(len(basis), -1) @ (w * ramp))
    q, r = np.linalg.qr(np.array(rows).T)
    q = q.T * (np.abs(np.diag(r)) > 1e-9 * max(np.abs(r).max(), 1e-300))[:, None]
    maps: np.ndarray = q @ synthesis.astype(float)
    return q, maps


def zonal_tip_tilt(pupil: np.ndarray) -> np.ndarray:
    """No basis: pupil-weighted orthonormal global tip and tilt maps, (2, n*n)."""
    y, x = pupil_coordinates(pupil.shape[0])
    w = pupil.ravel()
    maps: np.ndarray = np.array([x.ravel(), y.ravel()]) * (w > 0)
    maps -= np.outer(maps @ w / w.sum(), w > 0)
    for j in range(2):
        for i in range(j):
            maps[j] -= (maps[j] * w) @ maps[i] * maps[i]
        maps[j] /= np.sqrt((maps[j] ** 2) @ w)
    return maps
