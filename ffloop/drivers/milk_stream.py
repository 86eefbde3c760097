"""The ImageStreamIO 2.x stream file (CACAO / milk): its layout, a mapped stream, creating one.

A milk stream is a file ``<shm_dir>/<name>.im.shm`` in the layout of ImageStreamIO 2.x
(``ImageStruct.h`` and ``ImageStreamIO.c`` of milk-org/ImageStreamIO, structure versions
:data:`SUPPORTED_VERSIONS`), mapped by every process that uses it, 64-bit Linux only:

=======================  =========================================================
offset (each part padded  part
to 8 bytes)
=======================  =========================================================
0                        ``IMAGE_METADATA`` (:data:`METADATA`, 384 bytes): name, axes,
                         datatype, times, ``cnt0`` (frames written), ``write`` flag,
                         counts of semaphores, keywords and trace entries
384                      pixels, ``size[1]`` rows of ``size[0]`` (x fastest): ``[y, x]``
then                     keywords (128 bytes each), the semaphores (``sem_t``, 32
                         bytes each, process-shared, in the file), the log semaphore,
                         reader PIDs, writer PIDs, semaphore control and status words
                         (4 bytes each per semaphore), process traces (64 bytes each),
                         circular-buffer metadata and frames when there are some
=======================  =========================================================

A writer sets ``write = 1``, copies the pixels, sets the times, increments ``cnt0``, sets
``write = 0`` and posts every semaphore below its maximum (10), then the log semaphore. A
reader claims one semaphore (its PID in the reader PID slot) and waits on it, through libc's
``sem_clockwait`` (``ctypes``: ``ctypes`` releases the GIL while it waits).

:func:`create_stream` makes a new stream in the same layout (tests, simulators, a bench
without milk). The drivers that use streams are in :mod:`ffloop.drivers.milk`.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import functools
import math
import mmap
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from ffloop.drivers._validate import as_int
from ffloop.drivers.errors import DriverError

__all__ = [
    "DATATYPES",
    "METADATA",
    "SUPPORTED_VERSIONS",
    "MilkStream",
    "create_stream",
    "semaphores_available",
    "shm_directory",
    "stream_path",
]

SUPPORTED_VERSIONS = ("2.00", "2.01")
CREATED_VERSION = "2.01"
SEMAPHORE_MAXVAL = 10  # ImageStreamIO posts a semaphore only below this value
DEFAULT_SEMAPHORES = 10
DEFAULT_PROC_TRACES = 10

_TIMESPEC = np.dtype([("tv_sec", "<i8"), ("tv_nsec", "<i8")], align=True)
METADATA = np.dtype(
    [
        ("version", "S32"),
        ("name", "S80"),
        ("naxis", "u1"),
        ("size", "<u4", (3,)),
        ("nelement", "<u8"),
        ("datatype", "u1"),
        ("imagetype", "<u8"),
        ("creationtime", _TIMESPEC),
        ("lastaccesstime", _TIMESPEC),
        ("atime", _TIMESPEC),
        ("writetime", _TIMESPEC),
        ("creatorPID", "<i4"),
        ("ownerPID", "<i4"),
        ("shared", "u1"),
        ("inode", "<u8"),
        ("location", "i1"),
        ("status", "u1"),
        ("flag", "<u8"),
        ("logflag", "u1"),
        ("sem", "<u2"),
        ("NBproctrace", "<u2"),
        ("cnt0", "<u8"),
        ("cnt1", "<u8"),
        ("cnt2", "<u8"),
        ("write", "u1"),
        ("NBkw", "<u2"),
        ("CBsize", "<u4"),
        ("CBindex", "<u4"),
        ("CBcycle", "<u8"),
        ("imdatamemsize", "<u8"),
        ("cudaMemHandle", "V64"),
    ],
    align=True,  # the C compiler's natural alignment, as ImageStreamIO is built (not packed)
)
KEYWORD_BYTES = 128
SEM_T_BYTES = 32  # glibc, 64-bit
PROC_TRACE_BYTES = 64
CB_FRAME_MD_BYTES = 48
_CIRCULAR_BUFFER, _ZAXIS_TEMPORAL = 0x1, 0x20000

# ImageStreamIO datatype codes (ImageStruct.h) of the real types we read and write.
DATATYPES: dict[int, np.dtype] = {
    1: np.dtype("u1"),
    2: np.dtype("i1"),
    3: np.dtype("<u2"),
    4: np.dtype("<i2"),
    5: np.dtype("<u4"),
    6: np.dtype("<i4"),
    7: np.dtype("<u8"),
    8: np.dtype("<i8"),
    9: np.dtype("<f4"),
    10: np.dtype("<f8"),
    13: np.dtype("<f2"),
}
_CODES = {dtype: code for code, dtype in DATATYPES.items()}


def _up8(n: int) -> int:
    return (n + 7) // 8 * 8


def shm_directory(shm_dir: str | os.PathLike[str] | None = None) -> Path:
    """The stream directory: ``shm_dir`` when given, else ImageStreamIO's own choice:
    ``$MILK_SHM_DIR``, then ``/milk/shm``, then ``/tmp``, the first that exists."""
    if shm_dir is not None:
        return Path(shm_dir)
    for candidate in (os.environ.get("MILK_SHM_DIR"), "/milk/shm"):
        if candidate and Path(candidate).is_dir():
            return Path(candidate)
    return Path("/tmp")


def stream_path(name: str, shm_dir: str | os.PathLike[str] | None = None) -> Path:
    if not isinstance(name, str) or not name or "/" in name or len(name) >= 80:
        raise ValueError(f"stream name must be 1-79 characters without '/', got {name!r}")
    return shm_directory(shm_dir) / f"{name}.im.shm"


def _record(md: np.ndarray) -> np.void:
    """The record of a 0-d structured array (numpy's stubs type ``md[()]`` as an array)."""
    return cast(np.void, md[()])


def _offset(field: str) -> int:
    """Byte offset of ``field`` in the ``IMAGE_METADATA`` record."""
    fields = METADATA.fields
    assert fields is not None  # a structured dtype has them
    return int(fields[field][1])


def _layout(md: np.void) -> dict[str, int]:
    """Offsets of the parts of a stream file, and its total size (``"end"``)."""
    n_sem = int(md["sem"])
    offsets: dict[str, int] = {}
    at = _up8(METADATA.itemsize)
    parts = [
        ("data", int(md["imdatamemsize"]) if md["location"] == -1 else 0),
        ("keywords", KEYWORD_BYTES * int(md["NBkw"])),
        ("semaphores", SEM_T_BYTES * n_sem),
        ("semlog", SEM_T_BYTES),
        ("read_pids", 4 * n_sem),
        ("write_pids", 4 * n_sem),
        ("semctrl", 4 * n_sem),
        ("semstatus", 4 * n_sem),
        ("proctrace", PROC_TRACE_BYTES * int(md["NBproctrace"])),
    ]
    if int(md["imagetype"]) & 0xF000F == _CIRCULAR_BUFFER | _ZAXIS_TEMPORAL:
        depth = int(md["size"][2])
        parts += [("atimes", 16 * depth), ("writetimes", 16 * depth), ("counts", 8 * depth)]
    cb = int(md["CBsize"])
    parts += [("cb_md", CB_FRAME_MD_BYTES * cb), ("cb_data", int(md["imdatamemsize"]) * cb)]
    for name, size in parts:
        offsets[name] = at
        at += _up8(size)
    offsets["end"] = at
    return offsets


# ------------------------------------------------------------------ libc semaphores
class _Libc:
    """libc's semaphore calls on ``sem_t`` in the mapped file (``ctypes`` releases the GIL
    while a call waits). ``None`` from :func:`_libc` where they cannot be used."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        ptr, ts = ctypes.c_void_p, ctypes.POINTER(_Timespec)
        self.sem_init = lib.sem_init
        self.sem_init.argtypes = [ptr, ctypes.c_int, ctypes.c_uint]
        self.sem_post = lib.sem_post
        self.sem_post.argtypes = [ptr]
        self.sem_trywait = lib.sem_trywait
        self.sem_trywait.argtypes = [ptr]
        self.sem_getvalue = lib.sem_getvalue
        self.sem_getvalue.argtypes = [ptr, ctypes.POINTER(ctypes.c_int)]
        # sem_clockwait (glibc >= 2.30) waits against CLOCK_MONOTONIC; sem_timedwait's
        # CLOCK_REALTIME deadline would move with the wall clock.
        if hasattr(lib, "sem_clockwait"):
            self.clock = time.CLOCK_MONOTONIC
            wait = lib.sem_clockwait
            wait.argtypes = [ptr, ctypes.c_int, ts]
            self._wait: Callable[[int, Any], int] = lambda sem, deadline: wait(
                sem, self.clock, deadline
            )
        else:
            self.clock = time.CLOCK_REALTIME
            timed = lib.sem_timedwait
            timed.argtypes = [ptr, ts]
            self._wait = timed
        for fn in (self.sem_init, self.sem_post, self.sem_trywait, self.sem_getvalue):
            fn.restype = ctypes.c_int

    def wait_until(self, sem: int, deadline: _Timespec) -> bool:
        """Wait on ``sem`` until ``deadline`` (on ``self.clock``): True when it was posted."""
        while True:
            if self._wait(sem, ctypes.byref(deadline)) == 0:
                return True
            err = ctypes.get_errno()
            if err == errno.EINTR:  # a signal: wait again for the rest
                continue
            if err == errno.ETIMEDOUT:
                return False
            raise OSError(err, f"semaphore wait failed: {os.strerror(err)}")


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


@functools.cache
def _libc() -> _Libc | None:
    if not (sys.platform.startswith("linux") and ctypes.sizeof(ctypes.c_void_p) == 8):
        return None
    name = ctypes.util.find_library("c")
    try:
        return _Libc(ctypes.CDLL(name, use_errno=True)) if name else None
    except (OSError, AttributeError):  # no libc, or one without these calls
        return None


def semaphores_available() -> bool:
    """True where :class:`MilkStream` can wait on and post a stream's semaphores."""
    return _libc() is not None


# ------------------------------------------------------------------ the stream
class MilkStream:
    """One mapped milk stream: its metadata, pixels, counter and semaphores.

    Parameters
    ----------
    path : path-like
        The ``.im.shm`` file.

    Raises
    ------
    DriverError
        The file is missing, too small, of another structure version or layout, not in
        CPU memory, or of a datatype other than :data:`DATATYPES`.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        if sys.byteorder != "little" or ctypes.sizeof(ctypes.c_void_p) != 8:
            raise DriverError("milk streams are read on 64-bit little-endian hosts only")
        self.path = Path(path)
        try:
            fd = os.open(self.path, os.O_RDWR)
        except FileNotFoundError:
            raise DriverError(f"no milk stream at {self.path}") from None
        except OSError as exc:
            raise DriverError(f"cannot open milk stream {self.path}: {exc}") from exc
        try:
            stat = os.fstat(fd)
            if stat.st_size <= METADATA.itemsize:
                raise DriverError(f"{self.path} is too small for a milk stream")
            self.inode = stat.st_ino
            self._map = mmap.mmap(fd, stat.st_size, mmap.MAP_SHARED)
        finally:
            os.close(fd)
        try:
            self._bind(stat.st_size)
        except BaseException:
            self.close()
            raise

    def _bind(self, file_size: int) -> None:
        self._md = np.ndarray((), METADATA, buffer=self._map)
        md = _record(self._md)
        version = bytes(md["version"]).split(b"\0", 1)[0].decode("ascii", "replace")
        if version not in SUPPORTED_VERSIONS:
            raise DriverError(
                f"{self.path}: ImageStreamIO structure version {version!r}; this driver reads "
                f"{', '.join(SUPPORTED_VERSIONS)}"
            )
        if md["shared"] != 1 or md["location"] != -1:
            raise DriverError(f"{self.path}: not a shared stream in CPU memory")
        code = int(md["datatype"])
        if code not in DATATYPES:
            raise DriverError(
                f"{self.path}: datatype code {code} is not supported; supported: real types "
                f"{', '.join(str(DATATYPES[c]) for c in DATATYPES)}"
            )
        naxis, size = int(md["naxis"]), [int(s) for s in md["size"]]
        if not 1 <= naxis <= 3 or min(size[:naxis]) < 1:
            raise DriverError(f"{self.path}: invalid axes naxis={naxis} size={size}")
        self.dtype = DATATYPES[code]
        self.naxis = naxis
        self.shape = tuple(reversed(size[:naxis]))  # [z, y, x]: x is the fastest axis
        nelement = math.prod(size[:naxis])
        nbytes = nelement * self.dtype.itemsize
        if int(md["nelement"]) != nelement or int(md["imdatamemsize"]) != nbytes:
            raise DriverError(f"{self.path}: element count does not match the axes")
        self.layout = _layout(md)
        if self.layout["end"] != file_size:
            raise DriverError(
                f"{self.path}: file is {file_size} bytes, the layout needs {self.layout['end']} "
                "(another ImageStreamIO build or a damaged stream)"
            )
        self.name = bytes(md["name"]).split(b"\0", 1)[0].decode("utf-8", "replace")
        self.n_semaphores = int(md["sem"])
        self.data = np.ndarray(self.shape, self.dtype, buffer=self._map, offset=self.layout["data"])
        self._cnt0 = np.ndarray((), "<u8", buffer=self._map, offset=_offset("cnt0"))
        self._write = np.ndarray((), "u1", buffer=self._map, offset=_offset("write"))
        self.read_pids = np.ndarray(
            (self.n_semaphores,), "<i4", buffer=self._map, offset=self.layout["read_pids"]
        )
        self.write_pids = np.ndarray(
            (self.n_semaphores,), "<i4", buffer=self._map, offset=self.layout["write_pids"]
        )
        self._anchor = ctypes.c_char.from_buffer(self._map)  # the mapping's address
        self._base = ctypes.addressof(self._anchor)
        self._libc = _libc()
        self._value = ctypes.c_int()
        self._deadline = _Timespec()

    # ------------------------------------------------------------------ state
    @property
    def cnt0(self) -> int:
        """Frames written since the stream was created."""
        return int(self._cnt0)

    @property
    def writing(self) -> bool:
        return bool(self._write)

    @property
    def metadata(self) -> np.void:
        """A copy of the ``IMAGE_METADATA`` record."""
        return _record(self._md).copy()

    def replaced(self) -> bool:
        """True when the file at ``path`` is no longer the one mapped (a writer re-created it)."""
        try:
            return os.stat(self.path).st_ino != self.inode
        except FileNotFoundError:
            return True

    def close(self) -> None:
        """Unmap the stream. Calling it again does nothing."""
        for view in ("data", "_md", "_cnt0", "_write", "read_pids", "write_pids", "_anchor"):
            self.__dict__.pop(view, None)  # the mapping closes only without exports
        if not self._map.closed:
            # A caller still holding a view of the pixels keeps the map (BufferError).
            with contextlib.suppress(BufferError):
                self._map.close()

    # ------------------------------------------------------------------ pixels
    def read_into(self, out: np.ndarray) -> int | None:
        """Copy the pixels into ``out``; their ``cnt0``, or ``None`` when a write raced the
        copy (try again)."""
        before = int(self._cnt0)
        if self._write:
            return None
        np.copyto(out, self.data, casting="no")
        if self._write or int(self._cnt0) != before:
            return None
        return before

    def write(self, values: np.ndarray) -> None:
        """Write ``values`` (the stream's shape and dtype) as ImageStreamIO does, then post
        every semaphore below its maximum and the log semaphore.

        Raises DriverError before writing when the stream has semaphores that cannot be
        posted here (its readers would never wake)."""
        libc = self._libc
        if libc is None and self.n_semaphores:
            raise DriverError(
                f"{self.path}: its semaphores cannot be posted here (no libc semaphores)"
            )
        md = self._md
        md["write"] = 1
        np.copyto(self.data, values, casting="no")
        now = time.clock_gettime_ns(time.CLOCK_REALTIME)
        md["writetime"] = (now // 1_000_000_000, now % 1_000_000_000)
        md["atime"] = md["writetime"]
        md["cnt0"] += 1
        md["write"] = 0
        if libc is not None:
            pid = os.getpid()
            for index in range(self.n_semaphores):
                if self._post(libc, self._semaphore(index)):
                    self.write_pids[index] = pid
            self._post(libc, self._base + self.layout["semlog"])

    # ------------------------------------------------------------------ semaphores
    def _semaphore(self, index: int) -> int:
        if not 0 <= index < self.n_semaphores:
            raise DriverError(f"{self.path}: no semaphore {index} (it has {self.n_semaphores})")
        return self._base + self.layout["semaphores"] + SEM_T_BYTES * index

    def _post(self, libc: _Libc, sem: int) -> bool:
        libc.sem_getvalue(sem, ctypes.byref(self._value))
        if self._value.value >= SEMAPHORE_MAXVAL:
            return False
        if libc.sem_post(sem) != 0:
            raise OSError(ctypes.get_errno(), "sem_post failed")
        return True

    def claim_semaphore(self, preferred: int | None = None) -> int:
        """Take a semaphore to wait on, as ``ImageStreamIO_getsemwaitindex``: one this process
        holds, else ``preferred`` when free, else the first free one (no reader PID, or a
        PID that is gone). Raises DriverError when all are taken."""
        pid = os.getpid()
        pids = [int(p) for p in self.read_pids]
        if pid in pids:
            return pids.index(pid)
        order = ([preferred] if preferred is not None else []) + list(range(len(pids)))
        for index in order:
            self._semaphore(index)  # checks the index
            if not _alive(pids[index]):
                self.read_pids[index] = pid
                return index
        raise DriverError(f"{self.path}: all {len(pids)} semaphores have live readers")

    def release_semaphore(self, index: int) -> None:
        if self.read_pids[index] == os.getpid():
            self.read_pids[index] = -1  # as a new stream's

    def _require_libc(self) -> _Libc:
        if self._libc is None:
            raise DriverError("waiting on milk semaphores needs Linux libc semaphores")
        return self._libc

    def flush(self, index: int) -> None:
        """Take back the posts already counted on semaphore ``index``."""
        libc, sem = self._require_libc(), self._semaphore(index)
        while libc.sem_trywait(sem) == 0:
            continue  # each successful trywait takes one post back

    def wait(self, index: int, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a post on semaphore ``index``: True when posted."""
        libc = self._require_libc()
        deadline_ns = time.clock_gettime_ns(libc.clock) + max(0, round(timeout_s * 1e9))
        self._deadline.tv_sec, self._deadline.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        return libc.wait_until(self._semaphore(index), self._deadline)


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def create_stream(
    name: str,
    shape: Sequence[int],
    dtype: Any,
    shm_dir: str | os.PathLike[str] | None = None,
    *,
    n_semaphores: int = DEFAULT_SEMAPHORES,
    n_keywords: int = 0,
) -> MilkStream:
    """Create (or replace) a stream ``name`` of ``shape`` ``[y, x]`` (or ``[x]``) and dtype.

    As ``ImageStreamIO_createIm``: zero pixels, ``cnt0 = 0``, semaphores initialised to 0,
    reader and writer PIDs -1; the file is written under a temporary name and renamed, its
    version last, so a reader never maps half a stream.
    """
    dt = np.dtype(dtype).newbyteorder("<")
    if dt not in _CODES:
        raise ValueError(f"dtype {dtype!r} is not a milk datatype ({', '.join(map(str, _CODES))})")
    dims = [as_int("shape", n, minimum=1) for n in shape]
    if not 1 <= len(dims) <= 2:
        raise ValueError(f"shape must be [y, x] or [x], got {shape!r}")
    libc = _libc()
    if n_semaphores and libc is None:
        raise DriverError("semaphores need libc's sem_init here: use n_semaphores=0")
    path = stream_path(name, shm_dir)
    md = np.zeros((), METADATA)
    md["name"] = name.encode()
    md["naxis"] = len(dims)
    md["size"][: len(dims)] = dims[::-1]
    md["nelement"] = math.prod(dims)
    md["datatype"] = _CODES[dt]
    md["imagetype"] = 0x2  # MATH_DATA, what ImageStreamIO_createIm gives
    md["shared"] = 1
    md["location"] = -1
    md["sem"] = n_semaphores
    md["NBkw"] = n_keywords
    md["NBproctrace"] = DEFAULT_PROC_TRACES
    md["imdatamemsize"] = md["nelement"] * dt.itemsize
    md["creatorPID"] = os.getpid()
    now = time.clock_gettime_ns(time.CLOCK_REALTIME)
    md["creationtime"] = md["lastaccesstime"] = (now // 1_000_000_000, now % 1_000_000_000)
    layout = _layout(_record(md))
    tmp = path.with_name(f"{name}_tmpcreate.im.shm")
    with open(tmp, "wb") as f:
        f.truncate(layout["end"])
    os.chmod(tmp, 0o666)
    md["inode"] = os.stat(tmp).st_ino
    fd = os.open(tmp, os.O_RDWR)
    try:
        with mmap.mmap(fd, layout["end"], mmap.MAP_SHARED) as m:
            m[: METADATA.itemsize] = md.tobytes()
            for part in ("read_pids", "write_pids"):
                pids = np.ndarray((n_semaphores,), "<i4", buffer=m, offset=layout[part])
                pids[:] = -1
                del pids
            if libc is not None:
                anchor = ctypes.c_char.from_buffer(m)
                base = ctypes.addressof(anchor)
                for k in range(n_semaphores):
                    libc.sem_init(base + layout["semaphores"] + SEM_T_BYTES * k, 1, 0)
                libc.sem_init(base + layout["semlog"], 1, 0)
                del anchor
            m[:32] = CREATED_VERSION.encode().ljust(32, b"\0")
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return MilkStream(path)
