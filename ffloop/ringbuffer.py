"""Preallocated frame ring shared by one producer thread and one consumer thread.

The producer (a camera driver) fills slots in place::

    with ring.write_slot() as slot:
        camera.read_into(slot.data)
        slot.set_meta(frame_number=n, timestamp_ns=t, exposure_s=0.001)

and the consumer (the worker) reads views::

    slot = ring.get(timeout_s=1.0)      # valid until the next get()/release()
    use(slot.data, slot.frame_number)

Nothing is allocated per frame: the pixel storage, the metadata arrays and the slot objects are
all made once. On overflow the ring applies its explicit ``policy`` and counts every lost frame.

One module, kept whole at about 600 lines: the slots read the ring's own metadata arrays and
the write context drives its reserve and commit, so split apart they would reach into another
module's private state.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from types import TracebackType
from typing import Any

import numpy as np

__all__ = [
    "FrameSlot",
    "OverflowPolicy",
    "RingBuffer",
    "RingClosed",
    "RingFull",
    "StackInfo",
    "WritableSlot",
]

_NO_SLOT = -1


class OverflowPolicy(StrEnum):
    """What to do when a frame is committed while ``capacity`` frames are unread.

    ``drop_oldest``
        Discard the oldest unread frame to make room (freshest data wins; the usual choice
        for a control loop).
    ``drop_newest``
        Discard the frame just written (keep what is queued).
    ``reject``
        Refuse to hand out a slot: ``write_slot()`` raises ``RingFull`` before the producer
        fills anything, so it can apply back-pressure.

    Every discarded frame is counted in ``dropped``; every refusal in ``rejected``.
    """

    DROP_OLDEST = "drop_oldest"
    DROP_NEWEST = "drop_newest"
    REJECT = "reject"


class RingClosed(Exception):
    """The ring was closed: no more writes, and reads once it is empty."""


class RingFull(Exception):
    """Raised by ``write_slot()`` under the ``reject`` policy when the ring is full."""


class FrameSlot:
    """Read-only view of one slot as seen by the consumer.

    Attributes
    ----------
    index : int
        Physical slot number in the storage.
    data : numpy.ndarray
        Read-only view of the frame, shape ``frame_shape``.
    """

    __slots__ = ("_ring", "data", "index")

    def __init__(self, ring: RingBuffer, index: int, data: np.ndarray) -> None:
        self._ring = ring
        self.index = index
        self.data = data

    @property
    def frame_number(self) -> int:
        """Camera frame counter."""
        return int(self._ring._frame_number[self.index])

    @property
    def timestamp_ns(self) -> int:
        """Acquisition time, nanoseconds (clock chosen by the producer)."""
        return int(self._ring._timestamp_ns[self.index])

    @property
    def exposure_s(self) -> float:
        """Exposure time, seconds."""
        return float(self._ring._exposure_s[self.index])

    @property
    def saturated(self) -> bool:
        """Whether any pixel reached the detector's full scale."""
        return bool(self._ring._saturated[self.index])

    @property
    def command_id(self) -> int:
        """Id of the correction that was applied while the frame was exposed (-1: none)."""
        return int(self._ring._command_id[self.index])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(index={self.index}, frame_number={self.frame_number}, "
            f"timestamp_ns={self.timestamp_ns}, exposure_s={self.exposure_s}, "
            f"saturated={self.saturated}, command_id={self.command_id})"
        )


class WritableSlot(FrameSlot):
    """The slot handed to the producer by ``write_slot()``: writeable data and metadata.

    Metadata is reset to ``frame_number=-1, timestamp_ns=0, exposure_s=nan,
    saturated=False, command_id=-1`` when the slot is handed out, so nothing stale leaks
    from an earlier frame.
    """

    __slots__ = ()

    def set_meta(
        self,
        frame_number: int,
        timestamp_ns: int,
        exposure_s: float,
        saturated: bool = False,
        command_id: int = -1,
    ) -> None:
        """Set all metadata fields at once.

        Raises
        ------
        ValueError
            If an integer does not fit the ring's 64-bit fields; the slot's metadata is then
            left as handed out, and leaving the ``write_slot`` block by this error returns the
            slot unused.
        """
        ring, i = self._ring, self.index
        try:
            ring._frame_number[i] = frame_number
            ring._timestamp_ns[i] = timestamp_ns
            ring._command_id[i] = command_id
        except OverflowError:
            ring._frame_number[i], ring._timestamp_ns[i], ring._command_id[i] = -1, 0, -1
            raise ValueError(
                f"frame_number {frame_number}, timestamp_ns {timestamp_ns} or command_id "
                f"{command_id} is not a 64-bit integer"
            ) from None
        ring._exposure_s[i] = exposure_s
        ring._saturated[i] = saturated

    @property
    def frame_number(self) -> int:
        """Camera frame counter."""
        return int(self._ring._frame_number[self.index])

    @frame_number.setter
    def frame_number(self, value: int) -> None:
        self._ring._frame_number[self.index] = value

    @property
    def timestamp_ns(self) -> int:
        """Acquisition time, nanoseconds."""
        return int(self._ring._timestamp_ns[self.index])

    @timestamp_ns.setter
    def timestamp_ns(self, value: int) -> None:
        self._ring._timestamp_ns[self.index] = value

    @property
    def exposure_s(self) -> float:
        """Exposure time, seconds."""
        return float(self._ring._exposure_s[self.index])

    @exposure_s.setter
    def exposure_s(self, value: float) -> None:
        self._ring._exposure_s[self.index] = value

    @property
    def saturated(self) -> bool:
        """Whether any pixel reached the detector's full scale."""
        return bool(self._ring._saturated[self.index])

    @saturated.setter
    def saturated(self, value: bool) -> None:
        self._ring._saturated[self.index] = value

    @property
    def command_id(self) -> int:
        """Id of the correction applied during the exposure (-1: none)."""
        return int(self._ring._command_id[self.index])

    @command_id.setter
    def command_id(self, value: int) -> None:
        self._ring._command_id[self.index] = value


@dataclass(frozen=True, slots=True)
class StackInfo:
    """Summary of the frames summed by ``RingBuffer.stack``.

    Attributes
    ----------
    n : int
        Frames summed.
    first_frame_number, last_frame_number : int
        Frame numbers of the first and last frame summed.
    first_timestamp_ns, last_timestamp_ns : int
        Their timestamps.
    exposure_s : float
        Total exposure (sum over frames).
    saturated : bool
        Whether any frame was saturated.
    command_id : int
        Command id of the last frame.
    mixed_commands : bool
        Whether the frames were taken under different command ids.
    missing : int
        Frame numbers skipped between first and last (frames dropped upstream or by the
        ring), ``last - first + 1 - n``.
    """

    n: int
    first_frame_number: int
    last_frame_number: int
    first_timestamp_ns: int
    last_timestamp_ns: int
    exposure_s: float
    saturated: bool
    command_id: int
    mixed_commands: bool
    missing: int


class _WriteContext:
    # One reusable instance per ring: a single producer never needs two at once.
    __slots__ = ("_ring",)

    def __init__(self, ring: RingBuffer) -> None:
        self._ring = ring

    def __enter__(self) -> WritableSlot:
        return self._ring._reserve()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._ring._commit(exc_type is None)


class RingBuffer:
    """Bounded queue of frames stored in one preallocated array.

    Parameters
    ----------
    capacity : int
        Committed-but-unread frames the ring holds before the overflow policy applies.
    frame_shape : sequence of int
        Shape of one frame.
    dtype : numpy dtype-like
        Pixel type.
    policy : OverflowPolicy or str
        ``"drop_oldest"``, ``"drop_newest"`` or ``"reject"``.

    Notes
    -----
    The storage holds ``capacity + 2`` slots: ``capacity`` queued frames, the one the producer
    is filling and the one the consumer holds, so that both work in place and neither can
    overwrite the other's slot.

    One producer thread calls ``write_slot``; one consumer thread calls ``get``, ``release``,
    ``wait_for``, ``stack`` and ``flush``. ``close`` and the counters are safe from any thread.
    The counters satisfy ``written == read + dropped + flushed + len(ring)``.
    """

    def __init__(
        self,
        capacity: int,
        frame_shape: Sequence[int],
        dtype: Any,
        policy: OverflowPolicy | str = OverflowPolicy.DROP_OLDEST,
    ) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
        try:
            self.policy = OverflowPolicy(policy)
        except ValueError:
            allowed = ", ".join(p.value for p in OverflowPolicy)
            raise ValueError(f"policy must be one of {allowed}, got {policy!r}") from None
        self.capacity = capacity
        self.frame_shape = tuple(int(n) for n in frame_shape)
        self.dtype = np.dtype(dtype)
        n_slots = capacity + 2

        self._data = np.empty((n_slots, *self.frame_shape), dtype=self.dtype)
        # Touch every page now so the first frames do not pay for page faults.
        self._data.fill(0)
        self._frame_number = np.full(n_slots, -1, dtype=np.int64)
        self._timestamp_ns = np.zeros(n_slots, dtype=np.int64)
        self._exposure_s = np.full(n_slots, np.nan, dtype=np.float64)
        self._saturated = np.zeros(n_slots, dtype=np.bool_)
        self._command_id = np.full(n_slots, -1, dtype=np.int64)

        self._writers = [WritableSlot(self, i, self._data[i]) for i in range(n_slots)]
        readers = []
        for i in range(n_slots):
            view = self._data[i].view()
            view.flags.writeable = False
            readers.append(FrameSlot(self, i, view))
        self._readers = readers

        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._free = list(range(n_slots - 1, -1, -1))
        self._queue: deque[int] = deque()
        self._writing = _NO_SLOT
        self._held = _NO_SLOT
        self._closed = False
        self._write_context = _WriteContext(self)

        self._written = 0
        self._read = 0
        self._dropped = 0
        self._rejected = 0
        self._aborted = 0
        self._flushed = 0

    # -- producer ---------------------------------------------------------------------------

    def write_slot(self) -> _WriteContext:
        """Context manager handing the producer a slot to fill in place.

        The slot is committed when the block exits normally and returned unused if it raises
        (counted in ``aborted``).

        Raises
        ------
        RingFull
            On entry, under the ``reject`` policy, when ``capacity`` frames are unread.
        RingClosed
            On entry, if the ring is closed.
        """
        return self._write_context

    def _reserve(self) -> WritableSlot:
        with self._lock:
            if self._closed:
                raise RingClosed("ring is closed")
            if self._writing != _NO_SLOT:
                raise RuntimeError("write_slot() is already in use: one producer, one slot")
            if self.policy is OverflowPolicy.REJECT and len(self._queue) >= self.capacity:
                self._rejected += 1
                raise RingFull(f"ring is full ({self.capacity} unread frames)")
            # Free is never empty here: capacity + 2 slots, at most capacity queued, one held.
            index = self._free.pop()
            self._writing = index
        self._frame_number[index] = -1
        self._timestamp_ns[index] = 0
        self._exposure_s[index] = np.nan
        self._saturated[index] = False
        self._command_id[index] = -1
        return self._writers[index]

    def _commit(self, ok: bool) -> None:
        with self._lock:
            index = self._writing
            self._writing = _NO_SLOT
            if not ok:
                self._free.append(index)
                self._aborted += 1
                return
            self._written += 1
            if len(self._queue) >= self.capacity:
                self._dropped += 1
                if self.policy is OverflowPolicy.DROP_OLDEST:
                    self._free.append(self._queue.popleft())
                else:
                    # drop_newest; reject never gets here because _reserve refused the slot.
                    self._free.append(index)
                    return
            self._queue.append(index)
            self._changed.notify_all()

    # -- consumer ---------------------------------------------------------------------------

    def get(self, timeout_s: float | None = None) -> FrameSlot:
        """Take the oldest unread frame.

        The returned slot stays valid until the next ``get``, ``stack`` or ``release``; the
        previously held slot is released first.

        Parameters
        ----------
        timeout_s : float, optional
            Wait at most this long; ``None`` waits until a frame arrives or the ring closes.

        Raises
        ------
        TimeoutError
            If no frame arrived in time.
        RingClosed
            If the ring is closed and empty.
        """
        with self._lock:
            self._release_locked()
            if not self._changed.wait_for(self._readable, timeout_s):
                raise TimeoutError(f"no frame within {timeout_s} s")
            if not self._queue:
                raise RingClosed("ring is closed and empty")
            index = self._queue.popleft()
            self._held = index
            self._read += 1
        return self._readers[index]

    def release(self) -> None:
        """Give back the slot returned by the last ``get`` (its view becomes invalid)."""
        with self._lock:
            self._release_locked()

    def wait_for(self, n: int, timeout_s: float | None = None) -> int:
        """Block until at least ``n`` unread frames are queued.

        Returns
        -------
        int
            Unread frames queued (>= n).

        Raises
        ------
        ValueError
            If ``n`` exceeds ``capacity`` (it could never be satisfied).
        TimeoutError
            If fewer than ``n`` frames arrived in time.
        RingClosed
            If the ring closed before ``n`` frames were queued.
        """
        if not 1 <= n <= self.capacity:
            raise ValueError(f"n must be in [1, capacity={self.capacity}], got {n}")
        with self._lock:
            if not self._changed.wait_for(lambda: len(self._queue) >= n or self._closed, timeout_s):
                raise TimeoutError(f"{len(self._queue)} of {n} frames within {timeout_s} s")
            available = len(self._queue)
            if available < n:
                raise RingClosed(f"ring closed with {available} of {n} frames")
            return available

    def stack(self, n: int, out: np.ndarray, timeout_s: float | None = None) -> StackInfo:
        """Sum the next ``n`` frames into ``out``.

        Frames are added as they arrive, so the sum is ready as soon as the last frame is.

        Parameters
        ----------
        n : int
            Frames to sum, >= 1.
        out : numpy.ndarray
            Destination of shape ``frame_shape``, overwritten. Its dtype must hold the sum of
            ``n`` frames without overflow (e.g. ``float64``, or ``uint32`` for ``uint16``
            frames).
        timeout_s : float, optional
            Deadline for all ``n`` frames together.

        Returns
        -------
        StackInfo

        Raises
        ------
        TimeoutError, RingClosed
            If the frames do not all arrive; ``out`` then holds a partial sum and the frames
            taken are counted as read.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        self._check_stack_out(n, out)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s

        slot = self.get(timeout_s)
        np.copyto(out, slot.data, casting="safe")
        first_frame, first_ts = slot.frame_number, slot.timestamp_ns
        exposure_s = slot.exposure_s
        saturated = slot.saturated
        command_id = slot.command_id
        mixed = False
        for taken in range(1, n):
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                slot = self.get(remaining)
            except TimeoutError:
                message = f"stack got {taken} of {n} frames within {timeout_s} s"
                raise TimeoutError(message) from None
            np.add(out, slot.data, out=out, casting="safe")
            exposure_s += slot.exposure_s
            saturated = saturated or slot.saturated
            mixed = mixed or slot.command_id != command_id
            command_id = slot.command_id
        last_frame = slot.frame_number
        return StackInfo(
            n=n,
            first_frame_number=first_frame,
            last_frame_number=last_frame,
            first_timestamp_ns=first_ts,
            last_timestamp_ns=slot.timestamp_ns,
            exposure_s=exposure_s,
            saturated=saturated,
            command_id=command_id,
            mixed_commands=mixed,
            missing=last_frame - first_frame + 1 - n,
        )

    def flush(self) -> int:
        """Discard every unread frame (e.g. frames exposed before a new correction).

        Returns
        -------
        int
            Frames discarded, also added to ``flushed``.
        """
        with self._lock:
            count = len(self._queue)
            self._free.extend(self._queue)
            self._queue.clear()
            self._flushed += count
            return count

    # -- any thread -------------------------------------------------------------------------

    def close(self) -> None:
        """Refuse further writes and wake a waiting consumer; queued frames can still be read."""
        with self._lock:
            self._closed = True
            self._changed.notify_all()

    @property
    def closed(self) -> bool:
        """Whether ``close`` was called."""
        return self._closed

    def __len__(self) -> int:
        """Unread frames queued."""
        return len(self._queue)

    @property
    def written(self) -> int:
        """Frames committed by the producer (including those later dropped)."""
        return self._written

    @property
    def read(self) -> int:
        """Frames handed to the consumer."""
        return self._read

    @property
    def dropped(self) -> int:
        """Frames discarded by the overflow policy."""
        return self._dropped

    @property
    def counters(self) -> dict[str, int]:
        """Consistent snapshot of all counters and the queue length."""
        with self._lock:
            return {
                "written": self._written,
                "read": self._read,
                "dropped": self._dropped,
                "rejected": self._rejected,
                "aborted": self._aborted,
                "flushed": self._flushed,
                "available": len(self._queue),
            }

    # -- internals --------------------------------------------------------------------------

    def _readable(self) -> bool:
        return bool(self._queue) or self._closed

    def _release_locked(self) -> None:
        if self._held != _NO_SLOT:
            self._free.append(self._held)
            self._held = _NO_SLOT

    def _check_stack_out(self, n: int, out: np.ndarray) -> None:
        if not isinstance(out, np.ndarray) or out.shape != self.frame_shape:
            shape = getattr(out, "shape", None)
            raise ValueError(f"out must be an array of shape {self.frame_shape}, got {shape}")
        if not np.can_cast(self.dtype, out.dtype, "safe"):
            raise ValueError(f"cannot sum {self.dtype} frames into {out.dtype} safely")
        if np.issubdtype(out.dtype, np.integer) and np.issubdtype(self.dtype, np.integer):
            frame_info, out_info = np.iinfo(self.dtype), np.iinfo(out.dtype)
            if n * frame_info.max > out_info.max or n * frame_info.min < out_info.min:
                raise ValueError(f"the sum of {n} {self.dtype} frames can overflow {out.dtype}")
