"""Hamamatsu LCOS-SLM: F&F phase map -> 8-bit grey image on the panel.

:class:`SlmMapping` is pure (numpy/scipy, no device) and is shared by the real
:class:`SlmActuator` and the simulated SLM. For a ``(N, N)`` phase map in radians it

1. resamples the map onto the panel pixels inside the pupil's bounding box
   (``scipy.ndimage.map_coordinates``, order 1 or 3, edge values extended by half an F&F pixel so
   the pupil spans its full diameter; zero outside the pupil square),
2. adds the bench flat/calibration map (panel-sized, radians) and ``phase_offset_rad``, a
   piston (the images do not see it) that puts a zero command at mid-range: a command within
   +-pi of zero then never wraps, so a grey-to-phase calibration a few per cent off scales it
   instead of cutting a step into it along every zero crossing (docs/bench.md),
3. wraps modulo 2 pi and converts to grey levels, either linearly (``grey_2pi``: the grey level
   giving 2 pi at the working wavelength, phase = 2 pi g / grey_2pi) or through a measured LUT of
   256 phases (grey level g gives ``lut_rad[g]``; the nearest reachable phase is chosen),
4. returns the grey image (uint8) and the command as the SLM reproduces it at the F&F sample
   points: quantisation error included, not wrapped. In linear mode the flat is held in whole
   grey levels, so the reproduced command is exactly ``round(c * L / 2pi) * 2pi / L``
   (``L = grey_2pi``); with a LUT it is ``c + wrap(lut[g] - (c + flat))`` with ``g`` the grey
   level chosen for ``c + flat`` at the sample point.

Registration (panel coordinates: x = column, y = row, pixel centres at integers): an F&F sample
at ``[row, col]`` sits at pupil coordinates ``u = (col - (N-1)/2) * s``,
``v = (row - (N-1)/2) * s`` with ``s = pupil_diameter_px / N``; ``flip_x``/``flip_y`` negate
``u``/``v``, then the point is rotated by ``rotation_deg`` (positive turns +x towards +y, i.e.
clockwise as the panel is displayed with row 0 at the top) and shifted to
``pupil_center_xy_px``.

:class:`SlmActuator` shows the grey image full-screen on the SLM's display output through pygame
(extra ``slm-display``, imported in ``open()``) or writes it to a file sink (PNG, .npy or FITS,
atomic rename) for a separate display process or for the record.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Self

import numpy as np
from pydantic import Field, model_validator

from ffloop.drivers._validate import as_bool, as_int, as_real, positive
from ffloop.drivers.actuator import Actuator, Conversion, LimitPolicy
from ffloop.drivers.errors import ActuatorError, MissingExtra
from ffloop.drivers.options import ActuatorOptions, DriverOptions, Shape

__all__ = ["SLM_DISPLAY_EXTRA_MESSAGE", "SlmActuator", "SlmMapping", "SlmPattern"]

SLM_DISPLAY_EXTRA_MESSAGE = (
    "slm display sink needs the 'slm-display' extra: pip install 'ffloop[slm-display]'"
)
TWO_PI = 2.0 * math.pi
MID_RANGE_RAD = math.pi  # the default phase_offset_rad: zero command at the middle of a wave


@dataclass(frozen=True, slots=True, eq=False)
class SlmPattern:
    """Output of :meth:`SlmMapping.map`.

    Attributes
    ----------
    grey : numpy.ndarray
        ``(rows, cols)`` uint8 image for the panel.
    applied_rad : numpy.ndarray
        ``(N, N)`` float64: the command as reproduced (quantised, unwrapped).
    """

    grey: np.ndarray
    applied_rad: np.ndarray


class SlmMapping:
    """Pure mapping from an F&F phase map to SLM grey levels (see the module docstring).

    Parameters
    ----------
    n_pupil : int
        F&F pupil resolution N.
    panel_shape : (int, int)
        Panel ``(rows, cols)``, e.g. ``(1024, 1272)`` for the X13138 or ``(600, 792)``.
    pupil_diameter_px : float
        Pupil diameter on the panel, in SLM pixels (273 on MITHIC).
    pupil_center_xy_px : (float, float), optional
        Pupil centre ``(x, y)`` on the panel; default the panel centre.
    rotation_deg : float
        Rotation of the pupil on the panel (positive: +x towards +y).
    flip_x, flip_y : bool
        Mirror the F&F x (columns) or y (rows) axis before rotating.
    order : {1, 3}
        Interpolation order.
    flat_rad : array, optional
        Panel-sized bench flat/calibration phase in radians (quantised to whole grey levels in
        linear mode).
    grey_2pi : int
        Grey level giving 2 pi at the working wavelength (linear mode), 2..256.
    lut_rad : array of 256 floats, optional
        Phase (rad) produced by each grey level, non-decreasing; replaces ``grey_2pi``.
    phase_offset_rad : float, optional
        Constant phase added to every command with the flat (module docstring, step 2);
        default :data:`MID_RANGE_RAD`.
    """

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        panel_shape: Sequence[int] = (1024, 1272),
        pupil_diameter_px: float = 273.0,
        pupil_center_xy_px: Sequence[float] | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        order: int = 1,
        flat_rad: np.ndarray | None = None,
        grey_2pi: int = 213,
        lut_rad: Sequence[float] | np.ndarray | None = None,
        phase_offset_rad: float | None = None,
    ) -> None:
        self.phase_offset_rad = (
            MID_RANGE_RAD
            if phase_offset_rad is None
            else as_real("phase_offset_rad", phase_offset_rad)
        )
        self.n_pupil = as_int("n_pupil", n_pupil, minimum=2)
        if len(panel_shape) != 2:
            raise ValueError(f"panel_shape must be (rows, cols), got {panel_shape!r}")
        rows = as_int("panel_shape[0]", panel_shape[0], minimum=1)
        cols = as_int("panel_shape[1]", panel_shape[1], minimum=1)
        self.panel_shape = (rows, cols)
        self.pupil_diameter_px = positive("pupil_diameter_px", pupil_diameter_px)
        if pupil_center_xy_px is None:
            center = ((cols - 1) / 2.0, (rows - 1) / 2.0)
        else:
            if len(pupil_center_xy_px) != 2:
                raise ValueError(f"pupil_center_xy_px must be (x, y), got {pupil_center_xy_px!r}")
            center = (
                as_real("pupil_center_xy_px[0]", pupil_center_xy_px[0]),
                as_real("pupil_center_xy_px[1]", pupil_center_xy_px[1]),
            )
        self.pupil_center_xy_px = center
        self.rotation_deg = as_real("rotation_deg", rotation_deg)
        self.flip_x = as_bool("flip_x", flip_x)
        self.flip_y = as_bool("flip_y", flip_y)
        if order not in (1, 3):
            raise ValueError(f"order must be 1 or 3, got {order!r}")
        self.order = order
        # Imported here, not with the module: the sim-saxo bench imports this module for its
        # types and needs no interpolation, and scipy.ndimage slows the daemon's start-up.
        from scipy.ndimage import map_coordinates

        self._map_coordinates = map_coordinates
        radius = self.pupil_diameter_px / 2.0
        if not (
            center[0] - radius >= -0.5
            and center[0] + radius <= cols - 0.5
            and center[1] - radius >= -0.5
            and center[1] + radius <= rows - 0.5
        ):
            raise ValueError(
                f"a pupil of {self.pupil_diameter_px} px centred at {center} does not fit "
                f"on the {rows}x{cols} panel"
            )
        self._init_calibration(grey_2pi, lut_rad)
        self._init_geometry()
        self._init_flat(flat_rad)

    # ------------------------------------------------------------------ setup
    def _init_calibration(self, grey_2pi: int, lut_rad: Any) -> None:
        if lut_rad is None:
            self.grey_2pi: int | None = as_int("grey_2pi", grey_2pi, minimum=2)
            if self.grey_2pi > 256:
                raise ValueError(f"grey_2pi must be <= 256 for 8-bit levels, got {grey_2pi}")
            self.lut_rad: np.ndarray | None = None
            self._level_phase = np.arange(self.grey_2pi) * (TWO_PI / self.grey_2pi)
            return
        lut = np.asarray(lut_rad, dtype=np.float64)
        if lut.shape != (256,) or not np.isfinite(lut).all():
            raise ValueError(f"lut_rad must hold 256 finite phases, got shape {lut.shape}")
        if np.any(np.diff(lut) < 0) or lut[-1] <= lut[0]:
            raise ValueError("lut_rad must be non-decreasing and not constant")
        self.grey_2pi = None
        self.lut_rad = lut.copy()
        relative = lut - lut[0]
        # Levels beyond a full wave alias onto earlier ones: keep one wave of levels.
        self._usable_levels = np.flatnonzero(relative < TWO_PI - 1e-12).astype(np.uint8)
        self._level_phase = relative[self._usable_levels]
        self._lut_grey_phase = relative

    def _init_geometry(self) -> None:
        n = self.n_pupil
        rows, cols = self.panel_shape
        cx, cy = self.pupil_center_xy_px
        theta = math.radians(self.rotation_deg)
        cos, sin = math.cos(theta), math.sin(theta)
        half = self.pupil_diameter_px / 2.0
        extent = half * (abs(cos) + abs(sin))
        r0 = max(0, math.floor(cy - extent))
        r1 = min(rows, math.ceil(cy + extent) + 1)
        c0 = max(0, math.floor(cx - extent))
        c1 = min(cols, math.ceil(cx + extent) + 1)
        self._bbox = (slice(r0, r1), slice(c0, c1))
        yy, xx = np.mgrid[r0:r1, c0:c1].astype(np.float64)
        dx, dy = xx - cx, yy - cy
        u = dx * cos + dy * sin
        v = -dx * sin + dy * cos
        if self.flip_x:
            u = -u
        if self.flip_y:
            v = -v
        scale = self.pupil_diameter_px / n
        centre = (n - 1) / 2.0
        col = u / scale + centre
        row = v / scale + centre
        self._coords = np.stack([row, col])
        inside = (np.abs(u) <= half) & (np.abs(v) <= half)
        self._inside = inside.astype(np.float64)
        shape = inside.shape
        self._interp = np.empty(shape, dtype=np.float64)
        self._work = np.empty(shape, dtype=np.float64)
        self._bins = np.empty(shape, dtype=np.intp)
        # panel pixel nearest to each F&F sample point, for the LUT-mode flat at the samples
        jj, ii = np.meshgrid(np.arange(n), np.arange(n))
        x, y = self.panel_xy(ii, jj)
        self._sample_rc = (
            np.clip(np.rint(y).astype(np.intp), 0, rows - 1),
            np.clip(np.rint(x).astype(np.intp), 0, cols - 1),
        )

    def _init_flat(self, flat_rad: np.ndarray | None) -> None:
        if flat_rad is None:
            flat = np.zeros(self.panel_shape)
        else:
            flat = np.asarray(flat_rad, dtype=np.float64)
            if flat.shape != self.panel_shape or not np.isfinite(flat).all():
                raise ValueError(
                    f"flat_rad must be a finite {self.panel_shape} array, got {flat.shape}"
                )
        flat = flat + self.phase_offset_rad
        background = np.empty(self.panel_shape, dtype=np.uint8)
        if self.grey_2pi is not None:
            levels = self.grey_2pi
            flat_k = np.mod(np.rint(flat * (levels / TWO_PI)), levels)
            self.flat_rad = flat_k * (TWO_PI / levels)
            self._flat_k_bbox = flat_k[self._bbox].copy()
            np.copyto(background, flat_k, casting="unsafe")
        else:
            self.flat_rad = flat.copy()
            self._flat_bbox = flat[self._bbox].copy()
            self._flat_samples = flat[self._sample_rc]
            background[...] = self._lut_levels(np.mod(flat, TWO_PI))
        self._background = background

    # ------------------------------------------------------------------ public
    def panel_xy(self, row: np.ndarray | float, col: np.ndarray | float) -> tuple[Any, Any]:
        """Panel ``(x, y)`` of the F&F sample at ``[row, col]`` (arrays or scalars)."""
        n = self.n_pupil
        scale = self.pupil_diameter_px / n
        centre = (n - 1) / 2.0
        u = (np.asarray(col, dtype=np.float64) - centre) * scale
        v = (np.asarray(row, dtype=np.float64) - centre) * scale
        if self.flip_x:
            u = -u
        if self.flip_y:
            v = -v
        theta = math.radians(self.rotation_deg)
        cos, sin = math.cos(theta), math.sin(theta)
        cx, cy = self.pupil_center_xy_px
        return cx + u * cos - v * sin, cy + u * sin + v * cos

    def phase_of_grey(self, grey: np.ndarray) -> np.ndarray:
        """Phase in radians (within one wave, relative to grey 0) produced by grey levels."""
        grey = np.asarray(grey)
        if self.grey_2pi is not None:
            return grey.astype(np.float64) * (TWO_PI / self.grey_2pi)
        phase: np.ndarray = self._lut_grey_phase[grey]
        return phase

    def quantise(self, command_rad: np.ndarray) -> np.ndarray:
        """The command as reproduced at the F&F sample points (see the module docstring)."""
        command = self._checked(command_rad)
        if self.grey_2pi is not None:
            levels = self.grey_2pi
            rounded: np.ndarray = np.rint(command * (levels / TWO_PI)) * (TWO_PI / levels)
            return rounded
        total = command + self._flat_samples
        reached = self._level_phase_of(self._lut_levels(np.mod(total, TWO_PI)))
        quantised: np.ndarray = command + _wrap_pi(reached - total)
        return quantised

    def map(self, command_rad: np.ndarray, grey_out: np.ndarray | None = None) -> SlmPattern:
        """Grey image and reproduced command for ``command_rad``.

        ``grey_out`` (panel-shaped uint8) is filled and returned when given, so a driver can
        keep one preallocated panel buffer.
        """
        command = self._checked(command_rad)
        if grey_out is None:
            grey_out = np.empty(self.panel_shape, dtype=np.uint8)
        elif grey_out.shape != self.panel_shape or grey_out.dtype != np.uint8:
            raise ValueError(f"grey_out must be a {self.panel_shape} uint8 array")
        interp, work = self._interp, self._work
        self._map_coordinates(
            command,
            self._coords,
            output=interp,
            order=self.order,
            mode="nearest",
            prefilter=self.order > 1,
        )
        np.multiply(interp, self._inside, out=interp)
        np.copyto(grey_out, self._background)
        window = grey_out[self._bbox]
        if self.grey_2pi is not None:
            levels = self.grey_2pi
            np.multiply(interp, levels / TWO_PI, out=work)
            np.rint(work, out=work)
            np.add(work, self._flat_k_bbox, out=work)
            np.mod(work, levels, out=work)
            np.copyto(window, work, casting="unsafe")
        else:
            np.add(interp, self._flat_bbox, out=work)
            np.mod(work, TWO_PI, out=work)
            window[...] = self._lut_levels(work)
        return SlmPattern(grey=grey_out, applied_rad=self.quantise(command))

    # ------------------------------------------------------------------ internals
    def _checked(self, command_rad: np.ndarray) -> np.ndarray:
        command = np.asarray(command_rad, dtype=np.float64)
        if command.shape != (self.n_pupil, self.n_pupil):
            raise ValueError(
                f"command has shape {command.shape}, expected {(self.n_pupil, self.n_pupil)}"
            )
        if not np.isfinite(command).all():
            raise ValueError("command has non-finite values")
        return command

    def _lut_levels(self, wrapped: np.ndarray) -> np.ndarray:
        """Grey level whose phase is circularly nearest to each phase in [0, 2 pi)."""
        phases = self._level_phase
        count = phases.size
        above = np.searchsorted(phases, wrapped)
        wraps = above == count
        upper = np.where(wraps, 0, above)
        upper_phase = np.where(wraps, TWO_PI, phases[upper])
        lower = np.maximum(above - 1, 0)
        take_upper = (upper_phase - wrapped) < (wrapped - phases[lower])
        return self._usable_levels[np.where(take_upper, upper, lower)]

    def _level_phase_of(self, levels: np.ndarray) -> np.ndarray:
        phase: np.ndarray = self._lut_grey_phase[levels]
        return phase


def _wrap_pi(phase: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    wrapped: np.ndarray = np.mod(phase + math.pi, TWO_PI) - math.pi
    return wrapped


class SlmRegistration(DriverOptions):
    """Where the F&F pupil sits on the SLM panel and how phase becomes grey levels."""

    panel_shape: Shape = (1024, 1272)
    pupil_center_xy_px: tuple[float, float] | None = None
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    interpolation_order: Literal[1, 3] = 1
    flat_path: str | None = None
    flat_units: Literal["rad", "grey"] = "rad"
    grey_2pi: int = Field(213, ge=2, le=256)
    # a piston on every command; None: mid-range, so a command within +-pi does not wrap
    phase_offset_rad: float | None = Field(None, allow_inf_nan=False)


class SlmOptions(SlmRegistration, ActuatorOptions):
    """``slm``: the Hamamatsu LCOS-SLM, on its display output or a file sink."""

    stroke_rad: float = Field(4.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.1, ge=0)
    pupil_diameter_px: float = Field(273.0, gt=0)
    lut_path: str | None = None
    sink: Literal["file", "display"] = "file"
    sink_dir: str | None = None
    file_format: Literal["png", "npy", "fits"] = "png"
    basename: str = Field("slm", pattern=r"^[^/]+$")
    history: bool = False
    display_index: int = Field(1, ge=0)

    @model_validator(mode="after")
    def _file_sink_needs_a_directory(self) -> Self:
        if self.sink == "file" and self.sink_dir is None:
            raise ValueError("sink = 'file' needs sink_dir (or sink = 'display')")
        return self


class SlmActuator(Actuator):
    """Hamamatsu LCOS-SLM driven through its display input or a file sink.

    Parameters
    ----------
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        See :class:`~ffloop.drivers.actuator.Actuator`. The LCOS response time sets ``settle_time_s``.
    panel_shape, pupil_diameter_px, pupil_center_xy_px, rotation_deg, flip_x, flip_y,
    interpolation_order, grey_2pi, phase_offset_rad
        See :class:`SlmMapping`.
    flat_path : path, optional
        Panel-sized bench flat/calibration map (``.npy``, ``.fits``, text).
    flat_units : {"rad", "grey"}
        Units of the flat file (Hamamatsu correction patterns are grey levels).
    lut_path : path, optional
        256 phases (rad) per grey level; replaces ``grey_2pi``.
    sink : {"file", "display"}
        Where the grey image goes.
    sink_dir : path
        Directory of the file sink (created if missing).
    file_format : {"png", "npy", "fits"}
        File sink format. PNG and FITS carry the command id (tEXt ``ffloop.command_id`` /
        header ``CMD_ID``).
    basename : str
        The sink keeps ``<basename>.<ext>`` as the current pattern.
    history : bool
        Also keep every pattern as ``<basename>_<seq:08d>.<ext>``.
    display_index : int
        pygame display number of the SLM output.
    """

    Options = SlmOptions

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        stroke_rad: float = 4.0 * math.pi,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.1,
        panel_shape: Sequence[int] = (1024, 1272),
        pupil_diameter_px: float = 273.0,
        pupil_center_xy_px: Sequence[float] | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        interpolation_order: int = 1,
        flat_path: str | os.PathLike[str] | None = None,
        flat_units: Literal["rad", "grey"] = "rad",
        grey_2pi: int = 213,
        phase_offset_rad: float | None = None,
        lut_path: str | os.PathLike[str] | None = None,
        sink: Literal["file", "display"] = "file",
        sink_dir: str | os.PathLike[str] | None = None,
        file_format: Literal["png", "npy", "fits"] = "png",
        basename: str = "slm",
        history: bool = False,
        display_index: int = 1,
    ) -> None:
        super().__init__(
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
        )
        # astropy (slow to import) loads only when a file is read or written
        from ffloop.drivers._files import FILE_FORMATS, load_array, write_array

        self._write_array = write_array
        lut = None if lut_path is None else load_array(lut_path)
        flat = None
        if flat_path is not None:
            flat = np.asarray(load_array(flat_path), dtype=np.float64)
            if flat_units == "grey":
                if lut is not None:
                    flat = np.asarray(lut, dtype=np.float64)[np.clip(flat, 0, 255).astype(int)]
                else:
                    flat = flat * (TWO_PI / grey_2pi)
            elif flat_units != "rad":
                raise ValueError(f"flat_units must be 'rad' or 'grey', got {flat_units!r}")
        self.mapping = SlmMapping(
            n_pupil=n_pupil,
            panel_shape=panel_shape,
            pupil_diameter_px=pupil_diameter_px,
            pupil_center_xy_px=pupil_center_xy_px,
            rotation_deg=rotation_deg,
            flip_x=flip_x,
            flip_y=flip_y,
            order=interpolation_order,
            flat_rad=flat,
            grey_2pi=grey_2pi,
            lut_rad=lut,
            phase_offset_rad=phase_offset_rad,
        )
        if sink not in ("file", "display"):
            raise ValueError(f"sink must be 'file' or 'display', got {sink!r}")
        self._sink = sink
        if sink == "file":
            if sink_dir is None:
                raise ValueError("the file sink needs sink_dir")
            if file_format not in FILE_FORMATS:
                raise ValueError(f"file_format must be one of {FILE_FORMATS}")
        self._sink_dir = None if sink_dir is None else Path(sink_dir)
        self._file_format = file_format
        if not isinstance(basename, str) or not basename or "/" in basename:
            raise ValueError(f"basename must be a plain file name, got {basename!r}")
        self._basename = basename
        self._history = as_bool("history", history)
        self._display_index = as_int("display_index", display_index, minimum=0)
        self._grey = np.empty(self.mapping.panel_shape, dtype=np.uint8)
        self._sequence = 0
        self._pygame: Any = None
        self._screen: Any = None
        self._surface: Any = None

    @property
    def sink(self) -> str:
        return self._sink

    @property
    def current_path(self) -> Path | None:
        """File holding the current pattern (file sink only)."""
        if self._sink_dir is None or self._sink != "file":
            return None
        return self._sink_dir / f"{self._basename}.{self._file_format}"

    @property
    def grey_image(self) -> np.ndarray:
        """The last grey image sent (read-only view of the driver's panel buffer)."""
        view = self._grey.view()
        view.setflags(write=False)
        return view

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        if self._sink == "file":
            assert self._sink_dir is not None
            try:
                self._sink_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ActuatorError(f"cannot create SLM sink directory: {exc}") from exc
            return
        self._open_display()

    def _open_display(self) -> None:
        try:
            import pygame
        except ImportError as exc:
            raise MissingExtra(SLM_DISPLAY_EXTRA_MESSAGE) from exc
        rows, cols = self.mapping.panel_shape
        try:
            pygame.display.init()
            count = pygame.display.get_num_displays()
            if self._display_index >= count:
                raise ActuatorError(
                    f"display_index {self._display_index} but only {count} display(s) found"
                )
            desktop = tuple(pygame.display.get_desktop_sizes()[self._display_index])
            if desktop != (cols, rows):
                raise ActuatorError(
                    f"display {self._display_index} is {desktop[0]}x{desktop[1]}, the SLM panel "
                    f"is {cols}x{rows}"
                )
            self._screen = pygame.display.set_mode(
                (cols, rows), pygame.FULLSCREEN | pygame.NOFRAME, display=self._display_index
            )
            pygame.mouse.set_visible(False)
            surface = pygame.Surface((cols, rows), depth=8)
            surface.set_palette([(g, g, g) for g in range(256)])
            self._surface = surface
        except pygame.error as exc:
            pygame.display.quit()
            raise ActuatorError(f"cannot open the SLM display: {exc}") from exc
        except ActuatorError:
            pygame.display.quit()
            raise
        self._pygame = pygame

    def _close_hw(self) -> None:
        if self._pygame is not None:
            self._pygame.display.quit()
        self._pygame = None
        self._screen = None
        self._surface = None

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        pattern = self.mapping.map(command_rad, grey_out=self._grey)
        return Conversion(device=pattern.grey, applied_rad=pattern.applied_rad)

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        grey: np.ndarray = device_command
        if self._sink == "display":
            pygame = self._pygame
            pygame.surfarray.blit_array(self._surface, grey.T)
            self._screen.blit(self._surface, (0, 0))
            pygame.display.flip()
            pygame.event.pump()
            return
        assert self._sink_dir is not None
        meta: dict[str, int | float | str]
        if self._file_format == "png":
            meta = {"ffloop.command_id": command_id, "ffloop.sequence": self._sequence}
        else:
            meta = {"CMD_ID": command_id, "SEQ": self._sequence}
        write_array = self._write_array
        write_array(
            self._sink_dir / f"{self._basename}.{self._file_format}", grey, self._file_format, meta
        )
        if self._history:
            name = f"{self._basename}_{self._sequence:08d}.{self._file_format}"
            write_array(self._sink_dir / name, grey, self._file_format, meta)
        self._sequence += 1
