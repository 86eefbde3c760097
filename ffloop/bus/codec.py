"""The wire format: one message to its frames and back, every part checked.

A message is ``[topic, header, buffer_0, ...]``: a dotted ASCII topic, a msgpack header with
``v``, ``kind``, ``arrays`` and the fields of its kind (:data:`HEADER_FIELDS`), and one raw
C-ordered buffer per array. Nothing received is evaluated or unpickled: dtypes come from a
fixed allow-list, header values are plain msgpack types. No sockets here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np
import zmq

from ffloop.bus.schema import (
    _TOPIC_RE,
    ALLOWED_DTYPES,
    HEADER_FIELDS,
    INT_MAX,
    INT_MIN,
    MAX_ARRAYS,
    MAX_HEADER_BYTES,
    MAX_NDIM,
    MAX_TOPIC_BYTES,
    PROTOCOL_VERSION,
    MalformedMessage,
    Message,
    _check_topic,
)

__all__ = ["FrameEncoder", "decode", "encode", "int64_problem", "unique_map"]


_DTYPES: dict[str, np.dtype] = {name: np.dtype(name) for name in ALLOWED_DTYPES}
_RESERVED_KEYS = ("v", "kind", "arrays")
_TAG_TYPES: Mapping[str, tuple[type, ...]] = {
    "int": (int,),  # exact types: a bool is not an int here
    "float": (int, float),
    "bool": (bool,),
    "str": (str,),
    "map": (dict,),
}
# HEADER_FIELDS as (name, accepted exact types) pairs, the form a received header is checked in
_FIELD_TYPES: Mapping[str, tuple[tuple[str, tuple[type, ...]], ...]] = {
    kind: tuple((name, _TAG_TYPES[tag]) for name, tag in fields.items())
    for kind, fields in HEADER_FIELDS.items()
}
_MISSING = object()


def encode(
    topic: str | bytes, header: Mapping[str, Any], *arrays: np.ndarray
) -> list[bytes | memoryview]:
    """Build the frames of one message without copying array data.

    Parameters
    ----------
    topic : str or bytes
        Dotted ASCII topic.
    header : mapping
        Must contain ``kind`` and the fields that kind requires (see ``HEADER_FIELDS``).
        ``v`` and ``arrays`` are filled in; a ``v`` other than ``PROTOCOL_VERSION`` is refused.
        Numpy scalars are converted to Python scalars.
    *arrays : numpy.ndarray
        C-contiguous arrays with a dtype in ``ALLOWED_DTYPES``. They are sent as memoryviews of
        their own memory: do not modify them until ZeroMQ has sent them (see ``send``).

    Returns
    -------
    list
        ``[topic_bytes, header_bytes, memoryview, ...]``.

    Raises
    ------
    ValueError, TypeError
        If the topic, header or an array cannot be sent as-is.
    """
    if isinstance(topic, (bytes, bytearray)):
        topic = bytes(topic).decode("ascii", errors="replace")
    _check_topic(topic)
    topic_bytes = topic.encode("ascii")
    if not isinstance(header, Mapping):
        raise TypeError(f"header must be a mapping, got {type(header).__name__}")
    if len(arrays) > MAX_ARRAYS:
        raise ValueError(f"at most {MAX_ARRAYS} arrays per message, got {len(arrays)}")
    # Plain values first, so that np.int64 counters pass the kind's type checks.
    full_header = {k: v.item() if isinstance(v, np.generic) else v for k, v in header.items()}
    version = full_header.get("v", PROTOCOL_VERSION)
    if version != PROTOCOL_VERSION:
        raise ValueError(f"header v={version!r} but this is protocol version {PROTOCOL_VERSION}")
    problem = _kind_problem(full_header.get("kind"), full_header)
    if problem is not None:
        raise ValueError(problem[1])

    descriptors = []
    buffers: list[bytes | memoryview] = []
    for i, array in enumerate(arrays):
        if not isinstance(array, np.ndarray):
            raise TypeError(f"array {i} must be a numpy.ndarray, got {type(array).__name__}")
        if array.dtype.str not in ALLOWED_DTYPES:
            raise ValueError(
                f"array {i} has dtype {array.dtype.str!r}, not in the allowed set "
                f"{sorted(ALLOWED_DTYPES)}"
            )
        if array.ndim > MAX_NDIM:
            raise ValueError(f"array {i} has {array.ndim} dimensions, at most {MAX_NDIM}")
        if not array.flags.c_contiguous:
            # Refuse rather than copy behind the caller's back on the hot path.
            raise ValueError(f"array {i} is not C-contiguous; pass np.ascontiguousarray(a)")
        descriptors.append({"dtype": array.dtype.str, "shape": list(array.shape)})
        buffers.append(array.reshape(-1).view(np.uint8).data)

    full_header["v"] = PROTOCOL_VERSION
    full_header["arrays"] = descriptors
    try:
        header_bytes = msgpack.packb(full_header, use_bin_type=True, default=_plain)
    except (TypeError, ValueError, OverflowError) as exc:
        raise TypeError(f"header is not msgpack-serialisable: {exc}") from exc
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise ValueError(f"header is {len(header_bytes)} bytes, at most {MAX_HEADER_BYTES}")
    return [topic_bytes, header_bytes, *buffers]


class FrameEncoder:
    """:func:`encode` for one topic, one kind and one array layout, checked once.

    The per-frame path of a producer of trusted data (the camera node): the topic, the kind and
    the array layout are checked at construction and the header of the first call is checked
    in full by :func:`encode`; later calls only pack the header, whose values the caller builds
    from the same sources with the same types. An array of another layout (a new ROI) goes
    through :func:`encode` again, fully checked. The frames are those :func:`encode` returns.

    Parameters
    ----------
    topic : str
        Dotted ASCII topic.
    kind : str
        The header kind (``KIND_FRAME``).
    like : numpy.ndarray
        An array of the layout to be sent.
    """

    def __init__(self, topic: str, kind: str, like: np.ndarray) -> None:
        _check_topic(topic)
        if kind not in HEADER_FIELDS:
            raise ValueError(f"unknown kind {kind!r}")
        if like.dtype.str not in ALLOWED_DTYPES or like.ndim > MAX_NDIM:
            raise ValueError(f"cannot send arrays of dtype {like.dtype.str} and ndim {like.ndim}")
        self.topic = topic
        self.kind = kind
        self._topic_bytes = topic.encode("ascii")
        self._dtype, self._shape = like.dtype, like.shape
        self._descriptors = [{"dtype": like.dtype.str, "shape": list(like.shape)}]
        self._packer = msgpack.Packer(use_bin_type=True, default=_plain)
        self._checked = False

    def __call__(self, header: dict[str, Any], array: np.ndarray) -> list[bytes | memoryview]:
        """The frames of one message; ``header`` (a fresh dict, without ``v`` and ``arrays``)
        is completed in place."""
        if (
            not self._checked
            or array.dtype != self._dtype
            or array.shape != self._shape
            or not array.flags.c_contiguous
            or header.get("kind") != self.kind
        ):
            frames = encode(self.topic, header, array)
            self._checked = array.dtype == self._dtype and array.shape == self._shape
            return frames
        header["v"] = PROTOCOL_VERSION
        header["arrays"] = self._descriptors
        return [self._topic_bytes, self._packer.pack(header), array.reshape(-1).view(np.uint8).data]


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def decode(frames: Sequence[Any]) -> Message:
    """Validate and decode the frames of one message.

    Parameters
    ----------
    frames : sequence of bytes, memoryview or zmq.Frame
        As returned by ``recv_multipart`` (with ``copy`` true or false).

    Returns
    -------
    Message
        Arrays are read-only views over the frames' buffers.

    Raises
    ------
    MalformedMessage
        For any violation of the wire format; ``reason`` says which.
    """
    n_parts = len(frames)
    if n_parts < 2:
        raise MalformedMessage("parts", f"expected topic and header parts, got {n_parts} part(s)")
    if n_parts > 2 + MAX_ARRAYS:
        raise MalformedMessage(
            "parts", f"too many parts: {n_parts}, at most {2 + MAX_ARRAYS} (topic, header, arrays)"
        )
    topic = _decode_topic(_buffer(frames[0]))
    header = _decode_header(_buffer(frames[1]))

    descriptors = header.get("arrays")
    if not isinstance(descriptors, list):
        raise MalformedMessage("header", "header 'arrays' must be a list of {dtype, shape}")
    if len(descriptors) != n_parts - 2:
        kind = "too many" if n_parts - 2 > len(descriptors) else "missing"
        raise MalformedMessage(
            "parts",
            f"{kind} parts: header describes {len(descriptors)} array(s), "
            f"message carries {n_parts - 2} buffer part(s)",
        )
    arrays = tuple(
        _decode_array(i, descriptor, _buffer(frame))
        for i, (descriptor, frame) in enumerate(zip(descriptors, frames[2:], strict=True))
    )
    return Message(topic, header, arrays)


def _buffer(frame: Any) -> memoryview:
    if isinstance(frame, zmq.Frame):
        view = frame.buffer
    else:
        try:
            view = memoryview(frame)
        except TypeError as exc:
            raise MalformedMessage(
                "parts", f"part is not a buffer: {type(frame).__name__}"
            ) from exc
    if view.ndim != 1 or view.format != "B":
        try:
            view = view.cast("B")
        except TypeError as exc:
            raise MalformedMessage("parts", "part is not a contiguous byte buffer") from exc
    return view


# Topics already validated: a node hears a handful, and a dict lookup is cheaper than the
# regular expression on every message (docs/performance.md, figures moved from the code).
_KNOWN_TOPICS: dict[bytes, str] = {}
_MAX_KNOWN_TOPICS = 1024


def _decode_topic(buf: memoryview) -> str:
    if buf.nbytes > MAX_TOPIC_BYTES:  # before any copy of it
        raise MalformedMessage("topic", f"topic is {buf.nbytes} bytes, at most {MAX_TOPIC_BYTES}")
    raw = bytes(buf)
    known = _KNOWN_TOPICS.get(raw)
    if known is not None:
        return known
    try:
        topic = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MalformedMessage("topic", "topic is not ASCII") from exc
    if not _TOPIC_RE.fullmatch(topic):
        raise MalformedMessage("topic", f"topic {topic!r} is not a dotted name")
    if len(_KNOWN_TOPICS) < _MAX_KNOWN_TOPICS:
        _KNOWN_TOPICS[raw] = topic
    return topic


def _reject_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


def _decode_header(buf: memoryview) -> dict[str, Any]:
    if buf.nbytes > MAX_HEADER_BYTES:
        raise MalformedMessage(
            "header", f"header is {buf.nbytes} bytes, at most {MAX_HEADER_BYTES}"
        )
    try:
        header = msgpack.unpackb(
            buf, raw=False, strict_map_key=True, use_list=True, ext_hook=_reject_ext
        )
    except Exception as exc:  # msgpack raises many unrelated types on garbage
        raise MalformedMessage("header", f"header is not valid msgpack: {exc}") from exc
    if type(header) is not dict:
        raise MalformedMessage("header", f"header must be a map, got {type(header).__name__}")
    for key in _RESERVED_KEYS:
        if key not in header:
            raise MalformedMessage("header", f"header is missing {key!r}")
    version = header["v"]
    if type(version) is not int:
        raise MalformedMessage("version", f"header 'v' must be an integer, got {version!r}")
    if version != PROTOCOL_VERSION:
        raise MalformedMessage(
            "version", f"protocol version {version}, this node speaks {PROTOCOL_VERSION}"
        )
    problem = _kind_problem(header["kind"], header)
    if problem is not None:
        raise MalformedMessage(*problem)
    return header


def _kind_problem(kind: Any, header: Mapping[str, Any]) -> tuple[str, str] | None:
    fields = _FIELD_TYPES.get(kind) if type(kind) is str else None
    if fields is None:
        if not isinstance(kind, str):
            return "kind", f"header 'kind' must be a string, got {kind!r}"
        return "kind", f"unknown kind {kind!r}; known kinds: {', '.join(sorted(HEADER_FIELDS))}"
    for name, types in fields:
        value = header.get(name, _MISSING)
        kind_of_value = type(value)
        if kind_of_value not in types:
            if value is _MISSING:
                return "field", f"{kind} header is missing {name!r}"
            tag = HEADER_FIELDS[kind][name]
            return "field", f"{kind} header {name!r} must be {tag}, got {_short(value)}"
        if kind_of_value is int and not INT_MIN <= value <= INT_MAX:
            return "field", f"{kind} header {name!r} is {_short(value)}, not a 64-bit integer"
    return None


def int64_problem(name: str, value: Any) -> str | None:
    """Why an optional integer header field cannot be used (not an int, or beyond int64)."""
    if type(value) is not int:
        return f"{name!r} must be int, got {_short(value)}"
    if not INT_MIN <= value <= INT_MAX:
        return f"{name!r} is {_short(value)}, not a 64-bit integer"
    return None


def unique_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """The map of ``pairs``, refusing a key given twice: which one a reader keeps is not
    defined, so a request ``{"cmd": "status", "cmd": "shutdown"}`` must mean nothing. Pass as
    ``object_pairs_hook`` to ``msgpack.unpackb`` or ``json.loads`` (raises ``ValueError``)."""
    mapping = dict(pairs)
    if len(mapping) != len(pairs):
        seen: set[Any] = set()
        for key, _ in pairs:
            if key in seen:
                raise ValueError(f"key {_short(key)} appears twice in one map")
            seen.add(key)
    return mapping


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _sizes(shape: list[Any]) -> bool:
    for n in shape:  # noqa: SIM110 (per decoded array: a loop is faster than all() over a genexpr)
        if type(n) is not int or not 0 <= n <= INT_MAX:
            return False
    return True


def _decode_array(index: int, descriptor: Any, buf: memoryview) -> np.ndarray:
    if (
        type(descriptor) is not dict
        or len(descriptor) != 2
        or "dtype" not in descriptor
        or "shape" not in descriptor
    ):
        raise MalformedMessage(
            "header", f"arrays[{index}] must be a map with exactly 'dtype' and 'shape'"
        )
    dtype = _DTYPES.get(descriptor["dtype"]) if isinstance(descriptor["dtype"], str) else None
    if dtype is None:
        raise MalformedMessage(
            "dtype",
            f"arrays[{index}] dtype {descriptor['dtype']!r} is not one of "
            f"{', '.join(sorted(ALLOWED_DTYPES))}",
        )
    shape = descriptor["shape"]
    if type(shape) is not list or len(shape) > MAX_NDIM or not _sizes(shape):
        raise MalformedMessage(
            "shape",
            f"arrays[{index}] shape {shape!r} must be a list of at most {MAX_NDIM} "
            "non-negative integers",
        )
    expected = math.prod(shape) * dtype.itemsize
    if expected != buf.nbytes:
        raise MalformedMessage(
            "size",
            f"arrays[{index}] is {descriptor['dtype']} {shape}: expected {expected} bytes, "
            f"got {buf.nbytes}",
        )
    try:
        array = np.frombuffer(buf, dtype=dtype).reshape(shape)
    except ValueError as exc:  # an empty array whose other sizes numpy cannot hold
        raise MalformedMessage("shape", f"arrays[{index}] shape {shape!r}: {exc}") from None
    # zmq.Frame buffers are writable; a received message must not be edited in place.
    array.flags.writeable = False
    return array
