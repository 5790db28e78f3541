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

import math
import os
from pathlib import Path

from umvs.errors import DatasetFormatError
from umvs.io.atomic import atomic_write_text
from umvs.io.layouts import read_text_lines

#: ref view id -> [(source view id, score), ...] best first, as stored.
ViewPairs = dict[int, list[tuple[int, float]]]


def read_pairs(path: str | os.PathLike, num_views: int | None = None) -> ViewPairs:
    """Read ``pair.txt``; raises :class:`DatasetFormatError` naming the line for
    counts that don't match, a view listed as its own source, a source listed twice,
    non-finite scores, and (with ``num_views``) ids outside ``0 .. num_views - 1``."""
    path = Path(path)
    lines = read_text_lines(path, "a pair.txt view-selection file")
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
        ref = _view_id(path, ref_line, _int(path, ref_line, ref_tokens, "a reference view id"), num_views)
        if ref in pairs:
            raise DatasetFormatError(path, "each reference view once", line=ref_line, found=f"view {ref} again")
        pairs[ref] = _sources(path, *body[2 * i + 1], ref, num_views)
    return pairs


def write_pairs(path: str | os.PathLike, pairs: ViewPairs) -> Path:
    """Write ``pairs`` as ``pair.txt`` (atomically), views in key order."""
    rows = [str(len(pairs))]
    for ref in sorted(pairs):
        rows.append(str(ref))
        sources = pairs[ref]
        rows.append(" ".join([str(len(sources))] + [f"{src} {float(score)!r}" for src, score in sources]))
    return atomic_write_text(path, "\n".join(rows) + "\n")


def _sources(path: Path, line_no: int, tokens: list[str], ref: int, num_views: int | None) -> list[tuple[int, float]]:
    k = _int(path, line_no, tokens[:1], "the number of source views")
    if len(tokens) != 1 + 2 * k:
        raise DatasetFormatError(path, f"{k} (id, score) pairs after the count {k}", line=line_no, found=f"{len(tokens) - 1} numbers")
    try:
        sources = [(int(tokens[1 + 2 * j]), float(tokens[2 + 2 * j])) for j in range(k)]
    except ValueError:
        raise DatasetFormatError(path, "integer ids and numeric scores", line=line_no, found=" ".join(tokens)) from None
    seen = set()
    for src, score in sources:
        _view_id(path, line_no, src, num_views)
        if src == ref:
            raise DatasetFormatError(path, f"source views of view {ref} other than itself", line=line_no, found=f"{ref} as its own source")
        if src in seen:
            raise DatasetFormatError(path, f"each source view of view {ref} once", line=line_no, found=f"source {src} again")
        if not math.isfinite(score):
            raise DatasetFormatError(path, "finite scores", line=line_no, found=f"{score} for source {src}")
        seen.add(src)
    return sources


def _view_id(path: Path, line_no: int, view: int, num_views: int | None) -> int:
    if view < 0 or (num_views is not None and view >= num_views):
        expected = "non-negative view ids" if num_views is None else f"view ids in 0 .. {num_views - 1} ({num_views} views)"
        raise DatasetFormatError(path, expected, line=line_no, found=str(view))
    return view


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
