"""Point clouds as PLY: binary writing of ``xyz float32 + rgb uint8`` (what DTU's
evaluation reads, e.g. ``mvsnet001_l3.ply``) and reading of the common variants
(ascii, binary little/big endian; extra vertex properties and later elements such as
faces are skipped).

Example:
    >>> import numpy as np, tempfile, pathlib
    >>> xyz = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    >>> rgb = np.full((5, 3), 200, np.uint8)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "c.ply"
    >>> back_xyz, back_rgb = read_ply(write_ply(path, xyz, rgb))
    >>> bool(np.array_equal(back_xyz, xyz)), bool(np.array_equal(back_rgb, rgb))
    (True, True)
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_write_bytes

#: Largest element count read (numpy's index range; a sanity bound on the header).
MAX_ELEMENTS = 2**62
_COUNT = re.compile(r"[0-9]{1,19}")

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def write_ply(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Write points ``(N, 3)`` and optional colours ``(N, 3)`` (uint8, or float in
    [0, 1]) as binary little-endian PLY, atomically."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8:
            rgb = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        rgb = rgb.reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise DatasetFormatError(path, f"{len(xyz)} colours for {len(xyz)} points", found=f"{len(rgb)}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(xyz), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    if rgb is not None:
        vertices["red"], vertices["green"], vertices["blue"] = rgb.T
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    header += [f"property {names[dtype]} {name}" for name, dtype in fields]
    header += ["end_header", ""]
    return atomic_write_bytes(path, "\n".join(header).encode("ascii") + vertices.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertices of a PLY: ``xyz (N, 3) float32`` and ``rgb (N, 3) uint8``
    (``None`` when the file has no colours)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(path, "a PLY point cloud") from None
    fmt, elements, body_offset = _parse_header(path, data)
    if not elements or elements[0][0] != "vertex":
        raise DatasetFormatError(path, "the 'vertex' element first in the PLY header")
    _, count, properties = elements[0]
    for axis in "xyz":
        if axis not in [name for name, _ in properties]:
            raise DatasetFormatError(path, f"a vertex property '{axis}'")
    if fmt == "ascii":
        text = data[body_offset:].decode("ascii", errors="replace").split("\n")
        rows = [line.split() for line in text if line.strip()][:count]
        if len(rows) < count or any(len(r) < len(properties) for r in rows):
            raise DatasetFormatError(path, f"{count} vertex rows of {len(properties)} values", found=f"{len(rows)} rows")
        try:
            table = np.array([[float(v) for v in r[: len(properties)]] for r in rows]).reshape(count, len(properties))
        except ValueError:
            raise DatasetFormatError(path, "numeric vertex values in the ASCII body") from None
        column = {name: table[:, i] for i, (name, _) in enumerate(properties)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + code) for name, code in properties])
        needed = dtype.itemsize * count
        if len(data) - body_offset < needed:
            raise DatasetFormatError(path, f"{needed} bytes of vertex data for {count} vertices", found=f"{len(data) - body_offset}")
        vertices = np.frombuffer(data, dtype=dtype, count=count, offset=body_offset)
        column = {name: vertices[name] for name, _ in properties}
    xyz = np.stack([column["x"], column["y"], column["z"]], axis=1).astype(np.float64)
    if not np.all(np.abs(xyz) <= np.finfo(np.float32).max):  # also false for nan
        raise DatasetFormatError(path, "finite vertex coordinates x y z (float32 range)", found="nan, inf or a huge value")
    rgb = None
    if all(c in column for c in ("red", "green", "blue")):
        rgb = np.stack([column["red"], column["green"], column["blue"]], axis=1)
        if not np.all((rgb >= 0) & (rgb <= 255)):
            raise DatasetFormatError(path, "vertex colours red green blue in 0 .. 255", found="a value outside (or nan)")
        rgb = rgb.astype(np.uint8)
    return xyz.astype(np.float32), rgb


def _parse_header(path: Path, data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise DatasetFormatError(path, "a PLY header starting with 'ply' and closed by 'end_header'", line=1)
    newline = data.find(b"\n", end)
    body_offset = len(data) if newline < 0 else newline + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line_no, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or tokens[0] in ("ply", "comment", "obj_info"):
            continue
        if tokens[0] == "format":
            fmt = tokens[1] if len(tokens) > 1 else ""
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise DatasetFormatError(path, "format ascii, binary_little_endian or binary_big_endian", line=line_no, found=fmt)
        elif tokens[0] == "element":
            if len(tokens) != 3 or not _COUNT.fullmatch(tokens[2]) or int(tokens[2]) > MAX_ELEMENTS:
                raise DatasetFormatError(path, f"'element NAME COUNT' with an integer count <= {MAX_ELEMENTS}", line=line_no, found=line)
            elements.append((tokens[1], int(tokens[2]), []))
        elif tokens[0] == "property" and elements:
            if len(tokens) < 3:
                raise DatasetFormatError(path, "'property TYPE NAME'", line=line_no, found=line)
            if tokens[1] == "list":
                if elements[-1][0] == "vertex":
                    raise DatasetFormatError(path, "scalar vertex properties", line=line_no, found="a list property")
                continue
            if tokens[1] not in _PLY_TYPES:
                raise DatasetFormatError(path, "a known PLY property type", line=line_no, found=tokens[1])
            if tokens[2] in [name for name, _ in elements[-1][2]]:
                raise DatasetFormatError(path, f"each property of element '{elements[-1][0]}' once", line=line_no, found=line)
            elements[-1][2].append((tokens[2], _PLY_TYPES[tokens[1]]))
        else:
            raise DatasetFormatError(path, "a PLY header line (format/element/property/comment)", line=line_no, found=line)
    if fmt is None:
        raise DatasetFormatError(path, "a 'format' line in the PLY header")
    return fmt, elements, body_offset
