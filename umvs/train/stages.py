"""The training stages of U-MVS as plain step functions, with no Ray and no MLflow.

Each stage is a :class:`Task`: it builds its model and datasets from a
:class:`~umvs.train.config.TrainConfig` and turns a batch into a dict of named loss
terms (``"total"`` is the one to minimise). :mod:`umvs.train.loop` runs any task in one
process or under Ray Train.

* ``flow`` (stage 0) -- PWC-Lite on (reference, source) pairs, unsupervised.
* ``pretrain`` (stage 1) -- L'_ssp = L'_pc + λ·L_fc (Eq. 9), flows from the flow cache
  or estimated on the fly by the stage-0 model.
* ``posttrain`` (stage 3) -- L_uc on augmented inputs against the pseudo labels of a
  label set, plus the stage-1 loss at ``self_training.stage1_weight`` (Eq. 12).
* ``supervised`` -- smooth-L1 to ground truth (reference).
* ``semisupervised`` -- ground truth on a fraction of the scenes, L'_ssp elsewhere.

No stage that is self-supervised reads ground truth: their datasets are built with
``load_gt=False`` (validation alone reads it, to measure).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from umvs.config import replace
from umvs.data.augment import augment_views
from umvs.data.datasets import MVSDataset, build_dataset
from umvs.data.flows import WithCachedFlows
from umvs.errors import ConfigError, DatasetFormatError
from umvs.losses.combined import self_supervised_loss
from umvs.losses.flow_unsup import unsupervised_flow_loss
from umvs.losses.self_training import uncertainty_loss
from umvs.losses.supervised import select_labeled_scenes, semi_supervised_loss, supervised_loss
from umvs.models import build_model
from umvs.models.pwcnet import PWCLite, full_resolution
from umvs.train.checkpoint import load_checkpoint, unwrap
from umvs.train.config import MVSNET_DEPTH_SCALE, TrainConfig
from umvs.train.flows import flows_for_views

#: Keys of a batch that are tensors to move to the device.
_NON_TENSOR_KEYS = ("scene",)


class Task:
    """One training stage: model, datasets, step and validation."""

    #: does the stage's training set read ground truth?
    uses_gt = False
    #: does the loss leave some parameters without gradient (DDP must then look)?
    find_unused_parameters = False

    def __init__(self, config: TrainConfig):
        self.config = config

    # -- model and data -------------------------------------------------------

    def build_model(self) -> torch.nn.Module:
        model = build_model(self.config.model.name, self.config.model.backbone_config())
        if self.config.init_checkpoint:
            model.load_state_dict(load_checkpoint(self.config.init_checkpoint)["model"], strict=True)
        return model

    def train_dataset(self) -> Dataset:
        return build_dataset(replace(self.config.data.train, load_gt=self.uses_gt))

    def val_dataset(self) -> Dataset | None:
        val = self.config.data.val
        return None if val is None else build_dataset(replace(val, load_gt=True))

    def prepare(self, device: torch.device) -> None:
        """Load whatever the step needs besides the model (e.g. a frozen flow net)."""

    # -- steps ------------------------------------------------------------------

    def step(self, model: torch.nn.Module, batch: dict, global_step: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def predict(self, model: torch.nn.Module, batch: dict, **model_kwargs) -> dict[str, torch.Tensor]:
        return model(batch["images"], batch["K"], batch["world_to_cam"], batch["depth_values"], **model_kwargs)

    @property
    def depth_scale(self) -> float:
        """Resolution of the final depth map relative to the input image."""
        return MVSNET_DEPTH_SCALE if self.config.model.name == "mvsnet" else 1.0


class FlowTask(Task):
    """Stage 0: RGB2Flow (PWC-Lite) trained without labels on (ref, src) pairs."""

    def build_model(self) -> torch.nn.Module:
        model = PWCLite(self.config.model.flow)
        if self.config.init_checkpoint:
            model.load_state_dict(load_checkpoint(self.config.init_checkpoint)["model"], strict=True)
        return model

    def step(self, model, batch, global_step):
        image1, image2 = reference_source_pairs(batch["images"])
        flow_loss = self.config.loss.flow
        # The occlusion test needs the backward flow even when only the forward is scored.
        output = model(image1, image2, with_backward=flow_loss.with_backward or flow_loss.occlusion)
        return unsupervised_flow_loss(output, image1, image2, self.config.loss.flow, global_step)

    def predict(self, model, batch):
        """The full-resolution flow from each reference to its first source view."""
        image1, image2 = reference_source_pairs(batch["images"][:, :2])
        flow = model(image1, image2, with_backward=False)["flow_fw"][0]
        return {"flow_fw": full_resolution(flow, unwrap(model).config, tuple(image1.shape[-2:]))}


class PretrainTask(Task):
    """Stage 1: L'_ssp (Eq. 9) — photometric + aleatoric, plus λ·flow-depth."""

    def __init__(self, config: TrainConfig):
        super().__init__(config)
        self.flow_model: PWCLite | None = None

    def train_dataset(self):
        dataset = super().train_dataset()
        if self.config.loss.use_flow_depth and self.config.data.flow_cache:
            return WithCachedFlows(dataset, self.config.data.flow_cache)
        return dataset

    def prepare(self, device):
        if not self.config.loss.use_flow_depth or self.config.data.flow_cache:
            return
        if not self.config.flow_checkpoint:
            raise ConfigError(
                "flow_checkpoint", "a stage-0 checkpoint (or data.flow_cache, or loss.use_flow_depth: false) for L_fc", None
            )
        self.flow_model = PWCLite(self.config.model.flow).to(device).eval()
        self.flow_model.load_state_dict(load_checkpoint(self.config.flow_checkpoint)["model"], strict=True)
        for parameter in self.flow_model.parameters():
            parameter.requires_grad_(False)

    def step(self, model, batch, global_step):
        outputs = self.predict(model, batch)
        return self.loss(outputs, self.with_flows(batch))

    def with_flows(self, batch: dict) -> dict:
        if not self.config.loss.use_flow_depth or "flow_fw" in batch:
            return batch
        flow_fw, flow_bw = flows_for_views(self.flow_model, batch["images"], MVSNET_DEPTH_SCALE)
        return {**batch, "flow_fw": flow_fw, "flow_bw": flow_bw}

    def loss(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        flow_cfg = self.config.loss.flow_depth
        if not self.config.loss.use_flow_depth:
            flow_cfg = dataclasses.replace(flow_cfg, weight=0.0)
            batch = {k: v for k, v in batch.items() if k not in ("flow_fw", "flow_bw")}
        return self_supervised_loss(
            quarter_outputs(outputs, self.depth_scale), batch, self.config.loss.photometric, flow_cfg, MVSNET_DEPTH_SCALE
        )


class PosttrainTask(PretrainTask):
    """Stage 3: L_uc (Eq. 11-12) on augmented inputs + stage1_weight × L'_ssp."""

    def train_dataset(self):
        from umvs.data.labels import WithPseudoLabels

        if not self.config.data.label_set:
            raise ConfigError("data.label_set", "the folder of a pseudo-label set for post-training", None)
        return WithPseudoLabels(super().train_dataset(), self.config.data.label_set)

    def step(self, model, batch, global_step):
        seeds = (batch["index"] + global_step * 1_000_003).tolist() if "index" in batch else global_step
        images, K = augment_views(batch["images"], batch["K"], self.config.loss.augment, seeds)
        # Depth from the augmented views; log Σ² from the clean reference, whose
        # photometric error Eq. 8 weighs: read off a masked (black) rectangle, the head
        # predicts the near-zero variance it learned on black background, and
        # exp(-log Σ²) times the clean image's real error there blew the loss up to ~1e8.
        outputs = self.predict(model, {**batch, "images": images, "K": K}, log_var_images=batch["images"])
        stage1 = self.loss(outputs, self.with_flows(batch))  # photometric terms on the clean images
        depth = quarter_outputs(outputs, self.depth_scale)["depth"]
        terms = uncertainty_loss(depth, batch["pseudo_depth"], batch["uncertainty"], self.config.loss.self_training, stage1["total"])
        return {**terms, **{f"ssp/{k}": v for k, v in stage1.items()}}


class SupervisedTask(Task):
    """Reference: smooth-L1 to ground-truth depth on its mask."""

    uses_gt = True
    find_unused_parameters = True  # the aleatoric head gets no gradient

    def train_dataset(self):
        dataset = super().train_dataset()
        if not getattr(dataset, "provides_gt", False):
            raise DatasetFormatError(self.config.data.train.root, "ground-truth depth files for supervised training", found="none")
        return dataset

    def step(self, model, batch, global_step):
        depth = quarter_outputs(self.predict(model, batch), self.depth_scale)["depth"]
        return supervised_loss(depth, batch["depth_gt"], batch.get("mask_gt"), self.config.loss.supervised)


class SemiSupervisedTask(PretrainTask):
    """Ground truth on ``loss.semi.labeled_fraction`` of the scenes, L'_ssp on the rest."""

    uses_gt = True
    find_unused_parameters = True  # a batch of labelled scenes leaves the aleatoric head idle

    def train_dataset(self):
        dataset = Task.train_dataset(self)
        labeled = select_labeled_scenes(list(dataset.scans), self.config.loss.semi.labeled_fraction, self.config.loss.semi.seed)
        dataset = OnlyLabeledScenesHaveGT(dataset, labeled)
        if self.config.loss.use_flow_depth and self.config.data.flow_cache:
            return WithCachedFlows(dataset, self.config.data.flow_cache)
        return dataset

    def step(self, model, batch, global_step):
        outputs = quarter_outputs(self.predict(model, batch), self.depth_scale)
        loss = self.config.loss
        flow_cfg = loss.flow_depth if loss.use_flow_depth else dataclasses.replace(loss.flow_depth, weight=0.0)
        return semi_supervised_loss(outputs, self.with_flows(batch), loss.semi, loss.photometric, flow_cfg, MVSNET_DEPTH_SCALE)


TASKS = {
    "flow": FlowTask,
    "pretrain": PretrainTask,
    "posttrain": PosttrainTask,
    "supervised": SupervisedTask,
    "semisupervised": SemiSupervisedTask,
}


def make_task(config: TrainConfig) -> Task:
    return TASKS[config.stage](config)


# --------------------------------------------------------------------------- helpers


class OnlyLabeledScenesHaveGT(Dataset):
    """Hide the ground truth of every scene not in ``labeled`` (``has_gt`` False,
    zeros in its place), so the semi-supervised loss sees exactly the chosen fraction."""

    def __init__(self, dataset: MVSDataset, labeled: list[str]):
        self.dataset = dataset
        self.labeled = set(labeled)

    def __len__(self):
        return len(self.dataset)

    def __getattr__(self, name: str):
        # scans, items, config, provides_gt, ...: those of the wrapped dataset.
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def set_epoch(self, epoch):
        self.dataset.set_epoch(epoch)

    def __getitem__(self, index):
        sample = self.dataset[index]
        if sample["scene"] not in self.labeled:
            sample["has_gt"] = torch.tensor(False)
            for key in ("depth_gt", "mask_gt"):
                if key in sample:
                    sample[key] = torch.zeros_like(sample[key])
        return sample


def reference_source_pairs(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, V, 3, H, W)`` → every (reference, source) pair as two ``(B·(V-1), 3, H, W)``."""
    batch, views = images.shape[:2]
    reference = images[:, :1].expand(-1, views - 1, -1, -1, -1)
    return reference.reshape(-1, *images.shape[2:]), images[:, 1:].reshape(-1, *images.shape[2:])


def quarter_outputs(outputs: dict, depth_scale: float) -> dict:
    """The model's outputs at 1/4 resolution, where the self-supervised losses, the
    flow cache and the ground truth live: MVSNet's as they are, CasMVSNet's final
    full-resolution depth sampled at ``[::4, ::4]`` (exact in the project's convention)."""
    step = round(MVSNET_DEPTH_SCALE / depth_scale)
    if step == 1:
        return outputs
    return {k: (v[..., ::step, ::step] if k in ("depth", "confidence", "log_var") else v) for k, v in outputs.items()}


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def depth_error_maps(prediction: dict, batch: dict, depth_scale: float) -> dict[str, Any]:
    """Per-sample arrays for validation metrics and PNGs: predicted depth, GT, mask,
    σ² (from log Σ²) at 1/4 resolution, as numpy."""
    out = quarter_outputs(prediction, depth_scale)
    maps = {"depth": out["depth"].detach().float().cpu().numpy()}
    if "log_var" in out:
        maps["sigma2"] = np.exp(np.clip(out["log_var"].detach().float().cpu().numpy(), -30, 30))
    if "depth_gt" in batch:
        maps["depth_gt"] = batch["depth_gt"].cpu().numpy()
        mask = batch.get("mask_gt")
        maps["mask_gt"] = (mask.cpu().numpy() > 0) if mask is not None else maps["depth_gt"] > 0
        maps["has_gt"] = batch["has_gt"].cpu().numpy() if "has_gt" in batch else np.ones(len(maps["depth"]), bool)
    return maps
