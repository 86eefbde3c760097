"""What the engine is told, from the configuration: its geometry and its settings.

The daemon's worker, ``ffloop simulate`` and replay build their engines from these, so the
core derives the F&F geometry without the simulator (``ffloop.simulate`` re-exports both).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ffloop.config import Config, ConfigError
from ffloop.ff.engine import FFGeometry, FFSettings
from ffloop.ff.engines import Engine, build_engine
from ffloop.ff.ffgs import FFGS, GSSettings
from ffloop.ff.probe import with_probe
from ffloop.ff.slow_stack import SlowStackSettings, with_slow_stack
from ffloop.ff.target import (
    TargetSettings,
    target_map_rad,
    target_on_pupil,
    target_phase_rad,
    with_target,
)
from ffloop.optics.pupils import make_pupil
from ffloop.params import engine_values

__all__ = [
    "configured",
    "engine_factory",
    "ff_engine",
    "ff_geometry",
    "ff_settings",
    "ff_slow_stack_settings",
    "ff_target_rad",
    "ff_target_settings",
    "gs_settings",
]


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
    """``build_engine`` with what the configuration adds to every engine a loop builds (the
    first, and those ``set algorithm`` or a rotation builds later): the engine's own settings
    (``[ff.gs]``), its even probe (``ff.probe_rms_nm``) and the target it holds
    (:func:`ff_target_rad`)."""

    f = cfg.ff
    wavelength_nm = ff_wavelength_nm(cfg)
    try:  # read once: the pupil it is put on may turn between builds, the file does not
        phase = target_phase_rad(f.target_modes_nm, f.target_file, wavelength_nm, f.pupil_px)
    except ValueError as exc:
        raise ConfigError(f"ff.target: {exc}") from None
    probe_rad, target_settings = ff_probe_rad(cfg), ff_target_settings(cfg)
    slow = ff_slow_stack_settings(cfg)

    def build(algorithm: str, geometry: FFGeometry, settings: FFSettings) -> Engine:
        engine = configured(build_engine(algorithm, geometry, settings), cfg)
        try:
            engine = with_slow_stack(engine, slow)
        except ValueError as exc:
            raise ConfigError(f"ff.slow_stack_frames: {exc}") from None
        try:
            engine = with_probe(engine, probe_rad, f.probe_patterns, f.probe_steps)
        except ValueError as exc:
            raise ConfigError(f"ff.probe_rms_nm: {exc}") from None
        try:
            pupil = geometry.pupil
            target = None if phase is None else target_on_pupil(phase, pupil, wavelength_nm)
            return with_target(engine, target, target_settings)
        except ValueError as exc:
            raise ConfigError(f"ff.target: {exc}") from None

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


def ff_wavelength_nm(cfg: Config) -> float:
    """The F&F wavelength: the camera's ``wavelength_nm``, else the bench's."""
    wavelength_nm: float = getattr(cfg.camera, "wavelength_nm", None) or cfg.bench.wavelength_nm
    return wavelength_nm


def ff_probe_rad(cfg: Config) -> float:
    """``ff.probe_rms_nm`` in rad at the F&F wavelength (0: no probe)."""
    return 2 * np.pi * cfg.ff.probe_rms_nm / ff_wavelength_nm(cfg)


def ff_target_rad(cfg: Config, pupil: np.ndarray) -> np.ndarray | None:
    """``ff.target_modes_nm`` and ``ff.target_file`` on the F&F grid of ``pupil``, rad at
    the F&F wavelength (the camera's ``wavelength_nm``, else the bench's); None: flat."""
    f = cfg.ff
    if not f.target_modes_nm and f.target_file is None:
        return None
    try:
        return target_map_rad(f.target_modes_nm, f.target_file, ff_wavelength_nm(cfg), pupil)
    except ValueError as exc:
        raise ConfigError(f"ff.target: {exc}") from None


def ff_slow_stack_settings(cfg: Config) -> SlowStackSettings:
    """The slow path on stacked frames: ``ff.slow_stack_frames``, ``ff.slow_gain``,
    ``ff.slow_response_below`` and ``ff.slow_filter``."""
    f = cfg.ff
    settings = SlowStackSettings(
        frames=f.slow_stack_frames,
        gain=f.slow_gain,
        response_below=f.slow_response_below,
        filter=f.slow_filter,
    )
    try:
        settings.validate()
    except ValueError as exc:
        raise ConfigError(f"ff.slow_stack_frames: {exc}") from None
    return settings


def ff_target_settings(cfg: Config) -> TargetSettings:
    """The lock-in that holds the target: ``ff.target_dither_nm`` and ``ff.target_gain``."""
    nm_to_rad = 2 * np.pi / ff_wavelength_nm(cfg)
    return TargetSettings(dither_rad=cfg.ff.target_dither_nm * nm_to_rad, gain=cfg.ff.target_gain)


def ff_engine(
    cfg: Config, fov_px: int | None = None, sampling_px_per_lod: float | None = None
) -> Engine:
    """The engine ``ff.algorithm`` names, on :func:`ff_geometry` with :func:`ff_settings`,
    built by :func:`engine_factory`."""
    geometry = ff_geometry(cfg, fov_px, sampling_px_per_lod)
    return engine_factory(cfg)(cfg.ff.algorithm, geometry, ff_settings(cfg))
