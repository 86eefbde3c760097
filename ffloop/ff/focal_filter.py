"""The adaptive radial sigmoid focal-plane filter of Wilby et al. 2018 (Eqs. 8-9).

Noise-dominated pixels are replaced smoothly by the reference PSF |a|^2, so that F&F
sees them as perfect and applies no correction at those spatial frequencies:
``p_filt = w p + (1 - w) |a|^2`` with ``w(r) = 1 / (1 + exp(r - r_c))``. The cut-off
r_c is where the local maxima (Airy-ring peaks) of the diffraction-limited PSF, scaled
to the image flux, fall below a critical S/N (2.5).
"""

from __future__ import annotations

import numpy as np

from ffloop.ff.kernels import window_table

RC_STEP_PX = 0.05


def ring_peaks(
    psf: np.ndarray, radius_px: np.ndarray, bin_px: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Radii and heights of the successive local maxima of a PSF's radial max-profile."""
    edges = np.arange(0.0, radius_px.max() + bin_px, bin_px)
    idx = np.digitize(radius_px.ravel(), edges) - 1
    profile = np.zeros(len(edges))
    centres = np.zeros(len(edges))
    flat = psf.ravel()
    for b in range(len(edges)):
        sel = idx == b
        if sel.any():
            j = np.argmax(np.where(sel, flat, -np.inf))
            profile[b] = flat[j]
            centres[b] = radius_px.ravel()[j]
    radii, heights = [centres[0]], [profile[0]]
    for b in range(1, len(edges) - 1):
        if profile[b] > 0 and profile[b] >= profile[b - 1] and profile[b] > profile[b + 1]:
            radii.append(centres[b])
            heights.append(profile[b])
    return np.array(radii), np.array(heights)


# Sigmoid tables kept for reuse: r_c dithers over a few of its steps from frame to frame.
WINDOW_CACHE = 8


class AdaptiveFilter:
    """Precomputed sigmoid windows for the adaptive filter, looked up per frame.

    Parameters
    ----------
    reference_psf : (fov, fov) array, the diffraction-limited |a|^2 (peak 1)
    radius_px : (fov, fov) distance of each pixel from the optical axis
    snr_threshold : critical S/N of a ring peak (paper: 2.5)
    """

    def __init__(
        self, reference_psf: np.ndarray, radius_px: np.ndarray, snr_threshold: float = 2.5
    ):
        self.snr_threshold = snr_threshold
        self.peak_radii_px, self.peak_heights = ring_peaks(reference_psf, radius_px)
        self.log_heights = np.log(self.peak_heights)
        self.max_rc_px = float(radius_px.max()) + 10.0
        # w depends on the radius only: one weight per distinct radius, gathered per pixel.
        self.radii_px, inverse = np.unique(radius_px, return_inverse=True)
        self.radius_class = np.ascontiguousarray(inverse.reshape(radius_px.shape))
        # [w per radius, ones (no filter), exp(r / width) (window_table's factors), the
        # last tables made]; their keys: [(r_c index, width) of w, the factors' width,
        # the next cache slot, (r_c index, width) of each cached table].
        self.table = np.ones((3 + WINDOW_CACHE) * self.radii_px.size)
        self.table_key = np.array([-1.0, 0.0, 0.0, 0.0] + [-1.0, 0.0] * WINDOW_CACHE)
        self._window = np.empty_like(radius_px, dtype=float)

    def cutoff_radius_px(
        self, flux_scale: float, noise_sigma: float, snr_threshold: float | None = None
    ) -> float:
        """r_c for an image whose flux is ``flux_scale`` times the reference's.

        Interpolates log ring heights between successive maxima; returns 0 when even
        the core is below threshold and ``max_rc_px`` when every ring is above it.
        """
        if noise_sigma <= 0 or not np.isfinite(noise_sigma):
            return self.max_rc_px
        threshold = self.snr_threshold if snr_threshold is None else snr_threshold
        level = np.log(threshold * noise_sigma / max(flux_scale, 1e-300))
        below = np.nonzero(self.log_heights < level)[0]
        if len(below) == 0:
            return self.max_rc_px
        m = int(below[0])
        if m == 0:
            return 0.0
        r0, r1 = self.peak_radii_px[m - 1], self.peak_radii_px[m]
        h0, h1 = self.log_heights[m - 1], self.log_heights[m]
        return float(r0 + (r1 - r0) * (h0 - level) / (h0 - h1))

    def update_table(self, rc_px: float, width_px: float = 1.0) -> None:
        """``table[:n radii]`` = w(r) for ``rc_px`` rounded to RC_STEP_PX (computed only
        for a key none of the last tables had); the engine's step does the same in its
        kernel."""
        window_table(
            rc_px, width_px, RC_STEP_PX, self.max_rc_px, self.radii_px, self.table, self.table_key
        )

    def window(self, rc_px: float, width_px: float = 1.0) -> np.ndarray:
        """w(r) for ``rc_px`` rounded to RC_STEP_PX, as an image.

        The returned array is reused: copy it to keep it.
        """
        self.update_table(rc_px, width_px)
        np.take(self.table, self.radius_class, out=self._window)
        return self._window
