"""Where a simulated corrector's command grid lands on the bench pupil (registration errors).

A corrector is commanded on the F&F grid; on a real bench that grid is never exactly where the
controller assumes: it is shifted, rotated and magnified against the pupil. A point ``u`` of
the command grid (pupil diameters, the ``ffloop.optics.pupils`` convention) lands on the pupil
at ``x = s + M R(theta) u``, with ``s`` the shift, ``theta`` the rotation (counter-clockwise
from +x, as pupil angles) and ``M`` the magnification. The corrector only ever needs the
inverse: which command-grid point a pupil pixel sees, :meth:`Registration.source_coordinates`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ffloop.optics.pupils import pupil_coordinates

__all__ = ["Registration", "nearest_pixel_index", "registered_influence"]

# Actuators within this many pitches of a point, per axis, enter its registered influence:
# beyond them the Gaussian is below 1e-5 of its peak (coupling 0.15), below any command's
# rounding on the bench.
INFLUENCE_HALF_WINDOW = 3


@dataclass(frozen=True)
class Registration:
    """The command grid's shift, rotation and magnification against the pupil.

    Attributes
    ----------
    shift_px : (y, x) shift in pixels of the command (F&F) grid
    rotation_deg : rotation, counter-clockwise from +x
    magnification : size of the command grid on the pupil over its nominal size
    """

    shift_px: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    magnification: float = 1.0

    def __post_init__(self) -> None:
        if len(self.shift_px) != 2 or not all(math.isfinite(v) for v in self.shift_px):
            raise ValueError(f"shift_px must be two finite numbers (y, x), got {self.shift_px!r}")
        if not math.isfinite(self.rotation_deg):
            raise ValueError(f"rotation_deg must be finite, got {self.rotation_deg}")
        if not (math.isfinite(self.magnification) and self.magnification > 0):
            raise ValueError(f"magnification must be > 0, got {self.magnification}")

    @property
    def is_identity(self) -> bool:
        return (
            self.shift_px == (0.0, 0.0) and self.rotation_deg == 0.0 and self.magnification == 1.0
        )

    def source_coordinates(self, n_px: int, ff_px: int) -> tuple[np.ndarray, np.ndarray]:
        """(y, x) command-grid coordinates (in D) seen by each pixel of an n-px pupil grid.

        ``ff_px`` is the command grid size, the unit of :attr:`shift_px`.
        """
        y, x = pupil_coordinates(n_px)
        dy = y - self.shift_px[0] / ff_px
        dx = x - self.shift_px[1] / ff_px
        t = math.radians(self.rotation_deg)
        c, s = math.cos(t) / self.magnification, math.sin(t) / self.magnification
        # R(-theta) (x - s) / M
        return -s * dx + c * dy, c * dx + s * dy


def nearest_pixel_index(u_y: np.ndarray, u_x: np.ndarray, n_px: int) -> np.ndarray:
    """Flat index of the n-px grid pixel nearest each point (edge pixels beyond the grid).

    An SLM's pixels are the bench grid: a pupil pixel sees the one SLM pixel it falls on.
    """
    iy = np.clip(np.rint(u_y * n_px + (n_px - 1) / 2), 0, n_px - 1).astype(np.intp)
    ix = np.clip(np.rint(u_x * n_px + (n_px - 1) / 2), 0, n_px - 1).astype(np.intp)
    flat: np.ndarray = (iy * n_px + ix).ravel()
    return flat


def registered_influence(
    u_y: np.ndarray, u_x: np.ndarray, positions_d: np.ndarray, sigma_d: float
) -> sp.csr_matrix:
    """(points, k*k) Gaussian influences of a k x k actuator grid at command-grid points.

    Row p holds the influence of actuator (i, j) (column ``i * k + j``) at point
    ``(u_y[p], u_x[p])``; actuators beyond :data:`INFLUENCE_HALF_WINDOW` pitches are left out.
    """
    k = positions_d.size
    pitch = float(positions_d[1] - positions_d[0])
    uy, ux = u_y.ravel(), u_x.ravel()
    offsets = np.arange(-INFLUENCE_HALF_WINDOW, INFLUENCE_HALF_WINDOW + 1)

    def axis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nearest = np.rint((u - positions_d[0]) / pitch).astype(np.intp)
        index = nearest[:, None] + offsets[None, :]  # (points, window)
        inside = (index >= 0) & (index < k)
        index = np.clip(index, 0, k - 1)
        value = np.exp(-0.5 * ((u[:, None] - positions_d[index]) / sigma_d) ** 2) * inside
        return index, value

    iy, gy = axis(uy)
    ix, gx = axis(ux)
    w = offsets.size
    rows = np.repeat(np.arange(uy.size), w * w)
    cols = (iy[:, :, None] * k + ix[:, None, :]).ravel()
    values = (gy[:, :, None] * gx[:, None, :]).ravel()
    keep = values > 0
    matrix = sp.csr_matrix(
        (values[keep], (rows[keep], cols[keep])), shape=(uy.size, k * k), dtype=np.float64
    )
    matrix.sum_duplicates()
    return matrix
