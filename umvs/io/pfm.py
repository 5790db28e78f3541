"""Portable float maps (``.pfm``), the depth format of MVSNet's datasets.

Header ``Pf`` (one channel) or ``PF`` (three), then ``W H``, then a scale whose sign
gives the byte order (negative: little-endian); rows are stored bottom to top.

Example:
    >>> import numpy as np, tempfile, pathlib
    >>> depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "d.pfm"
    >>> bool(np.array_equal(read_pfm(write_pfm(path, depth)), depth))
    True
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_write_bytes

#: The three header lines are looked for in the file's first bytes only.
MAX_HEADER_BYTES = 256
#: Largest width or height read (a sanity bound: 2^20 px is far beyond any depth map).
MAX_SIDE = 1 << 20


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM as float32 ``(H, W)`` or ``(H, W, 3)``, top row first.

    The header is checked against the file's size before the data is read: a header
    that claims a huge map costs no memory."""
    path = Path(path)
    try:
        stream = path.open("rb")
    except (FileNotFoundError, IsADirectoryError):
        raise MissingFileError(path, "a PFM depth map") from None
    with stream:
        (kind, size, scale), offset = _header_lines(path, stream.read(MAX_HEADER_BYTES))
        channels, width, height, dtype = _parse_header(path, kind, size, scale)
        expected = width * height * channels * 4
        stream.seek(offset)
        size_left = os.fstat(stream.fileno()).st_size - offset
        payload = stream.read(expected) if size_left == expected else b""
        if len(payload) != expected:
            raise DatasetFormatError(path, f"{expected} bytes of float data for {width}x{height}x{channels}", found=f"{size_left} bytes")
    shape = (height, width, channels) if channels == 3 else (height, width)
    array = np.frombuffer(payload, dtype=dtype).reshape(shape)
    return np.ascontiguousarray(np.flipud(array)).astype(np.float32)


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write float ``(H, W)`` or ``(H, W, 3)`` as little-endian PFM (atomically)."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        kind = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        kind = b"PF"
    else:
        raise DatasetFormatError(path, "an (H, W) or (H, W, 3) array to write", found=f"shape {array.shape}")
    height, width = array.shape[:2]
    header = kind + b"\n" + f"{width} {height}\n".encode() + b"-1\n"
    body = np.flipud(array).astype("<f4").tobytes()
    return atomic_write_bytes(path, header + body)


def _parse_header(path: Path, kind: bytes, size: bytes, scale: bytes) -> tuple[int, int, int, str]:
    """``(channels, width, height, numpy dtype)`` of the three header lines."""
    if kind not in (b"Pf", b"PF"):
        raise DatasetFormatError(path, "'Pf' or 'PF' on the first line", line=1, found=repr(kind.decode(errors="replace")))
    try:
        width, height = (int(x) for x in size.split())
    except ValueError:
        raise DatasetFormatError(path, "'W H' on line 2", line=2, found=repr(size.decode(errors="replace"))) from None
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise DatasetFormatError(path, f"W and H in 1 .. {MAX_SIDE}", line=2, found=repr(size.decode(errors="replace")))
    try:
        scale_value = float(scale)
    except ValueError:
        raise DatasetFormatError(path, "a scale on line 3 (its sign gives the byte order)", line=3, found=repr(scale)) from None
    if not (math.isfinite(scale_value) and scale_value != 0):
        raise DatasetFormatError(path, "a finite non-zero scale", line=3, found=repr(scale_value))
    return (1 if kind == b"Pf" else 3), width, height, ("<f4" if scale_value < 0 else ">f4")


def _header_lines(path: Path, data: bytes) -> tuple[tuple[bytes, bytes, bytes], int]:
    offset = 0
    lines = []
    for line_no in range(1, 4):
        end = data.find(b"\n", offset)
        if end < 0:
            found = "end of file" if len(data) < MAX_HEADER_BYTES else f"no line end in the first {MAX_HEADER_BYTES} bytes"
            raise DatasetFormatError(path, "a 3-line PFM header (type, 'W H', scale)", line=line_no, found=found)
        lines.append(data[offset:end].strip())
        offset = end + 1
    return (lines[0], lines[1], lines[2]), offset
