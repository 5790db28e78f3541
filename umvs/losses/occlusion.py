"""Forward-backward occlusion check (UnFlow; the occlusion test of Eq. 5), shared by
L_fc (:mod:`umvs.losses.flow_depth`) and RGB2Flow's loss (:mod:`umvs.losses.flow_unsup`).

Pixel ``p`` is occluded where
``|F_fw(p) + F_bw(p + F_fw(p))|² > alpha1 · (|F_fw(p)|² + |F_bw(p + F_fw(p))|²) + alpha2``:
going forward then back does not return to ``p``. ``F_bw(p + F_fw(p))`` is sampled
bilinearly (zero outside image 2).

Example:
    >>> fw = torch.zeros(1, 2, 4, 4); fw[:, 0] = 1.0  # everything moves one pixel right
    >>> forward_backward_occlusion(fw, -fw)[0, 0].int().tolist()[0]  # the last column leaves the image
    [0, 0, 0, 1]
"""

from __future__ import annotations

import torch

from umvs.errors import ShapeError
from umvs.geometry import flow_warp, pixel_grid
from umvs.losses.photometric import FINITE_SAMPLE_THRESHOLD


def forward_backward_occlusion(
    flow_fw: torch.Tensor,
    flow_bw: torch.Tensor,
    alpha1: float = 0.01,
    alpha2: float = 0.5,
    *,
    outside_is_occluded: bool = True,
    require_finite: bool = True,
) -> torch.Tensor:
    """The occlusion mask of image 1 from its forward flow and image 2's backward flow.

    Args:
        flow_fw: ``(..., 2, H, W)`` from image 1 to image 2, in pixels, e.g.
            ``(B, 2, H, W)`` or ``(B, V-1, 2, H, W)``.
        alpha1: relative tolerance, times ``|F_fw|² + |F_bw|²`` (UnFlow's 0.01).
        alpha2: absolute tolerance in pixels² (UnFlow's 0.5).
        outside_is_occluded: also occlude pixels whose match ``p + F_fw(p)`` lies
            outside image 2: nothing there to check against.
        require_finite: zero non-finite flow values before the test, and occlude
            pixels whose forward flow is non-finite or whose backward-flow sample
            draws weight from a non-finite pixel or from outside image 2. False: a NaN
            in the test leaves the pixel unoccluded.

    Returns:
        bool ``(..., 1, H, W)``, True = occluded. Not differentiable (a comparison).
    """
    if flow_fw.dim() < 4 or flow_fw.shape[-3] != 2:
        raise ShapeError("flow_fw", "(..., 2, H, W)", tuple(flow_fw.shape))
    if tuple(flow_bw.shape) != tuple(flow_fw.shape):
        raise ShapeError("flow_bw", f"the shape of flow_fw {tuple(flow_fw.shape)}", tuple(flow_bw.shape))
    lead, (height, width) = flow_fw.shape[:-3], flow_fw.shape[-2:]
    fw = flow_fw.reshape(-1, 2, height, width)
    bw = flow_bw.reshape(-1, 2, height, width)
    if require_finite:
        fw_ok = torch.isfinite(fw).all(1, keepdim=True)
        bw_ok = torch.isfinite(bw).all(1, keepdim=True).to(bw.dtype)
        fw = torch.nan_to_num(fw, nan=0.0, posinf=0.0, neginf=0.0)
        bw = torch.nan_to_num(bw, nan=0.0, posinf=0.0, neginf=0.0)
        warped = flow_warp(torch.cat([bw, bw_ok], 1), fw)
        bw_at_match = warped[:, :2]  # F_bw(p + F_fw(p))
        checkable = fw_ok & (warped[:, 2:] > FINITE_SAMPLE_THRESHOLD)
    else:
        bw_at_match = flow_warp(bw, fw)  # F_bw(p + F_fw(p))
        checkable = None
    mismatch = (fw + bw_at_match).square().sum(1, keepdim=True)
    tolerance = alpha1 * (fw.square().sum(1, keepdim=True) + bw_at_match.square().sum(1, keepdim=True)) + alpha2
    if checkable is not None:
        occluded = ~((mismatch <= tolerance) & checkable)  # occluded unless the test passes (NaN fails it)
    else:
        occluded = mismatch > tolerance
    if outside_is_occluded:
        occluded = occluded | ~lands_inside(fw)
    return occluded.reshape(*lead, 1, height, width)


def lands_inside(flow: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: ``p + flow(p)`` lies inside the image (pixel centres
    ``0..W-1``, ``0..H-1``), for ``flow (B, 2, H, W)`` in pixels."""
    _, _, height, width = flow.shape
    grid = pixel_grid(height, width, device=flow.device, dtype=flow.dtype)[:2].reshape(1, 2, height, width)
    target = grid + flow
    u, v = target[:, 0:1], target[:, 1:2]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
