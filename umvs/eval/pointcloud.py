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

With ``error_clouds``, the two sides' distances are also written as DTU's
distance-coloured error clouds (:func:`write_error_cloud`): data → stl and stl → data.

Nearest neighbours come from scipy's ``cKDTree``: exact, and it stops searching at
``max_dist``; queries go in a spatial order. The thinning is DTU's greedy one, exactly,
computed in rounds over the pairs of points closer than ``downsample_density``
(:func:`_radius_thinning`); a seed makes it repeatable.

Example:
    >>> import numpy as np
    >>> grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), [0.0]), -1).reshape(-1, 3)
    >>> cloud_to_cloud(grid + [0, 0, 0.5], grid)
    0.5
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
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
from umvs.io.ply import read_ply, write_ply

__all__ = [
    "DTU_DOWNSAMPLE_DENSITY",
    "DTU_MAX_DIST",
    "DTU_PATCH_MARGIN",
    "DTUMetricConfig",
    "cloud_to_cloud",
    "downsample",
    "dtu_metrics",
    "error_cloud_paths",
    "error_colors",
    "evaluate_ply",
    "nearest_distances",
    "write_error_cloud",
]

#: Thinning batches (see :func:`_radius_thinning`): the points whose pairs size the first
#: batch, the pairs a batch's survivors may have (2^22 pairs: 64 MB as scipy returns
#: them), how much and how far a batch may grow.
_THIN_PROBE = 1 << 14
_THIN_PAIR_BUDGET = 1 << 22
_THIN_GROWTH = 64
_THIN_MAX_BATCH = 1 << 22
#: Points queried at once against the points kept so far.
_THIN_QUERY_CHUNK = 1 << 18
#: Grid cells along the longest side of the box that orders nearest-neighbour queries.
_ORDER_CELLS = 1024

#: Colours of the error clouds (DTU's convention): a distance of 0 is white, blending to
#: red at ``max_dist``; a distance from ``max_dist`` on is green; a point not evaluated
#: (outside the observation mask, or an stl point below the ground plane) is blue.
ERROR_NEAR_RGB = (255, 255, 255)
ERROR_FAR_RGB = (255, 0, 0)
ERROR_BEYOND_RGB = (0, 255, 0)
ERROR_UNEVALUATED_RGB = (0, 0, 255)


def dtu_metrics(
    points: Any,
    scan: int | str,
    eval_root: str | os.PathLike,
    config: DTUMetricConfig = DTUMetricConfig(),
    *,
    name: str = "point cloud",
    error_clouds: str | os.PathLike | None = None,
) -> dict[str, float]:
    """DTU accuracy / completeness / overall of ``points`` for one scan.

    Args:
        points: ``(N, 3)`` estimated points in DTU's world frame.
        scan: the scan number (24) or name (``"scan24"``).
        eval_root: DTU's evaluation folder (:class:`umvs.io.dtu_eval.DTUEvalLayout`).
        name: how errors name the cloud (e.g. its file).
        error_clouds: a folder to write the distance-coloured error clouds into
            (:func:`error_cloud_paths`, coloured by :func:`error_colors`): the
            thinned estimate by its distance to the stl (data → stl; points outside
            the observation mask blue), and the stl by its distance to the estimate
            (stl → data; points not evaluated blue). The distances are the ones the
            metrics are computed from.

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
    number = scan if isinstance(scan, int) else scan_number(scan)
    layout = DTUEvalLayout(eval_root)
    obs = read_obs_mask(layout.obs_mask(number))
    plane = read_plane(layout.plane(number))
    stl = read_stl(layout.stl(number)).astype(np.float64)
    if len(stl) == 0:
        raise DatasetFormatError(layout.stl(number), "at least one stl point", found="0 points")
    estimated = check_points(points, name)
    counts = {"num_points": len(estimated), "num_stl_points": len(stl)}
    thinned = downsample(estimated, config.downsample_density, config.downsample, config.seed)
    del estimated  # each big array goes as soon as it is used: the peak is the stl and its tree
    inside = obs.contains(thinned)
    in_mask = _spatially_ordered(thinned[inside])
    if len(in_mask) == 0:
        low, high = obs.bounds
        raise UMVSError(
            f"{name}: none of its {len(thinned)} points lies in the observation mask "
            f"(bounds {low.round(1).tolist()} .. {high.round(1).tolist()}); is the cloud in the scan's world frame?"
        )
    counts.update(num_points_downsampled=len(thinned), num_points_in_mask=len(in_mask))
    to_stl = _distances_to(stl, in_mask, config.max_dist)  # accuracy side
    data_to_stl, stl_to_data = error_cloud_paths(error_clouds, number) if error_clouds is not None else (None, None)
    if data_to_stl is not None:
        write_error_cloud(data_to_stl, in_mask, to_stl, config.max_dist, unevaluated=thinned[~inside])
    del in_mask, inside
    evaluated = _evaluated_stl_mask(stl, plane, obs, config)
    evaluated_stl = _spatially_ordered(stl[evaluated])
    unevaluated_stl = stl[~evaluated] if stl_to_data is not None else None
    del stl, evaluated
    near_bbox = np.all((thinned >= obs.bounds[0] - config.bbox_margin) & (thinned < obs.bounds[1] + config.bbox_margin), axis=1)
    near = thinned if near_bbox.all() else thinned[near_bbox]
    del thinned
    counts["num_stl_evaluated"] = len(evaluated_stl)
    if len(evaluated_stl) and len(near):
        to_estimate = _distances_to(near, evaluated_stl, config.max_dist)  # completeness side
    else:
        to_estimate = np.full(len(evaluated_stl), np.inf)
    if stl_to_data is not None:
        write_error_cloud(stl_to_data, evaluated_stl, to_estimate, config.max_dist, unevaluated=unevaluated_stl)
    accuracy = _mean_below(to_stl, config.max_dist)
    completeness = _mean_below(to_estimate, config.max_dist)
    return {
        "accuracy": accuracy,
        "completeness": completeness,
        "overall": 0.5 * (accuracy + completeness),
        "accuracy_median": _median_below(to_stl, config.max_dist),
        "completeness_median": _median_below(to_estimate, config.max_dist),
        **counts,
    }


def evaluate_ply(
    ply_path: str | os.PathLike, scan: int | str, eval_root: str | os.PathLike, config: DTUMetricConfig = DTUMetricConfig()
) -> dict[str, float]:
    """:func:`dtu_metrics` of the points of a PLY file (e.g. ``mvsnet024_l3.ply``)."""
    points, _ = read_ply(ply_path)
    if len(points) == 0:
        raise DatasetFormatError(ply_path, "a point cloud with at least one point", found="0 points")
    return dtu_metrics(points, scan, eval_root, config, name=str(ply_path))


def error_cloud_paths(folder: str | os.PathLike, scan: int | str) -> tuple[Path, Path]:
    """Where :func:`dtu_metrics` writes a scan's error clouds in ``folder``: the
    data → stl and the stl → data cloud, named as DTUeval-python names them."""
    number = scan if isinstance(scan, int) else scan_number(scan)
    return Path(folder) / f"vis_{number:03d}_d2s.ply", Path(folder) / f"vis_{number:03d}_s2d.ply"


def error_colors(distances: Any, max_dist: float = DTU_MAX_DIST) -> np.ndarray:
    """``uint8 (N, 3)`` colours of distances ``(N,)``: white at 0 blending linearly to
    red at ``max_dist``, green from ``max_dist`` on (a distance that does not count;
    ``inf`` included), as in DTU's error clouds."""
    distance = np.asarray(distances, dtype=np.float64).reshape(-1)
    if np.isnan(distance).any():
        raise UMVSError(f"error_colors: expected distances, found {int(np.isnan(distance).sum())} nan")
    weight = np.clip(distance / max_dist, 0.0, 1.0)[:, None]
    colors = np.asarray(ERROR_NEAR_RGB) * (1.0 - weight) + np.asarray(ERROR_FAR_RGB) * weight
    colors[distance >= max_dist] = ERROR_BEYOND_RGB
    return (colors + 0.5).astype(np.uint8)


def write_error_cloud(
    path: str | os.PathLike, points: Any, distances: Any, max_dist: float = DTU_MAX_DIST, *, unevaluated: Any = None
) -> Path:
    """A PLY of ``points (N, 3)`` coloured by their ``distances (N,)``
    (:func:`error_colors`), plus ``unevaluated (M, 3)`` points in
    :data:`ERROR_UNEVALUATED_RGB`."""
    xyz = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = error_colors(distances, max_dist)
    if len(colors) != len(xyz):
        raise ShapeError("distances", f"({len(xyz)},)", colors.shape)
    if unevaluated is not None and len(unevaluated):
        rest = np.asarray(unevaluated, dtype=np.float64).reshape(-1, 3)
        xyz = np.concatenate([xyz, rest])
        colors = np.concatenate([colors, np.tile(np.asarray(ERROR_UNEVALUATED_RGB, dtype=np.uint8), (len(rest), 1))])
    return write_ply(path, xyz, colors)


def nearest_distances(query: Any, reference: Any, max_dist: float = math.inf) -> np.ndarray:
    """Distance from each ``query (N, 3)`` point to its nearest ``reference (M, 3)``
    point; ``inf`` where none lies within ``max_dist``. ``(N,)`` float64."""
    return _nearest(check_points(query, "query points"), check_points(reference, "reference points"), max_dist)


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
    cloud = check_points(points, "point cloud")
    if method == "none":
        return cloud
    if method == "voxel":
        import open3d as o3d  # imported here: it is slow to import, and only this method needs it

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
        return np.asarray(pcd.voxel_down_sample(density).points, dtype=np.float64)
    if method == "radius":
        return cloud[_radius_thinning(cloud, density, seed)]
    raise ConfigError("downsample", "'radius', 'voxel' or 'none'", repr(method))


# --------------------------------------------------------------------------- helpers


def _evaluated_stl_mask(stl: np.ndarray, plane: np.ndarray, obs: ObsMask, config: DTUMetricConfig) -> np.ndarray:
    """Boolean ``(M,)``: the stl points completeness is measured from (above the
    ground plane; in the observation mask if ``stl_in_obs_mask``)."""
    keep = above_plane(stl, plane)
    if config.stl_in_obs_mask:
        keep &= obs.contains(stl)
    return keep


def _nearest(query: np.ndarray, reference: np.ndarray, max_dist: float) -> np.ndarray:
    """:func:`nearest_distances` of checked float64 arrays, in the order of ``query``."""
    order = _spatial_order(query)
    distances = np.empty(len(query), dtype=np.float64)
    distances[order] = _distances_to(reference, query[order], max_dist)
    return distances


def _distances_to(reference: np.ndarray, query: np.ndarray, max_dist: float) -> np.ndarray:
    """Distance ``(N,)`` from each ``query (N, 3)`` point to its nearest ``reference (M, 3)``
    point, ``inf`` from ``max_dist`` on. Queries in a spatial order
    (:func:`_spatially_ordered`) visit the same tree nodes one after another: several
    times faster than a shuffled cloud's."""
    bound = max_dist if math.isfinite(max_dist) else np.inf
    return _tree(reference).query(query, k=1, distance_upper_bound=bound, workers=-1)[0]


def _spatially_ordered(points: np.ndarray) -> np.ndarray:
    """``points (N, 3)`` sorted by :func:`_spatial_order` (a copy)."""
    return points[_spatial_order(points)] if len(points) else points


def _spatial_order(points: np.ndarray) -> np.ndarray:
    """Indices ``(N,)`` sorting ``points (N, 3)`` by :func:`_spatial_key`."""
    return np.argsort(_spatial_key(points))


def _spatial_key(points: np.ndarray) -> np.ndarray:
    """``(N,)`` int64: the cell of each of ``points (N, 3)`` in a grid of
    ``_ORDER_CELLS`` cells along their bounding box's longest side, numbered row-major."""
    low = points.min(axis=0)
    extent = float((points.max(axis=0) - low).max())
    scale = (_ORDER_CELLS - 1) / extent if extent > 0 else 0.0
    key = np.zeros(len(points), dtype=np.int64)
    for axis in range(3):
        key *= _ORDER_CELLS
        key += ((points[:, axis] - low[axis]) * scale).astype(np.int64)
    return key


def _radius_thinning(points: np.ndarray, radius: float, seed: int) -> np.ndarray:
    """Sorted indices kept by DTU's greedy thinning: visit the points in a seeded random
    order; a point with no kept point within ``radius`` is kept.

    Exact, in batches of that order: a batch's points within ``radius`` of a point kept
    by an earlier batch go (one bounded nearest-neighbour query each), and the rest are
    thinned among themselves by :func:`_greedy_in_order`. A batch is a uniform sample,
    so its pairs grow with the square of its survivors: each batch is as large as its
    survivors' pairs, predicted from the last batch's (the first from the pairs of the
    first ``_THIN_PROBE`` points), stay within ``_THIN_PAIR_BUDGET``. A sparse cloud is
    thinned in one batch; a dense one in several, in bounded memory.
    """
    order = np.random.default_rng(seed).permutation(len(points))
    key = _spatial_key(points)
    bound = np.nextafter(radius, np.inf)  # cKDTree's bound is exclusive; DTU's radius is not
    kept: list[np.ndarray] = []
    kept_tree = None
    probe = order[:_THIN_PROBE]
    probe_pairs = len(_tree(points[probe]).query_pairs(radius, output_type="ndarray"))
    begin, size = 0, _next_batch_size(len(probe), len(probe), probe_pairs, growth=math.inf)
    while begin < len(order):
        batch = order[begin : begin + size]
        if kept_tree is not None:
            batch = batch[~_has_neighbour(kept_tree, points, batch, key, bound)]
        keep, pairs = _greedy_in_order(points[batch], radius)
        kept.append(batch[keep])
        begin += size
        size = _next_batch_size(size, len(batch), pairs)
        if begin < len(order):
            kept_tree = None  # the old tree goes before the new one is built
            kept_tree = _tree(points[np.concatenate(kept)])
    return np.sort(np.concatenate(kept))


def _next_batch_size(size: int, survivors: int, pairs: int, growth: float = _THIN_GROWTH) -> int:
    """Points of the next thinning batch after one of ``size`` points whose
    ``survivors`` had ``pairs`` pairs, at most ``growth`` times ``size`` (see
    :func:`_radius_thinning`)."""
    if pairs == 0:
        return int(min(growth * size, _THIN_MAX_BATCH))
    survivors_allowed = survivors * math.sqrt(_THIN_PAIR_BUDGET / pairs)
    return max(1, int(min(survivors_allowed * size / max(survivors, 1), growth * size, _THIN_MAX_BATCH)))


def _has_neighbour(tree: cKDTree, points: np.ndarray, indices: np.ndarray, key: np.ndarray, bound: float) -> np.ndarray:
    """Boolean ``(len(indices),)``: whether ``points[indices]`` have a tree point closer
    than ``bound``; queried in spatial order (``key``: :func:`_spatial_key` of every
    point), ``_THIN_QUERY_CHUNK`` at a time."""
    order = np.argsort(key[indices])
    found = np.empty(len(indices), dtype=bool)
    for begin in range(0, len(indices), _THIN_QUERY_CHUNK):
        chunk = order[begin : begin + _THIN_QUERY_CHUNK]
        distances, _ = tree.query(points[indices[chunk]], k=1, distance_upper_bound=bound, workers=-1)
        found[chunk] = np.isfinite(distances)
    return found


def _greedy_in_order(points: np.ndarray, radius: float) -> tuple[np.ndarray, int]:
    """Boolean ``(N,)``: the greedy thinning of ``points (N, 3)`` visited in their
    order, and the number of pairs closer than ``radius``.

    In rounds over those pairs: a point whose earlier neighbours are all gone is kept,
    and its later neighbours go. Each round keeps exactly what the sequential visit
    keeps, so the result is the same.
    """
    pairs = _tree(points).query_pairs(radius, output_type="ndarray")  # rows (i, j), i < j
    count = len(pairs)
    earlier, later = pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32)
    del pairs
    open_ = np.ones(len(points), dtype=bool)  # neither kept nor removed yet
    kept = np.zeros(len(points), dtype=bool)
    while len(earlier):
        waiting = np.zeros(len(points), dtype=bool)
        waiting[later] = True  # an open earlier neighbour decides first
        chosen = open_ & ~waiting
        kept |= chosen
        open_ &= ~chosen
        open_[later[chosen[earlier]]] = False
        live = open_[earlier] & open_[later]
        earlier, later = earlier[live], later[live]
    return kept | open_, count


def _tree(points: np.ndarray) -> cKDTree:
    """A k-d tree of ``points (N, 3)`` that builds fast (sliding-midpoint splits, boxes
    not shrunk to the data); its queries are as exact as any."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _mean_below(distances: np.ndarray, max_dist: float) -> float:
    inside = distances[distances < max_dist]
    return float(inside.mean()) if inside.size else math.nan


def _median_below(distances: np.ndarray, max_dist: float) -> float:
    inside = distances[distances < max_dist]
    return float(np.median(inside)) if inside.size else math.nan


def check_points(points: Any, name: str, purpose: str = "") -> np.ndarray:
    """``points`` (array or tensor, ``(N, 3)``, N >= 1, finite) as float64; errors name
    ``name`` (and ``purpose``, e.g. ``" to render"``)."""
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ShapeError(name, "(N, 3)", array.shape)
    if len(array) == 0:
        raise UMVSError(f"{name}: expected at least one point{purpose}, found an empty point cloud")
    if not np.all(np.isfinite(array)):
        raise UMVSError(f"{name}: expected finite coordinates, found {int((~np.isfinite(array)).any(axis=1).sum())} points with nan/inf")
    return array
