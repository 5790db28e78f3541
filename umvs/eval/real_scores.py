"""Scores of a fused cloud on real data without a ground-truth cloud (issue #14).

Given the cloud ``points (N, 3)`` in world units and the scan's cameras (``K (V, 3, 3)``
at each view's mask resolution, ``world_to_cam (V, 4, 4)``) and object masks:

* :func:`share_inside_box` / :func:`share_inside_ellipsoid`: the share of points
  inside the object's bounding box (Middlebury's README) or sphere (NeuS's
  ``scale_mat``);
* :func:`visual_hull_consistency`: the share of points whose projection lands inside
  the object mask, dilated by ``dilation_px`` (3), in *every* view that sees them. A
  view sees a point when the point is in front of it (depth > ``MIN_DEPTH``) and
  projects onto one of its pixels. A point no view sees counts as inconsistent (every
  fused point is seen by the view it came from, so only a broken cloud has one);
* :func:`mask_coverage`: per view, the share of its mask pixels hit by the projection
  of some point, averaged over the views with a non-empty mask. ``scale`` scores the
  masks at that fraction of their resolution (``K`` scaled by rows, mask pixel ``i / s``
  for pixel ``i``): a cloud fused from depth maps at ¼ resolution can cover at most
  about 1/16 of a full-resolution mask, so score it at the depth maps' scale.

Pixel centres sit at integer coordinates (the project's K convention): a projection
``(x, y)`` falls on pixel ``(floor(x + 0.5), floor(y + 0.5))``. Occlusion is not
modelled: a point behind the object still counts for the mask pixel it projects onto.
Masks are used here for scoring only.

Example:
    >>> K = np.array([[[10.0, 0, 4], [0, 10, 4], [0, 0, 1]]])
    >>> world_to_cam = np.eye(4)[None].copy(); world_to_cam[0, 2, 3] = 10.0
    >>> mask = np.zeros((9, 9), bool); mask[3:6, 3:6] = True
    >>> points = np.array([[0.0, 0, 0], [2.0, 0, 0]])  # pixel (4, 4) on the mask; (6, 4) off it
    >>> visual_hull_consistency(points, K, world_to_cam, [mask], dilation_px=0)["consistency"]
    0.5
    >>> round(mask_coverage(points, K, world_to_cam, [mask])["coverage"], 4)  # 1 of 9 pixels
    0.1111
"""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np

from umvs.errors import ShapeError
from umvs.geometry import MIN_DEPTH
from umvs.io.cams import read_cam
from umvs.io.images import header_size
from umvs.io.layouts import TestLayout
from umvs.io.masks import read_object_mask

__all__ = [
    "HULL_DILATION_PX",
    "mask_coverage",
    "read_scan_views",
    "real_scores",
    "share_inside_box",
    "share_inside_ellipsoid",
    "visual_hull_consistency",
]

#: The object masks are dilated by this many pixels before the visual-hull test: the
#: masks' silhouettes and the calibration are accurate to a pixel or two, not exactly.
HULL_DILATION_PX = 3


def share_inside_box(points: np.ndarray, box: np.ndarray) -> float:
    """Share of ``points (N, 3)`` inside the axis-aligned ``box (2, 3)`` (min row, max
    row), faces included; NaN for an empty cloud."""
    points = _as_points(points)
    box = np.asarray(box, dtype=np.float64).reshape(2, 3)
    inside = np.all((points >= box[0]) & (points <= box[1]), axis=1)
    return _share(inside)


def share_inside_ellipsoid(points: np.ndarray, center: np.ndarray, axes: np.ndarray) -> float:
    """Share of ``points (N, 3)`` inside ``{center + axes @ u : |u| <= 1}`` (a sphere of
    radius r: ``axes = r * I``; NeuS's ``scale_mat``: its 3x3 block and translation);
    NaN for an empty cloud."""
    points = _as_points(points)
    offsets = points - np.asarray(center, dtype=np.float64).reshape(1, 3)
    unit = np.linalg.solve(np.asarray(axes, dtype=np.float64).reshape(3, 3), offsets.T).T
    return _share(np.einsum("ij,ij->i", unit, unit) <= 1.0)


def visual_hull_consistency(
    points: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray, masks: Sequence[np.ndarray], dilation_px: int = HULL_DILATION_PX
) -> dict:
    """The visual-hull test of every point (see the module docstring).

    Args:
        points: ``(N, 3)`` world coordinates.
        K: ``(V, 3, 3)``, each at its mask's resolution; ``world_to_cam`` ``(V, 4, 4)``.
        masks: V bool masks ``(H_v, W_v)``.
        dilation_px: radius of the disc the masks are dilated with (0: as they are).

    Returns:
        ``consistency`` (share of the N points inside the dilated mask of every view
        that sees them), ``seen`` (share seen by at least one view), ``mean_views``
        (views seeing a point, on average over the seen points), ``num_points``.
    """
    points = _as_points(points)
    K, world_to_cam = _check_cameras(K, world_to_cam, masks)
    consistent = np.ones(len(points), dtype=bool)
    seen_by = np.zeros(len(points), dtype=np.int32)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation_px + 1, 2 * dilation_px + 1))
    for view, mask in enumerate(masks):
        mask = np.asarray(mask, dtype=bool)
        grown = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool) if dilation_px > 0 else mask
        pixel, seen = _pixels(points, K[view], world_to_cam[view], mask.shape)
        seen_by += seen
        consistent[seen] &= grown.ravel()[pixel[seen]]
    consistent &= seen_by > 0
    return {
        "consistency": _share(consistent),
        "seen": _share(seen_by > 0),
        "mean_views": float(seen_by[seen_by > 0].mean()) if np.any(seen_by > 0) else float("nan"),
        "num_points": len(points),
    }


def mask_coverage(points: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray, masks: Sequence[np.ndarray], scale: float = 1.0) -> dict:
    """The share of each view's mask pixels that some point projects onto.

    Args:
        points: ``(N, 3)`` world coordinates.
        K: ``(V, 3, 3)`` at the masks' resolution; ``world_to_cam`` ``(V, 4, 4)``.
        masks: V bool masks ``(H_v, W_v)``.
        scale: score at this fraction of the masks' resolution (e.g. the depth maps').

    Returns:
        ``coverage`` (mean over the views with a non-empty mask; NaN if none),
        ``per_view`` (V shares, NaN for an empty mask), ``scale``.
    """
    points = _as_points(points)
    K, world_to_cam = _check_cameras(K, world_to_cam, masks)
    per_view = []
    for view, mask in enumerate(masks):
        small, K_small = _at_scale(np.asarray(mask, dtype=bool), K[view], scale)
        pixel, seen = _pixels(points, K_small, world_to_cam[view], small.shape)
        hit = np.zeros(small.size, dtype=bool)
        hit[pixel[seen]] = True
        area = int(small.sum())
        per_view.append(float((hit & small.ravel()).sum() / area) if area else float("nan"))
    scored = [share for share in per_view if not np.isnan(share)]
    return {"coverage": float(np.mean(scored)) if scored else float("nan"), "per_view": per_view, "scale": float(scale)}


def real_scores(
    points: np.ndarray,
    K: np.ndarray | None = None,
    world_to_cam: np.ndarray | None = None,
    masks: Sequence[np.ndarray] | None = None,
    *,
    box: np.ndarray | None = None,
    ellipsoid: tuple[np.ndarray, np.ndarray] | None = None,
    coverage_scale: float = 1.0,
    dilation_px: int = HULL_DILATION_PX,
) -> dict:
    """Every score the data allows: ``num_points``; ``inside_box`` with ``box``;
    ``inside_sphere`` with ``ellipsoid = (center, axes)``; ``hull_consistency``,
    ``hull_seen`` and ``mask_coverage`` with cameras and masks."""
    points = _as_points(points)
    scores: dict = {"num_points": len(points)}
    if box is not None:
        scores["inside_box"] = share_inside_box(points, box)
    if ellipsoid is not None:
        scores["inside_sphere"] = share_inside_ellipsoid(points, *ellipsoid)
    if masks is not None and K is not None and world_to_cam is not None:
        hull = visual_hull_consistency(points, K, world_to_cam, masks, dilation_px)
        scores.update(hull_consistency=hull["consistency"], hull_seen=hull["seen"])
        scores["mask_coverage"] = mask_coverage(points, K, world_to_cam, masks, coverage_scale)["coverage"]
    return scores


def read_scan_views(test_root: str | os.PathLike, scan: str, *, masks: bool = True) -> dict:
    """A test-layout scan's cameras and object masks for the scores above.

    Returns:
        ``views`` (ids), ``K (V, 3, 3)`` at image resolution, ``world_to_cam (V, 4, 4)``,
        ``image_sizes`` (V ``(H, W)``) and, with ``masks``, ``masks`` (V bool ``(H, W)``,
        each checked against its image's size; errors name the file) or ``None`` where
        some view has no mask.
    """
    layout = TestLayout(test_root)
    views = layout.views(scan)
    cameras = [read_cam(layout.cam(scan, view)) for view in views]
    sizes = [header_size(layout.image(scan, view)) for view in views]
    out: dict = {
        "views": views,
        "K": np.stack([camera.K for camera in cameras]),
        "world_to_cam": np.stack([camera.world_to_cam for camera in cameras]),
        "image_sizes": sizes,
        "masks": None,
    }
    paths = [layout.object_mask(scan, view) for view in views]
    if masks and views and all(path.is_file() for path in paths):
        out["masks"] = [read_object_mask(path, size) for path, size in zip(paths, sizes)]
    return out


# --------------------------------------------------------------------------- helpers


def _pixels(points: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel index ``(N,)`` of each point's projection into an ``(H, W)`` image and
    ``(N,)`` bool: in front of the camera and on a pixel (the index means nothing elsewhere)."""
    height, width = shape[:2]
    camera = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    in_front = camera[:, 2] > MIN_DEPTH
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = camera @ K.T
        x = np.floor(projected[:, 0] / projected[:, 2] + 0.5)
        y = np.floor(projected[:, 1] / projected[:, 2] + 0.5)
    seen = in_front & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    pixel = np.where(seen, y * width + x, 0).astype(np.int64)
    return pixel, seen


def _at_scale(mask: np.ndarray, K: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """``mask`` sampled at pixel ``i / scale`` (nearest) and ``K`` with rows 0, 1 times ``scale``."""
    if scale == 1.0:
        return mask, K
    if not 0 < scale <= 1:
        raise ShapeError("scale", "a fraction in (0, 1] of the masks' resolution", (scale,))
    height, width = mask.shape
    rows = np.clip(np.floor(np.arange(int(np.floor((height - 1) * scale)) + 1) / scale + 0.5), 0, height - 1).astype(np.intp)
    cols = np.clip(np.floor(np.arange(int(np.floor((width - 1) * scale)) + 1) / scale + 0.5), 0, width - 1).astype(np.intp)
    K_scaled = np.array(K, dtype=np.float64)
    K_scaled[:2] *= scale
    return mask[np.ix_(rows, cols)], K_scaled


def _check_cameras(K, world_to_cam, masks) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    world_to_cam = np.asarray(world_to_cam, dtype=np.float64)
    views = len(masks)
    if K.shape != (views, 3, 3):
        raise ShapeError("K", f"(V, 3, 3) with V = {views} masks", K.shape)
    if world_to_cam.shape != (views, 4, 4):
        raise ShapeError("world_to_cam", f"(V, 4, 4) with V = {views} masks", world_to_cam.shape)
    for view, mask in enumerate(masks):
        if np.ndim(mask) != 2:
            raise ShapeError(f"masks[{view}]", "(H, W)", np.shape(mask))
    return K, world_to_cam


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError("points", "(N, 3)", points.shape)
    return points


def _share(flags: np.ndarray) -> float:
    return float(flags.mean()) if len(flags) else float("nan")
