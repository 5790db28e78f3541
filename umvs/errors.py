"""The project's one family of errors.

Every error a user can cause with bad input is a :class:`UMVSError`, and says where
the problem is (file, line or field) and what was expected, so that a message read in
a Ray worker's log is enough to fix the input.

Example:
    >>> err = DatasetFormatError("scan1/cams/00000000_cam.txt", "4 rows of the extrinsic", line=3, found="2 numbers")
    >>> str(err)
    'scan1/cams/00000000_cam.txt, line 3: expected 4 rows of the extrinsic, found 2 numbers'
"""

from __future__ import annotations

import os
from typing import Any, Sequence


class UMVSError(Exception):
    """Base class of every error this project raises for bad input or bad state."""


class DatasetFormatError(UMVSError, ValueError):
    """A file or folder does not hold what its format says (``line``: 1-based)."""

    def __init__(self, path: str | os.PathLike, expected: str, line: int | None = None, found: str | None = None):
        self.path = str(path)
        self.expected = expected
        self.line = line
        self.found = found
        where = self.path if line is None else f"{self.path}, line {line}"
        message = f"{where}: expected {expected}"
        if found is not None:
            message += f", found {found}"
        super().__init__(message)

    def __reduce__(self):  # keep the fields when the error crosses a Ray process boundary
        return (type(self), (self.path, self.expected, self.line, self.found))


class MissingFileError(DatasetFormatError, FileNotFoundError):
    """A file that a layout requires is not on disk."""

    def __init__(self, path: str | os.PathLike, expected: str = "this file to exist", line: int | None = None, found: str | None = None):
        super().__init__(path, expected, line=line, found=found)


class ShapeError(UMVSError, ValueError):
    """A tensor or array does not have the shape a function needs.

    Example:
        >>> str(ShapeError("depth", "(B, H, W)", (2, 1, 8, 8)))
        'depth: expected shape (B, H, W), got (2, 1, 8, 8)'
    """

    def __init__(self, name: str, expected: str, actual: Sequence[int] | Any):
        self.name = name
        self.expected = expected
        self.actual = tuple(actual) if not isinstance(actual, str) else actual
        super().__init__(f"{name}: expected shape {expected}, got {self.actual}")

    def __reduce__(self):
        return (type(self), (self.name, self.expected, self.actual))


class ConfigError(UMVSError, ValueError):
    """A configuration field is unknown, of the wrong type, or out of range.

    Example:
        >>> str(ConfigError("train.lr", "a positive float", "-1"))
        'config field train.lr: expected a positive float, got -1'
    """

    def __init__(self, field: str, expected: str, got: Any = None, source: str | None = None):
        self.field = field
        self.expected_text = expected
        self.got = got
        self.source = source
        prefix = f"{source}: " if source else ""
        message = f"{prefix}config field {field}: expected {expected}"
        if got is not None:
            message += f", got {got}"
        super().__init__(message)

    def __reduce__(self):
        return (type(self), (self.field, self.expected_text, self.got, self.source))


class OutputError(UMVSError, OSError):
    """An output cannot be written (a folder that is a file, no permission, a full disk):
    names the output, never a temp file of the write."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: cannot write: {reason}")

    def __str__(self) -> str:
        return self.args[0]

    def __reduce__(self):
        return (type(self), (self.path, self.reason))


def check_shape(name: str, tensor: Any, ndim: int, expected: str) -> None:
    """Raise :class:`ShapeError` unless ``tensor`` has ``ndim`` dimensions.

    Example:
        >>> import numpy as np
        >>> check_shape("depth", np.zeros((1, 4, 4)), 3, "(B, H, W)")
    """
    if len(tensor.shape) != ndim:
        raise ShapeError(name, expected, tuple(tensor.shape))


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message, or its type's name where it has none."""
    return (str(exc).splitlines() or [type(exc).__name__])[0]
