"""The labelling model: the stage-1 checkpoint (a path or an MLflow run) loaded with
:func:`umvs.train.loading.load_model` -- in the driver, before any worker starts, so
that a wrong checkpoint fails at once with a clear error -- as the plain state every
labelling worker rebuilds it from.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import torch

from umvs.config import to_dict
from umvs.models import build_model
from umvs.models.aleatoric import UncertaintyMVS
from umvs.train.loading import CHECKPOINT_ARTIFACT, ResolvedCheckpoint, load_model, parse_run_spec, resolve_checkpoint

__all__ = ["CHECKPOINT_ARTIFACT", "LabelModel", "ResolvedCheckpoint", "load_label_model", "parse_run_spec", "resolve_checkpoint"]


@dataclasses.dataclass
class LabelModel:
    """What every labelling worker needs to rebuild the model.

    Attributes:
        name: the backbone, ``"mvsnet"`` or ``"casmvsnet"``.
        backbone_config: its config as a dict.
        state_dict: the whole :class:`UncertaintyMVS` state (CPU tensors).
        checkpoint_hash: SHA-256 of the checkpoint's weights
            (:func:`umvs.train.checkpoint.checkpoint_hash`).
        aleatoric_trained: the checkpoint held the aleatoric head (a public backbone
            checkpoint does not: σ² is then the untrained head's 1 everywhere).
        train_config: the checkpoint's training config (``{}`` if none), whose
            ``data.train`` gives the labelling data defaults.
    """

    name: str
    backbone_config: dict
    state_dict: dict[str, torch.Tensor]
    checkpoint_hash: str
    aleatoric_trained: bool
    train_config: dict = dataclasses.field(default_factory=dict)

    def build(self, device: torch.device | str = "cpu") -> UncertaintyMVS:
        """The model in eval mode on ``device``."""
        model = build_model(self.name, self.backbone_config)
        model.load_state_dict(self.state_dict, strict=True)
        return model.eval().to(device)


def load_label_model(path: str | Path, model: str | None = None, backbone_overrides: Mapping[str, Any] | None = None) -> LabelModel:
    """The checkpoint's network (:func:`~umvs.train.loading.load_model`) as a
    :class:`LabelModel`; ``model`` names the backbone the caller expects (required for
    a public checkpoint without config), ``backbone_overrides`` changes fields that do
    not change weight shapes (e.g. ``num_depths``)."""
    loaded = load_model(path, expect=model, backbone_overrides=backbone_overrides)
    return LabelModel(
        name=loaded.name,
        backbone_config=to_dict(loaded.config),
        state_dict={key: value.detach().cpu() for key, value in loaded.model.state_dict().items()},
        checkpoint_hash=loaded.checkpoint_hash,
        aleatoric_trained=loaded.aleatoric_trained,
        train_config=loaded.train_config,
    )
