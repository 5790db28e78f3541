"""DTU-style point-cloud metrics: accuracy, completeness and overall.

What DTU's evaluation (the official MATLAB code and its Python ports) computes:

1. The estimated cloud is thinned to a spacing of ``downsample_density`` (0.2 mm):
   ``"radius"`` is DTU's own ``reducePts``; ``"voxel"`` is open3d's
   ``voxel_down_sample`` (faster, slightly different numbers); ``"none"`` keeps all.
2. **Accuracy**: the thinned points inside DTU's observation mask
   (:meth:`umvs.io.dtu_eval.ObsMask.contains`, voxels of ``ObsMask{N}_10.mat`` over
   its ``BB``) are matched to their nearest structured-light (stl) point; the mean of
   the distances below ``max_dist`` (20 mm) is the accuracy.
3. **Completeness**: the stl points above the ground plane (``Plane{N}.mat``,
   :func:`umvs.io.dtu_eval.above_plane`) are matched to their nearest thinned
   estimated point within ``BB`` grown by ``bbox_margin`` (the Python port's 60 mm
   patch; a margin above ``max_dist`` changes no distance that counts); the mean of
   the distances below ``max_dist`` is the completeness. As in DTU's evaluation, the
   stl points are not filtered by the observation mask (``stl_in_obs_mask=True``
   does filter them).
4. **Overall** = (accuracy + completeness) / 2.

Nearest neighbours come from scipy's ``cKDTree``: exact, and it stops searching at
``max_dist``.

Example:
    >>> import numpy as np
    >>> grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), [0.0]), -1).reshape(-1, 3)
    >>> cloud_to_cloud(grid + [0, 0, 0.5], grid)
    0.5
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from umvs.errors import ConfigError, DatasetFormatError, ShapeError, UMVSError
from umvs.eval.config import DTU_DOWNSAMPLE_DENSITY, DTU_MAX_DIST, DTU_PATCH_MARGIN, DTUMetricConfig
from umvs.io.dtu_eval import (
    DTUEvalLayout,
    ObsMask,
    above_plane,
    read_obs_mask,
    read_plane,
    read_stl,
)
from umvs.io.layouts import scan_number
from umvs.io.ply import read_ply

__all__ = [
    "DTU_DOWNSAMPLE_DENSITY",
    "DTU_MAX_DIST",
    "DTU_PATCH_MARGIN",
    "DTUMetricConfig",
    "cloud_to_cloud",
    "downsample",
    "dtu_metrics",
    "evaluate_ply",
    "nearest_distances",
]

#: Points of the cloud queried per batch while thinning (bounds the neighbour lists in memory).
_THIN_BATCH = 65536


def dtu_metrics(
    points: Any,
    scan: int | str,
    eval_root: str | os.PathLike,
    config: DTUMetricConfig = DTUMetricConfig(),
    *,
    name: str = "point cloud",
) -> dict[str, float]:
    """DTU accuracy / completeness / overall of ``points`` for one scan.

    Args:
        points: ``(N, 3)`` estimated points in DTU's world frame.
        scan: the scan number (24) or name (``"scan24"``).
        eval_root: DTU's evaluation folder (:class:`umvs.io.dtu_eval.DTUEvalLayout`).
        name: how errors name the cloud (e.g. its file).

    Returns:
        ``accuracy``, ``completeness``, ``overall``, their medians
        (``accuracy_median``, ``completeness_median``, over the distances below
        ``max_dist``), and the counts ``num_points``, ``num_points_downsampled``,
        ``num_points_in_mask``, ``num_stl_points``, ``num_stl_evaluated``. A side with
        no distance below ``max_dist`` is NaN.

    Raises:
        UMVSError: an empty cloud, or one with no point in the observation mask.
        MissingFileError / DatasetFormatError: the evaluation files.
    """
    estimated = _check_points(points, name)
    number = scan if isinstance(scan, int) else scan_number(scan)
    layout = DTUEvalLayout(eval_root)
    obs = read_obs_mask(layout.obs_mask(number))
    plane = read_plane(layout.plane(number))
    stl = read_stl(layout.stl(number)).astype(np.float64)
    if len(stl) == 0:
        raise DatasetFormatError(layout.stl(number), "at least one stl point", found="0 points")
    return _metrics(estimated, obs, plane, stl, config, name)


def evaluate_ply(
    ply_path: str | os.PathLike, scan: int | str, eval_root: str | os.PathLike, config: DTUMetricConfig = DTUMetricConfig()
) -> dict[str, float]:
    """:func:`dtu_metrics` of the points of a PLY file (e.g. ``mvsnet024_l3.ply``)."""
    points, _ = read_ply(ply_path)
    if len(points) == 0:
        raise DatasetFormatError(ply_path, "a point cloud with at least one point", found="0 points")
    return dtu_metrics(points, scan, eval_root, config, name=str(ply_path))


def nearest_distances(query: Any, reference: Any, max_dist: float = math.inf) -> np.ndarray:
    """Distance from each ``query (N, 3)`` point to its nearest ``reference (M, 3)``
    point; ``inf`` where none lies within ``max_dist``. ``(N,)`` float64."""
    query_np = _check_points(query, "query points")
    reference_np = _check_points(reference, "reference points")
    tree = cKDTree(reference_np)
    bound = max_dist if math.isfinite(max_dist) else np.inf
    distances, _ = tree.query(query_np, k=1, distance_upper_bound=bound, workers=-1)
    return np.asarray(distances, dtype=np.float64)


def cloud_to_cloud(points_a: Any, points_b: Any, max_dist: float = DTU_MAX_DIST) -> float:
    """Mean distance from the points of ``a (N, 3)`` to their nearest point of
    ``b (M, 3)``, over the distances below ``max_dist`` (DTU's one-sided measure:
    ``a`` = estimate, ``b`` = stl gives accuracy; swapped, completeness). NaN when no
    distance is below ``max_dist``; an empty cloud raises :class:`UMVSError`."""
    return _mean_below(nearest_distances(points_a, points_b, max_dist), max_dist)


def downsample(points: Any, density: float, method: str = "radius", seed: int = 0) -> np.ndarray:
    """Thin ``points (N, 3)`` to about one point per ``density``; ``(M, 3)`` float64.
    ``radius`` keeps no two points closer than ``density``, and every input point
    within ``density`` of a kept one."""
    cloud = _check_points(points, "point cloud")
    if method == "none":
        return cloud
    if method == "voxel":
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
        return np.asarray(pcd.voxel_down_sample(density).points, dtype=np.float64)
    if method == "radius":
        return cloud[_radius_thinning(cloud, density, seed)]
    raise ConfigError("downsample", "'radius', 'voxel' or 'none'", repr(method))


# --------------------------------------------------------------------------- helpers


def _metrics(estimated: np.ndarray, obs: ObsMask, plane: np.ndarray, stl: np.ndarray, config: DTUMetricConfig, name: str) -> dict:
    thinned = downsample(estimated, config.downsample_density, config.downsample, config.seed)
    in_mask = thinned[obs.contains(thinned)]
    if len(in_mask) == 0:
        low, high = obs.bounds
        raise UMVSError(
            f"{name}: none of its {len(thinned)} points lies in the observation mask "
            f"(bounds {low.round(1).tolist()} .. {high.round(1).tolist()}); is the cloud in the scan's world frame?"
        )
    near_bbox = np.all((thinned >= obs.bounds[0] - config.bbox_margin) & (thinned < obs.bounds[1] + config.bbox_margin), axis=1)
    evaluated_stl = stl[above_plane(stl, plane)]
    if config.stl_in_obs_mask:
        evaluated_stl = evaluated_stl[obs.contains(evaluated_stl)]

    to_stl = nearest_distances(in_mask, stl, config.max_dist)  # accuracy side
    if len(evaluated_stl) and near_bbox.any():
        to_estimate = nearest_distances(evaluated_stl, thinned[near_bbox], config.max_dist)  # completeness side
    else:
        to_estimate = np.full(len(evaluated_stl), np.inf)
    accuracy = _mean_below(to_stl, config.max_dist)
    completeness = _mean_below(to_estimate, config.max_dist)
    return {
        "accuracy": accuracy,
        "completeness": completeness,
        "overall": 0.5 * (accuracy + completeness),
        "accuracy_median": _median_below(to_stl, config.max_dist),
        "completeness_median": _median_below(to_estimate, config.max_dist),
        "num_points": len(estimated),
        "num_points_downsampled": len(thinned),
        "num_points_in_mask": len(in_mask),
        "num_stl_points": len(stl),
        "num_stl_evaluated": len(evaluated_stl),
    }


def _radius_thinning(points: np.ndarray, radius: float, seed: int) -> np.ndarray:
    """Indices kept by DTU's greedy thinning: visit points in a seeded random order;
    a point not yet removed is kept and removes its neighbours within ``radius``."""
    order = np.random.default_rng(seed).permutation(len(points))
    tree = cKDTree(points)
    alive = np.ones(len(points), dtype=bool)
    kept = np.zeros(len(points), dtype=bool)
    for begin in range(0, len(order), _THIN_BATCH):
        batch = order[begin : begin + _THIN_BATCH]
        batch = batch[alive[batch]]
        neighbours = tree.query_ball_point(points[batch], r=radius, workers=-1, return_sorted=False)
        for index, near in zip(batch.tolist(), neighbours):
            if alive[index]:
                alive[near] = False
                kept[index] = True
    return np.flatnonzero(kept)


def _mean_below(distances: np.ndarray, max_dist: float) -> float:
    inside = distances[distances < max_dist]
    return float(inside.mean()) if inside.size else math.nan


def _median_below(distances: np.ndarray, max_dist: float) -> float:
    inside = distances[distances < max_dist]
    return float(np.median(inside)) if inside.size else math.nan


def _check_points(points: Any, name: str) -> np.ndarray:
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ShapeError(name, "(N, 3)", array.shape)
    if len(array) == 0:
        raise UMVSError(f"{name}: expected at least one point, found an empty point cloud")
    if not np.all(np.isfinite(array)):
        raise UMVSError(f"{name}: expected finite coordinates, found {int((~np.isfinite(array)).any(axis=1).sum())} points with nan/inf")
    return array
