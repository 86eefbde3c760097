"""Gaussian smoothing with zero edges, the same numbers as ``scipy.ndimage.gaussian_filter``.

The engine smooths its modal basis once at construction; importing ``scipy.ndimage`` for that
alone is a visible part of the daemon's start-up (docs/performance.md), so this is the few
lines of it the engine uses: ``mode="constant"`` (``cval`` 0), ``truncate`` 4, order 0, one
``sigma`` for every axis, filtered axis by axis in order, with scipy's kernel and summation
order.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fwhm_to_sigma", "gaussian_filter", "gaussian_kernel", "gaussian_matrix", "smooth_maps"]


def gaussian_kernel(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """The normalised 1-D kernel of ``gaussian_filter``: ``2 r + 1`` taps, ``r = int(truncate
    sigma + 0.5)``, as ``scipy.ndimage._filters._gaussian_kernel1d`` builds it."""
    sd = float(sigma)
    radius = int(truncate * sd + 0.5)
    x = np.arange(-radius, radius + 1)
    phi: np.ndarray = np.exp(-0.5 / (sd * sd) * x**2)
    phi /= phi.sum()
    return phi


def gaussian_filter(
    x: np.ndarray, sigma: float, mode: str = "constant", truncate: float = 4.0
) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter(x, sigma, mode="constant", truncate=truncate)``.

    Parameters
    ----------
    x : ndarray of floats
        Any shape; every axis is filtered.
    sigma : float
        Standard deviation in pixels, > 0.
    mode : str
        ``"constant"`` only (zeros beyond the edges), scipy's keyword kept for drop-in use.
    truncate : float
        The kernel stops at this many standard deviations.

    Returns
    -------
    ndarray
        A new array of ``x``'s shape and dtype (computed in float64, as scipy does).
    """
    if mode != "constant":
        raise ValueError(f"only mode='constant' is implemented, got {mode!r}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"gaussian_filter takes floating-point arrays, got {a.dtype}")
    weights = gaussian_kernel(sigma, truncate)
    radius = len(weights) // 2
    out = a.astype(np.float64, copy=True)
    for axis in range(out.ndim):
        out = _correlate_symmetric(out, weights, radius, axis)
    return out.astype(a.dtype, copy=False)


def _correlate_symmetric(a: np.ndarray, weights: np.ndarray, radius: int, axis: int) -> np.ndarray:
    # scipy's loop for a symmetric kernel: centre tap first, then each pair of taps (in[i - k]
    # + in[i + k]) * w[k] from the outermost pair inwards; zeros beyond the edges.
    moved = np.moveaxis(a, axis, -1)
    n = moved.shape[-1]
    padded = np.zeros((*moved.shape[:-1], n + 2 * radius))
    padded[..., radius : radius + n] = moved
    out: np.ndarray = moved * weights[radius]
    for k in range(radius, 0, -1):
        below = padded[..., radius - k : radius - k + n]
        above = padded[..., radius + k : radius + k + n]
        out += (below + above) * weights[radius + k]
    return np.moveaxis(out, -1, axis)


def gaussian_matrix(n: int, sigma: float) -> np.ndarray:
    """G such that ``G x`` is ``gaussian_filter`` of ``x`` along its first axis (``n``
    samples; the identity for ``sigma <= 0``): ``G X G^T`` smooths an (n, n) map."""
    if sigma <= 0:
        return np.eye(n)
    return np.stack([gaussian_filter(row, sigma, mode="constant") for row in np.eye(n)]).T


def fwhm_to_sigma(fwhm_px: float) -> float:
    """A Gaussian's standard deviation from its full width at half maximum."""
    return float(fwhm_px / (2 * np.sqrt(2 * np.log(2))))


def smooth_maps(maps: np.ndarray, fwhm_px: float) -> np.ndarray:
    """Maps (k, n, n) smoothed as an engine smooths its modes' synthesis (a Gaussian of
    ``fwhm_px``, zeros beyond the edges; ``FFGeometry.synthesis_fwhm_px``): a new array,
    a copy for a width of 0."""
    sigma = fwhm_to_sigma(fwhm_px)
    a = np.asarray(maps, dtype=float)
    if not sigma > 0:
        return a.copy()
    return np.stack([gaussian_filter(m, sigma, mode="constant") for m in a])
