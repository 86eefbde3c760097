"""The fitting limit: what is left of an aberration once the best the corrector can make is
taken off it (pupil-weighted least squares on the bench grid).

A corrector gives the linear map from its free parameters to the surface the pupil sees
(``reachable``, its adjoint ``reachable_adjoint`` and its weighted Gram matrix
``reachable_gram``, parameters of shape ``reachable_shape``) and the surface an F&F command
makes (``command_surface``). Without a basis the projection is onto the whole reachable
space (a DM's 1681 actuators, an SLM's 2304 command pixels); with an F&F basis it is onto
the surfaces the corrector makes of the basis modes. Both solve the normal equations.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ffloop.optics.pupils import pupil_coordinates

__all__ = ["fit_residual_rad"]

RIDGE = 1e-10  # relative to the mean diagonal of the normal matrix


class Reachable(Protocol):
    ff_px: int

    @property
    def reachable_shape(self) -> tuple[int, int]: ...

    def reachable(self, params: np.ndarray) -> np.ndarray: ...

    def reachable_adjoint(self, surface: np.ndarray) -> np.ndarray: ...

    def reachable_gram(self, weight: np.ndarray) -> np.ndarray: ...

    def command_surface(self, cmd_rad: np.ndarray) -> np.ndarray: ...


def _tilt_maps(n_px: int) -> list[np.ndarray]:
    y, x = pupil_coordinates(n_px)
    return [y, x]


def fit_residual_rad(
    aberration_rad: np.ndarray,
    weight: np.ndarray,
    corrector: Reachable,
    basis: np.ndarray | None = None,
    tip_tilt: bool = False,
) -> np.ndarray:
    """``aberration + best correction``: the residual phase (n, n) after the least-squares
    fit, weighted by ``weight`` (the pupil amplitude).

    ``basis`` (n_modes, m, m): fit only the surfaces the corrector makes of these F&F
    commands. ``tip_tilt``: a separate tip-tilt mirror adds global tip and tilt to what can
    be made. Outside the pupil (zero weight) the residual is the aberration.
    """
    ab = np.asarray(aberration_rad, dtype=float)
    n = ab.shape[0]
    w = np.asarray(weight, dtype=float)
    if w.shape != ab.shape:
        raise ValueError(f"weight must have shape {ab.shape}, got {w.shape}")
    extra = _tilt_maps(n) if tip_tilt else []
    if basis is None:
        fitted: np.ndarray = ab + _fit_whole_space(ab, w, corrector, extra)
        return fitted
    b = np.asarray(basis, dtype=float)
    m = corrector.ff_px
    if b.ndim != 3 or b.shape[1:] != (m, m):
        raise ValueError(f"basis must have shape (n_modes, {m}, {m}), got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError("basis contains non-finite values")
    fitted_in_basis: np.ndarray = ab + _fit_basis(ab, w, corrector, b, extra)
    return fitted_in_basis


def _fit_whole_space(
    ab: np.ndarray, w: np.ndarray, corrector: Reachable, extra: list[np.ndarray]
) -> np.ndarray:
    """Normal equations of the whole reachable space (plus the extra maps), a ridge
    below any rounding holding the parameters the pupil does not see (actuators beyond
    its edge) at zero."""
    from scipy.linalg import cho_factor, cho_solve

    shape = corrector.reachable_shape
    p = shape[0] * shape[1]
    q = len(extra)
    normal = np.empty((p + q, p + q))
    normal[:p, :p] = corrector.reachable_gram(w)
    cross = [corrector.reachable_adjoint(w * e).ravel() for e in extra]
    for j, e in enumerate(extra):
        normal[:p, p + j] = normal[p + j, :p] = cross[j]
        for i, f in enumerate(extra):
            normal[p + i, p + j] = float((w * e * f).sum())
    rhs = np.concatenate(
        [corrector.reachable_adjoint(w * ab).ravel(), [float((w * e * ab).sum()) for e in extra]]
    )
    normal[np.diag_indices_from(normal)] += RIDGE * float(np.trace(normal)) / (p + q)
    solution = cho_solve(cho_factor(normal), -rhs, check_finite=False)
    correction = corrector.reachable(solution[:p].reshape(shape))
    for e, coefficient in zip(extra, solution[p:], strict=True):
        correction += coefficient * e
    return correction


def _fit_basis(
    ab: np.ndarray,
    w: np.ndarray,
    corrector: Reachable,
    basis: np.ndarray,
    extra: list[np.ndarray],
) -> np.ndarray:
    """Normal equations over the surfaces of the basis modes (on the pupil's pixels)."""
    inside = w > 0
    wi = w[inside]
    surfaces = np.array(
        [corrector.command_surface(mode)[inside] for mode in basis] + [e[inside] for e in extra]
    )
    weighted = surfaces * wi
    normal = weighted @ surfaces.T
    rhs = weighted @ ab[inside]
    # modes that make the same surface (or none) are degenerate: least-norm solution
    coefficients = np.linalg.lstsq(normal, -rhs, rcond=1e-12)[0]
    correction = np.zeros(ab.shape)
    correction[inside] = coefficients @ surfaces
    return correction
