"""Training checkpoints: one ``checkpoint.pt`` per epoch holding the model, optimizer,
scheduler, epoch, step and config, loadable with ``torch.load(weights_only=True)``.

The model entry uses the public MVSNet / CasMVSNet convention ``{'model': state_dict,
...}`` so a backbone checkpoint of ours loads where theirs does and vice versa. torch
is imported lazily, so a job that only needs :data:`CHECKPOINT_FILE` does not load it.
A checkpoint on an object store (``s3://…/checkpoint_000001``, where Ray Train's
``storage`` is a URI) loads through :func:`fetched`: a temp copy of its file and record.

Example:
    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.Adam(model.parameters())
    >>> path = save_checkpoint(tempfile.mkdtemp(), model=model, optimizer=opt, epoch=1, step=10, config={"lr": 1e-3})
    >>> load_checkpoint(path)["epoch"]
    1
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator

from umvs.errors import DatasetFormatError, MissingFileError, UMVSError
from umvs.io import storage
from umvs.io.atomic import atomic_dir, atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:
    import torch

#: The file name of a checkpoint inside its folder (a Ray Train checkpoint folder).
CHECKPOINT_FILE = "checkpoint.pt"

#: Beside each checkpoint file: its SHA-256 in ``sha256sum`` format (``sha256sum -c``
#: checks it), verified on load; torch.load itself reads a flipped byte silently.
DIGEST_SUFFIX = ".sha256"

#: Bumped when the checkpoint's content changes incompatibly.
CHECKPOINT_VERSION = 1

#: A committed checkpoint folder of a run: ``checkpoint_000003`` for epoch 3 (the
#: name both runtimes give it). Commits in progress are hidden: ``.checkpoint_*``.
CHECKPOINT_DIR = re.compile(r"^checkpoint_(\d{6})$")

#: What the training loop reads back to resume a run.
RESUME_KEYS = ("model", "optimizer", "scheduler", "epoch", "step")

log = logging.getLogger(__name__)


def save_checkpoint(
    folder: str | os.PathLike,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    scaler: Any | None = None,
    epoch: int,
    step: int,
    config: dict,
    extra: dict | None = None,
    network: dict | None = None,
) -> Path:
    """Write ``folder/checkpoint.pt`` atomically and return its path. ``model`` may be
    wrapped in DDP; the saved names are those of the bare module. ``network``
    (``{"name", "config"}``, :func:`umvs.train.loading.network_spec`) describes the
    network so that :func:`umvs.train.loading.load_model` rebuilds it."""
    import torch

    content = {
        "version": CHECKPOINT_VERSION,
        "model": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "epoch": int(epoch),
        "step": int(step),
        "config": config,
        "extra": extra or {},
    }
    if network is not None:
        content["network"] = network
    path = Path(folder) / CHECKPOINT_FILE
    buffer = io.BytesIO()  # serialised in memory: torch's own file writer hides ENOSPC in a RuntimeError
    torch.save(content, buffer)
    data = buffer.getvalue()
    atomic_write_bytes(path, data)
    atomic_write_text(_digest_file(path), f"{hashlib.sha256(data).hexdigest()}  {path.name}\n")
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint (a file, or a folder holding ``checkpoint.pt``) with
    ``weights_only=True``."""
    import torch

    if storage.is_uri(path):
        with fetched(str(path)) as local:
            return load_checkpoint(local, map_location)
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise MissingFileError(path, "a checkpoint file")
    verify_digest(path)
    try:
        content = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises pickle/zip/runtime errors for bad files
        raise DatasetFormatError(path, "a torch checkpoint readable with weights_only=True", found=f"{type(exc).__name__}: {exc}") from None
    if not isinstance(content, dict) or "model" not in content:
        raise DatasetFormatError(path, "a checkpoint dict with a 'model' entry")
    return content


def fetch(uri: str) -> Path:
    """Copy the checkpoint at ``uri`` (its folder or its ``checkpoint.pt``, on any
    filesystem :mod:`umvs.io.storage` knows) and its SHA-256 record into a new temp
    folder; returns the folder (the caller removes it)."""
    source = uri if storage.is_file(uri) else storage.join(uri, CHECKPOINT_FILE)
    try:
        data = storage.read_bytes(source)
    except FileNotFoundError:
        raise MissingFileError(source, f"a checkpoint file (a checkpoint folder holding {CHECKPOINT_FILE}, or the file)") from None
    folder = Path(tempfile.mkdtemp(prefix="umvs-checkpoint-"))
    (folder / CHECKPOINT_FILE).write_bytes(data)
    try:
        (folder / f"{CHECKPOINT_FILE}{DIGEST_SUFFIX}").write_bytes(storage.read_bytes(f"{source}{DIGEST_SUFFIX}"))
    except FileNotFoundError:  # a checkpoint without the record (verify_digest lets it pass)
        pass
    return folder


@contextlib.contextmanager
def fetched(uri: str) -> Iterator[Path]:
    """:func:`fetch` for the ``with`` block: the temp folder is removed after it."""
    folder = fetch(uri)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def verify_digest(path: str | os.PathLike) -> None:
    """Raise :class:`DatasetFormatError` unless ``path`` has the SHA-256 recorded beside
    it (a checkpoint without the record, e.g. a downloaded one, passes)."""
    path = Path(path)
    record = _digest_file(path)
    if not record.is_file():
        return
    expected = record.read_text(errors="replace").split(maxsplit=1)[0] if record.stat().st_size else ""
    if _sha256(path) != expected:
        found = "other bytes (damaged or changed after it was written)"
        raise DatasetFormatError(path, f"the bytes whose SHA-256 is in {record.name}", found=found)


def _digest_file(path: Path) -> Path:
    return path.with_name(path.name + DIGEST_SUFFIX)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_resumable(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """:func:`load_checkpoint`, and the content has every entry of :data:`RESUME_KEYS`.

    Raises:
        MissingFileError, DatasetFormatError: naming the file.
    """
    content = load_checkpoint(path, map_location)
    missing = [key for key in RESUME_KEYS if content.get(key) is None]
    if missing or not all(isinstance(content[key], int) for key in ("epoch", "step")):
        found = "missing " + ", ".join(missing) if missing else f"epoch {content['epoch']!r}, step {content['step']!r}"
        raise DatasetFormatError(
            _file(path), "a training checkpoint with " + ", ".join(RESUME_KEYS) + " (integer epoch and step)", found=found
        )
    return content


def checkpoint_folders(run_folder: str | os.PathLike) -> list[Path | str]:
    """The committed checkpoint folders of a run, oldest first: paths, or URIs where
    ``run_folder`` is one (Ray Train's ``storage_path`` given as a URI)."""
    if storage.is_uri(run_folder):
        return [storage.join(run_folder, name) for name, folder in storage.list_dir(run_folder) if folder and CHECKPOINT_DIR.match(name)]
    folder = Path(run_folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if CHECKPOINT_DIR.match(p.name) and p.is_dir())


def newest_intact(folders: Iterable[Path | str], map_location: str | torch.device = "cpu") -> tuple[Path | str, dict] | None:
    """The newest of ``folders`` (oldest first) whose checkpoint loads for resuming,
    with its content; each newer one is skipped with a warning naming it and why."""
    for folder in reversed(list(folders)):
        try:
            return folder, load_resumable(folder, map_location)
        except UMVSError as exc:
            log.warning("skipping the damaged checkpoint %s: %s", _file(folder), exc)
    return None


def commit_checkpoint(source: str | os.PathLike, target: str | os.PathLike) -> Path | str:
    """Copy the folder ``source`` to ``target`` in one rename: a hidden temp folder
    beside ``target`` is filled, then renamed (a crash leaves the old ``target`` or the
    new one, never a part). On an object store (``target`` a URI) each file is uploaded
    whole, :data:`CHECKPOINT_FILE` last: a folder without it is no checkpoint, and one
    with it has its SHA-256 record beside it (:func:`newest_intact` skips any other)."""
    if storage.is_uri(target):
        storage.upload(source, target, last=CHECKPOINT_FILE)
        return storage.location(target)
    with atomic_dir(target) as tmp:
        shutil.copytree(source, tmp, dirs_exist_ok=True)
    return Path(target)


def remove_uncommitted(run_folder: str | os.PathLike) -> None:
    """Remove what a crash in :func:`commit_checkpoint` left in ``run_folder``; only
    the run's single writer may call it, before it writes. (An object store keeps no
    temp folders: :func:`commit_checkpoint` uploads in place.)"""
    if storage.is_uri(run_folder):
        return
    folder = Path(run_folder)
    if folder.is_dir():
        for leftover in folder.glob(".checkpoint_*"):
            if leftover.is_dir() and leftover.suffix in (".tmp", ".old"):
                shutil.rmtree(leftover, ignore_errors=True)


def checkpoint_hash(path: str | os.PathLike) -> str:
    """SHA-256 of the model weights in a checkpoint (not of the file: the optimizer
    state and epoch do not change the hash), so label sets can name their model."""
    import torch

    state = load_checkpoint(path)["model"]
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name]
        digest.update(name.encode())
        if isinstance(tensor, torch.Tensor):
            digest.update(str(tuple(tensor.shape)).encode())
            digest.update(str(tensor.dtype).encode())
            digest.update(tensor.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _file(path: str | os.PathLike) -> Path | str:
    if storage.is_uri(path):
        return str(path) if str(path).endswith(CHECKPOINT_FILE) else storage.join(path, CHECKPOINT_FILE)
    path = Path(path)
    return path / CHECKPOINT_FILE if path.is_dir() else path


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare module inside DDP / DataParallel wrappers."""
    import torch

    while hasattr(model, "module") and isinstance(model.module, torch.nn.Module):
        model = model.module
    return model
