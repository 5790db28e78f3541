"""MVSNet cam files (``xxxxxxxx_cam.txt``).

Layout::

    extrinsic
    r11 r12 r13 t1          # 4x4 world -> camera
    r21 r22 r23 t2
    r31 r32 r33 t3
    0 0 0 1

    intrinsic
    fx 0 cx
    0 fy cy
    0 0 1

    depth_min depth_interval [depth_num [depth_max]]

Example:
    >>> import numpy as np, tempfile, pathlib
    >>> cam = Camera(np.eye(4), np.array([[100., 0, 80], [0, 100, 64], [0, 0, 1]]), 425.0, 2.5, 192)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "00000000_cam.txt"
    >>> read_cam(write_cam(path, cam)).depth_max
    902.5
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError
from umvs.io.atomic import atomic_write_text
from umvs.io.layouts import read_text_lines

#: How far ``R Rᵀ`` of a cam file's extrinsic may be from the identity (the MVSNet
#: files give 6-7 significant digits, about 1e-6 off).
ROTATION_TOLERANCE = 1e-3


@dataclasses.dataclass
class Camera:
    """One view's camera: ``world_to_cam (4, 4)``, ``K (3, 3)`` at the resolution the
    file is meant for, and the depth hypotheses (``depth_num``, ``depth_max_given``:
    ``None`` where the file omits them)."""

    world_to_cam: np.ndarray
    K: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max_given: float | None = None

    def __post_init__(self):
        self.world_to_cam = np.asarray(self.world_to_cam, dtype=np.float64).reshape(4, 4)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    @property
    def depth_max(self) -> float:
        """The far end of the range: given, or ``min + interval * (num - 1)``."""
        if self.depth_max_given is not None:
            return float(self.depth_max_given)
        num = self.depth_num if self.depth_num is not None else 192
        return float(self.depth_min + self.depth_interval * (num - 1))

    @property
    def cam_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_cam)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``(3,)``."""
        return self.cam_to_world[:3, 3]

    def scaled(self, scale_x: float, scale_y: float | None = None) -> "Camera":
        """The same camera for an image resized by ``scale_x`` (and ``scale_y``)."""
        scale_y = scale_x if scale_y is None else scale_y
        K = self.K.copy()
        K[0] *= scale_x
        K[1] *= scale_y
        return dataclasses.replace(self, K=K)


def read_cam(path: str | os.PathLike) -> Camera:
    """Read a cam file; raises :class:`DatasetFormatError` naming the line.

    Checked: UTF-8 text of finite numbers; a rigid extrinsic with last row
    ``0 0 0 1``; ``K`` with positive focal lengths and last row ``0 0 1``;
    ``depth_min > 0``, ``depth_interval > 0``, ``depth_num`` an integer >= 2 and a
    finite :attr:`Camera.depth_max` beyond ``depth_min``."""
    path = Path(path)
    cursor = _Cursor(path, read_text_lines(path, "a cam file"))
    cursor.expect_word("extrinsic")
    world_to_cam, extrinsic_lines = cursor.matrix(4, 4, "extrinsic")
    _check_extrinsic(path, world_to_cam, extrinsic_lines)
    cursor.expect_word("intrinsic")
    K, intrinsic_lines = cursor.matrix(3, 3, "intrinsic")
    _check_intrinsic(path, K, intrinsic_lines)
    depth = cursor.numbers((2, 3, 4), "depth_min depth_interval [depth_num [depth_max]]")
    return Camera(world_to_cam, K, *_depth_range(path, depth, cursor.line_no))


def write_cam(path: str | os.PathLike, camera: Camera) -> Path:
    """Write ``camera`` as a cam file (atomically) and return the path."""
    rows = ["extrinsic"]
    rows += [" ".join(_fmt(x) for x in row) for row in camera.world_to_cam]
    rows += ["", "intrinsic"]
    rows += [" ".join(_fmt(x) for x in row) for row in camera.K]
    depth = [_fmt(camera.depth_min), _fmt(camera.depth_interval)]
    depth_num = camera.depth_num
    if depth_num is None and camera.depth_max_given is not None:
        # The format puts depth_num before depth_max: derive it from the interval.
        depth_num = int(round((camera.depth_max_given - camera.depth_min) / camera.depth_interval)) + 1
    if depth_num is not None:
        depth.append(str(int(depth_num)))
        if camera.depth_max_given is not None:
            depth.append(_fmt(camera.depth_max_given))
    rows += ["", " ".join(depth), ""]
    return atomic_write_text(path, "\n".join(rows))


def _depth_range(path: Path, depth: list[float], line: int) -> tuple[float, float, int | None, float | None]:
    depth_min, depth_interval = depth[0], depth[1]
    if not (depth_min > 0 and depth_interval > 0):
        raise DatasetFormatError(path, "depth_min > 0 and depth_interval > 0", line=line, found=f"{depth_min!r} {depth_interval!r}")
    depth_num = None
    if len(depth) >= 3:
        if not depth[2] >= 2 or depth[2] != int(depth[2]):
            raise DatasetFormatError(path, "depth_num to be a positive integer (at least 2 planes)", line=line, found=str(depth[2]))
        depth_num = int(depth[2])
    depth_max = depth[3] if len(depth) == 4 else None
    far = Camera(np.eye(4), np.eye(3), depth_min, depth_interval, depth_num, depth_max).depth_max
    if not (math.isfinite(far) and far > depth_min):
        raise DatasetFormatError(path, "a finite depth_max > depth_min", line=line, found=f"depth_max {far!r}, depth_min {depth_min!r}")
    return depth_min, depth_interval, depth_num, depth_max


def _check_extrinsic(path: Path, world_to_cam: np.ndarray, lines: list[int]) -> None:
    if not np.array_equal(world_to_cam[3], [0.0, 0.0, 0.0, 1.0]):
        raise DatasetFormatError(path, "the extrinsic's last row 0 0 0 1", line=lines[3], found=str(world_to_cam[3].tolist()))
    rotation = world_to_cam[:3, :3]
    if not is_rotation(rotation):
        raise DatasetFormatError(
            path, "a rotation (orthonormal, det +1) in the extrinsic's first 3 columns", line=lines[0], found=str(rotation.tolist())
        )


def is_rotation(matrix: np.ndarray, tolerance: float = ROTATION_TOLERANCE) -> bool:
    """Whether ``matrix (3, 3)`` is orthonormal with determinant +1, to ``tolerance``."""
    if not np.abs(matrix).max() <= 1.0 + tolerance:  # entries of a rotation are in [-1, 1]; huge ones would overflow below
        return False
    return bool(np.abs(matrix @ matrix.T - np.eye(3)).max() <= tolerance and np.linalg.det(matrix) > 0)


def _check_intrinsic(path: Path, K: np.ndarray, lines: list[int]) -> None:
    for row, name in ((0, "fx"), (1, "fy")):
        if not K[row, row] > 0:
            raise DatasetFormatError(path, f"a positive focal length {name} in the intrinsic", line=lines[row], found=repr(K[row, row]))
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise DatasetFormatError(path, "the intrinsic's last row 0 0 1", line=lines[2], found=str(K[2].tolist()))


def _fmt(value: float) -> str:
    return repr(float(value)) if not float(value).is_integer() else str(float(value))


class _Cursor:
    """Walks the non-blank lines of a text file, remembering line numbers for errors."""

    def __init__(self, path: Path, lines: list[str]):
        self.path = path
        self.lines = lines
        self.index = 0
        self.line_no = 0

    def next_tokens(self, expected: str) -> list[str]:
        while self.index < len(self.lines):
            self.index += 1
            tokens = self.lines[self.index - 1].split()
            if tokens:
                self.line_no = self.index
                return tokens
        raise DatasetFormatError(self.path, expected, line=len(self.lines) + 1, found="end of file")

    def expect_word(self, word: str) -> None:
        tokens = self.next_tokens(f"the word '{word}'")
        if tokens[0].lower() != word:
            raise DatasetFormatError(self.path, f"the word '{word}'", line=self.line_no, found=repr(" ".join(tokens)))

    def matrix(self, rows: int, cols: int, name: str) -> tuple[np.ndarray, list[int]]:
        """A ``rows x cols`` matrix, one row per line, and the line of each row."""
        values, lines = [], []
        for i in range(rows):
            values.append(self.numbers(cols, f"row {i + 1} of the {rows}x{cols} {name}"))
            lines.append(self.line_no)
        return np.array(values), lines

    def numbers(self, count: int | tuple[int, ...], expected: str) -> list[float]:
        counts = (count,) if isinstance(count, int) else count
        tokens = self.next_tokens(expected)
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            raise DatasetFormatError(self.path, f"{expected} (numbers)", line=self.line_no, found=repr(" ".join(tokens))) from None
        if not all(math.isfinite(v) for v in values):
            raise DatasetFormatError(self.path, f"{expected} (finite numbers)", line=self.line_no, found=repr(" ".join(tokens)))
        if len(values) not in counts:
            wanted = " or ".join(str(c) for c in counts)
            raise DatasetFormatError(self.path, f"{wanted} numbers: {expected}", line=self.line_no, found=f"{len(values)} numbers")
        return values
