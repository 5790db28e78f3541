"""Training checkpoints: one ``checkpoint.pt`` per epoch holding the model, optimizer,
scheduler, epoch, step and config, loadable with ``torch.load(weights_only=True)``.

The model entry uses the public MVSNet / CasMVSNet convention ``{'model': state_dict,
...}`` so a backbone checkpoint of ours loads where theirs does and vice versa. torch
is imported lazily, so a job that only needs :data:`CHECKPOINT_FILE` does not load it.

Example:
    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.Adam(model.parameters())
    >>> path = save_checkpoint(tempfile.mkdtemp(), model=model, optimizer=opt, epoch=1, step=10, config={"lr": 1e-3})
    >>> load_checkpoint(path)["epoch"]
    1
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_path

if TYPE_CHECKING:
    import torch

#: The file name of a checkpoint inside its folder (a Ray Train checkpoint folder).
CHECKPOINT_FILE = "checkpoint.pt"

#: Bumped when the checkpoint's content changes incompatibly.
CHECKPOINT_VERSION = 1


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
    with atomic_path(path) as tmp:
        torch.save(content, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint (a file, or a folder holding ``checkpoint.pt``) with
    ``weights_only=True``."""
    import torch

    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise MissingFileError(path, "a checkpoint file")
    try:
        content = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises pickle/zip/runtime errors for bad files
        raise DatasetFormatError(path, "a torch checkpoint readable with weights_only=True", found=f"{type(exc).__name__}: {exc}") from None
    if not isinstance(content, dict) or "model" not in content:
        raise DatasetFormatError(path, "a checkpoint dict with a 'model' entry")
    return content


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


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare module inside DDP / DataParallel wrappers."""
    import torch

    while hasattr(model, "module") and isinstance(model.module, torch.nn.Module):
        model = model.module
    return model
