"""Cross-view flow-depth consistency, L_fc (Eq. 4-6).

Depth2Flow (Eq. 4) turns the predicted reference depth into the virtual flow
``F̂_1j(p) = p̂_j − p`` towards every source view; RGB2Flow (an unsupervised PWC-Net)
gives the forward flow ``F_1j`` and the backward flow ``F_j1``. Per pixel and view the
error is ``‖F_1j(p) − F̂_1j(p)‖₂`` on the pixels the forward-backward check keeps
(Eq. 5); per pixel the minimum over the source views counts (Eq. 6), and the sum is
normalised by the number of pixels with at least one valid view.

Nothing here reads ground-truth depth: the only mask is the flow's own occlusion
check (the authors' public code multiplied this loss by a mask derived from GT depth;
this project must not).
"""

from __future__ import annotations

import math

import torch

from umvs import geometry
from umvs.errors import ShapeError
from umvs.losses.config import FlowDepthConfig
from umvs.losses.occlusion import forward_backward_occlusion, lands_inside
from umvs.losses.photometric import as_sample_mask, finite_cameras, finite_depth


def flow_depth_loss(
    depth: torch.Tensor,
    K: torch.Tensor,
    world_to_cam: torch.Tensor,
    flow_fw: torch.Tensor,
    flow_bw: torch.Tensor,
    config: FlowDepthConfig = FlowDepthConfig(),
    *,
    sample_mask: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """L_fc (Eq. 6), unweighted (the combined loss applies λ).

    Args:
        depth: ``(B, h, w)`` predicted reference depth.
        K: ``(B, V, 3, 3)`` at the depth's resolution.
        world_to_cam: ``(B, V, 4, 4)``.
        flow_fw: ``(B, V-1, 2, h, w)`` RGB2Flow flow reference → source ``j`` (``F_1j``),
            in pixels of the depth's resolution.
        flow_bw: ``(B, V-1, 2, h, w)`` flow source ``j`` → reference (``F_j1``).
        sample_mask: ``(B,)`` bool; samples where False contribute nothing.

    Returns:
        ``"total"`` (differentiable scalar), ``"valid_ratio"`` (detached: share of
        reference pixels with at least one valid view) and ``"nonoccluded_ratio"``
        (detached: share of pixel-view pairs that pass Eq. 5).

    Example:
        >>> B, V, h, w = 1, 2, 6, 8
        >>> K = torch.tensor([[8.0, 0, 3.5], [0, 8, 2.5], [0, 0, 1]]).expand(B, V, 3, 3)
        >>> w2c = torch.eye(4).expand(B, V, 4, 4).clone(); w2c[:, 1, 0, 3] = -1.0
        >>> fw = torch.zeros(B, 1, 2, h, w); fw[:, :, 0] = -1.0  # the flow depth 8 induces
        >>> out = flow_depth_loss(torch.full((B, h, w), 8.0), K, w2c, fw, -fw)
        >>> round(out["total"].item(), 6)
        0.0
    """
    batch, height, width = _check_inputs(depth, K, world_to_cam, flow_fw, flow_bw)
    depth, depth_ok = finite_depth(depth)
    K, world_to_cam, cams_ok = finite_cameras(K, world_to_cam)
    if sample_mask is not None:
        cams_ok = cams_ok & as_sample_mask(sample_mask, batch, depth.device)
    ref_ok = depth_ok & cams_ok[:, None, None]
    grid = geometry.pixel_grid(height, width, device=depth.device, dtype=depth.dtype)[:2].reshape(1, 2, height, width)

    errors: list[torch.Tensor] = []
    valids: list[torch.Tensor] = []
    nonoccluded_all: list[torch.Tensor] = []
    for view in range(1, K.shape[1]):
        fw, bw = flow_fw[:, view - 1], flow_bw[:, view - 1]
        # Eq. 5; the inside test below is separate, so that nonoccluded_ratio counts only Eq. 5
        occluded = forward_backward_occlusion(fw, bw, config.alpha1, config.alpha2, outside_is_occluded=False, require_finite=True)
        nonoccluded = ~occluded[:, 0]
        fw = torch.nan_to_num(fw, nan=0.0, posinf=0.0, neginf=0.0)
        ref_to_src = geometry.relative_transform(world_to_cam[:, 0], world_to_cam[:, view])
        # Eq. 4, keeping z for the in-front test
        pixels, z = geometry.project_to_source(depth, K[:, 0], K[:, view], ref_to_src)
        virtual_flow = pixels - grid
        valid = nonoccluded & ref_ok & (z > geometry.MIN_DEPTH)
        if config.require_inside:
            valid = valid & lands_inside(fw)[:, 0]
        errors.append(torch.linalg.vector_norm(fw - virtual_flow, dim=1))
        valids.append(valid)
        nonoccluded_all.append(nonoccluded)

    error, valid = torch.stack(errors, 1), torch.stack(valids, 1)
    keyed = torch.where(valid, error, torch.full_like(error, math.inf))
    best, _ = keyed.min(dim=1)  # Eq. 6: min over source views
    pixel_valid = valid.any(dim=1)
    best = torch.where(pixel_valid, best, torch.zeros_like(best))
    total = best.sum() / pixel_valid.sum().clamp(min=1).to(best.dtype)
    return {
        "total": total,
        "valid_ratio": pixel_valid.to(depth.dtype).mean().detach(),
        "nonoccluded_ratio": torch.stack(nonoccluded_all).to(depth.dtype).mean().detach(),
    }


# --------------------------------------------------------------------------- helpers


def _check_inputs(depth, K, world_to_cam, flow_fw, flow_bw) -> tuple[int, int, int]:
    if depth.dim() != 3:
        raise ShapeError("depth", "(B, h, w)", tuple(depth.shape))
    batch, height, width = depth.shape
    if K.dim() != 4 or K.shape[0] != batch or K.shape[1] < 2 or tuple(K.shape[2:]) != (3, 3):
        raise ShapeError("K", f"(B, V, 3, 3) with B = {batch}, V >= 2", tuple(K.shape))
    num_views = K.shape[1]
    if tuple(world_to_cam.shape) != (batch, num_views, 4, 4):
        raise ShapeError("world_to_cam", f"(B, V, 4, 4) = {(batch, num_views, 4, 4)}", tuple(world_to_cam.shape))
    expected = (batch, num_views - 1, 2, height, width)
    for name, flow in (("flow_fw", flow_fw), ("flow_bw", flow_bw)):
        if tuple(flow.shape) != expected:
            expected_text = f"(B, V-1, 2, h, w) = {expected} (flows at the depth's resolution)"
            raise ShapeError(name, expected_text, tuple(flow.shape))
    return batch, height, width
