"""The closed command table: each command's name and the pydantic model of its arguments.

A request names a command of ``COMMANDS``; the daemon supplies one handler per command, which
receives the validated model of its arguments and refuses by raising :class:`CommandFailed`.
Command names are looked up in ``COMMANDS`` only: nothing a client sends is ever used as an
attribute name. The wire side (the dispatcher and the ZeroMQ server) is
``ffloop.command_server``; this module loads no ZeroMQ, so the command line reads the table
cheaply.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationInfo,
    create_model,
    model_validator,
)
from pydantic_core import PydanticCustomError

from ffloop import params

__all__ = [
    "COMMANDS",
    "PATH_COMMANDS",
    "CommandArgs",
    "CommandFailed",
    "CommandSpec",
    "Handler",
    "NoArgs",
    "ReferenceArgs",
    "SetArgs",
]

_ERROR_TYPE_RE = re.compile(r"[a-z][a-z0-9_]{0,39}")


class CommandArgs(BaseModel):
    """Base of every argument model: unknown keys, type coercion and NaN/inf are refused."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class NoArgs(CommandArgs):
    """Arguments of a command that takes none."""


class _SetArgs(CommandArgs):
    """What every ``set`` model has; its fields are built from ``ffloop.params``."""

    @model_validator(mode="after")
    def _not_empty(self) -> Self:
        if not self.changes():
            raise PydanticCustomError(
                "no_parameters",
                "needs at least one parameter; allowed: {allowed}",
                {"allowed": ", ".join(type(self).model_fields)},
            )
        return self

    def changes(self) -> dict[str, Any]:
        """The parameters the client gave, as a dict."""
        return self.model_dump(exclude_none=True)


def _set_args() -> type[_SetArgs]:
    """``set``'s model: one optional argument per parameter ``set`` can change, its range
    that of the configuration."""
    settable = params.settable()
    doc = [
        "Arguments of ``set``: loop parameters to change; at least one must be given.",
        "",
        "Attributes",
        "----------",
    ]
    for p in settable:
        doc += [f"{p.name} : {p.type.__name__}, optional", f"    {p.doc[0].upper()}{p.doc[1:]}."]
    doc += [
        "",
        "Notes",
        "-----",
        "Declared in ``ffloop.params.PARAMETERS``, with each range's reason.",
    ]
    fields: dict[str, Any] = {
        p.name: (p.annotation(optional=True), p.field(None)) for p in settable
    }
    return create_model(
        "SetArgs", __base__=_SetArgs, __module__=__name__, __doc__="\n".join(doc), **fields
    )


if TYPE_CHECKING:
    SetArgs = _SetArgs
else:
    SetArgs = _set_args()


class ReferenceArgs(CommandArgs):
    """Arguments of ``save-reference`` and ``load-reference``.

    Attributes
    ----------
    path : str
        File name relative to the dispatcher's reference directory; sub-directories are
        allowed, anything resolving outside the directory (``..``, absolute paths, symlinks
        pointing out) is refused.

    Notes
    -----
    Validation needs ``context={"reference_dir": Path}``; the handler uses ``resolved_path``.
    """

    path: str = Field(
        min_length=1,
        max_length=255,
        description="a file name relative to the reference directory",
    )
    _resolved: Path = PrivateAttr()

    @model_validator(mode="after")
    def _inside_reference_dir(self, info: ValidationInfo) -> Self:
        base = (info.context or {}).get("reference_dir")
        if base is None:
            raise PydanticCustomError(
                "no_reference_dir", "path: no reference directory is configured"
            )
        self._resolved = _resolve_inside(self.path, Path(base))
        return self

    @property
    def resolved_path(self) -> Path:
        """Absolute path of the file, guaranteed inside the reference directory."""
        return self._resolved


def _resolve_inside(path: str, base: Path) -> Path:
    if "\x00" in path:
        raise PydanticCustomError("path_invalid", "path: must not contain NUL characters")
    if PurePosixPath(path).is_absolute():
        raise PydanticCustomError(
            "path_absolute",
            "path: must be relative to the reference directory, got '{path}'",
            {"path": path[:80]},
        )
    root = base.resolve()
    try:
        candidate = (root / path).resolve()
    except (OSError, RuntimeError, ValueError) as exc:
        raise PydanticCustomError(
            "path_invalid", "path: cannot be resolved ({error})", {"error": str(exc)[:120]}
        ) from None
    if candidate == root or not candidate.is_relative_to(root):
        raise PydanticCustomError(
            "path_outside",
            "path: '{path}' is outside the reference directory",
            {"path": path[:80]},
        )
    return candidate


@dataclass(frozen=True)
class CommandSpec:
    """One entry of the command table.

    Attributes
    ----------
    name : str
        Wire name of the command.
    args : type of CommandArgs
        Model the ``args`` map is validated against.
    summary : str
        One-line description.
    """

    name: str
    args: type[CommandArgs]
    summary: str


COMMANDS: Mapping[str, CommandSpec] = MappingProxyType(
    {
        spec.name: spec
        for spec in (
            CommandSpec("status", NoArgs, "report state, parameters and counters"),
            CommandSpec("start", NoArgs, "start the control loop"),
            CommandSpec("stop", NoArgs, "stop the control loop"),
            CommandSpec("pause", NoArgs, "hold the current correction, stop updating it"),
            CommandSpec("resume", NoArgs, "resume updating the correction after pause"),
            CommandSpec("reset", NoArgs, "clear the loop state and counters"),
            CommandSpec("set", SetArgs, "change loop parameters"),
            CommandSpec("get", NoArgs, "return the current loop parameters"),
            CommandSpec("flat", NoArgs, "apply a flat (zero) correction"),
            CommandSpec("save-reference", ReferenceArgs, "save the reference to a file"),
            CommandSpec("load-reference", ReferenceArgs, "load the reference from a file"),
            CommandSpec("shutdown", NoArgs, "stop the loop and exit the daemon"),
        )
    }
)

# The commands that take a path in the reference directory.
PATH_COMMANDS = tuple(name for name, spec in COMMANDS.items() if spec.args is ReferenceArgs)

Handler = Callable[[Any], Any]


class CommandFailed(Exception):
    """Raised by a handler to refuse a command with a specific error type.

    Parameters
    ----------
    message : str
        Shown to the client.
    type : str
        Error type, a lower-case identifier such as ``invalid_state`` or ``not_found``.
    """

    def __init__(self, message: str, type: str = "failed") -> None:
        if not _ERROR_TYPE_RE.fullmatch(type):
            raise ValueError(f"error type must match {_ERROR_TYPE_RE.pattern}, got {type!r}")
        super().__init__(message)
        self.type = type
        self.message = message
