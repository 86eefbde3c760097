"""The recording format: one multi-extension FITS file per segment.

Layout of a segment file (``ffloop-<recording id>-<segment>.fits``)::

    PRIMARY            no data; who wrote it, versions, time span, rotation, loss counters,
                       the optics (``ffloop.record.physics``)
    CONFIG             table, one row per line of the configuration text (TOML or JSON)
    <topic>            table, one row per message of that topic: the header fields, the
                       arrival time ``recv_time_ns`` and, beside a ``timestamp_ns``, the
                       same instant in UTC ``timestamp_utc_ns``; units in TUNITn from the
                       field names
    <topic>#<i>        image, array ``i`` of every message of that topic stacked along the
                       first axis (NAXIS3 is the message index for 2-D arrays)
    GAPS               table of the losses detected (topic, counter, last, next, missing)
    MALFORMED          table of malformed messages dropped, by reason

Header fields become columns: integers ``K``, floats ``D`` (a field mixing integers and floats
reads back as floats), booleans ``L``, strings ``A``; a map of scalars (``latencies_us``) is
flattened into ``latencies_us.<name>`` columns (listed in ``MAPn`` keywords); anything else
(lists, nested maps, mixed types, a field absent from some messages) is stored as JSON text
(listed in ``JSONn``), an empty cell meaning absent. Arrays keep their dtype, except that
booleans are stored as ``uint8``, complex numbers as a trailing axis of (real, imaginary) and
``float16`` as ``float32``; ``ORIGTYPE`` names the original and the reader restores it.

The writer and the reader stay in one module (a little over 600 lines): each layout rule above
is written and read back side by side, so the format is declared in one place.
"""

from __future__ import annotations

import json
import os
import platform
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits

from ffloop import bus
from ffloop.atomicfile import write_atomic
from ffloop.config import config_from_data
from ffloop.record.physics import Physics, physics_of
from ffloop.record.segment import Gap, Segment, StreamBuffer

__all__ = [
    "FORMAT_VERSION",
    "RecordingInfo",
    "SegmentFile",
    "StreamData",
    "read_segment",
    "unit_of",
    "write_segment",
]

FORMAT_VERSION = 1
CONFIG_EXTNAME = "CONFIG"
GAPS_EXTNAME = "GAPS"
MALFORMED_EXTNAME = "MALFORMED"
RECV_COLUMN = "recv_time_ns"
TIMESTAMP_COLUMN = "timestamp_ns"  # the publisher's clock (docs/protocol.md 2.4)
UTC_COLUMN = "timestamp_utc_ns"  # the same instants on the recorder's UTC clock

# Units from the naming convention of the protocol's fields (exposure_s, latencies_us, ...).
_UNIT_SUFFIXES = (
    ("_ns", "ns"),
    ("_us", "us"),
    ("_ms", "ms"),
    ("_s", "s"),
    ("_rad", "rad"),
    ("_nm", "nm"),
    ("_um", "um"),
    ("_px", "pix"),
    ("_hz", "Hz"),
    ("_deg", "deg"),
)
# What the arrays of each kind hold (docs/protocol.md): images in detector units, commands in
# radians of phase at the F&F wavelength.
_ARRAY_UNITS = {bus.KIND_FRAME: "adu", bus.KIND_CORRECTION: "rad", bus.KIND_APPLIED: "rad"}
_INT64 = np.iinfo(np.int64)


def unit_of(name: str) -> str | None:
    """FITS unit string implied by a field name's suffix, e.g. ``exposure_s`` -> ``s``."""
    base = name.split(".", 1)[0]  # a map's columns (latencies_us.step) take the map's unit
    for suffix, unit in _UNIT_SUFFIXES:
        if base.endswith(suffix):
            return unit
    return None


@dataclass
class RecordingInfo:
    """What a recorder knows of the whole recording, written into every segment's header.

    Attributes
    ----------
    recording_id : str
        Shared by all segments of a recording (UTC start time, ``YYYYmmddTHHMMSSZ``).
    endpoints : list of str
        Where the recorder subscribed.
    topics : list of str
        Topic prefixes it subscribed to (``""``: all).
    rotate_mb, rotate_s : float or None
        Rotation limits.
    config_text : str or None
        The configuration, verbatim.
    config_format : str
        ``toml`` or ``json``.
    config_source : str
        Where the configuration came from (a file name, a command endpoint).
    missing : dict
        Messages lost so far, by topic (cumulative over the recording).
    restarts : dict
        Counter restarts seen so far, by topic.
    malformed : dict
        Malformed messages dropped so far, by reason.
    frames_skipped : int
        Frames the loop skipped by design since the recording began (exposed while the
        corrector settled, never published), from the metrics' ``frames_skipped``.
    """

    recording_id: str
    endpoints: list[str] = field(default_factory=list)
    topics: list[str] = field(default_factory=list)
    rotate_mb: float | None = None
    rotate_s: float | None = None
    config_text: str | None = None
    config_format: str = "toml"
    config_source: str = ""
    missing: dict[str, int] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    frames_skipped: int = 0


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def _card_text(text: str, width: int = 44) -> str:
    """``text`` cut to fit one card beside its comment, keeping its end (a file's name)."""
    return text if len(text) <= width else "..." + text[-(width - 3) :]


def _iso(ns: int | None) -> str | None:
    if ns is None:
        return None
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="microseconds")


# ---------------------------------------------------------------------------------------------
# Writing


def write_segment(
    path: str | os.PathLike, segment: Segment, info: RecordingInfo, *, last: bool = False
) -> Path:
    """Write ``segment`` to ``path`` atomically (``ffloop.atomicfile``).

    Parameters
    ----------
    path : path-like
        Destination; must not exist.
    segment : Segment
        The messages to write.
    info : RecordingInfo
        Recording-wide metadata and counters.
    last : bool
        Whether this is the recording's final segment (``LASTSEG``).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    path = Path(path)
    hdus: list[fits.hdu.base.ExtensionHDU] = [_primary(segment, info, last)]
    if info.config_text is not None:
        hdus.append(_config_hdu(info))
    for stream in segment.streams.values():
        hdus.append(_stream_table(stream))
        hdus.extend(_stream_arrays(stream))
    hdus.append(_gaps_hdu(segment.gaps))
    hdus.append(_malformed_hdu(info.malformed))
    # Synced: a segment is the record of a run, written once, off the recorder's receive path.
    write_atomic(path, lambda fh: fits.HDUList(hdus).writeto(fh, output_verify="exception"))
    return path


def _primary(segment: Segment, info: RecordingInfo, last: bool) -> fits.PrimaryHDU:
    hdu = fits.PrimaryHDU()
    h = hdu.header
    h["ORIGIN"] = ("ffloop", "written by the ffloop telemetry recorder")
    h["FMTVER"] = (FORMAT_VERSION, "ffloop recording format version")
    h["PROTOVER"] = (bus.PROTOCOL_VERSION, "ffloop bus protocol version recorded")
    h["FFLVER"] = (_version("ffloop"), "ffloop version")
    h["NUMPYVER"] = (np.__version__, "numpy version")
    h["ASTROVER"] = (_version("astropy"), "astropy version")
    h["PYZMQVER"] = (_version("pyzmq"), "pyzmq version")
    h["MSGPKVER"] = (_version("msgpack"), "msgpack version")
    h["PYVER"] = (platform.python_version(), "Python version")
    h["HOST"] = (platform.node(), "host that recorded")
    h["RECID"] = (info.recording_id, "recording id, shared by its segments")
    h["SEGMENT"] = (segment.index, "segment number within the recording, from 0")
    h["LASTSEG"] = (last, "final segment of the recording")
    h["TIMESYS"] = ("UTC", "time scale of the DATE keywords")
    h["DATE"] = (_iso(time.time_ns()), "file written (UTC)")
    h["DATE-BEG"] = (_iso(segment.first_recv_ns), "first message received (UTC)")
    h["DATE-END"] = (_iso(segment.last_recv_ns), "last message received (UTC)")
    h["NMSG"] = (len(segment), "messages in this segment")
    for i, endpoint in enumerate(info.endpoints, start=1):
        h[f"ENDPT{i}"] = (endpoint, "subscribed endpoint")
    h["TOPICS"] = (",".join(info.topics) or "(all)", "subscribed topic prefixes")
    h["ROTMB"] = (info.rotate_mb, "[MB] rotation size")
    h["ROTS"] = (info.rotate_s, "[s] rotation time")
    h["MISSING"] = (sum(g.missing for g in segment.gaps), "messages lost in this segment")
    h["TMISSING"] = (sum(info.missing.values()), "messages lost since the recording began")
    h["RESTARTS"] = (sum(info.restarts.values()), "counter restarts since the recording began")
    h["MALFORM"] = (sum(info.malformed.values()), "malformed messages dropped since the start")
    # Not losses: frames the loop left out by design, which no subscriber ever gets.
    h["FSKIPPED"] = (info.frames_skipped, "frames left out while the corrector settled")
    h["CFGFMT"] = (
        info.config_format if info.config_text is not None else "none",
        "configuration format",
    )
    h["CFGSRC"] = (_card_text(info.config_source), "configuration source")
    for i, stream in enumerate(segment.streams.values(), start=1):
        h[f"STREAM{i}"] = (stream.topic, f"{stream.kind}: {len(stream)} messages")
    physics = _physics(info, segment)
    if physics is None:
        h["COMMENT"] = "No usable configuration recorded: the optics keywords are left out."
    else:
        for key, value, comment in physics.fits_cards():
            h[key] = (value, comment)
    return hdu


def _physics(info: RecordingInfo, segment: Segment) -> Physics | None:
    """The optics the recorded configuration describes, with the frames' exposure."""
    if info.config_text is None:
        return None
    try:
        if info.config_format == "json":
            data = json.loads(info.config_text)
        else:
            data = tomllib.loads(info.config_text)
        cfg = config_from_data(data if isinstance(data, dict) else {})
    except ValueError:  # TOML, JSON and configuration errors alike
        return None
    exposures = [
        h["exposure_s"]
        for stream in segment.streams.values()
        if stream.kind == bus.KIND_FRAME
        for h in stream.headers
        if _is_number(h.get("exposure_s"))
    ]
    return physics_of(cfg, float(np.median(exposures)) if exposures else None)


def _text_column(name: str, values: Sequence[str]) -> fits.Column:
    data = np.array([v.encode("utf-8") for v in values], dtype=bytes)
    width = max(1, data.dtype.itemsize)
    return fits.Column(name=name, format=f"{width}A", array=data)


def _config_hdu(info: RecordingInfo) -> fits.BinTableHDU:
    lines = (info.config_text or "").splitlines() or [""]
    hdu = fits.BinTableHDU.from_columns([_text_column("line", lines)], name=CONFIG_EXTNAME)
    hdu.header["CFGFMT"] = (info.config_format, "configuration format")
    hdu.header["CFGSRC"] = (_card_text(info.config_source), "configuration source")
    return hdu


def _is_int(v: Any) -> bool:
    return type(v) is int and _INT64.min <= v <= _INT64.max


def _is_number(v: Any) -> bool:
    return type(v) in (int, float)


def _flatten(headers: Sequence[Mapping[str, Any]]) -> tuple[dict[str, list[Any]], list[str]]:
    """Header values by column name (``None`` where absent), maps of scalars flattened."""
    keys: dict[str, None] = {}
    for h in headers:
        keys.update(dict.fromkeys(h))
    columns: dict[str, list[Any]] = {}
    maps: list[str] = []
    absent = object()
    for key in keys:
        values = [h.get(key, absent) for h in headers]
        present = [v for v in values if v is not absent]
        if any(present) and all(
            isinstance(v, dict) and all(isinstance(s, str) and "." not in s for s in v)
            for v in present
        ):
            maps.append(key)
            subkeys: dict[str, None] = {}
            for v in present:
                subkeys.update(dict.fromkeys(v))
            for sub in subkeys:
                columns[f"{key}.{sub}"] = [None if v is absent else v.get(sub) for v in values]
        else:
            columns[key] = [None if v is absent else v for v in values]
    return columns, maps


def _column(name: str, values: list[Any]) -> tuple[fits.Column, bool]:
    """One FITS column for ``values``; the flag says whether it holds JSON text."""
    unit = unit_of(name)
    complete = all(v is not None for v in values)
    if complete and all(type(v) is bool for v in values):
        return fits.Column(name=name, format="L", array=np.array(values, dtype=bool)), False
    if complete and all(_is_int(v) for v in values):
        array = np.array(values, dtype=np.int64)
        return fits.Column(name=name, format="K", unit=unit, array=array), False
    if complete and all(_is_number(v) for v in values):
        array = np.array([float(v) for v in values])
        return fits.Column(name=name, format="D", unit=unit, array=array), False
    if complete and all(type(v) is str and v.isascii() and v == v.rstrip() for v in values):
        return _text_column(name, values), False
    text = ["" if v is None else json.dumps(v, ensure_ascii=True, allow_nan=True) for v in values]
    return _text_column(name, text), True


def _stream_table(stream: StreamBuffer) -> fits.BinTableHDU:
    flat, maps = _flatten(stream.headers)
    columns = [
        fits.Column(
            name=RECV_COLUMN,
            format="K",
            unit="ns",
            array=np.array(stream.recv_time_ns, dtype=np.int64),
        )
    ]
    json_columns = []
    for name, values in flat.items():
        if name in (RECV_COLUMN, UTC_COLUMN):
            continue  # reserved for the arrival time and the UTC mapping
        column, is_json = _column(name, values)
        columns.append(column)
        if is_json:
            json_columns.append(name)
    offset_ns = _utc_offset_ns(flat.get(TIMESTAMP_COLUMN), stream.recv_time_ns)
    if offset_ns is not None:
        utc = np.array(flat[TIMESTAMP_COLUMN], dtype=np.int64) + offset_ns
        columns.append(fits.Column(name=UTC_COLUMN, format="K", unit="ns", array=utc))
    hdu = fits.BinTableHDU.from_columns(columns, name=stream.topic)
    h = hdu.header
    if offset_ns is not None:
        h["UTCOFFNS"] = (offset_ns, "[ns] timestamp_utc_ns - timestamp_ns")
        h["COMMENT"] = (
            "timestamp_utc_ns: timestamp_ns on the recorder's UTC clock, mapped by the least "
            "arrival delay seen in this segment (late by at most that delay's spread)."
        )
    h["TOPIC"] = (stream.topic, "bus topic")
    h["KIND"] = (stream.kind, "message kind")
    h["NARRAYS"] = (len(stream.layout), "arrays per message, in <topic>#<i> extensions")
    for i, name in enumerate(maps, start=1):
        h[f"MAP{i}"] = (name, "map field flattened into <name>.<key> columns")
    for i, name in enumerate(json_columns, start=1):
        h[f"JSON{i}"] = (name, "column holding JSON text; empty means absent")
    return hdu


def _utc_offset_ns(timestamps: list[Any] | None, recv_ns: Sequence[int]) -> int | None:
    """UTC minus the publisher's clock: the smallest arrival time minus timestamp, since each
    message arrives after it was stamped, the fastest one almost at once. ``None`` when the
    stream has no integer ``timestamp_ns`` on every message."""
    if not timestamps or not all(_is_int(t) for t in timestamps):
        return None
    return int(np.min(np.asarray(recv_ns, dtype=np.int64) - np.asarray(timestamps, np.int64)))


def _stream_arrays(stream: StreamBuffer) -> Iterable[fits.ImageHDU]:
    for i, ((dtype_str, shape), arrays) in enumerate(
        zip(stream.layout, stream.arrays, strict=True)
    ):
        data = np.stack(arrays)
        dtype = np.dtype(dtype_str)
        if dtype.kind == "b":
            data = data.view(np.uint8)
        elif dtype.kind == "c":
            data = np.stack([data.real, data.imag], axis=-1)
        elif dtype.itemsize == 2 and dtype.kind == "f":
            data = data.astype(np.float32)
        hdu = fits.ImageHDU(data, name=f"{stream.topic}#{i}")
        h = hdu.header
        h["TOPIC"] = (stream.topic, "bus topic")
        h["KIND"] = (stream.kind, "message kind")
        h["ARRAY"] = (i, "position of the array in its messages")
        h["ORIGTYPE"] = (dtype_str, "dtype as received (numpy notation)")
        h["ORIGSHAP"] = (json.dumps(list(shape)), "shape of one array as received")
        unit = _ARRAY_UNITS.get(stream.kind) if i == 0 else None
        if unit is not None:
            h["BUNIT"] = (unit, "data unit")
        h["COMMENT"] = "First data axis (last FITS axis, NAXISn) is the message index."
        yield hdu


def _gaps_hdu(gaps: Sequence[Gap]) -> fits.BinTableHDU:
    cols = [
        _text_column("topic", [g.topic for g in gaps]),
        _text_column("counter", [g.counter for g in gaps]),
        fits.Column(name="last", format="K", array=np.array([g.last for g in gaps], np.int64)),
        fits.Column(name="next", format="K", array=np.array([g.next for g in gaps], np.int64)),
        fits.Column(
            name="missing", format="K", array=np.array([g.missing for g in gaps], np.int64)
        ),
        fits.Column(
            name=RECV_COLUMN,
            format="K",
            unit="ns",
            array=np.array([g.recv_time_ns for g in gaps], np.int64),
        ),
    ]
    hdu = fits.BinTableHDU.from_columns(cols, name=GAPS_EXTNAME)
    hdu.header["COMMENT"] = "Messages never received, from jumps of each stream's counter."
    return hdu


def _malformed_hdu(malformed: Mapping[str, int]) -> fits.BinTableHDU:
    cols = [
        _text_column("reason", list(malformed)),
        fits.Column(name="count", format="K", array=np.array(list(malformed.values()), np.int64)),
    ]
    hdu = fits.BinTableHDU.from_columns(cols, name=MALFORMED_EXTNAME)
    hdu.header["COMMENT"] = "Malformed messages dropped since the recording began, by reason."
    return hdu


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass
class StreamData:
    """One topic's messages as read back.

    Attributes
    ----------
    topic, kind : str
        Bus topic and message kind.
    columns : dict of str to numpy.ndarray
        One entry per table column, including ``recv_time_ns``.
    units : dict of str to str
        FITS units of the columns that have one.
    arrays : list of numpy.ndarray
        ``arrays[i][k]`` is array ``i`` of message ``k``, in its original dtype.
    json_columns, map_fields : list of str
        Columns holding JSON text, and the map fields that were flattened.
    """

    topic: str
    kind: str
    columns: dict[str, np.ndarray]
    units: dict[str, str]
    arrays: list[np.ndarray]
    json_columns: list[str] = field(default_factory=list)
    map_fields: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.columns[RECV_COLUMN])

    def column(self, name: str, default: float | None = None) -> np.ndarray:
        """Column ``name``; an array of ``default`` if absent and a default is given."""
        if name in self.columns:
            return self.columns[name]
        if default is None:
            raise KeyError(f"{self.topic}: no field {name!r}; fields: {', '.join(self.columns)}")
        return np.full(len(self), default, dtype=float)

    def headers(self) -> list[dict[str, Any]]:
        """The message headers, rebuilt (without ``v``, ``kind``, ``arrays``)."""
        rows: list[dict[str, Any]] = [{} for _ in range(len(self))]
        maps = sorted(self.map_fields, key=len, reverse=True)
        for name, values in self.columns.items():
            if name in (RECV_COLUMN, UTC_COLUMN):  # the recorder's, not the publisher's
                continue
            parent = next((m for m in maps if name.startswith(m + ".")), None)
            is_json = name in self.json_columns
            for row, value in zip(rows, values, strict=True):
                if is_json:
                    if value == "":
                        continue
                    value = json.loads(value)
                else:
                    value = value.item() if isinstance(value, np.generic) else value
                if parent is None:
                    row[name] = value
                else:
                    row.setdefault(parent, {})[name[len(parent) + 1 :]] = value
        return rows


@dataclass
class SegmentFile:
    """One segment file as read back.

    Attributes
    ----------
    path : pathlib.Path
        Where it was read from.
    header : dict
        Primary header cards.
    config_text : str or None
        The configuration recorded, verbatim.
    config_format : str
        ``toml``, ``json`` or ``none``.
    streams : dict of str to StreamData
        By topic.
    gaps : list of Gap
        Losses detected while this segment was recorded.
    malformed : dict of str to int
        Malformed messages dropped since the recording began, by reason.
    """

    path: Path
    header: dict[str, Any]
    config_text: str | None
    config_format: str
    streams: dict[str, StreamData]
    gaps: list[Gap]
    malformed: dict[str, int]


def _text(values: np.ndarray) -> list[str]:
    return [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in values]


def _restore(data: np.ndarray, orig: str) -> np.ndarray:
    dtype = np.dtype(orig)
    if dtype.kind == "b":
        return data.astype(np.uint8).view(bool)
    if dtype.kind == "c":
        return (data[..., 0] + 1j * data[..., 1]).astype(dtype)
    return data.astype(dtype.newbyteorder("="))


def read_segment(path: str | os.PathLike) -> SegmentFile:
    """Read one segment file written by :func:`write_segment`.

    Raises
    ------
    ValueError
        If the file is not an ffloop recording segment.
    """
    path = Path(path)
    with fits.open(path, memmap=False) as hdus:
        primary = dict(hdus[0].header)
        if primary.get("ORIGIN") != "ffloop" or "FMTVER" not in primary:
            raise ValueError(f"{path}: not an ffloop recording segment")
        if primary["FMTVER"] > FORMAT_VERSION:
            raise ValueError(
                f"{path}: recording format {primary['FMTVER']} is newer than "
                f"this ffloop reads ({FORMAT_VERSION})"
            )
        config_text, config_format = None, "none"
        streams: dict[str, StreamData] = {}
        arrays: dict[str, dict[int, np.ndarray]] = {}
        gaps: list[Gap] = []
        malformed: dict[str, int] = {}
        for hdu in hdus[1:]:
            h = hdu.header
            if hdu.name == CONFIG_EXTNAME:
                config_text = "\n".join(_text(hdu.data["line"])) + "\n"
                config_format = h["CFGFMT"]
            elif hdu.name == GAPS_EXTNAME:
                d = hdu.data
                gaps = [
                    Gap(t, c, int(a), int(b), int(m), int(r))
                    for t, c, a, b, m, r in zip(
                        _text(d["topic"]),
                        _text(d["counter"]),
                        d["last"],
                        d["next"],
                        d["missing"],
                        d[RECV_COLUMN],
                        strict=True,
                    )
                ]
            elif hdu.name == MALFORMED_EXTNAME:
                d = hdu.data
                malformed = {r: int(n) for r, n in zip(_text(d["reason"]), d["count"], strict=True)}
            elif "ARRAY" in h:
                arrays.setdefault(h["TOPIC"], {})[h["ARRAY"]] = _restore(hdu.data, h["ORIGTYPE"])
            elif "TOPIC" in h:
                streams[h["TOPIC"]] = _stream_data(hdu)
        for topic, by_index in arrays.items():
            streams[topic].arrays = [by_index[i] for i in sorted(by_index)]
    return SegmentFile(path, primary, config_text, config_format, streams, gaps, malformed)


def _stream_data(hdu: fits.BinTableHDU) -> StreamData:
    h = hdu.header
    json_columns = [h[k] for k in h if k.startswith("JSON") and k[4:].isdigit()]
    map_fields = [h[k] for k in h if k.startswith("MAP") and k[3:].isdigit()]
    columns: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    for col in hdu.columns:
        data = hdu.data[col.name]
        if col.format.endswith("A"):
            data = np.array(_text(data), dtype=object)
        else:
            data = np.asarray(data).astype(data.dtype.newbyteorder("="))
        columns[col.name] = data
        if col.unit:
            units[col.name] = col.unit
    return StreamData(h["TOPIC"], h["KIND"], columns, units, [], json_columns, map_fields)
