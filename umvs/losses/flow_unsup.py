"""Unsupervised optical-flow loss of RGB2Flow (stage 0), as ARFlow trains PWC-Lite.

Per output level ``k`` (flows in pixels of their own resolution, finest first), with
the images area-resized to the flow's size:

* photometric: image 1 against image 2 warped by the forward flow (and the reverse for
  the backward flow), over non-occluded pixels: ``w_l1·L1 + w_ssim·(1-SSIM)/2`` during
  the warm-up, then ``w_census·census`` from ``census_from_step`` on (ARFlow's stage 1);
  each term's mean is divided by the mean of the mask, as ARFlow does;
* smoothness: edge-aware, first or second order, of the flow divided by
  ``min(h, w)`` of the finest level (ARFlow's scale-free normalisation);
* occlusion: forward-backward consistency (UnFlow; the test of Eq. 5,
  :func:`umvs.losses.occlusion.forward_backward_occlusion`), computed on the finest
  level and resized (nearest) to the others; on from ``occlusion_from_step``.
  Pixels whose match leaves the image are never counted (:func:`umvs.geometry.flow_warp`
  reads zeros there, where ARFlow pads with the border).

``total = Σ_k level_weights[k]·photometric_k + w_smooth · Σ_k smooth_level_weights[k]·smoothness_k``,
with both directions averaged (``with_backward``).

Example:
    >>> image = torch.rand(1, 3, 16, 16)
    >>> zero = [torch.zeros(1, 2, 16, 16)]
    >>> terms = unsupervised_flow_loss({"flow_fw": zero, "flow_bw": zero}, image, image,
    ...                                FlowLossConfig(level_weights=(1.0,), smooth_level_weights=(1.0,)), step=0)
    >>> sorted(terms), round(float(terms["total"]), 5)
    (['occlusion_ratio', 'photometric', 'smoothness', 'total'], 0.0)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from umvs.errors import ConfigError, ShapeError
from umvs.geometry import flow_warp
from umvs.losses.config import FlowLossConfig
from umvs.losses.occlusion import forward_backward_occlusion, lands_inside
from umvs.losses.ssim import ssim_dissimilarity

#: Census (ternary) transform constants of UnFlow / ARFlow: 3×3 patches of grey levels
#: in [0, 255], soft sign ``d / sqrt(0.81 + d²)``, soft Hamming ``e / (0.1 + e)``.
CENSUS_RADIUS = 1
CENSUS_SOFT_SIGN = 0.81
CENSUS_SOFT_HAMMING = 0.1
GREY_WEIGHTS = (0.2989, 0.5870, 0.1140)  # ITU-R BT.601 luma

#: Guards the division by the non-occluded fraction when (almost) everything is occluded.
MIN_MASK_MEAN = 1e-6

#: SSIM and census read 3×3 windows: a flow level smaller than this in either dimension
#: (the 1/32 level of a 96×64 image scored at its own resolution) has no photometric term.
PHOTOMETRIC_MIN_SIZE = 3


def unsupervised_flow_loss(
    output: dict[str, list[torch.Tensor]],
    image1: torch.Tensor,
    image2: torch.Tensor,
    config: FlowLossConfig,
    step: int,
) -> dict[str, torch.Tensor]:
    """ARFlow's unsupervised loss of a PWC-Lite output.

    Args:
        output: ``{"flow_fw": [...], "flow_bw": [...]}`` as :class:`umvs.models.pwcnet.PWCLite`
            returns it: ``(B, 2, h_k, w_k)`` flows, finest first, in pixels of their own
            resolution; one per entry of ``config.level_weights``. ``flow_bw`` may be
            absent only with ``with_backward=False`` while the occlusion mask is off.
        image1, image2: ``(B, 3, H, W)`` in [0, 1].
        step: the training step (a Python int): selects census and occlusion.

    Returns:
        ``"total"`` (differentiable), ``"photometric"``, ``"smoothness"`` (weighted, their
        sum is ``total``) and ``"occlusion_ratio"`` (detached: the fraction of
        finest-level pixels left out of the photometric term).
    """
    occlusion = config.occlusion and step >= config.occlusion_from_step
    census = config.census_from_step is not None and step >= config.census_from_step
    flows_fw, flows_bw = _check_output(output, image1, image2, config, needs_backward=config.with_backward or occlusion)
    masks = _visible_masks(flows_fw[0], flows_bw[0] if flows_bw else None, occlusion, config)  # each (B, 1, h0, w0)
    scale = float(min(flows_fw[0].shape[-2:]))  # ARFlow: smoothness of flow / min(h, w) of the finest level

    directions = [(image1, image2, flows_fw, masks[0])]
    if config.with_backward and flows_bw is not None:
        directions.append((image2, image1, flows_bw, masks[1]))
    photometric = image1.new_zeros(())
    smoothness = image1.new_zeros(())
    for level, (w_photo, w_smooth) in enumerate(zip(config.level_weights, config.smooth_level_weights)):
        if w_photo == 0 and w_smooth == 0:
            continue
        for target, source, flows, mask in directions:
            flow = flows[level]
            size = tuple(flow.shape[-2:])
            target_scaled = F.interpolate(target, size=size, mode="area")
            if w_photo > 0 and min(size) >= PHOTOMETRIC_MIN_SIZE:
                reconstructed = flow_warp(F.interpolate(source, size=size, mode="area"), flow)
                level_mask = F.interpolate(mask, size=size, mode="nearest")
                photometric = photometric + w_photo * _photometric(target_scaled, reconstructed, level_mask, config, census)
            if w_smooth > 0:
                smoothness = smoothness + w_smooth * edge_aware_smoothness(
                    flow / scale, target_scaled, config.edge_constant, config.smoothness_order
                )
    photometric = photometric / len(directions)
    smoothness = config.w_smooth * smoothness / len(directions)
    occlusion_ratio = 1.0 - torch.stack([mask.mean() for *_, mask in directions]).mean()
    return {
        "total": photometric + smoothness,
        "photometric": photometric,
        "smoothness": smoothness,
        "occlusion_ratio": occlusion_ratio.detach(),
    }


def edge_aware_smoothness(flow: torch.Tensor, image: torch.Tensor, edge_constant: float, order: int = 2) -> torch.Tensor:
    """Edge-aware smoothness of ``flow (B, 2, H, W)`` guided by ``image (B, 3, H, W)``.

    The mean of ``exp(-edge_constant · |∂I|) · |∂^order flow|`` along x and along y
    (``|∂I|`` averaged over colour channels), halved per axis as ARFlow does; a scalar.
    """
    image_dx, image_dy = _gradients(image)
    weight_x = torch.exp(-edge_constant * image_dx.abs().mean(dim=1, keepdim=True))
    weight_y = torch.exp(-edge_constant * image_dy.abs().mean(dim=1, keepdim=True))
    flow_dx, flow_dy = _gradients(flow)
    if order == 1:
        return (weight_x * flow_dx.abs()).mean() / 2 + (weight_y * flow_dy.abs()).mean() / 2
    if order == 2:
        flow_dxx = _gradients(flow_dx)[0]
        flow_dyy = _gradients(flow_dy)[1]
        # each second difference spans two image steps; weigh it by the second one (ARFlow)
        return (weight_x[..., 1:] * flow_dxx.abs()).mean() / 2 + (weight_y[..., 1:, :] * flow_dyy.abs()).mean() / 2
    raise ConfigError("smoothness_order", "1 or 2", order)


def census_transform(image: torch.Tensor) -> torch.Tensor:
    """Soft census (ternary) transform of ``image (B, 3, H, W)`` in [0, 1].

    Returns:
        ``(B, 9, H, W)``: for each of the 3×3 neighbours ``q`` of ``p``,
        ``d / sqrt(0.81 + d²)`` with ``d = grey(q) - grey(p)`` in grey levels [0, 255]
        (zero padding; :func:`census_loss` ignores the border).
    """
    weights = torch.tensor(GREY_WEIGHTS, device=image.device, dtype=image.dtype).view(1, 3, 1, 1)
    grey = 255.0 * (image * weights).sum(dim=1, keepdim=True)
    size = 2 * CENSUS_RADIUS + 1
    neighbour_picker = torch.eye(size * size, device=image.device, dtype=image.dtype).view(size * size, 1, size, size)
    difference = F.conv2d(grey, neighbour_picker, padding=CENSUS_RADIUS) - grey
    return difference / torch.sqrt(CENSUS_SOFT_SIGN + difference.square())


def census_loss(image: torch.Tensor, reconstructed: torch.Tensor) -> torch.Tensor:
    """Per-pixel soft Hamming distance of the census transforms, ``(B, 1, H, W)``,
    zero on the one-pixel border (its neighbourhood is incomplete)."""
    distance = (census_transform(image) - census_transform(reconstructed)).square()
    hamming = (distance / (CENSUS_SOFT_HAMMING + distance)).mean(dim=1, keepdim=True)
    r = CENSUS_RADIUS
    inner = torch.zeros_like(hamming)
    inner[..., r:-r, r:-r] = 1.0
    return hamming * inner


# --------------------------------------------------------------------------- helpers


def _photometric(
    target: torch.Tensor, reconstructed: torch.Tensor, mask: torch.Tensor, config: FlowLossConfig, census: bool
) -> torch.Tensor:
    """ARFlow's masked photometric term: Σ weighted term means / mean(mask)."""
    target, reconstructed = target * mask, reconstructed * mask
    if census:
        loss = config.w_census * census_loss(reconstructed, target).mean()
    else:
        loss = config.w_l1 * (target - reconstructed).abs().mean()
        loss = loss + config.w_ssim * ssim_dissimilarity(reconstructed, target, window=3, padding="valid").mean()  # ARFlow's 3×3
    return loss / mask.mean().clamp(min=MIN_MASK_MEAN)


def _visible_masks(flow_fw: torch.Tensor, flow_bw: torch.Tensor | None, occlusion: bool, config: FlowLossConfig) -> list[torch.Tensor]:
    """``(B, 1, h, w)`` masks (1 = counts) of image 1 (and image 2 where ``flow_bw`` is
    given) at the finest level: non-occluded with ``occlusion``, else landing inside."""
    flows = [flow_fw.detach()] + ([flow_bw.detach()] if flow_bw is not None else [])
    if not occlusion:
        return [lands_inside(flow).to(flow.dtype) for flow in flows]
    alphas = (config.occlusion_alpha1, config.occlusion_alpha2)
    return [
        (~forward_backward_occlusion(flow, other, *alphas, outside_is_occluded=True, require_finite=False)).to(flow.dtype)
        for flow, other in zip(flows, flows[::-1])
    ]


def _gradients(data: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward differences along x ``(..., H, W-1)`` and y ``(..., H-1, W)``."""
    return data[..., :, 1:] - data[..., :, :-1], data[..., 1:, :] - data[..., :-1, :]


def _check_output(
    output: dict, image1: torch.Tensor, image2: torch.Tensor, config: FlowLossConfig, needs_backward: bool
) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
    if image1.dim() != 4 or image1.shape[1] != 3:
        raise ShapeError("image1", "(B, 3, H, W)", tuple(image1.shape))
    if tuple(image2.shape) != tuple(image1.shape):
        raise ShapeError("image2", f"the shape of image1 {tuple(image1.shape)}", tuple(image2.shape))
    if needs_backward and "flow_bw" not in output:
        raise ShapeError(
            "output['flow_bw']", "backward flows (with_backward or occlusion is on: run the model with with_backward=True)", "no such key"
        )
    flows_fw = list(output["flow_fw"])
    flows_bw = list(output["flow_bw"]) if "flow_bw" in output else None
    for name in ("level_weights", "smooth_level_weights"):
        if len(getattr(config, name)) != len(flows_fw):
            raise ConfigError(name, f"{len(flows_fw)} weights, one per output flow level", list(getattr(config, name)))
    if flows_bw is not None and len(flows_bw) != len(flows_fw):
        raise ShapeError("output['flow_bw']", f"{len(flows_fw)} levels like flow_fw", f"{len(flows_bw)} levels")
    for level, fw in enumerate(flows_fw):
        if fw.dim() != 4 or fw.shape[1] != 2 or fw.shape[0] != image1.shape[0]:
            raise ShapeError(f"output['flow_fw'][{level}]", f"({image1.shape[0]}, 2, h, w)", tuple(fw.shape))
        if flows_bw is not None and tuple(flows_bw[level].shape) != tuple(fw.shape):
            raise ShapeError(f"output['flow_bw'][{level}]", f"the shape of flow_fw {tuple(fw.shape)}", tuple(flows_bw[level].shape))
    return flows_fw, flows_bw
