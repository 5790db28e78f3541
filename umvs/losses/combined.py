"""The self-supervised pre-training loss: L_ssp = L_pc + λ·L_fc (Eq. 7), and
L'_ssp = L'_pc + λ·L_fc (Eq. 9) when the model predicts log Σ²."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from umvs.errors import ConfigError, ShapeError, UMVSError
from umvs.losses.flow_depth import FlowDepthConfig, flow_depth_loss
from umvs.losses.photometric import PhotometricConfig, downsample_views, photometric_loss


def self_supervised_loss(
    outputs: Mapping[str, Any],
    batch: Mapping[str, Any],
    photometric_cfg: PhotometricConfig = PhotometricConfig(),
    flow_cfg: FlowDepthConfig = FlowDepthConfig(),
    *,
    scale: float,
    sample_mask: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Eq. 7 / Eq. 9.

    Args:
        outputs: the model's dict: ``"depth" (B, h, w)`` and optionally
            ``"log_var" (B, h, w)`` (then L'_pc, Eq. 8, is used).
        batch: ``"images" (B, V, 3, H, W)``, ``"K" (B, V, 3, 3)`` at image resolution,
            ``"world_to_cam" (B, V, 4, 4)``; optionally ``"flow_fw"`` and ``"flow_bw"``
            ``(B, V-1, 2, h, w)`` at the depth's resolution (RGB2Flow). Without flows
            the loss is the photometric term alone. With
            ``photometric_cfg.use_object_masks``, ``"masks" (B, V, H, W)`` bool: the
            reference's mask (subsampled to the depth) limits L_pc to the object.
        flow_cfg: λ is ``flow_cfg.weight``.
        scale: resolution of the depth relative to the images (:mod:`umvs.models.outputs`).
        sample_mask: ``(B,)`` bool; samples where False contribute nothing.

    Returns:
        ``"total"`` and every term prefixed: ``"pc/total"``, ``"pc/reconstr"``,
        ``"pc/ssim"``, ``"pc/smooth"``, ``"pc/valid_ratio"``, and with flows
        ``"fc/total"``, ``"fc/valid_ratio"``, ``"fc/nonoccluded_ratio"``.
    """
    for key in ("images", "K", "world_to_cam"):
        if key not in batch:
            raise UMVSError(f"self_supervised_loss: batch has no {key!r} (needs images, K, world_to_cam)")
    if "depth" not in outputs:
        raise UMVSError("self_supervised_loss: outputs has no 'depth'")
    depth, log_var = outputs["depth"], outputs.get("log_var")
    images, K = downsample_views(batch["images"], batch["K"], scale, antialias=photometric_cfg.downsample_antialias)
    if depth.dim() != 3 or tuple(depth.shape[-2:]) != tuple(images.shape[-2:]):
        raise ShapeError(
            "outputs['depth']",
            f"(B, h, w) with (h, w) = {tuple(images.shape[-2:])}, the images at scale {scale}",
            tuple(depth.shape),
        )
    world_to_cam = batch["world_to_cam"]

    losses: dict[str, torch.Tensor] = {}
    ref_mask = reference_mask(batch, scale, tuple(depth.shape[-2:])) if photometric_cfg.use_object_masks else None
    pc = photometric_loss(depth, images, K, world_to_cam, photometric_cfg, log_var, sample_mask=sample_mask, ref_mask=ref_mask)
    losses.update({f"pc/{name}": value for name, value in pc.items()})
    total = pc["total"]  # L_pc (Eq. 3) or L'_pc (Eq. 8)

    has_fw, has_bw = batch.get("flow_fw") is not None, batch.get("flow_bw") is not None
    if has_fw != has_bw:
        raise UMVSError("self_supervised_loss: batch has only one of 'flow_fw' and 'flow_bw'; L_fc needs both")
    if has_fw:
        fc = flow_depth_loss(depth, K, world_to_cam, batch["flow_fw"], batch["flow_bw"], flow_cfg, sample_mask=sample_mask)
        losses.update({f"fc/{name}": value for name, value in fc.items()})
        total = total + flow_cfg.weight * fc["total"]  # Eq. 7 / 9: + λ L_fc
    losses["total"] = total
    return losses


def reference_mask(batch: Mapping[str, Any], scale: float, size: tuple[int, int]) -> torch.Tensor:
    """The reference view's object mask ``(B, h, w)`` at ``scale`` of the images: image
    pixel ``i / scale`` for output pixel ``i``, as :func:`downsample_views` samples."""
    masks = batch.get("masks")
    if masks is None:
        raise UMVSError(
            "loss.photometric.use_object_masks: the batch has no 'masks' (the dataset loads them from the test layout's masks/)"
        )
    height, width = size
    rows = torch.clamp((torch.arange(height, device=masks.device) / scale + 0.5).floor().long(), max=masks.shape[-2] - 1)
    cols = torch.clamp((torch.arange(width, device=masks.device) / scale + 0.5).floor().long(), max=masks.shape[-1] - 1)
    return masks[:, 0][:, rows][:, :, cols].to(torch.bool)


def cascade_loss(stage_terms: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float]) -> dict[str, torch.Tensor]:
    """A cascade's loss: ``Σ_s w_s · total_s`` over its stages, coarse to fine
    (cascade-stereo's ``dlossw``); the terms of stage ``s`` prefixed ``"stage{s}/"``.
    One stage: its terms as they are (the weights are not used).

    Example:
        >>> one, two = {"total": torch.tensor(1.0)}, {"total": torch.tensor(3.0)}
        >>> out = cascade_loss([one, two], (0.5, 2.0))
        >>> out["total"].item(), sorted(out)
        (6.5, ['stage1/total', 'stage2/total', 'total'])
    """
    if len(stage_terms) == 1:
        return dict(stage_terms[0])
    if len(weights) != len(stage_terms):
        raise ConfigError("loss.stage_weights", f"{len(stage_terms)} weights, one per stage of the cascade", list(weights))
    out: dict[str, torch.Tensor] = {}
    total = stage_terms[0]["total"].new_zeros(())
    for index, (terms, weight) in enumerate(zip(stage_terms, weights)):
        out.update({f"stage{index + 1}/{name}": value for name, value in terms.items()})
        total = total + weight * terms["total"]
    out["total"] = total
    return out
