"""What a recording's configuration says of the optics, as FITS keywords and AOT values.

One place for the physical description of a recorded loop, written into every segment's
primary header (``ffloop.record.fitsio``) and used by the AOT export (``ffloop.record.aot``):
the working wavelength, the exposure, the F&F sampling and pixel scale, the pupil, and what
the camera and the corrector are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ffloop.config import Config

__all__ = ["INSTRUMENTS", "Physics", "physics_of"]

# The benches ffloop was built for, by (camera kind, actuator kind); others are named by kinds.
INSTRUMENTS = {
    ("pvcam", "slm"): "MITHIC",
    ("sim-coolsnap", "sim-slm"): "MITHIC (simulated)",
    ("dtts", "saxo"): "SPHERE",
    ("sim-hawaii", "sim-saxo"): "SPHERE (simulated)",
}
_ARCSEC_PER_RAD = 180 / math.pi * 3600


@dataclass(frozen=True)
class Physics:
    """The optics of a recorded loop, as far as its configuration tells.

    Attributes
    ----------
    wavelength_m : float
        F&F working wavelength.
    exposure_s : float or None
        Exposure of one frame (the recorded frames' median, else the configured one).
    sampling_px_per_lod : float or None
        Pixels per lambda/D on the F&F frame.
    telescope_diameter_m : float or None
        Only when the configuration gives it (SAXO's): a bench has no sky.
    pupil, pupil_rotation_deg, pupil_px
        The pupil F&F assumes, its rotation, and its sampling across the diameter.
    camera_kind, actuator_kind, camera_name, instrument : str
        What took the frames and what applied the corrections.
    frame_rate_hz : float or None
        The camera's configured rate.
    simulated : bool
        The simulated bench.
    """

    wavelength_m: float
    exposure_s: float | None
    sampling_px_per_lod: float | None
    telescope_diameter_m: float | None
    pupil: str
    pupil_rotation_deg: float
    pupil_px: int
    camera_kind: str
    actuator_kind: str
    camera_name: str
    instrument: str
    frame_rate_hz: float | None
    simulated: bool

    @property
    def pixel_scale_rad(self) -> float | None:
        """Sky angle per F&F pixel, lambda / D / sampling; None without a telescope."""
        if self.telescope_diameter_m is None or not self.sampling_px_per_lod:
            return None
        return self.wavelength_m / self.telescope_diameter_m / self.sampling_px_per_lod

    def fits_cards(self) -> list[tuple[str, str | float | int | bool, str]]:
        """``(keyword, value, comment)`` for a primary header; unknown values are left out."""
        cards: list[tuple[str, str | float | int | bool | None, str]] = [
            ("INSTRUME", self.instrument, "bench or instrument (camera + corrector)"),
            ("CAMERA", self.camera_kind, "camera driver kind"),
            ("CAMNAME", self.camera_name, "camera name on the bus"),
            ("ACTUATOR", self.actuator_kind, "wavefront corrector driver kind"),
            ("SIMULATE", self.simulated, "the simulated bench"),
            ("WAVELNTH", self.wavelength_m, "[m] F&F working wavelength"),
            ("EXPTIME", self.exposure_s, "[s] exposure of one frame"),
            ("FRATE", self.frame_rate_hz, "[Hz] configured camera frame rate"),
            ("PIXLOD", self.sampling_px_per_lod, "F&F frame sampling, px per lambda/D"),
            ("TELDIAM", self.telescope_diameter_m, "[m] telescope diameter"),
            (
                "PIXSCALE",
                None if self.pixel_scale_rad is None else self.pixel_scale_rad * _ARCSEC_PER_RAD,
                "[arcsec/pix] F&F frame pixel scale",
            ),
            ("PUPIL", self.pupil, "pupil shape F&F assumes"),
            ("PUPILROT", self.pupil_rotation_deg, "[deg] pupil rotation"),
            ("PUPILPX", self.pupil_px, "F&F pupil pixels across the diameter"),
        ]
        return [(k, v, c) for k, v, c in cards if v is not None]


def physics_of(cfg: Config, exposure_s: float | None = None) -> Physics:
    """The :class:`Physics` of ``cfg``; ``exposure_s`` as recorded, if known."""
    cam, act, ff = cfg.camera, cfg.actuator, cfg.ff
    # As the worker frames F&F (ffloop.daemon.runner.ff_frame): [worker.framing], else the
    # camera section's own sampling.
    framing = cfg.worker.framing
    sampling = framing.sampling_px_per_lod if framing else getattr(cam, "sampling_px_per_lod", None)
    if exposure_s is None:
        exposure_s = getattr(cam, "exposure_s", None) or getattr(cam, "nominal_exposure_s", None)
        rate = getattr(cam, "frame_rate_hz", None)
        if exposure_s is None and cam.SIMULATED and rate:
            exposure_s = 1.0 / rate  # the simulated detector integrates the whole frame
    b = cfg.bench
    return Physics(
        wavelength_m=b.wavelength_nm * 1e-9,
        exposure_s=exposure_s,
        sampling_px_per_lod=sampling,
        telescope_diameter_m=getattr(act, "telescope_diameter_m", None),
        # As ff_geometry resolves them for the engine.
        pupil=b.pupil if ff.pupil == "bench" else ff.pupil,
        pupil_rotation_deg=(
            b.pupil_rotation_deg if ff.pupil_rotation_deg is None else ff.pupil_rotation_deg
        ),
        pupil_px=ff.pupil_px,
        camera_kind=cam.kind,
        actuator_kind=act.kind,
        camera_name=cfg.bus.camera_name,
        instrument=INSTRUMENTS.get((cam.kind, act.kind), f"{cam.kind} + {act.kind}"),
        frame_rate_hz=getattr(cam, "frame_rate_hz", None),
        simulated=cfg.simulated,
    )
