"""Write files so that nothing half-written is ever left under the final name.

A write that fails for want of room or rights raises :class:`~umvs.errors.OutputError`
naming the final path (never the temp name).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from umvs.errors import OutputError

#: Errors of the output itself (rather than of an input read inside the ``with``).
_OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EEXIST}


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path beside ``path`` (same suffix, so writers that look at the
    extension still work); on success it is renamed to ``path``, on error removed.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
        >>> with atomic_path(target) as tmp:
        ...     _ = tmp.write_text("hello")
        >>> target.read_text()
        'hello'
    """
    path = Path(path)
    with _as_output_error(path):
        make_dirs(path.parent)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with _as_output_error(path, tmp):
            yield tmp
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
            os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temp file, then rename."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temp file, then rename."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp folder beside ``path``; on success it replaces ``path`` whole."""
    path = Path(path)
    with _as_output_error(path):
        make_dirs(path.parent)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        with _as_output_error(path, tmp):
            yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give what mkdir() would
        if path.exists():
            # Move the old folder aside first, so a crash leaves one of the two whole.
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def make_dirs(folder: str | os.PathLike) -> Path:
    """``mkdir -p`` that raises :class:`OutputError` naming the folder (or the file in
    its way) instead of a bare ``OSError``."""
    folder = Path(folder)
    with _as_output_error(folder):
        for parent in (folder, *folder.parents):
            if parent.exists() and not parent.is_dir():
                raise OutputError(folder, f"{parent} is a file, not a folder")
            if parent.exists():
                break
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OutputError(folder, "the folder is not writable")
    return folder


@contextlib.contextmanager
def _as_output_error(path: Path, tmp: Path | None = None) -> Iterator[None]:
    try:
        yield
    except OutputError:
        raise
    except OSError as exc:
        mine = exc.filename is None or tmp is None or Path(exc.filename) == tmp or str(exc.filename).startswith(str(tmp))
        if exc.errno in _OUTPUT_ERRNOS and mine:
            raise OutputError(path, exc.strerror or str(exc)) from None
        raise


def _umask() -> int:
    """The process umask, read without changing it (``os.umask`` would, for a moment,
    for every thread)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no /proc: the old way
    os.umask(mask)
    return mask
