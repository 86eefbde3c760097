"""SAXO's AO loop, simulated: the DM shape its integrator settles on for reference offsets.

The interaction matrix DM -> Shack-Hartmann slopes and its regularised reconstructor
(:class:`AoLoop`, cached per geometry and on disk), and the settled shape of one command
(:class:`SettledShape`), which :class:`~ffloop.drivers.sim.actuators.SimSaxoActuator` puts
on the bench's DM.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve

from ffloop.drivers.shack_hartmann import ShackHartmannModel
from ffloop.drivers.sim.correctors import DmCorrector, flush_subnormals, grid_coordinates
from ffloop.drivers.sim.opcache import load_or_build

__all__ = [
    "AoLoop",
    "SettledShape",
    "ao_loop",
    "commit_settled",
    "dm_influence",
    "settled_actuators",
]


class AoLoop:
    """Interaction matrix DM -> SH slopes and the regularised least-squares reconstructor.

    ``D`` (``2 n_valid`` x ``k^2``) holds the slopes (SH pixels) of each DM actuator's influence
    sampled at the F&F pixels. The equilibrium of SAXO's integrator driving the measured slopes
    onto the reference offsets ``s`` is the DM shape ``v`` minimising
    ``|D v - s|^2 + mu (smoothness |L v|^2 + regularisation |v|^2)`` (``L``: the actuator-grid
    Laplacian; ``mu``: the mean diagonal of ``D^T D``): modes the SH does not see (piston,
    waffle, actuators outside the valid subapertures) are held smooth and small instead of
    drifting. The normal matrix is factorised once (Cholesky), and the whole linear chain
    phase -> slopes -> equilibrium is precomputed as one float32 matrix
    (:meth:`command_equilibrium`, what ``apply`` uses unless the slopes were clipped).
    """

    def __init__(
        self,
        model: ShackHartmannModel,
        influence: np.ndarray,
        smoothness: float,
        regularisation: float,
        cache_key: bytes | None = None,
    ) -> None:
        k = influence.shape[1]
        g = influence.copy()
        g[np.abs(g) < 1e-12 * np.abs(g).max()] = 0.0  # Gaussian tails: keep D sparse
        h = sp.kron(sp.csr_matrix(g), sp.csr_matrix(g), format="csr")  # (N^2, k^2)
        d = (model.gradient_matrix @ h).tocsr() * model.px_per_rad_per_pixel
        self.interaction = d
        self.interaction_t = d.T.tocsr()
        self.n_actuators = k

        def build() -> dict[str, np.ndarray]:
            return self._build(model, smoothness, regularisation)

        # the factor and the command matrix (about a second) are kept on disk between runs
        ops = build() if cache_key is None else load_or_build("saxo-loop", cache_key, build)
        self.factor = (ops["factor"], bool(ops["lower"]))
        self.command_pixels = ops["command_pixels"]
        self.command_matrix = ops["command_matrix"]

    def _build(
        self, model: ShackHartmannModel, smoothness: float, regularisation: float
    ) -> dict[str, np.ndarray]:
        k, d = self.n_actuators, self.interaction
        normal = (self.interaction_t @ d).toarray()
        scale = float(np.trace(normal)) / (k * k)
        d1 = np.diff(np.eye(k), axis=0)
        l1 = d1.T @ d1
        l1sq, eye = l1 @ l1, np.eye(k)
        normal += (
            scale * smoothness * (np.kron(l1sq, eye) + 2 * np.kron(l1, l1) + np.kron(eye, l1sq))
        )
        normal[np.diag_indices_from(normal)] += scale * regularisation
        factor, lower = cho_factor(normal)
        # The whole chain phase -> slopes -> equilibrium is linear: one (k^2, n_used) matrix
        # replaces the two triangular solves per command (docs/performance.md). float32 keeps
        # it cache-sized; its error (~1e-6 relative) is below the float32 slopes SAXO gets.
        # Pixels no valid subaperture sees (zero columns) are left out.
        to_slopes = (model.gradient_matrix * model.px_per_rad_per_pixel).tocsc()
        rhs = (self.interaction_t @ to_slopes).tocsc()
        pixels = np.flatnonzero(np.diff(rhs.indptr))
        solved = cho_solve((factor, lower), rhs[:, pixels].toarray(), check_finite=False)
        return {
            "factor": factor,
            "lower": np.array(lower),
            "command_pixels": pixels,
            "command_matrix": np.ascontiguousarray(solved, dtype=np.float32),
        }

    def equilibrium(self, slopes_px: np.ndarray) -> np.ndarray:
        """DM actuator values (k, k) in rad whose slopes best match ``slopes_px`` (2, n_valid)."""
        rhs = self.interaction_t @ np.asarray(slopes_px, dtype=np.float64).ravel()
        solved: np.ndarray = cho_solve(self.factor, rhs, check_finite=False)
        return solved.reshape(self.n_actuators, self.n_actuators)

    def command_equilibrium(self, phase_rad: np.ndarray) -> np.ndarray:
        """``equilibrium(slopes(phase_rad))`` for unclipped slopes, by the precomputed
        matrix: (k, k) float64 actuator values in rad (a new array)."""
        x = np.asarray(phase_rad, dtype=np.float64).ravel()[self.command_pixels]
        # a piston has no slopes: removing it first is exact, and keeps a pure piston exactly
        # flat despite the float32 rounding of the matrix
        x -= x.mean()
        out: np.ndarray = np.matmul(self.command_matrix, x.astype(np.float32)).astype(np.float64)
        return out.reshape(self.n_actuators, self.n_actuators)


@functools.lru_cache(maxsize=4)
def ao_loop(key: tuple[Any, ...]) -> AoLoop:
    (
        n_pupil,
        n_subap,
        wavelength_nm,
        mask,
        threshold,
        rotation_deg,
        flip_x,
        flip_y,
        obscuration,
        positions,
        sigma_d,
        smoothness,
        regularisation,
    ) = key
    model = ShackHartmannModel(
        n_pupil=n_pupil,
        n_subap=n_subap,
        wavelength_nm=wavelength_nm,
        pixel_scale_arcsec_per_px=1.0,  # D and the offsets share the scale: it cancels
        obscuration=obscuration,
        illumination_threshold=threshold,
        valid_mask=np.unpackbits(np.frombuffer(mask, np.uint8), count=n_subap * n_subap)
        .reshape(n_subap, n_subap)
        .astype(bool),
        rotation_deg=rotation_deg,
        flip_x=flip_x,
        flip_y=flip_y,
    )
    influence = dm_influence(n_pupil, np.frombuffer(positions, dtype=np.float64), sigma_d)
    return AoLoop(model, influence, smoothness, regularisation, cache_key=repr(key).encode())


def dm_influence(n_px: int, positions_d: np.ndarray, sigma_d: float) -> np.ndarray:
    """(n_px, k) 1-D Gaussian DM influences at the F&F pixel centres (the bench's model)."""
    x = grid_coordinates(n_px)
    return flush_subnormals(np.exp(-0.5 * ((x[:, None] - positions_d[None, :]) / sigma_d) ** 2))


class SettledShape:
    """The DM shape SAXO's loop settles on for one set of offsets, computed once by whoever
    needs it first: the driver after the send (for ``Applied``) or the bench when the command
    settles (with no settling time that can come first)."""

    __slots__ = ("_lock", "_solve", "_value")

    def __init__(self, solve: Callable[[], tuple[np.ndarray, bool]]) -> None:
        self._lock = threading.Lock()
        self._solve: Callable[[], tuple[np.ndarray, bool]] | None = solve
        self._value: tuple[np.ndarray, bool] | None = None

    def get(self) -> tuple[np.ndarray, bool]:
        """``(actuators_rad (k, k), clipped)``; the array must not be modified."""
        with self._lock:
            if self._value is None:
                assert self._solve is not None
                self._value = self._solve()
                self._solve = None  # let the command go
            return self._value


def settled_actuators(
    loop: AoLoop,
    clipped_offsets_px: np.ndarray | None,
    command_rad: np.ndarray,
    stuck: dict[tuple[int, int], float],
    actuator_stroke_rad: float | None,
) -> tuple[np.ndarray, bool]:
    """SAXO's equilibrium on the offsets, then the DM's own faults (fault knobs)."""
    if clipped_offsets_px is not None:
        actuators = loop.equilibrium(clipped_offsets_px)
    else:
        actuators = loop.command_equilibrium(command_rad)
    clipped = False
    if actuator_stroke_rad is not None:
        clipped |= bool(np.any(np.abs(actuators) > actuator_stroke_rad))
        np.clip(actuators, -actuator_stroke_rad, actuator_stroke_rad, out=actuators)
    for (r, c), value in stuck.items():
        clipped |= not math.isclose(actuators[r, c], value, abs_tol=1e-12)
        actuators[r, c] = value
    return actuators, clipped


def commit_settled(dm: DmCorrector, settled: SettledShape) -> None:
    """Put the settled shape on the bench's DM (no reference to the driver, like _show_grey)."""
    dm.set_actuators(settled.get()[0])
