"""Raw contrast behind a perfect coronagraph (the motivation of Wilby et al. 2018, Fig. 2).

A perfect coronagraph (Cavarroc et al. 2006) removes the coherent part of the pupil field,
its projection on the unaberrated field ``A``: ``E_c = A e^{i phi} - c A`` with
``c = sum(A^2 e^{i phi}) / sum(A^2)``. A flat wavefront leaves nothing; what an aberration
leaves is the light a real coronagraph cannot stop. The raw contrast is the mean of
``|MFT(E_c)|^2`` over an annulus, in units of the peak of the unaberrated image without the
coronagraph, summed over the spectral channels as the bench forms its images.
"""

from __future__ import annotations

import math

import numpy as np

from ffloop.optics.fourier import mft_matrix

__all__ = ["perfect_coronagraph_contrast"]

SAMPLING_PX_PER_LOD = 4.0  # focal grid of the contrast (Nyquist is 2)


def perfect_coronagraph_contrast(
    phase_rad: np.ndarray,
    amplitude: np.ndarray,
    wavelength_factors: np.ndarray,
    weights: np.ndarray,
    lo_lod: float = 2.0,
    hi_lod: float = 4.0,
) -> float:
    """Mean raw contrast between ``lo_lod`` and ``hi_lod`` lambda/D (at the reference
    wavelength) of a pupil phase behind a perfect coronagraph.

    ``wavelength_factors`` and ``weights`` are the spectral channels (wavelength over the
    reference, photon weight), as ``Detector.spectral_channels`` gives them.
    """
    if not 0 <= lo_lod < hi_lod or not math.isfinite(hi_lod):
        raise ValueError(f"need 0 <= lo_lod < hi_lod, got {lo_lod}, {hi_lod}")
    phase = np.asarray(phase_rad, dtype=float)
    a = np.asarray(amplitude, dtype=float)
    n = a.shape[0]
    s = SAMPLING_PX_PER_LOD
    fov = 2 * math.ceil(hi_lod * s) + 2
    c = fov // 2
    r_lod = np.hypot(*np.meshgrid(np.arange(fov) - c, np.arange(fov) - c, indexing="ij")) / s
    annulus = (r_lod >= lo_lod) & (r_lod <= hi_lod)
    coronagraphic = np.zeros((fov, fov))
    peak = 0.0
    a2 = float((a * a).sum())
    for f, weight in zip(wavelength_factors, weights, strict=True):
        # the angular pixel is fixed: at wavelength f lambda it samples f times finer
        w = mft_matrix(n, fov, s * f)
        field = a * np.exp(1j * phase / f)
        field -= (complex((a * field).sum()) / a2) * a
        coronagraphic += weight / f**2 * np.abs(w @ field @ w.T) ** 2
        peak += weight / f**2 * abs(complex((w[c] @ a) @ w[c])) ** 2
    return float(coronagraphic[annulus].mean() / peak)
