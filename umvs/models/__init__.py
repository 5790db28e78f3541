"""Depth networks of U-MVS: MVSNet and CasMVSNet with MC-Dropout, the aleatoric head,
dropout control and fast MC sampling.

* :func:`build_model` -- ``"mvsnet"`` or ``"casmvsnet"`` → :class:`UncertaintyMVS`
  (``.backbone`` + ``.aleatoric``);
* :func:`load_backbone_checkpoint` -- MVSNet_pytorch / cascade-stereo checkpoints
  (``{'model': state_dict, ...}``) into ``.backbone``, strictly;
* :func:`mc_mode`, :func:`seeded_dropout` -- dropout control
  (:mod:`umvs.models.dropout`);
* :func:`mc_sample`, :func:`mc_sample_naive` -- Eq. 10 (:mod:`umvs.models.mc_dropout`).

Example:
    >>> model = build_model("casmvsnet")
    >>> type(model.backbone).__name__, type(model.aleatoric).__name__
    ('CasMVSNet', 'AleatoricNet')
"""

from __future__ import annotations

import importlib
import os
import pickle
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn as nn

from umvs.config import from_dict
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.lazy import lazy_exports

# Submodules load on first use (PEP 562): importing the package imports none of them,
# so a submodule imported on its own (pytest collecting its doctests) is never
# executed twice, which would give two copies of its classes.
_EXPORTS = {
    "AleatoricNet": "aleatoric",
    "UncertaintyMVS": "aleatoric",
    "CasMVSNet": "casmvsnet",
    "CasMVSNetConfig": "casmvsnet",
    "MCDropout": "dropout",
    "mc_mode": "dropout",
    "seeded_dropout": "dropout",
    "set_mc_mode": "dropout",
    "MCResult": "mc_dropout",
    "mc_sample": "mc_dropout",
    "mc_sample_naive": "mc_dropout",
    "DepthHypothesesError": "modules",
    "MVSNet": "mvsnet",
    "MVSNetConfig": "mvsnet",
    "at_scale": "outputs",
    "depth_scale": "outputs",
    "flow_scale": "outputs",
    "stage_outputs": "outputs",
    "stage_scales": "outputs",
}

__all__ = sorted([*_EXPORTS, "build_model", "check_state_dict", "load_backbone_checkpoint"])


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())


#: name → (module, backbone class, config class) under umvs.models.
BACKBONES = {"mvsnet": ("mvsnet", "MVSNet", "MVSNetConfig"), "casmvsnet": ("casmvsnet", "CasMVSNet", "CasMVSNetConfig")}

#: Prefix that ``DistributedDataParallel`` puts before every key.
DDP_PREFIX = "module."


def build_model(name: str, config: Any = None):
    """A backbone with the aleatoric head.

    Args:
        name: ``"mvsnet"`` or ``"casmvsnet"``.
        config: the backbone's config (:class:`MVSNetConfig` / :class:`CasMVSNetConfig`),
            a dict of its fields (checked strictly), or ``None`` for the defaults.

    Returns:
        :class:`~umvs.models.aleatoric.UncertaintyMVS`.
    """
    from umvs.models.aleatoric import AleatoricNet, UncertaintyMVS

    if name not in BACKBONES:
        raise ConfigError("model.name", "one of " + ", ".join(BACKBONES), repr(name))
    module_name, backbone_name, config_name = BACKBONES[name]
    module = importlib.import_module(f"{__name__}.{module_name}")
    backbone_cls, config_cls = getattr(module, backbone_name), getattr(module, config_name)
    if config is None:
        config = config_cls()
    elif isinstance(config, Mapping):
        config = from_dict(config_cls, config, prefix="model.")
    elif not isinstance(config, config_cls):
        raise ConfigError("model.config", f"a {config_cls.__name__} for {name!r}", type(config).__name__)
    return UncertaintyMVS(backbone_cls(config), AleatoricNet())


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
