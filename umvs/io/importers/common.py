"""What every importer shares: depth ranges, view selection, and writing one scene of
the test layout (:class:`umvs.io.layouts.TestLayout`) atomically.

An importer turns its source format into a list of :class:`SourceView` (image file,
``K`` at the image's resolution, ``world_to_cam``), one depth range per view and a
:data:`~umvs.io.pairs.ViewPairs`, and hands them to :func:`write_test_scene`, which
writes::

    {scene}/images/{vid:08d}.png|.jpg    # copied byte for byte where the format allows
    {scene}/cams/{vid:08d}_cam.txt       # K, world_to_cam, depth_min interval num max
    {scene}/pair.txt
    {scene}/import.json                  # original names -> view ids, how ranges and pairs were chosen

Example:
    >>> import numpy as np
    >>> world_to_cam = np.eye(4); world_to_cam[2, 3] = 10.0   # the world origin 10 units ahead
    >>> lo, hi = depth_range_from_bbox(world_to_cam, [[-1, -1, -1], [1, 1, 1]], margin=0.0)
    >>> float(lo), float(hi)
    (9.0, 11.0)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from umvs.errors import ConfigError, DatasetFormatError
from umvs.io.atomic import atomic_dir, atomic_write_text
from umvs.io.cams import Camera, write_cam
from umvs.io.images import load_image, read_image, write_image
from umvs.io.layouts import TestLayout
from umvs.io.pairs import ViewPairs, write_pairs
from umvs.io.view_selection import scores_from_points, scores_from_poses, select_views
from umvs.progress import track

logger = logging.getLogger(__name__)

#: MVSNet's number of depth planes, written as ``depth_num`` in every cam file.
DEFAULT_NUM_DEPTHS = 192
#: Source views per reference in pair.txt (the MVSNet files list 10).
DEFAULT_NUM_SOURCES = 10
#: A bounding box's projected depth range is widened by this fraction of its span on
#: each side: the box is tight, and a plane sweep needs a plane just outside it.
BBOX_MARGIN = 0.02
#: Sparse depths: percentiles that drop outlier points, then this fraction of the
#: span added on each side (the sparse points undersample the surface's extremes).
POINT_PERCENTILES = (1.0, 99.0)
POINT_MARGIN = 0.2
#: Views that observe fewer sparse points than this take their range from every
#: sparse point in front of them instead.
MIN_POINTS_PER_VIEW = 8
#: The near plane is never closer than this fraction of the far one (a plane sweep
#: cannot start at the camera centre).
MIN_DEPTH_RATIO = 1e-3
#: Relative half-thickness of a range that would otherwise be a single depth.
_THIN_RANGE = 0.05
#: Two camera centres closer than this fraction of the rig's size (median distance
#: of the centres from their mean) are one viewpoint for view selection.
DUPLICATE_CENTER_RATIO = 1e-4
#: Cap on the (V, V, n) work array of :func:`scores_from_points`, in elements.
_SCORE_CHUNK_ELEMENTS = 2**24
#: Image suffixes copied byte for byte, and the suffix they get in the test layout.
_COPYABLE = {".png": ".png", ".jpg": ".jpg", ".jpeg": ".jpg"}
#: Version tag of import.json.
IMPORT_FORMAT = "umvs-import/1"


@dataclasses.dataclass
class SourceView:
    """One view of a source data set.

    Attributes:
        name: the image's name in the source (what import.json maps to a view id).
        image_path: the source image file.
        K: ``(3, 3)`` intrinsics at the resolution of ``image_path``, pixel centres at
            integer coordinates.
        world_to_cam: ``(4, 4)`` extrinsic.
        size: ``(height, width)`` of the image when the importer has read it already.
    """

    name: str
    image_path: Path
    K: np.ndarray
    world_to_cam: np.ndarray
    size: tuple[int, int] | None = None

    def __post_init__(self):
        self.image_path = Path(self.image_path)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.world_to_cam = np.asarray(self.world_to_cam, dtype=np.float64).reshape(4, 4)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``(3,)``: ``-Rᵀ t``."""
        rotation, translation = self.world_to_cam[:3, :3], self.world_to_cam[:3, 3]
        return -rotation.T @ translation

    @property
    def view_dir(self) -> np.ndarray:
        """The optical axis (camera +z) in world coordinates, ``(3,)``."""
        return self.world_to_cam[2, :3] / np.linalg.norm(self.world_to_cam[2, :3])


# --------------------------------------------------------------------------- ranges


def as_bbox(bbox: Any, field: str = "bbox") -> np.ndarray:
    """A bounding box as ``(2, 3)`` ``[min corner, max corner]`` from six numbers
    ``xmin ymin zmin xmax ymax zmax`` or a ``(2, 3)`` array.

    Example:
        >>> as_bbox([0, 0, 0, 1, 2, 3]).tolist()
        [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]
    """
    try:
        box = np.asarray(bbox, dtype=np.float64).reshape(2, 3)
    except (ValueError, TypeError):
        raise ConfigError(field, "a bounding box of 6 numbers: xmin ymin zmin xmax ymax zmax", repr(bbox)) from None
    if not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
        raise ConfigError(field, "a finite bounding box with min < max on every axis", str(box.tolist()))
    return box


def bbox_corners(bbox: Any) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of a ``(2, 3)`` box."""
    box = as_bbox(bbox)
    index = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.stack([box[index[:, axis], axis] for axis in range(3)], axis=1)


def depth_range_from_bbox(world_to_cam: np.ndarray, bbox: Any, margin: float = BBOX_MARGIN, where: str = "bbox") -> tuple[float, float]:
    """Depth range of a box seen from one camera: min/max camera ``z`` of its 8
    corners (depth is linear, so its extremes over the box are at corners), widened
    by ``margin`` × span on each side, the near end clamped to
    ``> MIN_DEPTH_RATIO × far``.

    Args:
        world_to_cam: ``(4, 4)``.
        bbox: ``(2, 3)`` or six numbers, world units.
        where: names the view in the error raised when the box is behind the camera.
    """
    depths = _camera_z(world_to_cam, bbox_corners(bbox))
    return _widen(where, depths.min(), depths.max(), margin, "the bounding box in front of the camera")


def depth_range_from_points(
    world_to_cam: np.ndarray,
    points: np.ndarray,
    percentiles: tuple[float, float] = POINT_PERCENTILES,
    margin: float = POINT_MARGIN,
    where: str = "points",
) -> tuple[float, float] | None:
    """Robust depth range of sparse points ``(N, 3)`` seen from one camera: the given
    percentiles of the depths of the points in front of it, widened by ``margin`` ×
    span on each side. ``None`` when no point is in front of the camera."""
    depths = _camera_z(world_to_cam, np.asarray(points, dtype=np.float64).reshape(-1, 3))
    depths = depths[depths > 0]
    if len(depths) == 0:
        return None
    low, high = np.percentile(depths, percentiles)
    return _widen(where, low, high, margin, "sparse points in front of the camera")


def depth_range_from_ellipsoid(
    world_to_cam: np.ndarray, axes: np.ndarray, center: np.ndarray, margin: float = 0.0, where: str = "sphere"
) -> tuple[float, float]:
    """Depth range of the ellipsoid ``{center + axes @ u : |u| = 1}`` (the unit sphere
    under an affine map, e.g. NeuS's ``scale_mat``): ``z(center) ± |axesᵀ r₃|`` where
    ``r₃`` is the camera's third rotation row.

    Example:
        >>> w2c = np.eye(4); w2c[2, 3] = 5.0
        >>> tuple(float(x) for x in depth_range_from_ellipsoid(w2c, 2 * np.eye(3), np.zeros(3)))
        (3.0, 7.0)
    """
    world_to_cam = np.asarray(world_to_cam, dtype=np.float64)
    row = world_to_cam[2, :3]
    middle = float(row @ np.asarray(center, dtype=np.float64) + world_to_cam[2, 3])
    half = float(np.linalg.norm(np.asarray(axes, dtype=np.float64).T @ row))
    return _widen(where, middle - half, middle + half, margin, "the bounding sphere in front of the camera")


def _camera_z(world_to_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    world_to_cam = np.asarray(world_to_cam, dtype=np.float64)
    return points @ world_to_cam[2, :3] + world_to_cam[2, 3]


def _widen(where: str, low: float, high: float, margin: float, expected: str) -> tuple[float, float]:
    if not (np.isfinite(low) and np.isfinite(high)):
        raise DatasetFormatError(where, expected, found=f"depths {float(low):.6g} .. {float(high):.6g}")
    if not high > 0:
        raise DatasetFormatError(where, expected, found=f"every depth <= 0 (far end {float(high):.6g})")
    span = high - low
    low, high = low - margin * span, high + margin * span
    if high <= low:  # a single point or a flat box seen edge-on: give the sweep some thickness
        low, high = low * (1 - _THIN_RANGE), high * (1 + _THIN_RANGE)
    return float(max(low, MIN_DEPTH_RATIO * high)), float(high)


# ---------------------------------------------------------------------- view pairs


def pairs_from_points(views: Sequence[SourceView], points: np.ndarray, visible: np.ndarray, num_sources: int) -> ViewPairs:
    """MVSNet's score from shared sparse points (``visible``: ``(V, N)`` bool), then
    :func:`demote_duplicate_sources`."""
    centers = np.stack([view.center for view in views])
    chunk = max(1, _SCORE_CHUNK_ELEMENTS // max(1, len(views) ** 2))
    ranked = select_views(scores_from_points(points, visible, centers, chunk=chunk), max(0, len(views) - 1))
    return demote_duplicate_sources(ranked, centers, num_sources)


def pairs_from_poses(views: Sequence[SourceView], num_sources: int, look_at: np.ndarray | None = None) -> ViewPairs:
    """MVSNet's score from viewing angles and baselines at ``look_at`` (the object's
    centre where known, else the meeting point of the optical axes), then
    :func:`demote_duplicate_sources`."""
    centers = np.stack([view.center for view in views])
    view_dirs = np.stack([view.view_dir for view in views])
    ranked = select_views(scores_from_poses(centers, view_dirs, look_at), max(0, len(views) - 1))
    return demote_duplicate_sources(ranked, centers, num_sources)


def demote_duplicate_sources(ranked: ViewPairs, centers: np.ndarray, num_sources: int) -> ViewPairs:
    """Keep the first ``num_sources`` of each full ranking, after moving to the end
    every source whose camera centre coincides (to ``DUPLICATE_CENTER_RATIO`` of the
    rig's size) with a source ranked before it: a second image from the same
    position adds no parallax (the Middlebury temple ring holds one viewpoint twice).

    Example:
        >>> centers = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [-1, 0, 0]])
        >>> ranked = {0: [(1, 0.9), (2, 0.9), (3, 0.5)], 1: [], 2: [], 3: []}
        >>> demote_duplicate_sources(ranked, centers, 2)[0]
        [(1, 0.9), (3, 0.5)]
    """
    centers = np.asarray(centers, dtype=np.float64)
    size = float(np.median(np.linalg.norm(centers - centers.mean(axis=0), axis=1))) if len(centers) else 0.0
    tolerance = DUPLICATE_CENTER_RATIO * size
    pairs: ViewPairs = {}
    for ref, sources in ranked.items():
        kept: list[tuple[int, float]] = []
        demoted: list[tuple[int, float]] = []
        for src, score in sources:
            if len(kept) == num_sources:
                break
            repeats = any(np.linalg.norm(centers[src] - centers[other]) <= tolerance for other, _ in kept)
            (demoted if repeats else kept).append((src, score))
        pairs[ref] = (kept + demoted)[:num_sources]
    return pairs


# -------------------------------------------------------------------------- writing


def write_test_scene(
    out_dir: str | os.PathLike,
    scene: str,
    views: Sequence[SourceView],
    depth_ranges: Sequence[tuple[float, float]],
    pairs: ViewPairs,
    *,
    num_depths: int = DEFAULT_NUM_DEPTHS,
    world_scale: float = 1.0,
    image_format: str | None = None,
    metadata: dict | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write one scene of the test layout under ``out_dir/scene``, atomically: the
    scene folder appears complete or not at all.

    Args:
        views: the V views, in view-id order.
        depth_ranges: V ``(depth_min, depth_max)`` in source world units.
        num_depths: ``depth_num`` of the cam files; ``depth_interval = (max - min) / (num - 1)``.
        num_depths: ``depth_num`` of the cam files; ``depth_interval = (max - min) / (num - 1)``.
        world_scale: world units are multiplied by this (translations and depths;
            ``K`` is unchanged), e.g. ``1000`` for metres -> the project's millimetres.
        image_format: ``None`` keeps PNG as ``.png`` and JPEG as ``.jpg`` byte for
            byte (anything else is decoded and written as ``.png``); ``".png"`` or
            ``".jpg"`` re-encodes images of the other kind.
        overwrite: replace an existing scene folder instead of raising.

    Returns:
        The summary: ``scene``, ``scene_dir``, ``num_views``, ``image_size`` (H, W;
        ``None`` if sizes differ), ``image_sizes``, ``depth_min``/``depth_max`` over all
        views, ``depth_ranges`` per view, ``view_selection``, ``depth_range_method``,
        ``files`` written and ``notes``.
    """
    if num_depths < 2:
        raise ConfigError("num_depths", "at least 2 depth planes", num_depths)
    if not world_scale > 0:
        raise ConfigError("world_scale", "a positive scale", world_scale)
    if image_format is not None and image_format not in (".png", ".jpg"):
        raise ConfigError("image_format", "None, '.png' or '.jpg'", repr(image_format))
    if len(depth_ranges) != len(views):
        raise DatasetFormatError(scene, f"{len(views)} depth ranges, one per view", found=str(len(depth_ranges)))
    layout = TestLayout(out_dir)
    scene_dir = layout.scene_dir(scene)
    if scene_dir.exists() and not overwrite:
        raise DatasetFormatError(scene_dir, "no scene folder there yet (pass overwrite=True to replace it)", found="an existing folder")
    metadata = dict(metadata or {})
    relative_files: list[str] = []
    records: list[dict] = []
    sizes: list[tuple[int, int]] = []
    scaled_ranges = [(lo * world_scale, hi * world_scale) for lo, hi in depth_ranges]
    with atomic_dir(scene_dir) as tmp:
        for vid, (view, (lo, hi)) in enumerate(track(list(zip(views, scaled_ranges)), f"import {scene}", "view", enabled=progress)):
            image_file, size = _write_image(view, tmp / "images", vid, image_format)
            world_to_cam = view.world_to_cam.copy()
            world_to_cam[:3, 3] *= world_scale
            camera = Camera(world_to_cam, view.K, lo, (hi - lo) / (num_depths - 1), num_depths, hi)
            write_cam(tmp / "cams" / f"{vid:08d}_cam.txt", camera)
            relative_files += [f"images/{image_file.name}", f"cams/{vid:08d}_cam.txt"]
            sizes.append(size)
            records.append(
                {
                    "id": vid,
                    "name": view.name,
                    "source": str(view.image_path.resolve()),
                    "image": f"images/{image_file.name}",
                    "depth_min": lo,
                    "depth_max": hi,
                }
            )
            logger.info("%s: view %d/%d %s -> %s, depth [%.6g, %.6g]", scene, vid + 1, len(views), view.name, image_file.name, lo, hi)
        write_pairs(tmp / "pair.txt", pairs)
        import_record = {
            "format": IMPORT_FORMAT,
            "scene": scene,
            "world_scale": world_scale,
            "num_depths": num_depths,
            **metadata,
            "views": records,
        }
        atomic_write_text(tmp / "import.json", json.dumps(_plain(import_record), indent=1) + "\n")
        relative_files += ["pair.txt", "import.json"]
    uniform = len(set(sizes)) == 1
    return {
        "scene": scene,
        "scene_dir": str(scene_dir),
        "num_views": len(views),
        "image_size": list(sizes[0]) if uniform and sizes else None,
        "image_sizes": [list(s) for s in sizes],
        "depth_min": float(min(lo for lo, _ in scaled_ranges)) if views else None,
        "depth_max": float(max(hi for _, hi in scaled_ranges)) if views else None,
        "depth_ranges": [[float(lo), float(hi)] for lo, hi in scaled_ranges],
        "depth_range_method": metadata.get("depth_range", {}).get("method"),
        "view_selection": metadata.get("view_selection", {}).get("method"),
        "files": [str(scene_dir / f) for f in relative_files],
        "notes": list(metadata.get("notes", [])),
    }


def image_size(path: Path) -> tuple[int, int]:
    """``(height, width)`` of an image file; the project's errors when it is missing
    or undecodable."""
    image = load_image(path, cv2.IMREAD_UNCHANGED, "an image file named by the camera file")
    return int(image.shape[0]), int(image.shape[1])


def _write_image(view: SourceView, folder: Path, vid: int, image_format: str | None) -> tuple[Path, tuple[int, int]]:
    source = view.image_path
    size = view.size or image_size(source)
    suffix = source.suffix.lower()
    copy_as = _COPYABLE.get(suffix)
    target_suffix = image_format or copy_as or ".png"
    target = folder / f"{vid:08d}{target_suffix}"
    folder.mkdir(parents=True, exist_ok=True)
    if copy_as == target_suffix:
        shutil.copyfile(source, target)
    else:
        write_image(target, read_image(source))
    return target, size


def _plain(value: Any) -> Any:
    """import.json content as plain JSON types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value
