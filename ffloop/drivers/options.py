"""What a driver can be configured with: a pydantic model each driver class declares.

A driver class names its options model as ``Options``; the configuration validates its
``[camera]`` or ``[actuator]`` section through the model of the section's ``kind`` (found in
:mod:`ffloop.drivers.registry`), so a driver registered at run time is configurable as the
built-in ones are. Every model forbids unknown keys, so a typo is an error that names the key.

An option the driver gets from elsewhere is not one: the F&F resolution (``n_pupil``) is
``ff.pupil_px``, and the simulated drivers get the shared bench. ``BENCH_FIELDS`` are options
that shape the simulated bench rather than the driver (the factory does not pass them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "INF",
    "ActuatorOptions",
    "Binning",
    "CameraOptions",
    "DeliveredFrames",
    "DriverOptions",
    "Finite",
    "LimitPolicy",
    "PixelYX",
    "SensorRoi",
    "Shape",
]

INF = float("inf")
Finite = Annotated[float, Field(allow_inf_nan=False)]
LimitPolicy = Literal["clip", "refuse"]
PixelYX = tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]]
Shape = tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]  # (rows, cols)
# A camera's read-out window: (x, y, width, height) in unbinned sensor pixels.
SensorRoi = tuple[
    Annotated[int, Field(ge=0)],
    Annotated[int, Field(ge=0)],
    Annotated[int, Field(ge=1)],
    Annotated[int, Field(ge=1)],
]
Binning = tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]  # (x, y) pixels


@dataclass(frozen=True)
class DeliveredFrames:
    """The frames a camera delivers, as far as its options fix them.

    ``axis_yx_px`` is where the optical axis falls in them when the camera itself knows
    (a simulated camera); otherwise ``[worker.framing]`` says.
    """

    shape: tuple[int, int]  # (rows, cols)
    sampling_px_per_lod: float | None
    axis_yx_px: tuple[float, float] | None = None


class DriverOptions(BaseModel):
    """A driver's configurable options: the keyword arguments of its constructor.

    The configuration adds ``kind`` (the registered name) to the model it validates a section
    with; :meth:`driver_options` leaves it out again.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    BENCH_FIELDS: ClassVar[tuple[str, ...]] = ()
    SIMULATED: ClassVar[bool] = False  # the driver takes the shared simulated bench (``bench``)

    def driver_options(self) -> dict[str, Any]:
        """Keyword arguments for the driver's constructor."""
        skip = {"kind", *self.BENCH_FIELDS}
        return {name: getattr(self, name) for name in type(self).model_fields if name not in skip}

    def ff_frame(self) -> tuple[int, float] | None:
        """``(fov_px, sampling_px_per_lod)`` of the F&F frame when the section gives it."""
        return None

    def delivered_frames(self) -> DeliveredFrames | None:
        """The camera's frames: its ``shape``, or its ``roi`` at its ``binning`` (the sampling
        of unbinned pixels divided by the binning); None when its options do not fix them."""
        bx, by = getattr(self, "binning", (1, 1))
        sampling = getattr(self, "sampling_px_per_lod", None)
        sampling = None if sampling is None else sampling / bx
        if (roi := getattr(self, "roi", None)) is not None:
            return DeliveredFrames((roi[3] // by, roi[2] // bx), sampling)
        if (shape := getattr(self, "shape", None)) is not None:
            return DeliveredFrames(tuple(shape), sampling)
        return None


class CameraOptions(DriverOptions):
    """What every camera takes (``ffloop.drivers.camera.Camera``)."""

    sampling_px_per_lod: float | None = Field(None, gt=0)
    wavelength_nm: float | None = Field(None, gt=0)


class ActuatorOptions(DriverOptions):
    """Limits every actuator takes (``ffloop.drivers.actuator.Actuator``)."""

    stroke_rad: float = Field(gt=0)
    max_step_rad: float = Field(INF, gt=0)
    limit_policy: LimitPolicy = "clip"
    settle_time_s: float = Field(ge=0)
