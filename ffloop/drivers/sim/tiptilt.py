"""The bench's global tip-tilt: the telescope's jitter and the DTTS tip-tilt loop.

On SPHERE the DTTS loop owns global tip-tilt: after each exposure it measures the image
centroid and drives a tip-tilt mirror, separate from the F&F corrector, so that the centroid
sits on its own zero point (which need not be F&F's reference). :class:`TipTilt` is that
mirror and loop on the simulated bench, plus a fresh random tilt per frame (telescope
vibrations). Tilts are in lambda/D at the bench wavelength, ``[y, x]``: a tilt ``t`` moves
the image by ``t`` lambda/D (phase ``2 pi (t_y y + t_x x)``, y and x in pupil diameters, the
``ffloop.optics`` convention). Global over the whole pupil, not per segment.
"""

from __future__ import annotations

import numpy as np

from ffloop import metrics
from ffloop.optics.pupils import pupil_coordinates

__all__ = ["TipTilt"]


class TipTilt:
    """Tip-tilt mirror, its centroid loop and the per-frame jitter of one bench.

    Parameters
    ----------
    n_px : bench pupil grid size
    loop : whether the centroid loop runs (else the mirror stays where it is put)
    loop_gain : integrator gain of the loop, in (0, 1]
    zero_point_px : (y, x) where the loop puts the centroid, in pixels of the detector's
        frame from the optical-axis pixel ``fov_px // 2``
    sampling_px_per_lod, fov_px : the detector's frame the loop measures
    jitter_lod : standard deviation of the fresh tilt of each frame, per axis, in lambda/D
    rng : Generator of the jitter (needed when ``jitter_lod > 0``)
    """

    def __init__(
        self,
        n_px: int,
        *,
        loop: bool,
        loop_gain: float,
        zero_point_px: tuple[float, float],
        sampling_px_per_lod: float,
        fov_px: int,
        jitter_lod: float = 0.0,
        rng: np.random.Generator | None = None,
    ):
        if not 0.0 < loop_gain <= 1.0:
            raise ValueError(f"loop_gain must be in (0, 1], got {loop_gain}")
        if len(zero_point_px) != 2 or not np.isfinite(zero_point_px).all():
            raise ValueError(
                f"zero_point_px must be two finite numbers (y, x), got {zero_point_px}"
            )
        if not jitter_lod >= 0:
            raise ValueError(f"jitter_lod must be >= 0, got {jitter_lod}")
        if jitter_lod > 0 and rng is None:
            raise ValueError("tip-tilt jitter needs a numpy Generator")
        if not sampling_px_per_lod > 0:
            raise ValueError(f"sampling_px_per_lod must be > 0, got {sampling_px_per_lod}")
        self.loop = bool(loop)
        self.loop_gain = float(loop_gain)
        self.zero_point_px = (float(zero_point_px[0]), float(zero_point_px[1]))
        self.sampling_px_per_lod = float(sampling_px_per_lod)
        self.fov_px = int(fov_px)
        self.jitter_lod = float(jitter_lod)
        self.rng = rng
        y, x = pupil_coordinates(n_px)
        self._unit_y = 2.0 * np.pi * y  # rad per lambda/D of tilt
        self._unit_x = 2.0 * np.pi * x
        self.mirror_lod = np.zeros(2)
        self.last_jitter_lod = np.zeros(2)
        self.version = 0  # bumped when the mirror moves: the bench's unchanged-wavefront check
        self.measurements = 0
        self.missed_measurements = 0  # frames with no flux to centre on

    @property
    def jitters(self) -> bool:
        return self.jitter_lod > 0

    def set_mirror_lod(self, tilt_yx_lod: tuple[float, float]) -> None:
        """Put the mirror at a tilt (y, x) in lambda/D (the loop moves it from there)."""
        t = np.asarray(tilt_yx_lod, dtype=float)
        if t.shape != (2,) or not np.isfinite(t).all():
            raise ValueError(f"tilt must be two finite numbers (y, x), got {tilt_yx_lod!r}")
        self.mirror_lod[...] = t
        self.version += 1

    def mirror_phase_rad(self) -> np.ndarray:
        """The mirror's phase on the bench grid (a new array)."""
        phase: np.ndarray = self.mirror_lod[0] * self._unit_y + self.mirror_lod[1] * self._unit_x
        return phase

    def add_to(self, phase_rad: np.ndarray, jitter: bool) -> None:
        """Add the mirror (and, with ``jitter``, a fresh jitter draw) to a phase, in place."""
        tilt = self.mirror_lod
        if jitter and self.rng is not None and self.jitter_lod > 0:
            self.last_jitter_lod = self.jitter_lod * self.rng.standard_normal(2)
            tilt = tilt + self.last_jitter_lod
        if tilt[0] != 0.0:
            phase_rad += tilt[0] * self._unit_y
        if tilt[1] != 0.0:
            phase_rad += tilt[1] * self._unit_x

    def centroid_error_lod(self, frame: np.ndarray) -> np.ndarray | None:
        """Centroid of ``frame`` minus the zero point, (y, x) in lambda/D (``None``: no flux).

        Every pixel counts, negative ones too: clipping the noise would pull the centroid
        towards the frame's centre; on an even frame but the first row and column, which
        have no mirror pixel and would pull it off the axis pixel.
        """
        skip = 1 - self.fov_px % 2
        try:
            cy, cx = metrics.centroid_px(frame[skip:, skip:], threshold=-np.inf)
        except ValueError:
            return None
        c = self.fov_px // 2 - skip
        zy, zx = self.zero_point_px
        offset: np.ndarray = np.array([cy - c - zy, cx - c - zx]) / self.sampling_px_per_lod
        return offset

    def update(self, frame: np.ndarray) -> None:
        """One step of the loop on the frame just read out (nothing when it is off)."""
        if not self.loop:
            return
        error = self.centroid_error_lod(frame)
        if error is None or not np.isfinite(error).all():
            self.missed_measurements += 1
            return
        self.measurements += 1
        self.mirror_lod -= self.loop_gain * error
        self.version += 1
