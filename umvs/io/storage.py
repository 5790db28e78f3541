"""Files on a local disk or on any filesystem pyarrow knows (``s3://``, ``gs://``,
``hdfs://`` …), named by one string.

A *target* is a local path (``str`` or ``os.PathLike``) or a URI. Local targets keep
the behaviour of :mod:`pathlib` and :mod:`umvs.io.atomic` exactly (the same temp names
and renames); a URI goes through ``pyarrow.fs``. :func:`join` keeps the kind: a
:class:`~pathlib.Path` under a local root, a URI string under a URI.

Writes are atomic either way: a local file is written under a temp name and renamed;
an object store publishes an object only when its upload completes, so a reader sees
the old object or the whole new one, never a part.

Code that writes or reads whole folders of local files (PFMs, PLYs, PNGs) works on a
URI through :func:`staged` (files written in a local folder, published under the URI
when the block ends) and :func:`local_folder` / :func:`local_file` (a local copy to
read); on a local target both are the target itself.

S3 endpoints: where the URI's query gives none, ``AWS_ENDPOINT_URL_S3`` or
``AWS_ENDPOINT_URL`` (the AWS SDKs' variables, which pyarrow itself does not read)
name the server, e.g. a MinIO or moto server on loopback; ``AWS_REGION`` /
``AWS_DEFAULT_REGION`` its region. Credentials come from the usual AWS sources.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator, Union
from urllib.parse import urlsplit

from umvs.io.atomic import atomic_write_bytes

__all__ = [
    "Target",
    "absolute",
    "exists",
    "filesystem",
    "forwarded_env",
    "is_dir",
    "is_file",
    "is_uri",
    "join",
    "list_dir",
    "local_file",
    "local_folder",
    "location",
    "name",
    "read_bytes",
    "rebase",
    "remove",
    "sha256",
    "size",
    "staged",
    "upload",
    "write_bytes",
]

Target = Union[str, "os.PathLike[str]"]

#: Environment variables that name an S3 endpoint, first found wins.
S3_ENDPOINT_ENV = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
#: Region when the environment names none (S3-compatible servers accept any).
DEFAULT_S3_REGION = "us-east-1"
#: AWS settings a process that writes to S3 needs from its driver's environment.
S3_ENV = (*S3_ENDPOINT_ENV, "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_REGION", "AWS_DEFAULT_REGION")

_FILESYSTEMS: dict[tuple, Any] = {}


def is_uri(target: Target) -> bool:
    """True for ``scheme://…`` other than ``file://`` (a local path)."""
    return isinstance(target, str) and "://" in target and not target.startswith("file://")


def _local(target: Target) -> Path:
    """A local target as a :class:`Path` (``file://`` dropped)."""
    text = os.fspath(target)
    return Path(text[len("file://") :] if text.startswith("file://") else text)


def location(given: Target) -> Path | str:
    """A local target as a :class:`Path`; a URI as given, without a trailing ``/``."""
    return str(given).rstrip("/") if is_uri(given) else _local(given)


def absolute(given: Target) -> Path | str:
    """:func:`location`, a local one resolved to an absolute path."""
    found = location(given)
    return found if isinstance(found, str) else found.resolve()


def join(root: Target, *names: str) -> Path | str:
    """``root / name / …``: a :class:`Path` for a local root, a URI for a URI."""
    if is_uri(root):
        return "/".join([str(root).rstrip("/"), *(name.strip("/") for name in names)])
    return _local(root).joinpath(*names)


def filesystem(target: Target) -> tuple[Any, str]:
    """``(pyarrow filesystem, path inside it)`` of a URI (one filesystem object per
    scheme, host and endpoint); local targets get pyarrow's local filesystem."""
    import pyarrow.fs as pafs

    if not is_uri(target):
        return pafs.LocalFileSystem(), str(absolute(target))
    uri = str(target)
    parts = urlsplit(uri)
    path = (parts.netloc + parts.path).rstrip("/")
    if parts.scheme == "s3" and not parts.query:
        endpoint = next((os.environ[name] for name in S3_ENDPOINT_ENV if os.environ.get(name)), None)
        region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or DEFAULT_S3_REGION
        keys = {
            "access_key": os.environ.get("AWS_ACCESS_KEY_ID"),
            "secret_key": os.environ.get("AWS_SECRET_ACCESS_KEY"),
            "session_token": os.environ.get("AWS_SESSION_TOKEN"),
        }
        key = ("s3", endpoint, region, *keys.values())
        if key not in _FILESYSTEMS:
            # credentials given explicitly where the environment has them: the filesystem
            # then carries them when pickled to Ray Train's controller and workers, whose
            # nodes may lack them (else each process finds its own: its node's role)
            given = {name: value for name, value in keys.items() if value} if keys["access_key"] and keys["secret_key"] else {}
            _FILESYSTEMS[key] = pafs.S3FileSystem(endpoint_override=endpoint, region=region, **given)
        return _FILESYSTEMS[key], path
    return pafs.FileSystem.from_uri(uri)


def forwarded_env(*targets: Target | None) -> dict[str, str]:
    """The S3 settings of this process's environment (:data:`S3_ENV`: endpoint, region,
    credentials) that a Ray worker reading or writing one of ``targets`` needs and its
    node may lack; empty where none of them is a URI."""
    if not any(target and is_uri(target) for target in targets):
        return {}
    return {name: os.environ[name] for name in S3_ENV if os.environ.get(name)}


def _info(target: Target):
    fs, path = filesystem(target)
    return fs.get_file_info(path)


def exists(target: Target) -> bool:
    if not is_uri(target):
        return _local(target).exists()
    import pyarrow.fs as pafs

    return _info(target).type != pafs.FileType.NotFound


def is_file(target: Target) -> bool:
    if not is_uri(target):
        return _local(target).is_file()
    import pyarrow.fs as pafs

    return _info(target).type == pafs.FileType.File


def is_dir(target: Target) -> bool:
    """A folder; on an object store, a prefix that holds objects (or a bucket)."""
    if not is_uri(target):
        return _local(target).is_dir()
    import pyarrow.fs as pafs

    return _info(target).type == pafs.FileType.Directory


def list_dir(target: Target) -> list[tuple[str, bool]]:
    """``(name, is a folder)`` of each entry directly under ``target``, sorted by
    name; empty where there is no such folder."""
    if not is_uri(target):
        folder = _local(target)
        return sorted((p.name, p.is_dir()) for p in folder.iterdir()) if folder.is_dir() else []
    import pyarrow.fs as pafs

    fs, path = filesystem(target)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True, recursive=False))
    return sorted((info.base_name, info.type == pafs.FileType.Directory) for info in infos)


def read_bytes(target: Target) -> bytes:
    """The file's bytes; :class:`FileNotFoundError` when there is none."""
    if not is_uri(target):
        return _local(target).read_bytes()
    fs, path = filesystem(target)
    with fs.open_input_stream(path) as stream:  # pyarrow raises FileNotFoundError for a missing object
        return stream.read()


def write_bytes(target: Target, data: bytes) -> Path | str:
    """Write ``data`` to ``target`` atomically (see the module docstring); returns it."""
    if not is_uri(target):
        return atomic_write_bytes(_local(target), data)
    fs, path = filesystem(target)
    with fs.open_output_stream(path) as stream:
        stream.write(data)
    return str(target)


def remove(target: Target) -> None:
    """Delete a file or a whole folder; nothing when there is none."""
    if not is_uri(target):
        local = _local(target)
        if local.is_dir():
            shutil.rmtree(local)
        elif local.exists():
            local.unlink()
        return
    import pyarrow.fs as pafs

    fs, path = filesystem(target)
    kind = fs.get_file_info(path).type
    if kind == pafs.FileType.Directory:
        fs.delete_dir(path)
    elif kind == pafs.FileType.File:
        fs.delete_file(path)


def size(target: Target) -> int:
    if not is_uri(target):
        return _local(target).stat().st_size
    return int(_info(target).size)


def sha256(target: Target) -> str:
    """SHA-256 of a file's bytes."""
    if not is_uri(target):
        with open(_local(target), "rb") as file:
            return hashlib.file_digest(file, "sha256").hexdigest()
    return hashlib.sha256(read_bytes(target)).hexdigest()


def name(target: Target) -> str:
    """The file (or folder) name of a path or a URI."""
    return str(target).rstrip("/").replace(os.sep, "/").rsplit("/", 1)[-1]


def upload(folder: str | os.PathLike, target: Target, last: str | None = None) -> None:
    """Write every file under the local ``folder`` to the same relative name under
    ``target``, each whole (:func:`write_bytes`), in name order; files named ``last``
    after all others (a reader that looks for it finds the rest already there)."""
    files = sorted((path for path in Path(folder).rglob("*") if path.is_file()), key=lambda path: (path.name == last, str(path)))
    for path in files:
        write_bytes(join(target, *path.relative_to(folder).parts), path.read_bytes())


@contextlib.contextmanager
def staged(target: Target) -> Iterator[Path]:
    """A local folder in which to write the files of folder ``target``.

    A local ``target`` is itself the folder (created; its writers' own atomic writes
    apply). For a URI it is a new temp folder: when the block ends without an error,
    each file in it is uploaded to the same relative name under ``target`` (each
    object published whole, see the module docstring) and the temp folder is removed;
    on an error nothing is uploaded. Files already under ``target`` stay.
    """
    if not is_uri(target):
        folder = _local(target)
        folder.mkdir(parents=True, exist_ok=True)
        yield folder
        return
    folder = Path(tempfile.mkdtemp(prefix="umvs-staged-"))
    try:
        yield folder
        upload(folder, target)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def rebase(path: Target, folder: Target, target: Target) -> Path | str:
    """Where ``path``, a file under the :func:`staged` ``folder`` of ``target``, ends
    up: the same relative name under ``target``."""
    return join(target, *Path(path).relative_to(folder).parts)


def _download(target: str, folder: Path) -> None:
    """Copy every file under the URI ``target`` into ``folder`` (same relative names)."""
    import pyarrow.fs as pafs

    fs, root = filesystem(target)
    for info in fs.get_file_info(pafs.FileSelector(root, allow_not_found=True, recursive=True)):
        if info.type == pafs.FileType.File:
            local = folder.joinpath(*info.path[len(root) :].strip("/").split("/"))
            local.parent.mkdir(parents=True, exist_ok=True)
            with fs.open_input_stream(info.path) as stream:
                local.write_bytes(stream.read())


@contextlib.contextmanager
def local_folder(target: Target, *names: str) -> Iterator[Path]:
    """Folder ``target`` (only its subfolders ``names``, where given) as a local folder
    for the ``with`` block: a local ``target`` itself, else a temp copy of its files
    (removed after the block). A name with no files gives no folder."""
    if not is_uri(target):
        yield _local(target)
        return
    folder = Path(tempfile.mkdtemp(prefix="umvs-fetched-"))
    try:
        for name in names or ("",):
            _download(str(join(target, name)) if name else str(target), folder / name if name else folder)
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def local_file(target: Target) -> Iterator[Path]:
    """File ``target`` as a local file for the ``with`` block: a local ``target``
    itself, else a temp copy with the same name (removed after the block);
    :class:`FileNotFoundError` when there is none."""
    if not is_uri(target):
        yield _local(target)
        return
    folder = Path(tempfile.mkdtemp(prefix="umvs-fetched-"))
    try:
        local = folder / name(target)
        local.write_bytes(read_bytes(target))
        yield local
    finally:
        shutil.rmtree(folder, ignore_errors=True)
