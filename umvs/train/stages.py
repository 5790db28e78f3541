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

Self-supervised stages never read ground truth (only validation does).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from umvs.config import replace
from umvs.data.augment import augment_views
from umvs.data.datasets import DEPTH_SCALE as GT_SCALE
from umvs.data.datasets import MVSDataset, build_dataset
from umvs.data.flows import WithCachedFlows
from umvs.errors import ConfigError, DatasetFormatError
from umvs.losses.combined import cascade_loss, self_supervised_loss
from umvs.losses.flow_unsup import unsupervised_flow_loss
from umvs.losses.self_training import uncertainty_loss, with_stage1
from umvs.losses.supervised import select_labeled_scenes, semi_supervised_loss, supervised_loss
from umvs.models import build_model
from umvs.models.outputs import at_scale, stage_outputs, stage_scales
from umvs.models.pwcnet import PWCLite, full_resolution, network_images
from umvs.texture import textured
from umvs.train.checkpoint import unwrap
from umvs.train.config import TrainConfig
from umvs.train.flows import flows_for_views
from umvs.train.loading import FLOW_NETWORK, load_model, network_spec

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
        """The depth network: the one ``init_checkpoint`` describes (its backbone must
        be ``model.name``), else a new one from ``model``."""
        model = self.config.model
        if self.config.init_checkpoint:
            loaded = load_model(
                self.config.init_checkpoint,
                expect=model.name,
                tracking_uri=self.config.runtime.mlflow_uri,
                backbone_config=model.backbone_config(),
            )
            return loaded.model.train()
        return build_model(model.name, model.backbone_config())

    def network_spec(self, model: torch.nn.Module) -> dict:
        """What a checkpoint of this stage stores to describe its network."""
        backbone: Any = unwrap(model).backbone
        return network_spec(self.config.model.name, backbone.config)

    def train_dataset(self) -> Dataset:
        return build_dataset(self.dataset_config(self.config.data.train, load_gt=self.uses_gt))

    def val_dataset(self) -> Dataset | None:
        val = self.config.data.val
        return None if val is None else build_dataset(self.dataset_config(val, load_gt=True))

    def dataset_config(self, config, *, load_gt: bool):
        """``config`` with the model's stage scales, so that per-stage ground truth and
        pseudo labels come at the resolutions of the model's outputs, and with the
        object masks where the photometric loss uses them."""
        scales = self.stage_scales
        masks = config.load_masks or self.config.loss.photometric.use_object_masks
        return replace(config, load_gt=load_gt, num_stages=len(scales), stage_scales=scales, load_masks=masks)

    def prepare(self, device: torch.device) -> None:
        """Load whatever the step needs besides the model (e.g. a frozen flow net)."""

    # -- steps ------------------------------------------------------------------

    def step(self, model: torch.nn.Module, batch: dict, global_step: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def predict(self, model: torch.nn.Module, batch: dict, **model_kwargs) -> dict[str, torch.Tensor]:
        return model(batch["images"], batch["K"], batch["world_to_cam"], batch["depth_values"], **model_kwargs)

    @property
    def stage_scales(self) -> tuple[float, ...]:
        """Resolutions of the model's depth outputs, coarse to fine (:mod:`umvs.models.outputs`)."""
        return stage_scales(self.config.model.name)

    @property
    def depth_scale(self) -> float:
        """Resolution of the final depth map relative to the input image."""
        return self.stage_scales[-1]

    @property
    def flow_scale(self) -> float:
        """Resolution of the flows L_fc reads (stage 1 of a cascade)."""
        return self.stage_scales[0]


class FlowTask(Task):
    """Stage 0: RGB2Flow (PWC-Lite) trained without labels on (ref, src) pairs."""

    #: PWC-Lite's fields that an initial checkpoint fixes: its weights' shapes and what
    #: its features were trained on (the others, e.g. ``image_scale``, are the stage's).
    FIXED_BY_WEIGHTS = ("pyramid_channels", "search_range", "output_level", "normalize_features")

    def build_model(self) -> torch.nn.Module:
        """A new PWC-Lite from ``model.flow``, with the weights of ``init_checkpoint``
        where one is given (fine-tuning, e.g. the demo from ``shipped:rgb2flow_synthetic``).

        Raises:
            ConfigError: ``model.flow`` differs from the checkpoint's network in a field
                of :data:`FIXED_BY_WEIGHTS`.
        """
        network = PWCLite(self.config.model.flow)
        if self.config.init_checkpoint:
            loaded = load_model(self.config.init_checkpoint, kind="flow", tracking_uri=self.config.runtime.mlflow_uri)
            for field in self.FIXED_BY_WEIGHTS:
                ours, theirs = getattr(network.config, field), getattr(loaded.config, field)
                if ours != theirs:
                    found = list(ours) if isinstance(ours, tuple) else ours
                    wanted = list(theirs) if isinstance(theirs, tuple) else theirs
                    raise ConfigError(f"model.flow.{field}", f"{wanted}, as in init_checkpoint {self.config.init_checkpoint}", found)
            network.load_state_dict(loaded.model.state_dict())
        return network.train()

    def network_spec(self, model):
        return network_spec(FLOW_NETWORK, unwrap(model).config)

    def step(self, model, batch, global_step):
        config = unwrap(model).config
        image1, image2 = (network_images(images, config) for images in reference_source_pairs(batch["images"]))
        flow_loss = self.config.loss.flow
        # The occlusion test needs the backward flow even when only the forward is scored.
        output = model(image1, image2, with_backward=flow_loss.with_backward or flow_loss.occlusion)
        return unsupervised_flow_loss(output, image1, image2, self.config.loss.flow, global_step)

    def predict(self, model, batch):
        """The full-resolution flow from each reference to its first source view."""
        config = unwrap(model).config
        image1, image2 = reference_source_pairs(batch["images"][:, :2])
        flow = model(network_images(image1, config), network_images(image2, config), with_backward=False)["flow_fw"][0]
        return {"flow_fw": full_resolution(flow, config, tuple(image1.shape[-2:]))}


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
            raise ConfigError("flow_checkpoint", "a stage-0 checkpoint (or data.flow_cache, or loss.use_flow_depth: false) for L_fc", None)
        # RGB2Flow as its checkpoint describes it (not as this stage's config would)
        self.flow_model = (
            load_model(self.config.flow_checkpoint, kind="flow", tracking_uri=self.config.runtime.mlflow_uri).model.to(device).eval()
        )
        for parameter in self.flow_model.parameters():
            parameter.requires_grad_(False)

    def step(self, model, batch, global_step):
        outputs = self.predict(model, batch)
        return self.loss(outputs, self.with_flows(batch))

    def with_flows(self, batch: dict) -> dict:
        if not self.config.loss.use_flow_depth or "flow_fw" in batch:
            return batch
        if self.flow_model is None:
            raise ConfigError("flow_checkpoint", "a stage-0 checkpoint loaded by prepare() for on-the-fly flows", None)
        flow_fw, flow_bw = flows_for_views(self.flow_model, batch["images"], self.flow_scale)
        return {**batch, "flow_fw": flow_fw, "flow_bw": flow_bw}

    def loss(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        """L'_ssp (Eq. 9) on every stage of the model at its own resolution, L_fc on
        the stage at the flows' resolution (a cascade's stage 1), summed with
        ``loss.stage_weights`` for a cascade."""
        flow_cfg = self.config.loss.flow_depth
        if not self.config.loss.use_flow_depth:
            flow_cfg = dataclasses.replace(flow_cfg, weight=0.0)
            batch = without_flows(batch)
        terms = [
            self_supervised_loss(stage, self.flows_at(batch, scale), self.config.loss.photometric, flow_cfg, scale=scale)
            for scale, stage in zip(self.stage_scales, stage_outputs(outputs, self.stage_scales))
        ]
        return cascade_loss(terms, self.config.loss.stage_weights)

    def flows_at(self, batch: dict, scale: float) -> dict:
        """``batch`` for the stage at ``scale``: with its flows only at the flows' own
        resolution (L_fc scores that stage alone)."""
        return batch if scale == self.flow_scale else without_flows(batch)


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
        # Depth from the augmented views; log Σ² from the clean reference, whose error
        # Eq. 8 weighs (off a masked black rectangle the head would predict the
        # near-zero variance of black background).
        outputs = self.predict(model, {**batch, "images": images, "K": K}, log_var_images=batch["images"])
        stage1 = self.loss(outputs, self.with_flows(batch))
        terms = self.label_loss(outputs, batch, stage1["total"])
        return {**terms, **{f"ssp/{k}": v for k, v in stage1.items()}}

    def label_loss(self, outputs: dict, batch: dict, stage1_total: torch.Tensor) -> dict[str, torch.Tensor]:
        """L_uc (Eq. 12) against the pseudo labels (at the final depth's resolution,
        subsampled for a cascade's coarser stages), where the clean reference image is
        textured (``min_texture``), + ``stage1_weight`` × L'_ssp."""
        config = self.config.loss.self_training
        scales = self.stage_scales
        labels = {"depth": batch["pseudo_depth"], "uncertainty": batch["uncertainty"]}
        reference, interval = batch["images"][:, 0], batch["depth_interval"]  # the clean reference image
        terms = []
        for scale, stage in zip(scales, stage_outputs(outputs, scales)):
            label = at_scale(labels, self.depth_scale, scale)
            size = tuple(label["depth"].shape[-2:])
            supervised = textured(reference, size, config.min_texture) if config.min_texture > 0 else None
            terms.append(
                uncertainty_loss(
                    stage["depth"], label["depth"], label["uncertainty"], config, depth_interval=interval, supervised=supervised
                )
            )
        return with_stage1(cascade_loss(terms, self.config.loss.stage_weights), stage1_total, config)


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
        """Smooth-L1 on every stage against the ground truth at its resolution."""
        scales = self.stage_scales
        terms = []
        for index, stage in enumerate(stage_outputs(self.predict(model, batch), scales)):
            gt = stage_ground_truth(batch, index, len(scales))
            terms.append(supervised_loss(stage["depth"], gt["depth_gt"], gt.get("mask_gt"), self.config.loss.supervised))
        return cascade_loss(terms, self.config.loss.stage_weights)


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
        """The semi-supervised loss on every stage at its resolution (ground truth of
        that resolution, L_fc at the flows'), summed with ``loss.stage_weights``."""
        loss = self.config.loss
        flow_cfg = loss.flow_depth if loss.use_flow_depth else dataclasses.replace(loss.flow_depth, weight=0.0)
        batch = self.with_flows(batch) if loss.use_flow_depth else without_flows(batch)
        scales = self.stage_scales
        terms = []
        for index, (scale, stage) in enumerate(zip(scales, stage_outputs(self.predict(model, batch), scales))):
            stage_batch = {**self.flows_at(batch, scale), **stage_ground_truth(batch, index, len(scales))}
            terms.append(semi_supervised_loss(stage, stage_batch, loss.semi, loss.photometric, flow_cfg, scale=scale))
        return cascade_loss(terms, loss.stage_weights)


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
            for key in ("depth_gt_stages", "mask_gt_stages"):
                if key in sample:
                    sample[key] = [torch.zeros_like(stage) for stage in sample[key]]
        return sample


def reference_source_pairs(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, V, 3, H, W)`` → every (reference, source) pair as two ``(B·(V-1), 3, H, W)``."""
    batch, views = images.shape[:2]
    reference = images[:, :1].expand(-1, views - 1, -1, -1, -1)
    return reference.reshape(-1, *images.shape[2:]), images[:, 1:].reshape(-1, *images.shape[2:])


def stage_ground_truth(batch: dict, index: int, num_stages: int) -> dict:
    """``depth_gt`` / ``mask_gt`` for stage ``index`` of ``num_stages``: a cascade's
    from ``depth_gt_stages`` (each at its stage's resolution), one stage's as they are
    (¼); empty when the batch has none."""
    if num_stages > 1 and "depth_gt_stages" in batch:
        return {"depth_gt": batch["depth_gt_stages"][index], "mask_gt": batch["mask_gt_stages"][index]}
    return {key: batch[key] for key in ("depth_gt", "mask_gt") if key in batch}


def without_flows(batch: dict) -> dict:
    """``batch`` without its RGB2Flow flows (a stage that L_fc does not score)."""
    return {k: v for k, v in batch.items() if k not in ("flow_fw", "flow_bw")}


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def depth_error_maps(prediction: dict, batch: dict, depth_scale: float) -> dict[str, Any]:
    """Per-sample arrays for validation metrics and PNGs: predicted depth, GT, mask,
    σ² (from log Σ²) at the ground truth's resolution (``depth_gt``'s ¼), as numpy."""
    out = at_scale(prediction, depth_scale, GT_SCALE)
    maps = {"depth": out["depth"].detach().float().cpu().numpy()}
    if "log_var" in out:
        maps["sigma2"] = np.exp(np.clip(out["log_var"].detach().float().cpu().numpy(), -30, 30))
    if "depth_gt" in batch:
        maps["depth_gt"] = batch["depth_gt"].cpu().numpy()
        mask = batch.get("mask_gt")
        maps["mask_gt"] = (mask.cpu().numpy() > 0) if mask is not None else maps["depth_gt"] > 0
        maps["has_gt"] = batch["has_gt"].cpu().numpy() if "has_gt" in batch else np.ones(len(maps["depth"]), bool)
    return maps
