"""Public MVSNet / CasMVSNet weights into a backbone: :func:`load_backbone_checkpoint`
(MVSNet_pytorch / cascade-stereo ``{'model': state_dict, ...}`` checkpoints, strictly)
and :func:`check_state_dict` (what differs between a state_dict and a module)."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn as nn

from umvs.errors import DatasetFormatError, MissingFileError

__all__ = ["DDP_PREFIX", "check_state_dict", "load_backbone_checkpoint"]

#: Prefix that ``DistributedDataParallel`` puts before every key.
DDP_PREFIX = "module."


def load_backbone_checkpoint(source: str | os.PathLike | Mapping[str, Any], model: nn.Module) -> dict[str, Any]:
    """Load a public MVSNet/CasMVSNet checkpoint into ``model``'s backbone, strictly.

    Accepts a path (read with ``torch.load(..., weights_only=True)`` onto the CPU), a
    checkpoint dict ``{'model': state_dict, ...}``, or a bare state_dict. A leading
    ``module.`` (DDP) is stripped; BatchNorm ``num_batches_tracked`` buffers that
    checkpoints of torch < 0.4.1 lack are filled with 0.

    Args:
        source: the checkpoint.
        model: an :class:`UncertaintyMVS` (loads into ``.backbone``) or a backbone.

    Returns:
        The checkpoint's other top-level entries (e.g. ``epoch``), ``{}`` for a bare
        state_dict.

    Raises:
        MissingFileError: the path does not exist.
        DatasetFormatError: unreadable, or keys/shapes differ from the backbone's
            (the message lists missing, unexpected and mis-shaped keys).
    """
    from umvs.models.aleatoric import UncertaintyMVS

    where = str(source) if isinstance(source, (str, os.PathLike)) else "<state_dict>"
    checkpoint = _read_checkpoint(source) if isinstance(source, (str, os.PathLike)) else source
    if not isinstance(checkpoint, Mapping):
        raise DatasetFormatError(where, "a checkpoint dict {'model': state_dict, ...}", found=type(checkpoint).__name__)
    wrapped = isinstance(checkpoint.get("model"), Mapping)
    state = dict(checkpoint["model"] if wrapped else checkpoint)
    extras = {key: value for key, value in checkpoint.items() if key != "model"} if wrapped else {}
    backbone = model.backbone if isinstance(model, UncertaintyMVS) else model
    state = _fill_num_batches_tracked(_strip_prefix(state, DDP_PREFIX), backbone)
    check_state_dict(where, state, backbone)
    backbone.load_state_dict(state, strict=True)
    return extras


# --------------------------------------------------------------------------- helpers


def _read_checkpoint(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "a checkpoint file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        raise DatasetFormatError(path, "a torch checkpoint readable with weights_only=True", found=str(exc).splitlines()[0]) from None


def _strip_prefix(state: dict, prefix: str) -> dict:
    if state and all(key.startswith(prefix) for key in state):
        return {key[len(prefix) :]: value for key, value in state.items()}
    return state


def _fill_num_batches_tracked(state: dict, backbone: nn.Module) -> dict:
    for key, value in backbone.state_dict().items():
        if key.endswith("num_batches_tracked") and key not in state:
            if key.rsplit(".", 1)[0] + ".running_mean" in state:
                state[key] = torch.zeros_like(value)
    return state


def check_state_dict(where: str, state: dict, backbone: nn.Module) -> None:
    """Raise :class:`DatasetFormatError` naming ``where`` unless ``state`` loads into
    ``backbone`` (any module) strictly; the message lists missing, unexpected,
    mis-shaped and non-tensor keys."""
    expected = {key: tuple(value.shape) for key, value in backbone.state_dict().items()}
    not_tensors = sorted(key for key, value in state.items() if not isinstance(value, torch.Tensor))
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mis_shaped = sorted(
        f"{key} {tuple(state[key].shape)} (expected {expected[key]})"
        for key in set(expected) & set(state)
        if isinstance(state[key], torch.Tensor) and tuple(state[key].shape) != expected[key]
    )
    problems = []
    for label, keys in (("not tensors", not_tensors), ("missing", missing), ("unexpected", unexpected), ("wrong shape", mis_shaped)):
        if keys:
            problems.append(f"{label}: " + ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else ""))
    if problems:
        raise DatasetFormatError(where, f"the parameters of {type(backbone).__name__}", found="; ".join(problems))
