"""SAXO reference-slope offsets: F&F phase map -> Shack-Hartmann slopes -> SAXO RTC.

The slopes come from :class:`~ffloop.drivers.shack_hartmann.ShackHartmannModel` (a pure
model, in its own module: the simulated SAXO uses it without this driver's transport).

:class:`SaxoActuator` sends float32 offsets to the instrument RTC gateway (ZeroMQ REQ with a
reply, or PUSH; see ``docs/saxo-gateway.md``) or writes reference-slope FITS files. Its
``Applied.command_rad`` is the reconstruction of the float32 slopes actually sent, i.e. what
SAXO can reproduce.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Literal, Self

import msgpack
import numpy as np
import zmq
from pydantic import Field, model_validator

from ffloop.drivers._validate import as_bool, positive
from ffloop.drivers.actuator import Actuator, Conversion, LimitPolicy
from ffloop.drivers.errors import ActuatorError, CommandRejected
from ffloop.drivers.options import ActuatorOptions
from ffloop.drivers.shack_hartmann import ShackHartmannModel, ShackHartmannOptions

__all__ = ["SAXO_TOPIC", "WIRE_VERSION", "SaxoActuator", "SaxoOptions"]

SAXO_TOPIC = b"saxo.refslopes"
WIRE_VERSION = 1


class SaxoOptions(ShackHartmannOptions, ActuatorOptions):
    """``saxo``: reference-slope offsets to the SAXO RTC gateway or FITS files."""

    stroke_rad: float = Field(2.0 * math.pi, gt=0)
    settle_time_s: float = Field(0.5, ge=0)
    sink: Literal["req", "push", "file"] = "req"
    endpoint: str | None = Field(None, pattern=r"^[a-z]+://.+")
    request_timeout_s: float = Field(2.0, gt=0)
    sink_dir: str | None = None
    basename: str = Field("saxo_refslopes", pattern=r"^[^/]+$")
    history: bool = False
    wavelength_nm: float = Field(1536.0, gt=0)
    pixel_scale_arcsec_per_px: float = Field(gt=0)
    rcond: float = Field(1e-9, gt=0)

    @model_validator(mode="after")
    def _sink_needs_a_target(self) -> Self:
        if self.sink in ("req", "push") and self.endpoint is None:
            raise ValueError(f"sink = {self.sink!r} needs endpoint (e.g. 'tcp://saxo-gw:5571')")
        if self.sink == "file" and self.sink_dir is None:
            raise ValueError("sink = 'file' needs sink_dir")
        return self


class SaxoActuator(Actuator):
    """Reference-slope offsets for SAXO, through the RTC gateway or FITS files.

    Parameters
    ----------
    n_pupil, stroke_rad, max_step_rad, limit_policy, settle_time_s
        See :class:`~ffloop.drivers.actuator.Actuator`; ``limit_policy`` also governs ``max_slope_px``.
    sink : {"req", "push", "file"}
        ``"req"``: ZeroMQ REQ to the gateway, which replies to every command (recommended:
        ``apply`` returns only once SAXO accepted the offsets). ``"push"``: ZeroMQ PUSH, no
        reply. ``"file"``: reference-slope FITS files in ``sink_dir``.
    endpoint : str
        Gateway endpoint for ``"req"``/``"push"``, e.g. ``"tcp://saxo-gw:5571"``.
    request_timeout_s : float
        How long ``"req"`` waits for the reply (the socket is recreated after a timeout).
    sink_dir, basename, history
        File sink: ``<basename>.fits`` holds the current offsets, ``history`` also keeps
        ``<basename>_<seq:08d>.fits``.
    valid_mask_path : path, optional
        The RTC's valid-subaperture mask (``.npy``/``.fits``/text, 40x40, non-zero = valid).
    n_subap, wavelength_nm, pixel_scale_arcsec_per_px, telescope_diameter_m, obscuration,
    illumination_threshold, rotation_deg, flip_x, flip_y, max_slope_px, rcond
        See :class:`ShackHartmannModel`.
    context : zmq.Context, optional
        Context for the gateway socket (``inproc://`` needs the gateway's).
    """

    Options = SaxoOptions

    def __init__(
        self,
        *,
        n_pupil: int = 48,
        stroke_rad: float = 2.0 * math.pi,
        max_step_rad: float = float("inf"),
        limit_policy: LimitPolicy = "clip",
        settle_time_s: float = 0.5,
        sink: Literal["req", "push", "file"] = "req",
        endpoint: str | None = None,
        request_timeout_s: float = 2.0,
        sink_dir: str | os.PathLike[str] | None = None,
        basename: str = "saxo_refslopes",
        history: bool = False,
        valid_mask_path: str | os.PathLike[str] | None = None,
        n_subap: int = 40,
        wavelength_nm: float = 1536.0,
        pixel_scale_arcsec_per_px: float,
        telescope_diameter_m: float = 8.0,
        obscuration: float = 0.14,
        illumination_threshold: float = 0.5,
        rotation_deg: float = 0.0,
        flip_x: bool = False,
        flip_y: bool = False,
        max_slope_px: float = float("inf"),
        rcond: float = 1e-9,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        super().__init__(
            n_pupil=n_pupil,
            stroke_rad=stroke_rad,
            max_step_rad=max_step_rad,
            limit_policy=limit_policy,
            settle_time_s=settle_time_s,
        )
        valid_mask = None
        if valid_mask_path is not None:
            from ffloop.drivers._files import load_array  # astropy only when a file is read

            valid_mask = load_array(valid_mask_path) != 0
        self.model = ShackHartmannModel(
            n_pupil=n_pupil,
            n_subap=n_subap,
            wavelength_nm=wavelength_nm,
            pixel_scale_arcsec_per_px=pixel_scale_arcsec_per_px,
            telescope_diameter_m=telescope_diameter_m,
            obscuration=obscuration,
            illumination_threshold=illumination_threshold,
            valid_mask=valid_mask,
            rotation_deg=rotation_deg,
            flip_x=flip_x,
            flip_y=flip_y,
            max_slope_px=max_slope_px,
            rcond=rcond,
        )
        if sink not in ("req", "push", "file"):
            raise ValueError(f"sink must be 'req', 'push' or 'file', got {sink!r}")
        self._sink = sink
        if sink in ("req", "push") and (not isinstance(endpoint, str) or "://" not in endpoint):
            raise ValueError(f"the {sink!r} sink needs a ZeroMQ endpoint, got {endpoint!r}")
        if sink == "file" and sink_dir is None:
            raise ValueError("the file sink needs sink_dir")
        if not isinstance(basename, str) or not basename or "/" in basename:
            raise ValueError(f"basename must be a plain file name, got {basename!r}")
        self._endpoint = endpoint
        self._request_timeout_ms = math.ceil(positive("request_timeout_s", request_timeout_s) * 1e3)
        self._sink_dir = None if sink_dir is None else Path(sink_dir)
        self._basename = basename
        self._history = as_bool("history", history)
        self._context = context
        self._socket: zmq.Socket[Any] | None = None
        self._slopes32 = np.empty((2, self.model.n_valid), dtype=np.float32)
        self._sequence = 0
        self._mask_u8 = self.model.valid_mask.astype(np.uint8)

    @property
    def sink(self) -> str:
        return self._sink

    @property
    def current_path(self) -> Path | None:
        """File holding the current offsets (file sink only)."""
        if self._sink != "file" or self._sink_dir is None:
            return None
        return self._sink_dir / f"{self._basename}.fits"

    # ------------------------------------------------------------------ hooks
    def _open_hw(self) -> None:
        if self._sink == "file":
            assert self._sink_dir is not None
            try:
                self._sink_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ActuatorError(f"cannot create SAXO sink directory: {exc}") from exc
            return
        self._connect()

    def _connect(self) -> None:
        context = self._context if self._context is not None else zmq.Context.instance()
        socket = context.socket(zmq.REQ if self._sink == "req" else zmq.PUSH)
        socket.setsockopt(zmq.LINGER, 0)
        if self._sink == "push":
            # fail instead of queueing when no gateway is connected
            socket.setsockopt(zmq.IMMEDIATE, 1)
            socket.setsockopt(zmq.SNDTIMEO, self._request_timeout_ms)
        try:
            socket.connect(self._endpoint)
        except zmq.ZMQError as exc:
            socket.close(linger=0)
            raise ActuatorError(f"cannot connect to SAXO gateway {self._endpoint}: {exc}") from exc
        self._socket = socket

    def _close_hw(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
        self._socket = None

    def _to_device_units(self, command_rad: np.ndarray) -> Conversion:
        clipped = self.model.offsets_into(command_rad, self._limit_policy, self._slopes32)
        # what SAXO makes of the offsets is worked out once they are sent (_reproduce)
        return Conversion(device=self._slopes32, applied_rad=None, clipped=clipped)

    def _reproduce(self, device_command: Any) -> tuple[np.ndarray, bool]:
        return self.model.reconstruct(device_command), False

    def _apply_hw(self, device_command: Any, command_id: int) -> None:
        slopes: np.ndarray = device_command
        if self._sink == "file":
            self._write_file(slopes, command_id)
        else:
            self._send_to_gateway(slopes, command_id)
        self._sequence += 1

    # ------------------------------------------------------------------ sinks
    def _header(self, command_id: int) -> bytes:
        header: bytes = msgpack.packb(
            {
                "v": WIRE_VERSION,
                "command_id": command_id,
                "timestamp_ns": time.time_ns(),
                "n_subap": self.model.n_subap,
                "n_valid": self.model.n_valid,
                "dtype": "<f4",
                "shape": [2, self.model.n_valid],
                "units": "px",
                "mask_sha256": self.model.mask_sha256,
            }
        )
        return header

    def _send_to_gateway(self, slopes: np.ndarray, command_id: int) -> None:
        if self._socket is None:
            self._connect()
        socket = self._socket
        assert socket is not None
        # copied into the message (copy=True): the slope buffer is reused by the next command
        parts: list[Any] = [SAXO_TOPIC, self._header(command_id), slopes.astype("<f4", copy=False)]
        if self._sink == "push":
            try:
                socket.send_multipart(parts)
            except zmq.Again:
                raise ActuatorError(
                    f"SAXO gateway {self._endpoint} is not connected or not reading"
                ) from None
            return
        try:
            socket.send_multipart(parts)
            if not socket.poll(self._request_timeout_ms):
                raise TimeoutError
            reply_parts = socket.recv_multipart()
        except (TimeoutError, zmq.ZMQError) as exc:
            # A REQ socket without its reply is stuck: recreate it for the next command.
            self._close_hw()
            raise ActuatorError(
                f"no reply from SAXO gateway {self._endpoint} within "
                f"{self._request_timeout_ms} ms" + (f" ({exc})" if str(exc) else "")
            ) from None
        self._check_reply(reply_parts, command_id)

    def _check_reply(self, parts: list[bytes], command_id: int) -> None:
        try:
            reply = msgpack.unpackb(parts[-1], raw=False, strict_map_key=True)
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise ActuatorError(f"SAXO gateway reply is not msgpack: {exc}") from None
        if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
            raise ActuatorError(f"SAXO gateway reply has no 'ok' flag: {reply!r}")
        if not reply["ok"]:
            raise CommandRejected(
                f"SAXO gateway refused command {command_id}: {reply.get('error')}"
            )
        result = reply.get("result")
        if not isinstance(result, dict) or result.get("command_id") != command_id:
            raise ActuatorError(
                f"SAXO gateway acknowledged {result!r}, expected command_id {command_id}"
            )

    def _write_file(self, slopes: np.ndarray, command_id: int) -> None:
        assert self._sink_dir is not None
        meta: dict[str, int | float | str] = {
            "CMD_ID": command_id,
            "SEQ": self._sequence,
            "NSUBAP": self.model.n_subap,
            "NVALID": self.model.n_valid,
            "WAVELEN": self.model.wavelength_nm,
            "PIXSCALE": self.model.pixel_scale_arcsec_per_px,
            "BUNIT": "pix",
            "MASKSHA": self.model.mask_sha256[:64],
        }
        from ffloop.drivers._files import (
            write_array,  # astropy (slow to import) only for the file sink
        )

        data = slopes.astype(">f4")
        extra = {"VALIDMSK": self._mask_u8}
        path = self._sink_dir / f"{self._basename}.fits"
        # durable: the RTC side may pick the file up after a crash of this host
        write_array(path, data, "fits", meta, extra_hdus=extra, durable=True)
        if self._history:
            name = f"{self._basename}_{self._sequence:08d}.fits"
            write_array(self._sink_dir / name, data, "fits", meta, extra_hdus=extra)
