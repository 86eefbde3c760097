"""Modal bases on a pupil grid: Zernike polynomials (Noll order) and segmented piston-tip-tilt."""

from __future__ import annotations

from math import factorial

import numpy as np

from ffloop.optics.pupils import pupil_coordinates, segment_labels
from ffloop.params import BASIS_NAMES


def noll_to_nm(j: int) -> tuple[int, int]:
    """Noll index (j >= 1) to radial order n and signed azimuthal order m."""
    if j < 1:
        raise ValueError("Noll indices start at 1")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    k = j - n * (n + 1) // 2 - 1  # position within the order, 0..n
    # |m| takes the values of n's parity, in increasing order, each twice except 0.
    ms = [m for m in range(n % 2, n + 1, 2) for _ in ((0,) if m == 0 else (0, 1))]
    m = ms[k]
    if m != 0 and j % 2 == 1:
        m = -m
    return n, m


def _radial(n: int, m: int, r: np.ndarray) -> np.ndarray:
    out = np.zeros_like(r)
    for s in range((n - m) // 2 + 1):
        c = (
            (-1) ** s
            * factorial(n - s)
            / (factorial(s) * factorial((n + m) // 2 - s) * factorial((n - m) // 2 - s))
        )
        out += c * r ** (n - 2 * s)
    return out


def zernike(j: int, n_px: int) -> np.ndarray:
    """Noll-normalised Zernike mode j on the unit-diameter pupil grid (RMS 1 on the disc)."""
    n, m = noll_to_nm(j)
    y, x = pupil_coordinates(n_px)
    r = np.hypot(x, y) * 2.0
    theta = np.arctan2(y, x)
    norm = np.sqrt(n + 1) if m == 0 else np.sqrt(2 * (n + 1))
    z: np.ndarray = norm * _radial(n, abs(m), r)
    if m > 0:
        z *= np.cos(m * theta)
    elif m < 0:
        z *= np.sin(-m * theta)
    z[r > 1.0] = 0.0
    return z


def zernike_modes(n_modes: int, n_px: int, first: int = 2) -> np.ndarray:
    """``n_modes`` Zernike maps from Noll index ``first`` (2 = tip: piston is unsensed)."""
    return np.stack([zernike(j, n_px) for j in range(first, first + n_modes)])


def segment_ptt_modes(n_px: int, rotation_deg: float = 0.0) -> np.ndarray:
    """Piston, tip and tilt of each of the four pupil quadrants: 12 maps."""
    y, x = pupil_coordinates(n_px)
    labels = segment_labels(n_px, rotation_deg)
    modes = []
    for k in range(4):
        seg = labels == k
        modes += [seg * 1.0, seg * x, seg * y]
    return np.stack(modes)


def modal_basis(
    kind: str, n_px: int, pupil: np.ndarray, n_zernike: int = 50, rotation_deg: float = 0.0
) -> np.ndarray | None:
    """Orthonormal basis (n_modes, n_px, n_px) on the pupil, or None for ``none``.

    Columns are orthonormal under the pupil-weighted inner product, with global
    piston removed (it has no effect on the image).
    """
    if kind not in BASIS_NAMES:
        raise ValueError(f"unknown basis {kind!r}; allowed: {', '.join(BASIS_NAMES)}")
    if kind == "none":
        return None
    maps = []
    if "ptt" in kind.split("+"):
        maps.append(segment_ptt_modes(n_px, rotation_deg))
    if "zernike" in kind.split("+"):
        maps.append(zernike_modes(n_zernike, n_px))
    raw = np.concatenate(maps).reshape(-1, n_px * n_px)
    weight = pupil.ravel()
    sqrt_w = np.sqrt(weight)
    piston = sqrt_w / np.linalg.norm(sqrt_w)
    weighted = raw * sqrt_w
    weighted -= np.outer(weighted @ piston, piston)
    # SVD drops the combinations that PTT and Zernike share (global tip-tilt, etc.).
    _, s, vt = np.linalg.svd(weighted, full_matrices=False)
    keep = s > s[0] * 1e-6
    ortho = vt[keep]
    inside = weight > 0
    out = np.zeros_like(ortho)
    out[:, inside] = ortho[:, inside] / sqrt_w[inside]
    modes: np.ndarray = out.reshape(-1, n_px, n_px)
    return modes


def in_basis(basis: np.ndarray | None, pupil: np.ndarray, command_rad: np.ndarray) -> np.ndarray:
    """``command_rad`` projected onto an engine's modes ``basis`` (n_modes, n, n), weighted by
    its ``pupil`` amplitude (unchanged when there are no modes).

    A turned engine carries on from the old command in its own modes: the old segments'
    edges are outside them, so the new loop could never take them out again, and they would
    pile up as the pupil turns.
    """
    if basis is None:
        return command_rad
    modes = basis.reshape(len(basis), -1)
    weighted = (pupil * command_rad).ravel()
    projected: np.ndarray = ((modes @ weighted) @ modes).reshape(command_rad.shape)
    return projected
