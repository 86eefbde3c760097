"""What F&F is told: the loop's run-time settings and the optics fixed when an engine is built.

Every engine (ffloop.ff.engines) takes these two; the configuration builds them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ffloop.optics.pupils import make_pupil
from ffloop.params import BASIS_NAMES, FILTER_NAMES, GLOBAL_TIP_TILT, PARAMETERS

__all__ = [
    "DM_ACTUATORS_ACROSS",
    "FILTER_NAMES",
    "GLOBAL_TIP_TILT",
    "ORIENTATION_OPS",
    "FFGeometry",
    "FFSettings",
    "dm_smoothing_fwhm_px",
]

ORIENTATION_OPS = ("flip_x", "flip_y", "transpose")
DM_ACTUATORS_ACROSS = 40  # 41x41 actuators: 40 pitches across the pupil


def dm_smoothing_fwhm_px(n_pupil_px: int, actuators_across: int = DM_ACTUATORS_ACROSS) -> float:
    """Two thirds of the DM actuator pitch, in F&F pupil pixels (paper Sect. 3.1)."""
    return 2.0 / 3.0 * n_pupil_px / actuators_across


@dataclass
class FFSettings:
    """Loop parameters that may change at run time (applied between steps).

    Each field is the loop parameter of the same name, its meaning and default declared in
    ``ffloop.params.PARAMETERS``; ``validate`` checks the step's domain only, the loop's
    narrower ranges are the parameters'.
    """

    gain: float = PARAMETERS["gain"].default
    leak: float = PARAMETERS["leak"].default
    epsilon: float = PARAMETERS["epsilon"].default
    filter: str = PARAMETERS["filter"].default
    snr_threshold: float = PARAMETERS["snr_threshold"].default
    filter_width_px: float = PARAMETERS["filter_width_px"].default
    noise_sigma: float | None = PARAMETERS["noise_sigma"].default
    global_tip_tilt: str = PARAMETERS["global_tip_tilt"].default

    def validate(self) -> None:
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")
        if not 0.0 <= self.leak < 1.0:
            raise ValueError(f"leak must be in [0, 1), got {self.leak}")
        if not self.epsilon > 0.0:
            raise ValueError(f"epsilon must be > 0, got {self.epsilon}")
        if self.filter not in FILTER_NAMES:
            raise ValueError(f"filter must be one of {FILTER_NAMES}, got {self.filter!r}")
        if self.global_tip_tilt not in GLOBAL_TIP_TILT:
            raise ValueError(
                f"global_tip_tilt must be one of {GLOBAL_TIP_TILT}, got {self.global_tip_tilt!r}"
            )


@dataclass(frozen=True)
class FFGeometry:
    """What F&F knows of the optics: fixed when the engine is built."""

    pupil: np.ndarray  # (n, n) amplitude A assumed by F&F, real and symmetric
    fov_px: int
    sampling_px_per_lod: float
    basis: str = "ptt+zernike"
    n_zernike: int = 50
    pupil_rotation_deg: float = 0.0
    smoothing_fwhm_px: float | None = None  # None: 2/3 of the 41x41 DM pitch; 0: off
    reference_offset_px: tuple[float, float] = (0.0, 0.0)  # (y, x) sub-pixel zero point
    orientation: tuple[str, ...] = field(default_factory=tuple)  # camera -> F&F frame
    # The pupil's name (ffloop.optics.pupils.make_pupil), so that it can follow a rotation
    # at run time (field tracking turns the spiders); None: a given array, fixed.
    pupil_kind: str | None = None

    @property
    def synthesis_fwhm_px(self) -> float:
        """FWHM (pupil pixels) of the smoothing of the modes' synthesis: ``smoothing_fwhm_px``,
        or two thirds of the DM pitch when it is None."""
        if self.smoothing_fwhm_px is None:
            return dm_smoothing_fwhm_px(self.pupil.shape[0])
        return self.smoothing_fwhm_px

    def rotated(self, rotation_deg: float) -> FFGeometry:
        """The same geometry with the pupil and its segments turned to ``rotation_deg``."""
        if self.pupil_kind is None:
            raise ValueError("the pupil was given as an array: it cannot be rotated")
        pupil = make_pupil(self.pupil_kind, self.pupil.shape[0], rotation_deg)
        return replace(self, pupil=pupil, pupil_rotation_deg=float(rotation_deg))

    def __post_init__(self) -> None:
        if self.basis not in BASIS_NAMES:
            raise ValueError(f"basis must be one of {BASIS_NAMES}, got {self.basis!r}")
        for op in self.orientation:
            if op not in ORIENTATION_OPS:
                raise ValueError(f"orientation ops must be in {ORIENTATION_OPS}, got {op!r}")
        if self.pupil.ndim != 2 or self.pupil.shape[0] != self.pupil.shape[1]:
            raise ValueError("pupil must be a square 2-D array")
