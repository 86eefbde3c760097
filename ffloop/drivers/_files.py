"""File input/output of the actuator drivers.

Atomic output for the file sinks (greyscale PNG written with numpy + zlib, .npy, FITS) and
loading of calibration arrays (flat maps, LUTs, valid-subaperture masks).

A reader polling the directory never sees a half-written file: each file is written to a
temporary name in the same directory, flushed, then moved over the target with ``os.replace``.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from astropy.io import fits

from ffloop.atomicfile import write_atomic

__all__ = ["FILE_FORMATS", "encode_png", "load_array", "read_png", "write_array"]

FILE_FORMATS = ("png", "npy", "fits")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def encode_png(
    image: np.ndarray, text: Mapping[str, str] | None = None, compress_level: int = 1
) -> bytes:
    """Encode a 2-D uint8 array as an 8-bit greyscale PNG, with optional tEXt entries."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"PNG sink needs a 2-D uint8 image, got {image.shape} {image.dtype}")
    height, width = image.shape
    # Each scanline starts with filter type 0 (None).
    raw = np.zeros((height, width + 1), dtype=np.uint8)
    raw[:, 1:] = image
    parts = [
        _PNG_SIGNATURE,
        _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)),
    ]
    for key, value in (text or {}).items():
        parts.append(_chunk(b"tEXt", key.encode("latin-1") + b"\x00" + value.encode("latin-1")))
    parts.append(_chunk(b"IDAT", zlib.compress(raw.tobytes(), compress_level)))
    parts.append(_chunk(b"IEND", b""))
    return b"".join(parts)


def read_png(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, str]]:
    """Read back a PNG written by :func:`encode_png` (8-bit greyscale, no interlace)."""
    data = Path(path).read_bytes()
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError(f"{path} is not a PNG file")
    offset = len(_PNG_SIGNATURE)
    idat = bytearray()
    text: dict[str, str] = {}
    width = height = 0
    while offset < len(data):
        (length,) = struct.unpack(">I", data[offset : offset + 4])
        kind = data[offset + 4 : offset + 8]
        payload = data[offset + 8 : offset + 8 + length]
        offset += 12 + length
        if kind == b"IHDR":
            width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", payload)
            if (depth, colour, interlace) != (8, 0, 0):
                raise ValueError(f"{path}: only 8-bit greyscale PNG is supported")
        elif kind == b"tEXt":
            key, _, value = payload.partition(b"\x00")
            text[key.decode("latin-1")] = value.decode("latin-1")
        elif kind == b"IDAT":
            idat += payload
    rows = np.frombuffer(zlib.decompress(bytes(idat)), dtype=np.uint8).reshape(height, width + 1)
    if np.any(rows[:, 0] != 0):
        raise ValueError(f"{path}: only unfiltered scanlines are supported")
    return rows[:, 1:].copy(), text


def write_array(
    path: str | os.PathLike[str],
    image: np.ndarray,
    file_format: str,
    meta: Mapping[str, int | float | str],
    *,
    extra_hdus: Mapping[str, np.ndarray] | None = None,
    compress_level: int = 1,
    durable: bool = False,
) -> None:
    """Atomically write ``image`` as PNG, .npy or FITS; ``meta`` goes to tEXt or the header.

    ``meta`` keys are FITS keywords (8 characters at most). ``.npy`` files carry no metadata.
    """
    if file_format == "png":
        data = encode_png(image, {k: str(v) for k, v in meta.items()}, compress_level)
    elif file_format == "npy":
        buffer = io.BytesIO()
        np.save(buffer, image, allow_pickle=False)
        data = buffer.getvalue()
    elif file_format == "fits":
        header = fits.Header()
        for key, value in meta.items():
            header[key] = value
        hdus = [fits.PrimaryHDU(image, header=header)]
        for name, array in (extra_hdus or {}).items():
            hdus.append(fits.ImageHDU(array, name=name))
        buffer = io.BytesIO()
        fits.HDUList(hdus).writeto(buffer)
        data = buffer.getvalue()
    else:
        raise ValueError(f"file_format must be one of {FILE_FORMATS}, got {file_format!r}")
    write_atomic(path, data, durable=durable)


def load_array(path: str | os.PathLike[str]) -> np.ndarray:
    """Load an array from ``.npy``, ``.fits``/``.fit`` (first HDU with data) or text."""
    suffix = Path(path).suffix.lower()
    if suffix == ".npy":
        array: np.ndarray = np.load(path, allow_pickle=False)
        return array
    if suffix in (".fits", ".fit"):
        with fits.open(path, memmap=False) as hdul:
            for hdu in hdul:
                if hdu.data is not None:
                    return np.array(hdu.data)
        raise ValueError(f"{path} holds no image data")
    if suffix in (".txt", ".csv", ".dat"):
        return np.loadtxt(path, delimiter="," if suffix == ".csv" else None)
    raise ValueError(f"unsupported array file type {suffix!r} ({path})")
