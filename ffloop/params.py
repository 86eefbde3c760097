"""The loop parameters, each declared once: type, range, default, owning node, when it changes.

Everything else derives from :data:`PARAMETERS`: the configuration's ``[ff]`` keys
(``ffloop.config.FFConfig``), the ``set`` command's arguments and their validation
(``ffloop.commands.SetArgs``), the engine's settings (``ffloop.ff.configure.ff_settings`` and
what the worker hands the engine at run time), what a reference file keeps
(``ffloop.daemon.references``), and the node a ``set`` goes to (:func:`by_owner`). A new
parameter is one entry here, plus its effect: an ``FFSettings`` field for an engine setting,
or the owning node's handling of it.

No numpy and no pydantic at import: the configuration, the engine and the optics all read it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

from ffloop.ff.engines import ALGORITHMS

__all__ = [
    "BASIS_NAMES",
    "FILTER_NAMES",
    "GLOBAL_TIP_TILT",
    "PARAMETERS",
    "REFERENCE_CARDS",
    "SETTABLE_ENGINE_SETTINGS",
    "Parameter",
    "by_owner",
    "configured",
    "engine_values",
    "owned_by",
    "settable",
]

# The choices of the parameters below; ffloop.optics.modes.modal_basis builds the bases and
# ffloop.ff.engine checks the others.
BASIS_NAMES = ("ptt", "zernike", "ptt+zernike", "none")
FILTER_NAMES = ("adaptive", "none")
GLOBAL_TIP_TILT = ("control", "ignore")

Node = Literal["camera", "worker", "actuator"]


@dataclass(frozen=True)
class Parameter:
    """One loop parameter.

    Attributes
    ----------
    name : str
        One name everywhere: the configuration key, the ``set`` argument, the key of the
        worker's ``settings`` and, for an engine setting, the ``FFSettings`` field.
    type : type
        ``float``, ``int`` or ``str`` (with ``choices``).
    default : any
        The value when the configuration gives none (unused for ``section = "camera"``).
    doc : str
        What it is, one line.
    low, high : float, optional
        Its range, inclusive (``low_exclusive``: ``low`` itself is refused).
    reason : str
        Why the range; a range ``set`` can reach needs one.
    choices : tuple of str
        The allowed values of a ``str`` parameter.
    optional : bool
        The configuration may give ``None`` (``doc`` says what it means); ``set`` never does.
    section : str
        Where the configuration holds it: ``"ff"`` (a key of ``[ff]``, derived from this
        entry) or ``"camera"`` (an option of the camera driver's own section, whose range
        and default are the driver's).
    owner : {"camera", "worker", "actuator"}
        The node that applies it, and so the one a ``set`` of it goes to.
    runtime : bool
        ``set`` may change it while the daemon runs.
    engine : bool
        A field of the engine's ``FFSettings``, handed to the engine as is.
    card : str, optional
        Its FITS card in reference files: a parameter with a card is saved with every
        reference and restored by ``load-reference``.
    """

    name: str
    type: type
    default: Any
    doc: str
    low: float | None = None
    high: float | None = None
    low_exclusive: bool = False
    reason: str = ""
    choices: tuple[str, ...] = ()
    optional: bool = False
    section: Literal["ff", "camera"] = "ff"
    owner: Node = "worker"
    runtime: bool = False
    engine: bool = False
    card: str | None = None

    def __post_init__(self) -> None:
        if self.choices and self.type is not str:
            raise ValueError(f"{self.name}: choices need type str")
        if self.type is str and not self.choices:
            raise ValueError(f"{self.name}: a str parameter needs its choices")
        if self.runtime and (self.low, self.high) != (None, None) and not self.reason:
            raise ValueError(f"{self.name}: a range set can reach needs its reason")
        if self.card is not None and not self.runtime:
            raise ValueError(f"{self.name}: load-reference restores only what set can change")
        if self.engine and self.owner != "worker":
            raise ValueError(f"{self.name}: engine settings belong to the worker")

    def annotation(self, optional: bool = False) -> Any:
        """The Python type of its values (``| None`` when ``optional``)."""
        kind: Any = Literal[self.choices] if self.choices else self.type
        return kind | None if optional or self.optional else kind

    def allowed(self) -> str:
        """Its allowed values, as error messages and the docs quote them."""
        if self.choices:
            return "one of " + ", ".join(map(repr, self.choices))
        low = "" if self.low is None else f"{self.low:g} {'<' if self.low_exclusive else '<='} "
        high = "" if self.high is None else f" <= {self.high:g}"
        if not low and not high:
            return f"any {self.type.__name__}"
        return f"{low}{self.name}{high}"

    def field(self, default: Any) -> Any:
        """A pydantic field of this parameter with ``default`` (``set``: None, not given)."""
        # Imported here: the engine and the optics read this module, and never build a model.
        from pydantic import Field

        exclusive = self.low_exclusive
        return Field(
            default,
            description=self.allowed(),
            ge=None if exclusive else self.low,
            gt=self.low if exclusive else None,
            le=self.high,
        )


PARAMETERS: Mapping[str, Parameter] = MappingProxyType(
    {
        p.name: p
        for p in (
            Parameter(
                "gain",
                float,
                1.0,
                "integrator gain; at 1 a step corrects the whole residual F&F estimates (Table 1, Fig. 5)",
                low=1e-3,
                high=1.0,
                reason="F&F estimates the whole residual (1); below 1e-3 a step corrects less "
                "than the noise of one estimate and the loop is an open loop that pretends",
                runtime=True,
                engine=True,
                card="GAIN",
            ),
            Parameter(
                "leak",
                float,
                0.0,
                "integrator leak: the share of the correction forgotten at each step",
                low=0.0,
                high=0.5,
                reason="beyond half the loop cannot hold a correction at all",
                runtime=True,
                engine=True,
                card="LEAK",
            ),
            Parameter(
                "basis",
                str,
                "ptt+zernike",
                "modal basis the correction is projected on; rebuilds the engine",
                choices=BASIS_NAMES,
                runtime=True,
                card="BASIS",
            ),
            Parameter(
                "epsilon",
                float,
                1e-3,
                "regularisation of the F&F inversion",
                low=1e-6,
                high=1.0,
                reason="regularises y = a p / (2 a^2 + epsilon) where a (peak 1) vanishes; the "
                "paper sets it ten times the image noise floor. Below 1e-6 (the noise of no "
                "camera, near float32 resolution) it no longer regularises and the loop "
                "diverges; at 1 it halves the even estimate at the PSF core",
                runtime=True,
                engine=True,
                card="EPSILON",
            ),
            Parameter(
                "filter",
                str,
                "adaptive",
                "focal-plane filter of the image: 'adaptive' (its cut-off follows the SNR) or 'none'",
                choices=FILTER_NAMES,
                runtime=True,
                engine=True,
                card="FILTER",
            ),
            Parameter(
                "n_stack",
                int,
                1,
                "frames summed per iteration",
                low=1,
                high=100,
                reason="100 gains the SNR tenfold and is already 10 s per step at 10 Hz; more "
                "holds the loop for longer than the low wind effect lasts",
                runtime=True,
                card="NSTACK",
            ),
            Parameter(
                "frame_rate_hz",
                float,
                None,
                "camera frame rate; at most the camera's maximum; restarts the camera",
                low=0.1,
                high=100_000.0,
                reason="slower than one frame in 10 s a stall (worker.stall_timeout_s) cannot "
                "be told from a frame; faster than 100 kHz no camera F&F runs on delivers",
                section="camera",
                owner="camera",
                runtime=True,
            ),
            Parameter(
                "global_tip_tilt",
                str,
                "control",
                "who corrects global tip-tilt: 'control' F&F, 'ignore' another loop (SPHERE's "
                "DTTS): F&F recentres each image and never corrects it (docs/control.md)",
                choices=GLOBAL_TIP_TILT,
                runtime=True,
                engine=True,
            ),
            Parameter(
                "pupil_rotation_deg",
                float,
                None,
                "pupil (spider) rotation F&F assumes, degrees; None: the bench's; rebuilds "
                "the engine",
                low=-360.0,
                high=360.0,
                reason="a turn either way reaches every angle; more is a mistake of unit",
                optional=True,
                runtime=True,
            ),
            Parameter(
                "algorithm",
                str,
                "ff",
                "the engine, a key of ffloop.ff.engines.ENGINES; rebuilds the engine, which "
                "goes on from the old one's command",
                choices=ALGORITHMS,
                runtime=True,
            ),
            Parameter(
                "snr_threshold",
                float,
                2.5,
                "adaptive filter: the signal-to-noise ratio where the focal-plane cut-off sits",
                low=0.0,
                low_exclusive=True,
                engine=True,
            ),
            Parameter(
                "filter_width_px",
                float,
                1.0,
                "adaptive filter's sigmoid scale: w = 1 / (1 + exp((r - r_c) / width))",
                low=0.0,
                low_exclusive=True,
                high=20.0,
                engine=True,
            ),
            Parameter(
                "noise_sigma",
                float,
                None,
                "image noise, image units; None: estimated from the image corners",
                low=0.0,
                low_exclusive=True,
                optional=True,
                engine=True,
            ),
        )
    }
)


def settable() -> tuple[Parameter, ...]:
    """The parameters ``set`` can change, in the order ``set`` lists them."""
    return tuple(p for p in PARAMETERS.values() if p.runtime)


# What the worker hands the engine's update() as it is, from a `set` or a reference.
SETTABLE_ENGINE_SETTINGS = tuple(p.name for p in settable() if p.engine)
# The parameters a reference file keeps, and their FITS cards.
REFERENCE_CARDS: Mapping[str, str] = MappingProxyType(
    {p.name: p.card for p in PARAMETERS.values() if p.card is not None}
)


def owned_by(node: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``values`` that name a parameter ``node`` owns."""
    return {k: v for k, v in values.items() if k in PARAMETERS and PARAMETERS[k].owner == node}


def by_owner(values: Mapping[str, Any], nodes: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``values`` split by the node that owns each parameter, in the order of ``nodes``
    (nodes that own none of them left out).

    Raises
    ------
    ValueError
        A key is no parameter, or its owner is not among ``nodes``.
    """
    nodes = tuple(nodes)
    unowned = sorted(k for k in values if k not in PARAMETERS or PARAMETERS[k].owner not in nodes)
    if unowned:
        raise ValueError(f"no node among {', '.join(nodes)} owns {', '.join(unowned)}")
    split = {node: owned_by(node, values) for node in nodes}
    return {node: owned for node, owned in split.items() if owned}


def configured(cfg: Any) -> dict[str, Any]:
    """The configured value of each parameter ``set`` can change (None where the section
    has no such option: a real camera runs at its maximum)."""
    return {p.name: getattr(getattr(cfg, p.section), p.name, None) for p in settable()}


def engine_values(section: Any) -> dict[str, Any]:
    """The engine settings held in a configuration's ``[ff]`` section, by name."""
    return {p.name: getattr(section, p.name) for p in PARAMETERS.values() if p.engine}
