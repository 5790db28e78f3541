"""Reference losses: the supervised baseline (smooth-L1 as MVSNet trains) and a
semi-supervised mix — ground truth on a fraction of the scenes (``batch["has_gt"]``),
self-supervision (Eq. 7/9) on the rest — for the paper's second limitation.
"""

from __future__ import annotations

import hashlib
import math
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F

from umvs.errors import ConfigError, ShapeError, UMVSError
from umvs.losses.combined import self_supervised_loss
from umvs.losses.config import FlowDepthConfig, PhotometricConfig, SemiSupervisedConfig, SupervisedConfig
from umvs.losses.photometric import as_sample_mask


def supervised_loss(
    depth_pred: torch.Tensor,
    depth_gt: torch.Tensor,
    mask_gt: torch.Tensor | None = None,
    config: SupervisedConfig = SupervisedConfig(),
    *,
    sample_mask: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Smooth-L1 between prediction and ground truth on the ground-truth mask.

    Args:
        depth_pred, depth_gt: ``(B, h, w)`` at the same resolution.
        mask_gt: ``(B, h, w)`` bool or 0/1; None: ``depth_gt > 0``. Pixels with a
            non-finite or non-positive ground truth are never used.
        sample_mask: ``(B,)`` bool; samples where False contribute nothing.

    Returns:
        ``"total"`` (differentiable), ``"abs_err"`` (detached mean absolute error on
        the mask) and ``"mask_ratio"`` (detached).

    Example:
        >>> out = supervised_loss(torch.full((1, 2, 2), 3.0), torch.tensor([[[1.0, 3.0], [0.0, 3.0]]]))
        >>> round(out["total"].item(), 4), round(out["abs_err"].item(), 4)
        (0.5, 0.6667)
    """
    if depth_pred.dim() != 3:
        raise ShapeError("depth_pred", "(B, h, w)", tuple(depth_pred.shape))
    if depth_gt.shape != depth_pred.shape:
        raise ShapeError("depth_gt", f"the shape of depth_pred {tuple(depth_pred.shape)}", tuple(depth_gt.shape))
    mask = torch.isfinite(depth_gt) & (depth_gt > 0) & torch.isfinite(depth_pred)
    if mask_gt is not None:
        if mask_gt.shape != depth_pred.shape:
            raise ShapeError("mask_gt", f"the shape of depth_pred {tuple(depth_pred.shape)}", tuple(mask_gt.shape))
        mask = mask & (mask_gt > 0.5 if mask_gt.is_floating_point() else mask_gt.to(torch.bool))
    if sample_mask is not None:
        mask = mask & as_sample_mask(sample_mask, depth_pred.shape[0], depth_pred.device)[:, None, None]
    pred = torch.nan_to_num(depth_pred, nan=0.0, posinf=0.0, neginf=0.0)
    gt = torch.nan_to_num(depth_gt, nan=0.0, posinf=0.0, neginf=0.0)
    count = mask.sum().clamp(min=1).to(pred.dtype)
    error = F.smooth_l1_loss(pred, gt, reduction="none", beta=config.smooth_l1_beta)
    total = torch.where(mask, error, torch.zeros_like(error)).sum() / count
    abs_err = torch.where(mask, (pred - gt).abs(), torch.zeros_like(pred)).sum() / count
    return {"total": total, "abs_err": abs_err.detach(), "mask_ratio": mask.to(pred.dtype).mean().detach()}


def semi_supervised_loss(
    outputs: Mapping[str, Any],
    batch: Mapping[str, Any],
    semi_cfg: SemiSupervisedConfig = SemiSupervisedConfig(),
    photometric_cfg: PhotometricConfig = PhotometricConfig(),
    flow_cfg: FlowDepthConfig = FlowDepthConfig(),
    *,
    scale: float,
) -> dict[str, torch.Tensor]:
    """Supervised loss on the samples with ``batch["has_gt"]``, self-supervised loss
    (Eq. 7/9, :func:`umvs.losses.combined.self_supervised_loss`) on the others.

    Args:
        outputs: ``"depth" (B, h, w)`` and optionally ``"log_var"``.
        batch: as for ``self_supervised_loss``, plus ``"has_gt" (B,)`` bool and, when
            any sample is labelled, ``"depth_gt" (B, h, w)`` at the depth's resolution
            (any finite or non-finite filler on unlabelled samples) and optionally
            ``"mask_gt" (B, h, w)``.

    Returns:
        ``"total" = supervised_weight·sup + self_supervised_weight·ssl``, the terms
        prefixed ``"sup/..."`` and ``"ssl/..."``, and ``"labeled_ratio"`` (detached).
    """
    if "has_gt" not in batch:
        raise UMVSError("semi_supervised_loss: batch has no 'has_gt' (B,) flags")
    depth = outputs["depth"]
    has_gt = as_sample_mask(batch["has_gt"], depth.shape[0], depth.device)

    losses: dict[str, torch.Tensor] = {}
    if batch.get("depth_gt") is not None:
        sup = supervised_loss(depth, batch["depth_gt"], batch.get("mask_gt"), semi_cfg.supervised, sample_mask=has_gt)
    else:  # then no sample may claim ground truth; checking would need a host sync
        sup = {"total": depth.new_zeros(()), "abs_err": depth.new_zeros(()), "mask_ratio": depth.new_zeros(())}
    losses.update({f"sup/{name}": value for name, value in sup.items()})

    unlabeled = torch.ones_like(has_gt) if semi_cfg.self_supervised_on_labeled else ~has_gt
    ssl = self_supervised_loss(outputs, batch, photometric_cfg, flow_cfg, scale=scale, sample_mask=unlabeled)
    losses.update({f"ssl/{name}": value for name, value in ssl.items()})

    losses["total"] = semi_cfg.supervised_weight * sup["total"] + semi_cfg.self_supervised_weight * ssl["total"]
    losses["labeled_ratio"] = has_gt.to(depth.dtype).mean().detach()
    return losses


def select_labeled_scenes(scenes: Sequence[str], fraction: float, seed: int = 0) -> list[str]:
    """The scenes that keep their ground truth: ``fraction · N`` of them, rounded half up (at
    least one when ``fraction > 0``), chosen by a seeded hash of each name — the
    same on every machine and process, and independent of the input order; returned
    in the order of ``scenes``.

    Example:
        >>> chosen = select_labeled_scenes([f"scan{i}" for i in range(1, 11)], 0.3, seed=0)
        >>> len(chosen), chosen == select_labeled_scenes([f"scan{i}" for i in range(10, 0, -1)], 0.3, seed=0)[::-1]
        (3, True)
    """
    if not 0 <= fraction <= 1:
        raise ConfigError("labeled_fraction", "a number in [0, 1]", fraction)
    scenes = [str(scene) for scene in scenes]
    if len(set(scenes)) != len(scenes):
        duplicates = sorted({s for s in scenes if scenes.count(s) > 1})
        raise UMVSError(f"select_labeled_scenes: duplicate scene names {duplicates}")
    count = int(math.floor(fraction * len(scenes) + 0.5))  # round half up
    if fraction > 0 and scenes:
        count = max(count, 1)
    ranked = sorted(scenes, key=lambda scene: hashlib.sha256(f"{seed}:{scene}".encode()).hexdigest())
    chosen = set(ranked[:count])
    return [scene for scene in scenes if scene in chosen]
