"""How good RGB2Flow's flow is where the training set has ground-truth depth.

A static scene's true flow from the reference to a source view is the flow its GT depth
and cameras induce (Depth2Flow, the paper's Eq. 5 on GT depth). The end-point error
(EPE, in pixels of the flow's resolution) is measured on the reference pixels the GT
geometry says the source sees: they project inside it, in front of it, and the
source's own GT depth there agrees within :data:`VISIBLE_REL_TOL`. Zero flow, the
error of a model that learnt nothing, is the baseline: ``ratio`` = zero flow's EPE /
the model's (above 1: the model beats it).
"""

from __future__ import annotations

import math
from typing import Callable

import cv2
import numpy as np
import torch

from umvs import geometry
from umvs.data.datasets import DatasetConfig
from umvs.io.layouts import DTUTrainLayout, TestLayout
from umvs.io.pfm import read_pfm
from umvs.models.pwcnet import PWCLite
from umvs.train.flows import flows_for_views

#: Relative depth agreement for "visible in the source view" (the GT occlusion test).
VISIBLE_REL_TOL = 0.01
#: GT flow magnitudes (pixels of the flow's resolution) the EPE is also reported by.
FLOW_BINS_PX = ((0.0, 2.0), (2.0, 4.0), (4.0, 6.0), (6.0, math.inf))

#: ``(scene, view) -> GT depth (H, W)`` of a view, as its layout stores it.
DepthReader = Callable[[str, int], np.ndarray]


def length_bins() -> list[tuple[str, str]]:
    """``(name, caption)`` of each bin of :data:`FLOW_BINS_PX`: the suffix of
    :func:`flow_epe`'s ``epe_<name>`` / ``share_<name>`` and how to print it.

    Example:
        >>> length_bins()[0], length_bins()[-1]
        (('gt_0_2px', '0-2 px'), ('gt_over_6px', 'over 6 px'))
    """
    return [
        (f"gt_{low:g}_{high:g}px", f"{low:g}-{high:g} px") if math.isfinite(high) else (f"gt_over_{low:g}px", f"over {low:g} px")
        for low, high in FLOW_BINS_PX
    ]


def gt_depth_reader(config: DatasetConfig) -> DepthReader:
    """The reader of a dataset's GT depth maps (DTU's training layout or the test
    layout, as :func:`umvs.data.datasets.build_dataset` reads them)."""
    if config.layout == "dtu_train":
        train = DTUTrainLayout(config.root)
        return lambda scene, view: read_pfm(train.depth(scene, view))
    test = TestLayout(config.root)
    return lambda scene, view: read_pfm(test.gt_depth(scene, view))


@torch.no_grad()
def flow_epe(flow_model: PWCLite, dataset, scale: float, gt_depth: DepthReader, max_items: int | None = None) -> dict:
    """RGB2Flow's EPE against the GT flow over the first ``max_items`` items of
    ``dataset`` (a dataset with ``load_gt``; every item where ``None``).

    Args:
        flow_model: the trained PWC-Lite, in eval mode on the CPU.
        scale: the flow's resolution relative to the images (the depth model's 1/4).
        gt_depth: the source views' GT depth (:func:`gt_depth_reader`).

    Returns:
        ``epe_px``, ``zero_epe_px``, ``ratio``, ``pixels`` (how many were scored), and
        per bin of :data:`FLOW_BINS_PX` the EPE and the share of pixels in it
        (``epe_gt_2_4px``, ``share_gt_2_4px``, …); NaN where nothing was visible.
    """
    flow_model.eval()
    errors, zero = [], []
    count = len(dataset) if max_items is None else min(max_items, len(dataset))
    for index in range(count):
        sample = dataset[index]
        images = sample["images"].unsqueeze(0)
        flow_fw, _ = flows_for_views(flow_model, images, scale)
        K = sample["K_stages"][0]
        for j in range(1, images.shape[1]):
            truth, visible = gt_flow(sample, K, j, gt_depth)
            errors.append(torch.linalg.norm(flow_fw[0, j - 1] - truth, dim=0)[visible].numpy())
            zero.append(torch.linalg.norm(truth, dim=0)[visible].numpy())
    error, baseline = (np.concatenate(parts) if parts else np.zeros(0) for parts in (errors, zero))
    epe = float(error.mean()) if error.size else float("nan")
    zero_epe = float(baseline.mean()) if baseline.size else float("nan")
    figures = {"epe_px": epe, "zero_epe_px": zero_epe, "ratio": zero_epe / max(epe, 1e-9), "pixels": int(error.size)}
    for (low, high), (name, _) in zip(FLOW_BINS_PX, length_bins()):
        selected = (baseline >= low) & (baseline < high)
        figures[f"epe_{name}"] = float(error[selected].mean()) if selected.any() else float("nan")
        figures[f"share_{name}"] = float(selected.mean()) if baseline.size else float("nan")
    return figures


def gt_flow(sample: dict, K: torch.Tensor, j: int, gt_depth: DepthReader) -> tuple[torch.Tensor, torch.Tensor]:
    """GT flow ``(2, h, w)`` from the reference to source ``j`` at the resolution of
    ``sample["depth_gt"]`` (``K (V, 3, 3)`` at it), and where the source sees the
    reference pixel (see the module docstring)."""
    depth = sample["depth_gt"].unsqueeze(0).double()
    world_to_cam = sample["world_to_cam"].double()
    ref_to_src = geometry.relative_transform(world_to_cam[0], world_to_cam[j]).unsqueeze(0)
    K_ref, K_src = K[0].double().unsqueeze(0), K[j].double().unsqueeze(0)
    flow = geometry.depth_to_flow(depth, K_ref, K_src, ref_to_src)[0]
    pixels, z = geometry.project_to_source(depth, K_ref, K_src, ref_to_src)
    height, width = depth.shape[-2:]
    source = gt_depth(sample["scene"], int(sample["src_views"][j - 1]))
    if source.shape != (height, width):  # stored at another resolution than the dataset reads
        source = cv2.resize(source, (width, height), interpolation=cv2.INTER_NEAREST)
    src_depth = torch.from_numpy(np.ascontiguousarray(source)).double()
    u, v = pixels[0]
    inside = (depth[0] > 0) & (z[0] > 0) & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    seen = src_depth[v.round().clamp(0, height - 1).long(), u.round().clamp(0, width - 1).long()]
    agrees = (seen - z[0]).abs() < VISIBLE_REL_TOL * z[0]
    return flow.float(), inside & agrees
