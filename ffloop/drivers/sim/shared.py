"""One simulated bench per configuration, shared by the simulated camera and actuator.

The simulated camera and the simulated actuator are separate drivers, built separately (the
core builds the camera, then the actuator, from one configuration), yet they must act on the
same :class:`~ffloop.drivers.sim.bench.OpticalBench`: what the actuator applies is what the camera sees
next. :class:`SimulatedBench` is that shared object. It holds

* the bench itself (``.bench``),
* the command schedule: a command reaches the bench only once it has settled
  (``settle_time_s`` after ``apply``), and each frame is exposed with the command that had
  settled when its exposure started, whose id the camera stamps on the frame
  (``FrameMeta.command_id``);
* one lock, held while a frame is rendered and while a command is committed, because the camera
  and the actuator are driven from different threads.

Getting the shared object
-------------------------
``SimulatedBench.for_setup(setup, role)`` pairs drivers built from one :class:`BenchSetup` (plain
values; the configuration makes them, ``Config.simulated_bench_setup()``) in one process: the
camera gets a bench of that setup that has no camera yet, and the actuator one that has no
actuator yet, so the two meet on the same bench; a later pair from the same setup (a restart,
another test) gets a fresh bench, never a used one. The registry holds benches weakly: a bench lives as long as a
driver (or the caller) holds it. ``SimulatedBench.of(bench)`` returns the one holder of an
existing ``OpticalBench`` (so a test can build a bench by hand and hand it to both drivers).
Holders do not cross processes: the simulated camera and actuator must run in one process.
"""

from __future__ import annotations

import collections
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar, Literal

from ffloop.drivers.sim.bench import OpticalBench
from ffloop.drivers.sim.benchspec import BenchSpec
from ffloop.drivers.sim.correctors import SlmCorrector

__all__ = ["BenchSetup", "BenchTruth", "OnSharedBench", "SimulatedBench"]


@dataclass(frozen=True)
class BenchSetup:
    """What a shared simulated bench is built from (``Config.simulated_bench_setup()``).

    Attributes
    ----------
    camera_spec : BenchSpec
        The bench as the simulated camera reads it out (for ``sim-coolsnap`` with
        ``numerical_binning = "worker"``, the native window the worker bins and crops).
    ff_spec : BenchSpec
        The bench as F&F sees its frames (``camera.fov_px`` at ``camera.sampling_px_per_lod``):
        ``bench.snr`` is defined on these frames, and ``ffloop simulate`` runs on them.
    exposure_s : float
        The detector's exposure.
    grey_2pi : int or None
        The grey level at which the simulated SLM shows 2 pi (the ``sim-slm`` driver's
        calibration); None for a DM.
    """

    camera_spec: BenchSpec
    ff_spec: BenchSpec
    exposure_s: float
    grey_2pi: int | None = None


@dataclass
class _Pending:
    command_id: int
    effective_ns: int
    commit: Callable[[], None]


class SimulatedBench:
    """An :class:`OpticalBench` with its command schedule and lock (see the module docstring).

    Parameters
    ----------
    bench : OpticalBench
        The bench; use :meth:`of` or :meth:`for_setup` rather than the constructor, so that
        both drivers get the same holder.
    """

    # Keyed by id(bench): a holder keeps its bench alive, so the id cannot be reused while the
    # entry exists (a WeakKeyDictionary would keep both alive through the value).
    _by_bench: ClassVar[weakref.WeakValueDictionary[int, SimulatedBench]] = (
        weakref.WeakValueDictionary()
    )
    _by_setup: ClassVar[dict[str, list[weakref.ref[SimulatedBench]]]] = {}
    _registry_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, bench: OpticalBench) -> None:
        if not isinstance(bench, OpticalBench):
            raise TypeError(f"bench must be an OpticalBench, got {type(bench).__name__}")
        self.bench = bench
        # Re-entrant: a commit may run inside a render (both take it).
        self.lock = threading.RLock()
        # The schedule alone has its own lock: an actuator scheduling a command does not
        # wait for a frame being rendered (which holds ``lock`` for a few hundred us).
        self._pending_lock = threading.Lock()
        self._pending: collections.deque[_Pending] = collections.deque()
        self._command_id = -1
        # Source flux is set by bench.snr at this exposure; other exposures scale it.
        self.nominal_exposure_s = bench.detector.exposure_s
        self.nominal_electrons_scale = bench.electrons_scale
        self._drivers: dict[str, weakref.ref[object]] = {}

    # ------------------------------------------------------------------ getting one
    @classmethod
    def of(cls, bench: OpticalBench | SimulatedBench) -> SimulatedBench:
        """The unique holder of ``bench`` in this process (created on first use)."""
        if isinstance(bench, SimulatedBench):
            return bench
        with cls._registry_lock:
            holder = cls._by_bench.get(id(bench))
            if holder is None:
                holder = cls(bench)
                cls._by_bench[id(bench)] = holder
            return holder

    @classmethod
    def for_setup(
        cls, setup: BenchSetup, role: Literal["camera", "actuator"] | None = None
    ) -> SimulatedBench:
        """The bench of ``setup`` for a driver of ``role`` (``None``: for both).

        A bench of this setup whose ``role`` is still free (no live driver of that role was
        built on it; for ``None``, neither) is shared; otherwise a new bench is built. So a
        camera and an actuator built one after the other from one configuration get the same
        bench, and a later, independent pair gets a fresh one.
        """
        key = repr(setup)
        roles = ("camera", "actuator") if role is None else (role,)
        with cls._registry_lock:
            alive = [h for ref in cls._by_setup.get(key, []) if (h := ref()) is not None]
            cls._by_setup[key] = [weakref.ref(h) for h in alive]
            for holder in reversed(alive):
                if all(holder.driver(r) is None for r in roles):
                    return holder
            holder = cls(_build_bench(setup))
            cls._by_bench[id(holder.bench)] = holder
            cls._by_setup[key].append(weakref.ref(holder))
            return holder

    def claim(self, role: Literal["camera", "actuator"], driver: object) -> None:
        """Record the driver of ``role`` built on this bench (weakly)."""
        self._drivers[role] = weakref.ref(driver)

    def driver(self, role: str) -> object | None:
        """The live driver of ``role`` built on this bench, if any."""
        ref = self._drivers.get(role)
        return None if ref is None else ref()

    # ------------------------------------------------------------------ commands
    @property
    def command_id(self) -> int:
        """Id of the command on the bench now (``-1``: none yet, or the flat of ``open``)."""
        return self._command_id

    @property
    def pending(self) -> int:
        """Commands applied but not settled yet."""
        return len(self._pending)

    def schedule(self, command_id: int, effective_ns: int, commit: Callable[[], None]) -> None:
        """Put ``commit`` on the bench at ``effective_ns`` (``time.monotonic_ns()`` clock).

        A command that settles no later than commands still pending supersedes them: the device
        goes straight to the newest shape, so those are dropped.
        """
        with self._pending_lock:
            while self._pending and self._pending[-1].effective_ns >= effective_ns:
                self._pending.pop()
            self._pending.append(_Pending(command_id, effective_ns, commit))

    def settle(self, at_ns: int | None = None) -> int:
        """Commit every command settled by ``at_ns`` (default now); return the id in effect."""
        if not self._pending:  # most frames: nothing to commit, no lock to take
            return self._command_id
        when = time.monotonic_ns() if at_ns is None else at_ns
        with self.lock:
            while True:
                with self._pending_lock:
                    if not self._pending or self._pending[0].effective_ns > when:
                        return self._command_id
                    item = self._pending.popleft()
                item.commit()
                self._command_id = item.command_id

    # ------------------------------------------------------------------ pupil
    @property
    def pupil_rotation_deg(self) -> float:
        """The angle of the bench's pupil now (spiders, segments, LWE)."""
        return self.bench.pupil_rotation_deg

    def set_pupil_rotation_deg(self, rotation_deg: float) -> None:
        """Turn the bench's pupil while it runs (field tracking): frames exposed from now
        on see it (:meth:`OpticalBench.set_pupil_rotation_deg`)."""
        with self.lock:
            self.bench.set_pupil_rotation_deg(rotation_deg)

    # ------------------------------------------------------------------ truth
    def true_strehl(self) -> float:
        """True Strehl of the bench now (settled commands included)."""
        with self.lock:
            self.settle()
            return self.bench.true_strehl()

    def truth(self, *, settle: bool = True) -> BenchTruth:
        """True Strehl and residual RMS of the command the bench holds, and that command.

        ``settle`` first commits the commands settled by now (as :meth:`true_strehl`); without
        it, the truth is that of what the camera's frames were last exposed with. The lock is
        held only to copy the bench's state (:meth:`OpticalBench.truth_state`, tens of us):
        the computation, milliseconds, runs outside it, so a camera rendering from another
        thread is not held up.
        """
        with self.lock:
            command_id = self.settle() if settle else self._command_id
            state = self.bench.truth_state()
            at_ns = time.monotonic_ns()
        strehl, rms_nm = state.strehl_and_rms_nm()
        return BenchTruth(command_id, float(strehl), float(rms_nm), at_ns)


@dataclass(frozen=True, slots=True)
class BenchTruth:
    """What :meth:`SimulatedBench.truth` returns.

    Attributes
    ----------
    command_id : int
        The command the bench held (``-1``: none yet).
    true_strehl, rms_nm : float
        Its true Strehl ratio and residual wavefront RMS (nm).
    at_ns : int
        ``time.monotonic_ns()`` when the bench's state was taken.
    """

    command_id: int
    true_strehl: float
    rms_nm: float
    at_ns: int


class OnSharedBench:
    """What a simulated driver (camera or actuator) shows of the bench it shares: the holder,
    the bench, and the pupil's angle, which it can turn while running. Needs ``self._sim``."""

    _sim: SimulatedBench

    @property
    def simulated_bench(self) -> SimulatedBench:
        """The shared bench holder (the camera's and the actuator's)."""
        return self._sim

    @property
    def bench(self) -> OpticalBench:
        return self._sim.bench

    @property
    def pupil_rotation_deg(self) -> float:
        """The shared bench's pupil angle; setting it turns the pupil while running
        (:meth:`SimulatedBench.set_pupil_rotation_deg`)."""
        return self._sim.pupil_rotation_deg

    @pupil_rotation_deg.setter
    def pupil_rotation_deg(self, value: float) -> None:
        self._sim.set_pupil_rotation_deg(value)


def _build_bench(setup: BenchSetup) -> OpticalBench:
    spec = setup.camera_spec
    if spec.sampling_px_per_lod != setup.ff_spec.sampling_px_per_lod:
        # bench.snr is defined on the F&F frame (the paper's S/N); frames the worker bins must
        # carry the same light, not the same S/N per native pixel.
        binned = OpticalBench.from_spec(setup.ff_spec).diffraction_limited_image().sum()
        native = OpticalBench.from_spec(spec).diffraction_limited_image().sum()
        spec = replace(spec, snr=spec.snr * float(binned / native))
    bench = OpticalBench.from_spec(spec)
    bench.detector.exposure_s = setup.exposure_s
    corrector = bench.corrector
    if (
        setup.grey_2pi is not None
        and isinstance(corrector, SlmCorrector)
        and corrector.levels != setup.grey_2pi
    ):
        # The simulated LCOS shows 2 pi at grey level grey_2pi, as the driver is calibrated.
        bench.corrector = SlmCorrector(
            corrector.n_px,
            corrector.ff_px,
            levels=setup.grey_2pi,
            flat_rad=corrector.flat_rad,
            registration=corrector.registration,
            lut_gain=corrector.lut_gain,
            phase_offset_rad=corrector.phase_offset_rad,
        )
    return bench
