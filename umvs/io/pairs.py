"""MVSNet view selection files (``pair.txt``).

Layout: the number of views ``N`` on the first line, then per view a line with the
reference id and a line ``k src score src score ...``.

Example:
    >>> import tempfile, pathlib
    >>> pairs = {0: [(1, 0.9), (2, 0.5)], 1: [(0, 0.9)], 2: [(0, 0.5)]}
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "pair.txt"
    >>> read_pairs(write_pairs(path, pairs)) == pairs
    True
"""

from __future__ import annotations

import os
from pathlib import Path

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_write_text

#: ref view id -> [(source view id, score), ...] best first, as stored.
ViewPairs = dict[int, list[tuple[int, float]]]


def read_pairs(path: str | os.PathLike) -> ViewPairs:
    """Read ``pair.txt``; counts that don't match raise :class:`DatasetFormatError`
    naming the line."""
    path = Path(path)
    try:
        lines = [line for line in path.read_text().splitlines()]
    except FileNotFoundError:
        raise MissingFileError(path, "a pair.txt view-selection file") from None
    numbered = [(i + 1, line.split()) for i, line in enumerate(lines) if line.strip()]
    if not numbered:
        raise DatasetFormatError(path, "the number of views on the first line", line=1, found="an empty file")
    line_no, tokens = numbered[0]
    count = _int(path, line_no, tokens, "the number of views")
    body = numbered[1:]
    if len(body) != 2 * count:
        raise DatasetFormatError(path, f"{2 * count} lines after the header for {count} views", line=line_no, found=f"{len(body)} lines")
    pairs: ViewPairs = {}
    for i in range(count):
        ref_line, ref_tokens = body[2 * i]
        ref = _int(path, ref_line, ref_tokens, "a reference view id")
        if ref in pairs:
            raise DatasetFormatError(path, "each reference view once", line=ref_line, found=f"view {ref} again")
        src_line, src_tokens = body[2 * i + 1]
        k = _int(path, src_line, src_tokens[:1], "the number of source views")
        if len(src_tokens) != 1 + 2 * k:
            raise DatasetFormatError(
                path, f"{k} (id, score) pairs after the count {k}", line=src_line, found=f"{len(src_tokens) - 1} numbers"
            )
        try:
            pairs[ref] = [(int(src_tokens[1 + 2 * j]), float(src_tokens[2 + 2 * j])) for j in range(k)]
        except ValueError:
            raise DatasetFormatError(path, "integer ids and numeric scores", line=src_line, found=" ".join(src_tokens)) from None
    return pairs


def write_pairs(path: str | os.PathLike, pairs: ViewPairs) -> Path:
    """Write ``pairs`` as ``pair.txt`` (atomically), views in key order."""
    rows = [str(len(pairs))]
    for ref in sorted(pairs):
        rows.append(str(ref))
        sources = pairs[ref]
        rows.append(" ".join([str(len(sources))] + [f"{src} {float(score)!r}" for src, score in sources]))
    return atomic_write_text(path, "\n".join(rows) + "\n")


def _int(path: Path, line_no: int, tokens: list[str], expected: str) -> int:
    if len(tokens) != 1:
        raise DatasetFormatError(path, f"{expected} alone on the line", line=line_no, found=repr(" ".join(tokens)))
    try:
        value = int(tokens[0])
    except ValueError:
        raise DatasetFormatError(path, f"{expected} (an integer)", line=line_no, found=repr(tokens[0])) from None
    if value < 0:
        raise DatasetFormatError(path, f"{expected} (non-negative)", line=line_no, found=str(value))
    return value
