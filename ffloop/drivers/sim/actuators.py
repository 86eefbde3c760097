"""Simulated actuators on the shared bench: the MITHIC LCOS-SLM and SAXO's reference slopes.

Both convert a command exactly as their real driver does and then act on the simulated bench
(:class:`~ffloop.drivers.sim.shared.SimulatedBench`, shared with the simulated camera) instead of a
device. ``Applied.command_rad`` is what the bench really holds at the F&F resolution.

Settling
--------
A command reaches the bench ``settle_time_s`` after ``apply`` (the LCOS response time, the time
SAXO's loop takes to converge on new offsets): frames whose exposure starts earlier show the
previous command and carry its id. ``apply`` returns at once, as the real drivers do, unless
``block_until_settled`` is set, in which case it returns only once the command has settled.

Fault knobs (constructor options, and attributes that can be changed at run time)
-------------------------------------------------------------------------------
``fail_every_n`` / ``fail_after_n``
    The n-th, 2n-th... command (``apply`` or ``flat``, the flat of ``open()`` not counted), or
    every command after the first n, fails with :class:`~ffloop.drivers.errors.ActuatorError`;
    nothing reaches the bench and ``current`` is unchanged.
``settle_time_s`` / ``block_until_settled``
    A slow device (see above).
``stuck_actuators`` / ``actuator_stroke_rad`` (``sim-saxo``)
    DM actuators ``(row, col)`` that hold a fixed value (rad) whatever the command, and a
    clip of every actuator command to +-``actuator_stroke_rad`` (rad). Both set
    ``Applied.clipped`` when they change the shape.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Iterable, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from ffloop.drivers._validate import as_bool, as_int, as_real, non_negative, positive
from ffloop.drivers.actuator import Actuator, Conversion, LimitPolicy
from ffloop.drivers.errors import ActuatorError
from ffloop.drivers.options import ActuatorOptions
from ffloop.drivers.shack_hartmann import ShackHartmannModel, ShackHartmannOptions
from ffloop.drivers.sim.ao_loop import (
    SettledShape,
    ao_loop,
    commit_settled,
    dm_influence,
    settled_actuators,
)
from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.correctors import (
    DmCorrector,
    SlmCorrector,
    interpolation_matrix,
)
from ffloop.drivers.sim.shared import OnSharedBench, SimulatedBench
from ffloop.drivers.slm import SlmMapping, SlmRegistration

__all__ = ["SimSaxoActuator", "SimSlmActuator"]

_NS = 1_000_000_000
TWO_PI = 2.0 * math.pi


class SimActuatorOptions(ActuatorOptions):
    """Slow settling and failures of the simulated actuators."""

    SIMULATED = True

    block_until_settled: bool = False
    fail_every_n: int | None = Field(None, ge=1)
    fail_after_n: int | None = Field(None, ge=0)


class SimSlmOptions(SlmRegistration, SimActuatorOptions):
    """``sim-slm``: the LCOS-SLM, simulated (the same mapping, applied to the bench)."""

    stroke_rad: float = Field(4.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.1, ge=0)
    pupil_diameter_px: float | None = Field(None, gt=0)  # None: the bench's beam (bench.pupil_px)


class SimSaxoOptions(ShackHartmannOptions, SimActuatorOptions):
    """``sim-saxo``: SAXO offsets, simulated: an AO loop around a 41x41 DM on the bench."""

    stroke_rad: float = Field(2.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.02, ge=0)
    wavelength_nm: float | None = Field(None, gt=0)  # None: the bench's
    pixel_scale_arcsec_per_px: float = Field(0.4, gt=0)
    smoothness: float = Field(1e-3, ge=0)
    regularisation: float = Field(1e-6, gt=0)
    stuck_actuators: list[
        tuple[Annotated[int, Field(ge=0, le=40)], Annotated[int, Field(ge=0, le=40)], float]
    ] = Field(default_factory=list)
    actuator_stroke_rad: float | None = Field(None, gt=0)


class _SimActuator(OnSharedBench, Actuator):
    """Scheduling on the shared bench and the common fault knobs."""

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        n_pupil: int,
        stroke_rad: float,
        max_step_rad: float,
        limit_policy: LimitPolicy,
        settle_time_s: float,
        block_until_settled: bool,
        fail_every_n: int | None,
        fail_after_n: int | None,
    ) -> None:
        super().__init__(
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
        )
        self._sim = SimulatedBench.of(bench)
        self._sim.claim("actuator", self)
        self.block_until_settled = as_bool("block_until_settled", block_until_settled)
        self.fail_every_n = fail_every_n
        self.fail_after_n = fail_after_n
        self.commands_sent = 0  # since open(), its flat not counted
        self.failures = 0
        self._opening = False

    # ------------------------------------------------------------------ knobs
    @property
    def settle_time_s(self) -> float:
        return self._settle_time_s

    @settle_time_s.setter
    def settle_time_s(self, value: float) -> None:
        self._settle_time_s = non_negative("settle_time_s", value)

    @property
    def fail_every_n(self) -> int | None:
        return self._fail_every

    @fail_every_n.setter
    def fail_every_n(self, value: int | None) -> None:
        self._fail_every = None if value is None else as_int("fail_every_n", value, minimum=1)

    @property
    def fail_after_n(self) -> int | None:
        return self._fail_after

    @fail_after_n.setter
    def fail_after_n(self, value: int | None) -> None:
        self._fail_after = None if value is None else as_int("fail_after_n", value, minimum=0)

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        self.commands_sent = 0
        self._opening = True

    def _close_hw(self) -> None:
        """Nothing to release: the shared bench outlives its drivers."""

    def _send(self, command_id: int, commit: Any) -> None:
        """Count the command, fail it if a knob says so, else schedule ``commit`` on the bench."""
        if self._opening:
            self._opening = False
        else:
            count = self.commands_sent + 1
            every, after = self._fail_every, self._fail_after
            if (every is not None and count % every == 0) or (after is not None and count > after):
                self.commands_sent = count
                self.failures += 1
                raise ActuatorError(
                    f"{type(self).__name__}: simulated failure of command {command_id} "
                    f"(command {count} since open; fail_every_n={every}, fail_after_n={after})"
                )
            self.commands_sent = count
        effective_ns = time.monotonic_ns() + round(self._settle_time_s * _NS)
        self._sim.schedule(command_id, effective_ns, commit)
        if self.block_until_settled:
            delay = effective_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / _NS)
            self._sim.settle(effective_ns)


class SimSlmActuator(_SimActuator):
    """The MITHIC Hamamatsu LCOS-SLM, simulated.

    The phase map becomes a grey image through :class:`ffloop.drivers.slm.SlmMapping`, exactly as in
    :class:`ffloop.drivers.slm.SlmActuator` (registration, flat, wrapping modulo 2 pi, 8-bit levels),
    and the part of the panel the beam sees is shown on the bench's
    :class:`~ffloop.drivers.sim.correctors.SlmCorrector` with ``set_grey``. ``Applied.command_rad``
    is the mapping's reproduced command (quantisation included, not wrapped).

    The beam covers a ``bench.n_px``-pixel square of the panel, pixel-aligned at its centre;
    the registration parameters default to that truth, so changing them simulates a
    misregistered SLM. The simulated panel is linear (2 pi at ``grey_2pi``; the bench's SLM
    must have as many levels, which :meth:`SimulatedBench.for_setup` arranges) and flat: a
    ``flat_path`` map is shown as it would be on the real panel, so on the bench it is an
    aberration F&F has to correct.

    Parameters
    ----------
    bench : OpticalBench or SimulatedBench
        A bench with an ``SlmCorrector``, shared with the simulated camera.
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        See :class:`~ffloop.drivers.actuator.Actuator` (``settle_time_s``: LCOS response time).
    block_until_settled : bool
        ``apply`` returns only once the command is on the bench.
    panel_shape, pupil_diameter_px, pupil_center_xy_px, rotation_deg, flip_x, flip_y,
    interpolation_order, grey_2pi, phase_offset_rad
        See :class:`~ffloop.drivers.slm.SlmMapping`; ``pupil_diameter_px`` and
        ``pupil_center_xy_px`` default to where the bench's beam really is.
    flat_path, flat_units
        Panel-sized flat/calibration map and its units (``"rad"`` or ``"grey"``).
    fail_every_n, fail_after_n
        Fault knobs (module docstring).
    """

    Options = SimSlmOptions

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        n_pupil: int = 48,
        stroke_rad: float = 4.0 * math.pi,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.1,
        block_until_settled: bool = False,
        panel_shape: Sequence[int] = (1024, 1272),
        pupil_diameter_px: float | None = None,
        pupil_center_xy_px: Sequence[float] | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        interpolation_order: int = 1,
        flat_path: str | os.PathLike[str] | None = None,
        flat_units: Literal["rad", "grey"] = "rad",
        grey_2pi: int = 213,
        phase_offset_rad: float | None = None,
        fail_every_n: int | None = None,
        fail_after_n: int | None = None,
    ) -> None:
        super().__init__(
            bench=bench,
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
            block_until_settled=block_until_settled,
            fail_every_n=fail_every_n,
            fail_after_n=fail_after_n,
        )
        corrector = self._sim.bench.corrector
        if not isinstance(corrector, SlmCorrector):
            raise TypeError(f"sim-slm needs a bench with an SlmCorrector, got {corrector!r}")
        if corrector.levels != grey_2pi:
            raise ValueError(
                f"grey_2pi={grey_2pi} but the simulated SLM shows 2 pi at grey level "
                f"{corrector.levels}; build the bench with SimulatedBench.for_setup"
            )
        if len(panel_shape) != 2:
            raise ValueError(f"panel_shape must be (rows, cols), got {panel_shape!r}")
        rows = as_int("panel_shape[0]", panel_shape[0], minimum=1)
        cols = as_int("panel_shape[1]", panel_shape[1], minimum=1)
        n = corrector.n_px
        if n > rows or n > cols:
            raise ValueError(f"the {n}-px beam does not fit on the {rows}x{cols} panel")
        self._beam = (
            slice((rows - n) // 2, (rows - n) // 2 + n),
            slice((cols - n) // 2, (cols - n) // 2 + n),
        )
        true_centre = ((cols - n) // 2 + (n - 1) / 2.0, (rows - n) // 2 + (n - 1) / 2.0)
        flat = None
        if flat_path is not None:
            from ffloop.drivers._files import load_array  # astropy only when a file is read

            flat = np.asarray(load_array(flat_path), dtype=np.float64)
            if flat_units == "grey":
                flat = flat * (TWO_PI / grey_2pi)
            elif flat_units != "rad":
                raise ValueError(f"flat_units must be 'rad' or 'grey', got {flat_units!r}")
        self.mapping = SlmMapping(
            n_pupil=n_pupil,
            panel_shape=(rows, cols),
            pupil_diameter_px=float(n) if pupil_diameter_px is None else pupil_diameter_px,
            pupil_center_xy_px=true_centre if pupil_center_xy_px is None else pupil_center_xy_px,
            rotation_deg=rotation_deg,
            flip_x=flip_x,
            flip_y=flip_y,
            order=interpolation_order,
            flat_rad=flat,
            grey_2pi=grey_2pi,
            phase_offset_rad=phase_offset_rad,
        )
        self._slm = corrector
        self._levels = grey_2pi
        self._grey = np.empty((rows, cols), dtype=np.uint8)
        self._up = interpolation_matrix(n_pupil, n, interpolation_order)  # F&F -> beam grid
        self._up_t = self._up.T.copy()
        self._command = np.zeros((n_pupil, n_pupil))

    @property
    def true_pupil_center_xy_px(self) -> tuple[float, float]:
        """Where the bench's beam really is on the panel (x, y)."""
        rows, cols = self._beam
        return (
            cols.start + (cols.stop - cols.start - 1) / 2.0,
            rows.start + (rows.stop - rows.start - 1) / 2.0,
        )

    @property
    def grey_image(self) -> np.ndarray:
        """The last full-panel grey image (read-only view)."""
        view = self._grey.view()
        view.setflags(write=False)
        return view

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        pattern = self.mapping.map(command_rad, grey_out=self._grey)
        self._command = command_rad
        return Conversion(device=pattern.grey, applied_rad=pattern.applied_rad)

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        seen = np.array(device_command[self._beam], dtype=np.uint8)  # the beam's part, owned
        # The panel holds the phase modulo 2 pi. For the bench's unwrapped residual (rms_nm),
        # take the branch nearest the intended phase (the command resampled, plus the flat).
        wrapped = seen * (TWO_PI / self._levels)
        intended = self._up @ self._command @ self._up_t + self.mapping.flat_rad[self._beam]
        unwrapped = wrapped + TWO_PI * np.rint((intended - wrapped) / TWO_PI)
        self._send(command_id, functools.partial(_show_grey, self._slm, seen, unwrapped))


def _show_grey(corrector: SlmCorrector, grey: np.ndarray, unwrapped_rad: np.ndarray) -> None:
    """Commit a grey image to the bench's SLM (no reference to the driver: the schedule must
    not keep it alive)."""
    # the grey image alone cannot tell the unwrapped phase; the driver does (for rms_nm)
    corrector.set_grey(grey, unwrapped_rad)


# ---------------------------------------------------------------------- SAXO
class SimSaxoActuator(_SimActuator):
    """SAXO reference-slope offsets, simulated: a simulated AO loop closes around them.

    The phase map becomes Shack-Hartmann slope offsets through
    :class:`ffloop.drivers.shack_hartmann.ShackHartmannModel`, as in
    :class:`ffloop.drivers.saxo.SaxoActuator` (valid
    subapertures, subaperture-averaged gradients, SH pixels, ``max_slope_px``, float32 on the
    wire). SAXO's loop then drives the bench's 41x41 :class:`~ffloop.drivers.sim.correctors.DmCorrector`
    until the slopes it measures equal the offsets; the simulation goes straight to that
    equilibrium (:class:`~ffloop.drivers.sim.ao_loop.AoLoop`: interaction matrix, regularised
    reconstructor) and puts it on the DM once settled. The SH sees only the DM here (the bench aberrations are
    non-common-path for SAXO).

    ``Applied.command_rad`` is the DM surface at the F&F pixels: what SAXO really did, fitting
    error, actuator gain errors and faults included. What SAXO cannot reproduce is absent from
    it: a uniform piston gives zero slopes and leaves the DM flat; a differential piston
    across a spider (a phase step) is seen by the SH only through the subapertures that
    straddle it, and the continuous DM can only make a smooth ramp of it; waffle is invisible
    to the Fried-geometry SH and held flat.

    Parameters
    ----------
    bench : OpticalBench or SimulatedBench
        A bench with a ``DmCorrector``, shared with the simulated camera.
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        See :class:`~ffloop.drivers.actuator.Actuator` (``settle_time_s``: SAXO's convergence on new
        offsets).
    block_until_settled : bool
        ``apply`` returns only once the DM holds the new shape.
    n_subap, pixel_scale_arcsec_per_px, telescope_diameter_m, obscuration,
    illumination_threshold, rotation_deg, flip_x, flip_y, max_slope_px
        See :class:`~ffloop.drivers.shack_hartmann.ShackHartmannModel`. The pixel scale only
        scales the slopes
        (and ``max_slope_px``): the simulated loop does not depend on it.
    wavelength_nm : float, optional
        Wavelength of the phase maps; default the bench's.
    valid_mask_path : path, optional
        The RTC's valid-subaperture mask.
    smoothness, regularisation : float
        Weights of the reconstructor's Laplacian and Tikhonov terms (see
        :class:`~ffloop.drivers.sim.ao_loop.AoLoop`).
    stuck_actuators : iterable of (row, col, value_rad)
        DM actuators frozen at a value (fault knob).
    actuator_stroke_rad : float, optional
        Clip of every actuator command (fault knob; ``None``: no clip).
    fail_every_n, fail_after_n
        Fault knobs (module docstring).
    """

    Options = SimSaxoOptions

    def __init__(
        self,
        *,
        bench: OpticalBench | SimulatedBench,
        n_pupil: int = 48,
        stroke_rad: float = 2.0 * math.pi,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.02,
        block_until_settled: bool = False,
        n_subap: int = 40,
        wavelength_nm: float | None = None,
        pixel_scale_arcsec_per_px: float = 0.4,
        telescope_diameter_m: float = 8.0,
        obscuration: float = 0.14,
        illumination_threshold: float = 0.5,
        valid_mask_path: str | os.PathLike[str] | None = None,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        max_slope_px: float = float("inf"),
        smoothness: float = 1e-3,
        regularisation: float = 1e-6,
        stuck_actuators: Iterable[Sequence[float]] = (),
        actuator_stroke_rad: float | None = None,
        fail_every_n: int | None = None,
        fail_after_n: int | None = None,
    ) -> None:
        super().__init__(
            bench=bench,
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
            block_until_settled=block_until_settled,
            fail_every_n=fail_every_n,
            fail_after_n=fail_after_n,
        )
        dm = self._sim.bench.corrector
        if not isinstance(dm, DmCorrector):
            raise TypeError(f"sim-saxo needs a bench with a DmCorrector, got {dm!r}")
        self._dm = dm
        valid_mask = None
        if valid_mask_path is not None:
            from ffloop.drivers._files import load_array  # astropy only when a file is read

            valid_mask = load_array(valid_mask_path) != 0
        self.model = ShackHartmannModel(
            n_pupil=n_pupil,
            n_subap=n_subap,
            wavelength_nm=self._sim.bench.wavelength_nm if wavelength_nm is None else wavelength_nm,
            pixel_scale_arcsec_per_px=pixel_scale_arcsec_per_px,
            telescope_diameter_m=telescope_diameter_m,
            obscuration=obscuration,
            illumination_threshold=illumination_threshold,
            valid_mask=valid_mask,
            rotation_deg=rotation_deg,
            flip_x=flip_x,
            flip_y=flip_y,
            max_slope_px=max_slope_px,
        )
        smooth = non_negative("smoothness", smoothness)
        reg = positive("regularisation", regularisation)
        m = self.model
        key = (
            m.n_pupil,
            m.n_subap,
            m.wavelength_nm,
            np.packbits(m.valid_mask.ravel()).tobytes(),
            m.illumination_threshold,
            m.rotation_deg,
            m.flip_x,
            m.flip_y,
            m.obscuration,
            np.ascontiguousarray(dm.actuator_positions_d, dtype=np.float64).tobytes(),
            float(dm.sigma_d),
            smooth,
            reg,
        )
        self.loop = ao_loop(key)
        # loop operators are in pixels of a 1"/px SH: convert this model's slopes to them
        self._to_loop_px = m.pixel_scale_arcsec_per_px
        # what the pupil sees at the F&F pixels: the DM's own (registration included) on
        # its grid, else the nominal influences at this actuator's resolution
        self._g_ff = dm_influence(n_pupil, dm.actuator_positions_d, dm.sigma_d)
        self._g_ff_t = self._g_ff.T.copy()
        if n_pupil != dm.ff_px and not dm.registration.is_identity:
            raise ValueError(
                f"n_pupil={n_pupil} differs from the bench DM's grid ({dm.ff_px} px): a "
                "misregistered DM is only seen on its own grid"
            )
        self.stuck_actuators = stuck_actuators
        self.actuator_stroke_rad = actuator_stroke_rad
        self.last_slopes_px: np.ndarray | None = None
        self.last_actuators_rad: np.ndarray | None = None

    # ------------------------------------------------------------------ knobs
    @property
    def stuck_actuators(self) -> dict[tuple[int, int], float]:
        return dict(self._stuck)

    @stuck_actuators.setter
    def stuck_actuators(
        self, items: Iterable[Sequence[float]] | dict[tuple[int, int], float]
    ) -> None:
        k = self.loop.n_actuators
        pairs = items.items() if isinstance(items, dict) else ((tuple(i[:2]), i[2]) for i in items)
        stuck: dict[tuple[int, int], float] = {}
        for (row, col), value in pairs:
            r = as_int("stuck actuator row", row, minimum=0)
            c = as_int("stuck actuator col", col, minimum=0)
            if r >= k or c >= k:
                raise ValueError(f"stuck actuator {(r, c)} outside the {k}x{k} DM")
            stuck[(r, c)] = as_real("stuck actuator value_rad", value)
        self._stuck = stuck

    @property
    def actuator_stroke_rad(self) -> float | None:
        return self._actuator_stroke

    @actuator_stroke_rad.setter
    def actuator_stroke_rad(self, value: float | None) -> None:
        self._actuator_stroke = None if value is None else positive("actuator_stroke_rad", value)

    # ------------------------------------------------------------------ conversion
    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        offsets = np.empty((2, self.model.n_valid), dtype=np.float32)  # what SAXO receives
        clipped = self.model.offsets_into(command_rad, self._limit_policy, offsets)
        # SAXO's loop finds the DM shape by itself: in the simulation it is worked out after
        # the send (by _reproduce, or by the bench if the command settles first).
        settled = SettledShape(
            functools.partial(
                settled_actuators,
                self.loop,
                # clipped offsets are no longer linear in the command: solve from them
                offsets * self._to_loop_px if clipped else None,
                command_rad,
                dict(self._stuck),
                self._actuator_stroke,
            )
        )
        return Conversion(device=(offsets, settled), applied_rad=None, clipped=clipped)

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        offsets, settled = device_command
        self._send(command_id, functools.partial(commit_settled, self._dm, settled))
        self.last_slopes_px = offsets

    def _reproduce(self, device_command: Any) -> tuple[np.ndarray, bool]:
        actuators, clipped = device_command[1].get()
        dm = self._dm
        effective = actuators * dm.gains  # as DmCorrector.set_actuators does
        if dm.stroke_rad is not None:
            clipped |= bool(np.any(np.abs(effective) > dm.stroke_rad))
            np.clip(effective, -dm.stroke_rad, dm.stroke_rad, out=effective)
        self.last_actuators_rad = actuators
        if self.n_pupil == dm.ff_px:
            return dm.ff_surface(effective), clipped
        return self._g_ff @ effective @ self._g_ff_t, clipped
