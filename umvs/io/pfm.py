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

import os
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_write_bytes


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM as float32 ``(H, W)`` or ``(H, W, 3)``, top row first."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(path, "a PFM depth map") from None
    header, offset = _header_lines(path, data)
    kind, size, scale = header
    if kind not in (b"Pf", b"PF"):
        raise DatasetFormatError(path, "'Pf' or 'PF' on the first line", line=1, found=repr(kind.decode(errors="replace")))
    channels = 1 if kind == b"Pf" else 3
    try:
        width, height = (int(x) for x in size.split())
        scale_value = float(scale)
    except ValueError:
        raise DatasetFormatError(path, "'W H' on line 2 and a scale on line 3", line=2, found=repr(size + b" / " + scale)) from None
    if width <= 0 or height <= 0 or scale_value == 0:
        raise DatasetFormatError(path, "positive W, H and a non-zero scale", line=2, found=f"{width} {height}, scale {scale_value}")
    dtype = "<f4" if scale_value < 0 else ">f4"
    expected = width * height * channels * 4
    payload = data[offset:]
    if len(payload) != expected:
        raise DatasetFormatError(path, f"{expected} bytes of float data for {width}x{height}x{channels}", found=f"{len(payload)} bytes")
    array = (
        np.frombuffer(payload, dtype=dtype).reshape(height, width, channels)
        if channels == 3
        else np.frombuffer(payload, dtype=dtype).reshape(height, width)
    )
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


def _header_lines(path: Path, data: bytes) -> tuple[tuple[bytes, bytes, bytes], int]:
    offset = 0
    lines = []
    for line_no in range(1, 4):
        end = data.find(b"\n", offset)
        if end < 0:
            raise DatasetFormatError(path, "a 3-line PFM header (type, 'W H', scale)", line=line_no, found="end of file")
        lines.append(data[offset:end].strip())
        offset = end + 1
    return (lines[0], lines[1], lines[2]), offset
