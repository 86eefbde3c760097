"""What the engine is told, from the configuration: its geometry and its settings.

The daemon's worker, ``ffloop simulate`` and replay build their engines from these, so the
core derives the F&F geometry without the simulator (``ffloop.simulate`` re-exports both).
"""

from __future__ import annotations

from collections.abc import Callable

from ffloop.config import Config, ConfigError
from ffloop.ff.engine import FFGeometry, FFSettings
from ffloop.ff.engines import Engine, build_engine
from ffloop.ff.ffgs import FFGS, GSSettings
from ffloop.optics.pupils import make_pupil
from ffloop.params import engine_values

__all__ = ["configured", "ff_engine", "ff_geometry", "ff_settings", "gs_settings"]


def ff_settings(cfg: Config) -> FFSettings:
    """The step's settings from ``[ff]``: the engine settings of ``ffloop.params``."""
    return FFSettings(**engine_values(cfg.ff))


def gs_settings(cfg: Config) -> GSSettings:
    """FF-GS's own settings from ``[ff.gs]``."""
    return GSSettings(**cfg.ff.gs.model_dump())


def configured(engine: Engine, cfg: Config) -> Engine:
    """``engine`` with the settings of its own that the configuration gives (``[ff.gs]``
    for FF-GS; F&F has none beyond ``[ff]``)."""
    if isinstance(engine, FFGS):
        engine.update(**gs_settings(cfg).__dict__)
    return engine


def engine_factory(cfg: Config) -> Callable[[str, FFGeometry, FFSettings], Engine]:
    """``build_engine`` with the configuration's own settings of each engine (``[ff.gs]``),
    for every engine a loop builds: the first, and those ``set algorithm`` or a rotation
    builds later."""

    def build(algorithm: str, geometry: FFGeometry, settings: FFSettings) -> Engine:
        return configured(build_engine(algorithm, geometry, settings), cfg)

    return build


def ff_geometry(
    cfg: Config, fov_px: int | None = None, sampling_px_per_lod: float | None = None
) -> FFGeometry:
    """What F&F is told of the optics: the pupil shape only, never the apodiser.

    The F&F frame (``fov_px`` pixels at ``sampling_px_per_lod``) defaults to the simulated
    camera's ``camera.fov_px`` and ``camera.sampling_px_per_lod``; a real camera's section has
    no such keys, so give them (the frame the worker cuts out of the camera's images).
    """
    f, b, cam = cfg.ff, cfg.bench, cfg.camera
    if fov_px is None or sampling_px_per_lod is None:
        frame = cam.ff_frame()
        if frame is None:
            raise ConfigError(
                f"camera.kind = {cam.kind!r}: give fov_px and sampling_px_per_lod of the F&F frame"
            )
        fov_px = frame[0] if fov_px is None else fov_px
        if sampling_px_per_lod is None:
            sampling_px_per_lod = frame[1]
    kind = b.pupil if f.pupil == "bench" else f.pupil
    rotation = b.pupil_rotation_deg if f.pupil_rotation_deg is None else f.pupil_rotation_deg
    return FFGeometry(
        pupil=make_pupil(kind, f.pupil_px, rotation),
        fov_px=fov_px,
        sampling_px_per_lod=sampling_px_per_lod,
        basis=f.basis,
        n_zernike=f.n_zernike,
        pupil_rotation_deg=rotation,
        smoothing_fwhm_px=f.smoothing_fwhm_px,
        reference_offset_px=f.reference_offset_px,
        orientation=f.orientation,
        pupil_kind=kind,
    )


def ff_engine(
    cfg: Config, fov_px: int | None = None, sampling_px_per_lod: float | None = None
) -> Engine:
    """The engine ``ff.algorithm`` names, on :func:`ff_geometry` with :func:`ff_settings`
    (and :func:`configured`)."""
    geometry = ff_geometry(cfg, fov_px, sampling_px_per_lod)
    return configured(build_engine(cfg.ff.algorithm, geometry, ff_settings(cfg)), cfg)
