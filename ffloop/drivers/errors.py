"""Exceptions raised by every ffloop driver.

One hierarchy for cameras and actuators, so that the core can tell a missed frame (retry), a
refused command (report to the operator, keep the loop alive) and a broken device (stop) apart
without inspecting messages::

    DriverError
    +-- MissingExtra        (also ImportError)   optional vendor package not installed
    +-- NotSupported                             the device has no such feature
    +-- UnknownDriver       (also LookupError)   registry has no such kind
    +-- CameraError                              the camera or its link failed
    |   +-- FrameTimeout    (also TimeoutError)  no frame within timeout_s; retrying is fine
    |   +-- EndOfData                            a replay reached its last frame
    +-- ActuatorError                            the actuator or its link failed
        +-- CommandRejected (also ValueError)    command refused before anything was sent

``FrameTimeout`` derives from ``CameraError`` the way ``socket.timeout`` derives from ``OSError``:
catch ``FrameTimeout`` before ``CameraError``.
"""

from __future__ import annotations

__all__ = [
    "ActuatorError",
    "CameraError",
    "CommandRejected",
    "DriverError",
    "EndOfData",
    "FrameTimeout",
    "MissingExtra",
    "NotSupported",
    "UnknownDriver",
]


class DriverError(Exception):
    """Base class of all driver errors."""


class MissingExtra(DriverError, ImportError):
    """An optional dependency (a vendor SDK, pygame) is not installed.

    The message names the extra to install, e.g.
    ``pip install 'ffloop[pvcam]'``.
    """


class NotSupported(DriverError):
    """The device does not have this feature (ROI, binning, settable exposure...)."""


class UnknownDriver(DriverError, LookupError):
    """The registry has no driver of this kind."""


class CameraError(DriverError):
    """The camera, its SDK or its link reported an error."""


class FrameTimeout(CameraError, TimeoutError):
    """No frame arrived within the timeout. The camera is still usable."""


class EndOfData(CameraError):
    """A replay camera has delivered its last frame and is not looping."""


class ActuatorError(DriverError):
    """The actuator, its SDK or its link reported an error."""


class CommandRejected(ActuatorError, ValueError):
    """A command was refused (shape, NaN/inf, limits). Nothing was sent to the device."""
