"""Depth filtering and fusion into a coloured point cloud (MVSNet's "filter + fusion").

For every reference view and each of its first ``num_sources`` source views in
``pair.txt``, the reference depth is checked against the source depth by
reprojection, ref -> src -> ref:

1. a reference pixel ``p`` with depth ``D_r(p)`` lands at ``p_s`` in the source view
   (Eq. 1, :func:`umvs.geometry.project_to_source`);
2. the source depth is sampled there (bilinearly) and ``p_s`` is lifted with it and
   projected back into the reference view, at ``p'`` with depth ``d'``;
3. the pixel is *consistent* with that source where ``|p' - p| < max_reproj_error_px``
   (1 px) and ``|d' - D_r(p)| / D_r(p) < max_rel_depth_diff`` (0.01).

A pixel is kept when consistent with at least ``min_consistent_views`` sources, its
confidence exceeds ``confidence_threshold`` and, optionally, its certainty ``exp(-U)``
exceeds ``min_certainty`` (Eq. 12's filter; 0 turns a test off). Its depth is the mean
of the reference and consistent ``d'``, coloured by the reference image; all views'
points go to one binary PLY (``xyz float32, rgb uint8``, what DTU's evaluation reads).

Depth maps may be smaller than the images: ``K`` is scaled by rows, so depth pixel
``(u, v)`` takes its colour at image position ``(u / s_x, v / s_y)``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from umvs.errors import ShapeError, UMVSError
from umvs.eval.config import FusionConfig
from umvs.geometry import (
    MIN_DEPTH,
    pixel_grid,
    project,
    project_to_source,
    relative_transform,
    sample,
    scale_intrinsics,
    transform_points,
)
from umvs.io.cams import Camera, read_cam
from umvs.io.images import read_image
from umvs.io.layouts import TestLayout
from umvs.io.pairs import ViewPairs, read_pairs
from umvs.io.ply import write_ply
from umvs.io.predictions import DepthPrediction, PredictionLayout, as_map, read_depth_prediction

__all__ = [
    "FusionView",
    "fuse_scene",
    "fuse_views",
    "geometric_consistency",
]

log = logging.getLogger(__name__)

#: Slack (pixels) of the "lands inside the source image" test, so that a border pixel
#: that maps onto the border (an identity round trip) is not lost to rounding.
_EDGE_TOLERANCE_PX = 1e-4

#: Depth maps whose x and y scale to the image differ by more than this (relative) are
#: probably crops, not resizes, of the image: fusion warns.
_ANISOTROPY_WARNING = 0.01


# --------------------------------------------------------------------------- data


@dataclasses.dataclass
class FusionView:
    """One view ready for fusion, everything at the depth map's resolution.

    Attributes:
        world_to_cam: ``(4, 4)``.
        K: ``(3, 3)`` at the resolution of ``depth``.
        depth: ``(h, w)``; 0 (or non-finite) = no depth.
        colors: ``(h, w, 3)`` float in [0, 1]: the image at each depth pixel.
        confidence, uncertainty: optional ``(h, w)``.
    """

    world_to_cam: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray | None = None
    uncertainty: np.ndarray | None = None

    def __post_init__(self):
        self.world_to_cam = np.asarray(self.world_to_cam, dtype=np.float64).reshape(4, 4)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.depth = _clean_depth(self.depth)
        self.colors = np.asarray(self.colors, dtype=np.float32)
        if self.colors.shape != (*self.depth.shape, 3):
            raise ShapeError("colors", f"{(*self.depth.shape, 3)} (the depth map's pixels, RGB)", self.colors.shape)
        for kind in ("confidence", "uncertainty"):
            value = getattr(self, kind)
            if value is not None:
                value = as_map(value, kind)
                if value.shape != self.depth.shape:
                    raise ShapeError(kind, f"the depth map's shape {self.depth.shape}", value.shape)
                setattr(self, kind, value)

    @classmethod
    def from_image(cls, camera: Camera, image: np.ndarray, prediction: DepthPrediction) -> FusionView:
        """A view from its camera (``K`` at the image resolution), image ``(H, W, 3)``
        (float in [0, 1] or uint8) and its depth prediction at any resolution."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ShapeError("image", "(H, W, 3)", image.shape)
        if image.dtype == np.uint8:
            image = image.astype(np.float32) / 255.0
        depth = _clean_depth(prediction.depth)
        height, width = depth.shape
        scale_x, scale_y = width / image.shape[1], height / image.shape[0]
        if abs(scale_x - scale_y) > _ANISOTROPY_WARNING * scale_x:
            log.warning(
                "depth map %dx%d and image %dx%d have different x/y scales (%.4f, %.4f): "
                "fusion is right only if the depth map is a resize, not a crop, of the image",
                width,
                height,
                image.shape[1],
                image.shape[0],
                scale_x,
                scale_y,
            )
        K = scale_intrinsics(torch.from_numpy(camera.K), scale_x, scale_y).numpy()
        colors = _colors_at_depth_pixels(image, height, width, scale_x, scale_y)
        return cls(camera.world_to_cam, K, depth, colors, prediction.confidence, prediction.uncertainty)


# --------------------------------------------------------------------------- fusion


def fuse_scene(
    test_root: str | os.PathLike,
    scan: str,
    predictions_root: str | os.PathLike,
    config: FusionConfig = FusionConfig(),
    ply_path: str | os.PathLike | None = None,
    *,
    write: bool = True,
) -> dict[str, Any]:
    """Fuse the predicted depth maps of one scan of a test-layout dataset.

    Args:
        test_root: the dataset in :class:`umvs.io.layouts.TestLayout` (images, cams, pair.txt).
        predictions_root: the predictions in :class:`PredictionLayout`.
        ply_path: where to write the cloud; default :meth:`PredictionLayout.point_cloud`.
        write: write the PLY (``False``: only return the points).

    Returns:
        :func:`fuse_views`'s dict plus ``ply_path`` (``None`` when not written).

    Raises:
        MissingFileError: a view of ``pair.txt`` without its cam, image, depth map or a
            needed confidence / uncertainty map (the message names the file and view).
    """
    layout = TestLayout(test_root)
    pair_path = layout.pair_file(scan)
    pairs = read_pairs(pair_path)
    needed = sorted(set(pairs) | {src for ref in pairs for src, _ in pairs[ref][: config.num_sources]})
    prediction_layout = PredictionLayout(predictions_root)
    views = {}
    for view in needed:
        prediction = read_depth_prediction(
            predictions_root,
            scan,
            view,
            require_confidence=config.confidence_threshold > 0,
            require_uncertainty=config.min_certainty > 0,
            referenced_by=pair_path,
        )
        camera = read_cam(layout.cam(scan, view))
        views[view] = FusionView.from_image(camera, read_image(layout.image(scan, view)), prediction)
    result = fuse_views(views, pairs, config, name=scan)
    result["ply_path"] = None
    if write:
        target = Path(ply_path) if ply_path is not None else prediction_layout.point_cloud(scan)
        result["ply_path"] = write_ply(target, result["points"], result["colors"])
        log.info("fusion %s: %d points written to %s", scan, len(result["points"]), target)
    return result


def fuse_views(
    views: dict[int, FusionView], pairs: ViewPairs, config: FusionConfig = FusionConfig(), *, name: str = "scene"
) -> dict[str, Any]:
    """Filter and fuse in-memory views.

    Args:
        views: view id -> :class:`FusionView`; must hold every reference of ``pairs``
            and their first ``num_sources`` sources.
        pairs: ``pair.txt``'s view selection.
        config: see :class:`FusionConfig`.
        name: names the scene in log lines and errors.

    Returns:
        ``points (N, 3)`` float32 world coordinates, ``colors (N, 3)`` float32 in [0, 1],
        ``views (N,)`` int32 and ``pixels (N, 2)`` int32 ``(u, v)`` (which depth pixel
        each point came from), ``kept_per_view`` ``{view: count}``, ``stats_per_view``
        ``{view: {valid, photometric, geometric, kept}}`` pixel counts, ``num_points``.
    """
    needed = set(pairs) | {src for ref in pairs for src, _ in pairs[ref][: config.num_sources]}
    missing = sorted(needed - set(views))
    if missing:
        raise UMVSError(f"fusion of {name}: pair.txt lists views {missing} that have no depth prediction")
    points, colors, view_ids, pixels, stats = [], [], [], [], {}
    refs = sorted(pairs)
    for ref in tqdm(refs, desc=f"fusion {name}", unit="view", disable=not config.progress):
        sources = [src for src, _ in pairs[ref][: config.num_sources]]
        kept, depth, view_stats = _filter_view(views[ref], [views[s] for s in sources], config)
        v, u = np.nonzero(kept)
        points.append(_lift(views[ref], u, v, depth[v, u]))
        colors.append(views[ref].colors[v, u].astype(np.float32))
        view_ids.append(np.full(len(u), ref, dtype=np.int32))
        pixels.append(np.stack([u, v], axis=1).astype(np.int32))
        stats[ref] = view_stats
        log.info(
            "fusion %s view %d: %d of %d pixels kept (photometric %d, geometric %d, %d sources)",
            name,
            ref,
            view_stats["kept"],
            view_stats["valid"],
            view_stats["photometric"],
            view_stats["geometric"],
            len(sources),
        )
    all_points = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    if len(all_points) == 0:
        log.warning("fusion %s kept no points: check confidence_threshold and min_consistent_views", name)
    return {
        "points": all_points.astype(np.float32),
        "colors": np.concatenate(colors) if colors else np.zeros((0, 3), np.float32),
        "views": np.concatenate(view_ids) if view_ids else np.zeros(0, np.int32),
        "pixels": np.concatenate(pixels) if pixels else np.zeros((0, 2), np.int32),
        "kept_per_view": {ref: s["kept"] for ref, s in stats.items()},
        "stats_per_view": stats,
        "num_points": len(all_points),
    }


def geometric_consistency(
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    ref_to_src: torch.Tensor,
    max_reproj_error_px: float = 1.0,
    max_rel_depth_diff: float = 0.01,
) -> dict[str, torch.Tensor]:
    """The ref -> src -> ref round trip of every reference pixel.

    Args:
        depth_ref: ``(B, H, W)``; depth_src ``(B, Hs, Ws)``.
        K_ref: ``(B, 3, 3)`` at ``(H, W)``; K_src at ``(Hs, Ws)``.
        ref_to_src: ``(B, 4, 4)``.

    Returns:
        ``consistent (B, H, W)`` bool, ``depth_reprojected (B, H, W)`` (the source's
        depth brought back to the reference, ``d'``), ``reproj_error (B, H, W)`` in
        pixels and ``rel_depth_diff (B, H, W)``; the last three are ``inf`` where the
        round trip is impossible (no reference depth, or the pixel leaves the source
        image or lands on no source depth).
    """
    batch, height, width = depth_ref.shape
    height_src, width_src = depth_src.shape[-2:]
    pixels_src, z_src = project_to_source(depth_ref, K_ref, K_src, ref_to_src)  # Eq. 1
    u_src, v_src = pixels_src[:, 0], pixels_src[:, 1]
    tol = _EDGE_TOLERANCE_PX
    inside = (u_src >= -tol) & (u_src <= width_src - 1 + tol) & (v_src >= -tol) & (v_src <= height_src - 1 + tol)
    in_front = z_src > MIN_DEPTH
    depth_sampled = sample(depth_src.unsqueeze(1), pixels_src, in_front=in_front)[:, 0]

    # Lift p_s with the sampled source depth, back into the reference camera.
    homogeneous = torch.cat([pixels_src, torch.ones_like(pixels_src[:, :1])], dim=1).reshape(batch, 3, -1)
    points_src = (torch.linalg.inv(K_src) @ homogeneous) * depth_sampled.reshape(batch, 1, -1)
    points_ref = transform_points(torch.linalg.inv(ref_to_src), points_src)
    pixels_back, depth_back = project(points_ref, K_ref)
    grid = pixel_grid(height, width, device=depth_ref.device, dtype=depth_ref.dtype)[:2].unsqueeze(0)
    reproj_error = (pixels_back - grid).norm(dim=1).reshape(batch, height, width)
    depth_back = depth_back.reshape(batch, height, width)
    rel_depth_diff = (depth_back - depth_ref).abs() / depth_ref.clamp(min=MIN_DEPTH)

    possible = (depth_ref > 0) & inside & in_front & (depth_sampled > 0) & (depth_back > MIN_DEPTH)
    infinity = torch.full_like(reproj_error, float("inf"))
    reproj_error = torch.where(possible, reproj_error, infinity)
    rel_depth_diff = torch.where(possible, rel_depth_diff, infinity)
    consistent = (reproj_error < max_reproj_error_px) & (rel_depth_diff < max_rel_depth_diff)
    return {
        "consistent": consistent,
        "depth_reprojected": torch.where(possible, depth_back, infinity),
        "reproj_error": reproj_error,
        "rel_depth_diff": rel_depth_diff,
    }


# --------------------------------------------------------------------------- helpers


def _filter_view(ref: FusionView, sources: list[FusionView], config: FusionConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Kept mask ``(h, w)``, averaged depth ``(h, w)`` and pixel counts of one reference view."""
    depth_ref = torch.from_numpy(ref.depth.astype(np.float64))[None]
    K_ref = torch.from_numpy(ref.K.astype(np.float64))[None]
    ref_w2c = torch.from_numpy(ref.world_to_cam.astype(np.float64))[None]
    depth_sum = depth_ref.clone()
    count = torch.zeros_like(depth_ref, dtype=torch.int64)
    for src in sources:
        check = geometric_consistency(
            depth_ref,
            K_ref,
            torch.from_numpy(src.depth.astype(np.float64))[None],
            torch.from_numpy(src.K.astype(np.float64))[None],
            relative_transform(ref_w2c, torch.from_numpy(src.world_to_cam.astype(np.float64))[None]),
            config.max_reproj_error_px,
            config.max_rel_depth_diff,
        )
        consistent = check["consistent"]
        depth_sum += torch.where(consistent, check["depth_reprojected"], torch.zeros_like(depth_sum))
        count += consistent.long()
    valid = ref.depth > 0
    photometric = valid & _photometric_mask(ref, config)
    geometric = valid & (count[0] >= config.min_consistent_views).numpy()
    kept = photometric & geometric
    averaged = (depth_sum / (count + 1))[0].numpy()  # mean of the reference and consistent sources
    stats = {"valid": int(valid.sum()), "photometric": int(photometric.sum()), "geometric": int(geometric.sum()), "kept": int(kept.sum())}
    return kept, averaged, stats


def _photometric_mask(view: FusionView, config: FusionConfig) -> np.ndarray:
    mask = np.ones(view.depth.shape, dtype=bool)
    if config.confidence_threshold > 0:
        if view.confidence is None:
            raise UMVSError("fusion: confidence_threshold > 0 needs confidence maps (set it to 0 to fuse without)")
        mask &= np.nan_to_num(view.confidence, nan=0.0) > config.confidence_threshold
    if config.min_certainty > 0:
        if view.uncertainty is None:
            raise UMVSError("fusion: min_certainty > 0 needs uncertainty maps (set it to 0 to fuse without)")
        mask &= np.exp(-np.nan_to_num(view.uncertainty, nan=np.inf)) > config.min_certainty  # Eq. 12's exp(-U) > xi
    return mask


def _lift(view: FusionView, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` of depth pixels ``(u, v)`` with ``depth``."""
    rays = np.linalg.inv(view.K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    camera_points = rays * depth[None]
    cam_to_world = np.linalg.inv(view.world_to_cam)
    return (cam_to_world[:3, :3] @ camera_points + cam_to_world[:3, 3:4]).T


def _colors_at_depth_pixels(image: np.ndarray, height: int, width: int, scale_x: float, scale_y: float) -> np.ndarray:
    """The image ``(H, W, 3)`` sampled at ``(u / scale_x, v / scale_y)`` for every depth pixel: ``(h, w, 3)``."""
    if image.shape[:2] == (height, width):
        return image.astype(np.float32)
    grid = pixel_grid(height, width, dtype=torch.float64)[:2]
    positions = (grid / torch.tensor([[scale_x], [scale_y]], dtype=torch.float64)).reshape(1, 2, height, width)
    tensor = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)).astype(np.float64))[None]
    return sample(tensor, positions)[0].permute(1, 2, 0).numpy().astype(np.float32)


def _clean_depth(depth: Any) -> np.ndarray:
    array = as_map(depth, "depth").astype(np.float32)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(array) & (array > 0), array, 0.0).astype(np.float32)
