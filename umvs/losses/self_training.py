"""Uncertainty-aware self-training consistency for pseudo-label post-training
(Eq. 11-12).

The certain pixels of the pseudo label, ``exp(−U_1) > ξ`` (Eq. 11), supervise the
prediction ``D_1,τ`` on augmented inputs with a smooth-L1 error normalised by the mask
(Eq. 12; smooth-L1 as in the authors' code).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from umvs.errors import ShapeError
from umvs.losses.config import SelfTrainingConfig


def uncertainty_mask(U: torch.Tensor, xi: float = 0.3, interval: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 11: the certain pixels, ``exp(−U) > ξ``; non-finite ``U`` is uncertain.
    With ``interval`` (``(B,)`` depth-plane spacings of ``(B, h, w)`` maps), ``U`` is
    measured in squared intervals: ``exp(−U / interval²) > ξ``.

    Example:
        >>> uncertainty_mask(torch.tensor([0.0, 1.0, 2.0, float("nan")]), 0.3).tolist()
        [True, True, False, False]
        >>> uncertainty_mask(torch.tensor([[[4.0, 8.0]]]), 0.3, interval=torch.tensor([2.0])).tolist()
        [[[True, False]]]
    """
    if interval is not None:
        U = U / interval.to(U.dtype).reshape(-1, *([1] * (U.dim() - 1))) ** 2
    return torch.isfinite(U) & (torch.exp(-torch.nan_to_num(U, nan=0.0)) > xi)


def certain_pixels(U: torch.Tensor, config: SelfTrainingConfig, depth_interval: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 11 as ``config`` has it: :func:`uncertainty_mask` at ``config.xi``, with ``U``
    in squared depth-plane intervals (``depth_interval``, the ``(B,)`` plane spacings;
    needed then) where ``config.uncertainty_unit`` is ``"interval"``. Post-training's
    L_uc and the label set's certain mask both take their pixels from here."""
    if config.uncertainty_unit != "interval":
        return uncertainty_mask(U, config.xi)
    if depth_interval is None:
        raise ValueError("uncertainty_unit 'interval' needs depth_interval, the (B,) plane spacings")
    return uncertainty_mask(U, config.xi, depth_interval)


def uncertainty_loss(
    depth_pred: torch.Tensor,
    pseudo_depth: torch.Tensor,
    U: torch.Tensor,
    config: SelfTrainingConfig = SelfTrainingConfig(),
    stage1_loss: torch.Tensor | None = None,
    depth_interval: torch.Tensor | None = None,
    supervised: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Eq. 12 plus ``stage1_weight · stage1_loss``.

    Args:
        depth_pred: ``(B, h, w)`` prediction on the augmented inputs (``D_1,τ``).
        pseudo_depth: ``(B, h, w)`` pseudo label (``D̄_1``); ``<= 0`` or non-finite
            means no label there.
        U: ``(B, h, w)`` uncertainty of the pseudo label (Eq. 10).
        stage1_loss: scalar stage-1 loss (e.g. ``self_supervised_loss(...)["total"]``)
            or None. A non-finite value is replaced by 0 in ``"total"`` and shows in
            ``"stage1"``.
        depth_interval: ``(B,)`` depth-plane spacing of each sample; needed when
            ``config.uncertainty_unit`` is ``"interval"``.
        supervised: optional ``(B, h, w)`` bool, the pixels a label may supervise
            besides Eq. 11's test (``config.min_texture``'s textured pixels).

    Returns:
        ``"total"``, ``"uc"`` (differentiable), ``"stage1"`` (detached; 0 when not
        given) and ``"mask_ratio"`` (detached share of supervised pixels).

    Example:
        >>> pred, label = torch.full((1, 2, 2), 5.0), torch.full((1, 2, 2), 4.0)
        >>> U = torch.tensor([[[0.0, 0.0], [9.0, 9.0]]])
        >>> out = uncertainty_loss(pred, label, U)
        >>> out["uc"].item(), out["mask_ratio"].item()
        (0.5, 0.5)
    """
    _check_same_shape(depth_pred, pseudo_depth, U)
    mask = certain_pixels(U, config, depth_interval) & torch.isfinite(pseudo_depth) & (pseudo_depth > 0) & torch.isfinite(depth_pred)
    if supervised is not None:
        if supervised.shape != depth_pred.shape:
            raise ShapeError("supervised", f"the shape of depth_pred {tuple(depth_pred.shape)}", tuple(supervised.shape))
        mask = mask & supervised.to(torch.bool)
    pred = torch.nan_to_num(depth_pred, nan=0.0, posinf=0.0, neginf=0.0)
    label = torch.nan_to_num(pseudo_depth, nan=0.0, posinf=0.0, neginf=0.0)
    error = F.smooth_l1_loss(pred, label.detach(), reduction="none", beta=config.smooth_l1_beta)
    error = torch.where(mask, error, torch.zeros_like(error))
    uc = error.sum() / mask.sum().clamp(min=1).to(error.dtype)  # Eq. 12, normalised by ‖Û_1‖₁

    terms = {"total": uc, "uc": uc, "stage1": uc.new_zeros(()), "mask_ratio": mask.to(error.dtype).mean().detach()}
    return with_stage1(terms, stage1_loss, config)


def with_stage1(terms: dict[str, torch.Tensor], stage1_loss: torch.Tensor | None, config: SelfTrainingConfig) -> dict[str, torch.Tensor]:
    """``terms`` with ``stage1_weight · stage1_loss`` added to ``"total"`` (a
    non-finite stage-1 loss counts 0 there) and the loss, detached, as ``"stage1"``."""
    if stage1_loss is None:
        return terms
    total = terms["total"] + config.stage1_weight * torch.nan_to_num(stage1_loss, nan=0.0, posinf=0.0, neginf=0.0)
    return {**terms, "total": total, "stage1": stage1_loss.detach()}


def _check_same_shape(depth_pred, pseudo_depth, U) -> None:
    if depth_pred.dim() != 3:
        raise ShapeError("depth_pred", "(B, h, w)", tuple(depth_pred.shape))
    for name, tensor in (("pseudo_depth", pseudo_depth), ("U", U)):
        if tensor.shape != depth_pred.shape:
            raise ShapeError(name, f"the shape of depth_pred {tuple(depth_pred.shape)}", tuple(tensor.shape))
