"""Depth filtering and fusion into a coloured point cloud (MVSNet's "filter + fusion").

For every reference view and each of its first ``num_sources`` source views in
``pair.txt``, the reference depth is checked against the source depth by
reprojection, ref -> src -> ref:

1. a reference pixel ``p`` with depth ``D_r(p)`` lands at ``p_s`` in the source view
   (Eq. 1);
2. the source depth is sampled there (bilinearly) and ``p_s`` is lifted with it and
   projected back into the reference view, at ``p'`` with depth ``d'``;
3. the pixel is *consistent* with that source where ``|p' - p| < max_reproj_error_px``
   (1 px) and ``|d' - D_r(p)| / D_r(p) < max_rel_depth_diff`` (0.01).

A pixel is kept when consistent with at least ``min_consistent_views`` sources, its
confidence exceeds ``confidence_threshold`` and, optionally, its certainty ``exp(-U)``
exceeds ``min_certainty`` (Eq. 12's filter; 0 turns a test off) and, with
``use_object_masks``, it lies inside the view's object mask. Its depth is the mean
of the reference and consistent ``d'``, coloured by the reference image; all views'
points go to one binary PLY (``xyz float32, rgb uint8``, what DTU's evaluation reads).
``max_confidence_drop`` caps the confidence test per reference view: where the
threshold would drop more than that share of the view's pixels with depth, the view's
threshold is that quantile of its confidences instead. ``min_texture`` then drops the
pixels whose reference image is flat around them (:mod:`umvs.texture`).
:func:`fuse_confidence_sweep` gives a scan's clouds at several confidence tests at once
(a model's accuracy / completeness trade-off, :mod:`umvs.eval.tradeoff`).

Step 2 needs no matrix per pixel: with ``X`` the reference point in the reference
camera, ``c`` the source camera's centre there and ``z_s`` the depth of ``X`` in the
source camera, the lifted point is ``c + a (X - c)`` with ``a = D_s(p_s) / z_s``, so
``d' = c_z + a (D_r(p) - c_z)`` and ``|p' - p| = |1 - a| |K c - c_z p~| / d'``
(``p~ = (u, v, 1)``).

:func:`fuse_scene` streams a scan from disk: one reference view's image and maps, and a
bounded cache of source depth maps, are held at a time, so memory does not grow with
the number of views; only the kept points do.

Depth maps may be smaller than the images: ``K`` is scaled by rows, so depth pixel
``(u, v)`` takes its colour at image position ``(u / s_x, v / s_y)``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from umvs.errors import MissingFileError, ShapeError, UMVSError
from umvs.eval.config import FusionConfig
from umvs.geometry import MIN_DEPTH, pixel_grid, sample, scale_intrinsics
from umvs.io.cams import Camera, read_cam
from umvs.io.images import header_size, load_image
from umvs.io.layouts import TestLayout
from umvs.io.masks import read_object_mask
from umvs.io.pairs import ViewPairs, read_pairs
from umvs.io.pfm import read_pfm
from umvs.io.ply import write_ply
from umvs.io.predictions import DepthPrediction, PredictionLayout, as_map, read_depth_prediction
from umvs.progress import track
from umvs.texture import local_contrast

__all__ = [
    "FusionView",
    "fuse_confidence_sweep",
    "fuse_scene",
    "fuse_scene_and_sweep",
    "fuse_views",
    "geometric_consistency",
    "sweep_config",
]

log = logging.getLogger(__name__)

#: Slack (pixels) of the "lands inside the source image" test, so that a border pixel
#: that maps onto the border (an identity round trip) is not lost to rounding.
_EDGE_TOLERANCE_PX = 1e-4

#: Depth maps whose x and y scale to the image differ by more than this (relative) are
#: probably crops, not resizes, of the image: fusion warns.
_ANISOTROPY_WARNING = 0.01

#: Source depth maps :func:`fuse_scene` keeps in memory (least recently used first out):
#: more than ``num_sources`` so that the neighbours shared by consecutive reference views
#: of ``pair.txt`` are read once.
_SOURCE_CACHE_VIEWS = 16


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
        mask: optional ``(h, w)`` bool object mask (``use_object_masks``).
    """

    world_to_cam: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    mask: np.ndarray | None = None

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
        if self.mask is not None:
            self.mask = np.asarray(self.mask, dtype=bool)
            if self.mask.shape != self.depth.shape:
                raise ShapeError("mask", f"the depth map's shape {self.depth.shape}", self.mask.shape)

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
        scale_x, scale_y = _depth_scale(depth.shape, image.shape[:2])
        K = _scaled_K(camera, scale_x, scale_y)
        colors = _colors_at_depth_pixels(image, height, width, scale_x, scale_y)
        return cls(camera.world_to_cam, K, depth, colors, prediction.confidence, prediction.uncertainty)

    def colors_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The PLY's uint8 colours ``(N, 3)`` of depth pixels ``(u, v)``."""
        return _to_uint8(self.colors[v, u])

    def contrast(self) -> np.ndarray:
        """``(h, w)`` local contrast of ``colors`` (:func:`umvs.texture.local_contrast`)."""
        return _contrast(self.colors, self.depth.shape)


@dataclasses.dataclass
class _StreamedView:
    """A reference view as :func:`fuse_scene` reads it: :class:`FusionView`'s fields at
    the depth map's resolution but the image itself, ``image (H, W, 3)`` uint8 BGR as
    OpenCV decodes it, sampled only where a point is kept."""

    world_to_cam: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    image: np.ndarray
    confidence: np.ndarray | None
    uncertainty: np.ndarray | None
    mask: np.ndarray | None = None

    def colors_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear at image position ``(u / s_x, v / s_y)``, as uint8 RGB ``(N, 3)``."""
        scale_x, scale_y = _depth_scale(self.depth.shape, self.image.shape[:2], warn=False)
        return _bilinear_uint8(self.image, u / scale_x, v / scale_y)[:, ::-1]

    _local_contrast: np.ndarray | None = dataclasses.field(default=None, init=False, repr=False)

    def contrast(self) -> np.ndarray:
        """``(h, w)`` local contrast of the image area-resized to the depth map's pixels
        (computed once: the one-pass fusion's tests ask for it too)."""
        if self._local_contrast is None:
            self._local_contrast = _contrast(self.image[..., ::-1].astype(np.float32) / 255.0, self.depth.shape)
        return self._local_contrast


@dataclasses.dataclass
class _DepthView:
    """What a source view contributes: ``world_to_cam (4, 4)``, ``K (3, 3)`` at the
    depth map's resolution, ``depth (h, w)`` float32 with 0 = none."""

    world_to_cam: np.ndarray
    K: np.ndarray
    depth: np.ndarray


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
    """Fuse the predicted depth maps of one scan of a test-layout dataset, streaming
    the views from disk.

    Args:
        test_root: the dataset in :class:`umvs.io.layouts.TestLayout` (images, cams, pair.txt).
        predictions_root: the predictions in :class:`PredictionLayout`.
        ply_path: where to write the cloud; default :meth:`PredictionLayout.point_cloud`.
        write: write the PLY (``False``: only return the points).

    Returns:
        :func:`fuse_views`'s dict plus ``ply_path`` (``None`` when not written).

    Raises:
        MissingFileError: a view of ``pair.txt`` without its cam, image, depth map or a
            needed confidence / uncertainty map (the message names the file and view),
            raised before any view is fused.
    """
    pair_path = TestLayout(test_root).pair_file(scan)
    pairs = read_pairs(pair_path)
    reader = _SceneReader(test_root, scan, predictions_root, config, pair_path, _needed_views(pairs, config.num_sources))
    return _written(_fuse(pairs, reader.reference, reader.source, config, scan), scan, predictions_root, ply_path, write)


def _written(result: dict[str, Any], scan: str, predictions_root, ply_path, write: bool) -> dict[str, Any]:
    """``result`` with ``ply_path``: its cloud written there (default
    :meth:`PredictionLayout.point_cloud`) when ``write``, else ``None``."""
    result["ply_path"] = None
    if write:
        target = Path(ply_path) if ply_path is not None else PredictionLayout(predictions_root).point_cloud(scan)
        result["ply_path"] = write_ply(target, result["points"], result["colors"])
        log.info("fusion %s: %d points written to %s", scan, len(result["points"]), target)
    return result


#: The confidence threshold of :func:`sweep_config`: the largest float32 under 1 (as
#: :class:`FusionConfig` requires), so that each view's threshold is the
#: ``max_confidence_drop`` quantile of its confidences; only a saturated confidence
#: (a probability mass of exactly 1) passes it whatever the quantile.
SWEEP_THRESHOLD = float(np.nextafter(np.float32(1.0), np.float32(0.0)))


def sweep_config(config: FusionConfig, drop: float) -> FusionConfig:
    """``config`` with a confidence test that drops the share ``drop`` of each reference
    view's pixels with depth, those of lowest confidence, whatever the confidences'
    scale (0: no confidence test). A model fused at several drops gives its accuracy /
    completeness trade-off, one point for each."""
    if not 0.0 <= drop < 1.0:
        raise UMVSError(f"fusion sweep: a drop is a share of a view's pixels in [0, 1), got {drop!r}")
    if drop == 0.0:
        return dataclasses.replace(config, confidence_threshold=0.0, max_confidence_drop=1.0)
    return dataclasses.replace(config, confidence_threshold=SWEEP_THRESHOLD, max_confidence_drop=drop)


def fuse_confidence_sweep(
    test_root: str | os.PathLike, scan: str, predictions_root: str | os.PathLike, config: FusionConfig, drops
) -> dict[float, dict[str, Any]]:
    """:func:`fuse_scene` at :func:`sweep_config` ``(config, drop)`` for each of
    ``drops``, from one fusion: neither the geometric test nor a point's averaged depth
    depends on the reference pixel's confidence, so the cloud of each drop is the
    subset of the cloud fused without the confidence test whose reference pixels pass
    that drop's test (the same points, in the same order, as fusing at that drop).

    Returns:
        drop -> ``points (N, 3)``, ``colors (N, 3)``, ``views (N,)``, ``pixels (N, 2)``
        and ``num_points``, as :func:`fuse_views` gives them. Nothing is written.

    Raises:
        MissingFileError: as :func:`fuse_scene`, a confidence map included.
    """
    return _swept(test_root, scan, predictions_root, config, drops, with_main=False)[1]


def fuse_scene_and_sweep(
    test_root: str | os.PathLike,
    scan: str,
    predictions_root: str | os.PathLike,
    config: FusionConfig,
    drops,
    ply_path: str | os.PathLike | None = None,
    *,
    write: bool = True,
) -> tuple[dict[str, Any], dict[float, dict[str, Any]]]:
    """:func:`fuse_scene` at ``config`` and :func:`fuse_confidence_sweep` at ``drops``
    from one fusion, each view read once: ``config``'s cloud is the subset of the cloud
    fused without the confidence test whose reference pixels pass ``config``'s test,
    by :func:`fuse_confidence_sweep`'s argument.

    Returns:
        ``(fused, swept)``: what :func:`fuse_scene` and :func:`fuse_confidence_sweep`
        return (the same points in the same order, the same per-view counts).

    Raises:
        MissingFileError: as :func:`fuse_scene`, every map either needs included.
    """
    fused, swept = _swept(test_root, scan, predictions_root, config, drops, with_main=True)
    assert fused is not None
    return _written(fused, scan, predictions_root, ply_path, write), swept


def _swept(
    test_root: str | os.PathLike, scan: str, predictions_root: str | os.PathLike, config: FusionConfig, drops, *, with_main: bool
) -> tuple[dict[str, Any] | None, dict[float, dict[str, Any]]]:
    """The clouds of :func:`fuse_confidence_sweep` and, ``with_main``, ``config``'s
    (:func:`_fuse`'s dict), subsets of one fusion without the confidence test."""
    configs = {float(drop): sweep_config(config, float(drop)) for drop in drops}  # each drop checked first
    strictest = sweep_config(config, max(configs, default=0.0))
    # The configs differ in their confidence test only: the reader looks for every map
    # one of them needs, so that a missing one fails before any view is fused.
    needs_main_confidence = with_main and config.needs_confidence and not strictest.needs_confidence
    pair_path = TestLayout(test_root).pair_file(scan)
    pairs = read_pairs(pair_path)
    views = _needed_views(pairs, config.num_sources)
    reader = _SceneReader(test_root, scan, predictions_root, config if needs_main_confidence else strictest, pair_path, views)
    tests: dict[int, dict[float, np.ndarray]] = {}  # view -> drop -> its confidence test's (h, w) mask
    main_tests: dict[int, np.ndarray] = {}  # view -> config's photometric test (the texture test included)

    def reference(view_id: int) -> _StreamedView:  # each view read once, for the fusion and the tests
        view = reader.reference(view_id)
        valid = _valid_pixels(view, strictest)
        tests[view_id] = {drop: _photometric_mask(view, swept, valid) for drop, swept in configs.items()}
        if with_main:
            main_tests[view_id] = _photometric_pixels(view, config, valid)
        return view

    loose = _fuse(pairs, reference, reader.source, sweep_config(config, 0.0), f"{scan} (no confidence test)" if with_main else scan)
    at_view = {ref: np.flatnonzero(loose["views"] == ref) for ref in tests}
    pixels = {ref: (loose["pixels"][at, 1], loose["pixels"][at, 0]) for ref, at in at_view.items()}  # (v, u) of its points

    def subset(masks: dict[int, np.ndarray]) -> np.ndarray:
        keep = np.zeros(loose["num_points"], dtype=bool)
        for ref, mask in masks.items():
            keep[at_view[ref]] = mask[pixels[ref]]
        return keep

    keys = ("points", "colors", "views", "pixels")
    swept = {}
    for drop in configs:
        keep = subset({ref: masks[drop] for ref, masks in tests.items()})
        swept[drop] = {**{key: loose[key][keep] for key in keys}, "num_points": int(keep.sum())}
    if not with_main:
        return None, swept
    keep = subset(main_tests)
    stats = {}
    for ref, loose_stats in loose["stats_per_view"].items():
        kept = int(keep[at_view[ref]].sum())
        stats[ref] = {**loose_stats, "photometric": int(main_tests[ref].sum()), "kept": kept}
        _log_view(scan, ref, stats[ref], len(pairs[ref][: config.num_sources]))
    fused = {key: loose[key][keep] for key in keys}
    fused.update(kept_per_view={ref: s["kept"] for ref, s in stats.items()}, stats_per_view=stats, num_points=int(keep.sum()))
    if loose["num_points"] and not fused["num_points"]:  # else _fuse has said so
        log.warning("fusion %s kept no points: check confidence_threshold and min_consistent_views", scan)
    return fused, swept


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
        ``points (N, 3)`` float32 world coordinates, ``colors (N, 3)`` uint8 (what the
        PLY stores), ``views (N,)`` int32 and ``pixels (N, 2)`` int32 ``(u, v)`` (which
        depth pixel each point came from), ``kept_per_view`` ``{view: count}``,
        ``stats_per_view`` ``{view: {valid, photometric, geometric, kept}}`` pixel
        counts, ``num_points``.
    """
    missing = sorted(_needed_views(pairs, config.num_sources) - set(views))
    if missing:
        raise UMVSError(f"fusion of {name}: pair.txt lists views {missing} that have no depth prediction")
    return _fuse(pairs, views.__getitem__, views.__getitem__, config, name)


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
        image or lands on no source depth). Computed in float32.
    """
    fields: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    for item in range(depth_ref.shape[0]):
        trip = _round_trip(
            _clean_depth(depth_ref[item]),
            _as_numpy(K_ref[item]),
            _clean_depth(depth_src[item]),
            _as_numpy(K_src[item]),
            _as_numpy(ref_to_src[item]),
        )
        for key, value in (
            ("depth_reprojected", trip.depth_back),
            ("reproj_error", trip.reproj_error),
            ("rel_depth_diff", trip.rel_depth_diff),
        ):
            fields[key].append(np.where(trip.possible, value, np.float32(np.inf)))
    dtype = depth_ref.dtype if depth_ref.is_floating_point() else torch.float32
    out = {key: torch.from_numpy(np.stack(values)).to(device=depth_ref.device, dtype=dtype) for key, values in fields.items()}
    out["consistent"] = (out["reproj_error"] < max_reproj_error_px) & (out["rel_depth_diff"] < max_rel_depth_diff)
    return out


# --------------------------------------------------------------------------- the round trip


@dataclasses.dataclass
class _RoundTrip:
    """One source's verdict on every reference pixel, ``(h, w)`` float32 maps:
    ``possible`` (bool), ``depth_back`` (``d'``), ``reproj_error`` (pixels),
    ``rel_depth_diff``; the last three mean nothing where ``possible`` is False."""

    possible: np.ndarray
    depth_back: np.ndarray
    reproj_error: np.ndarray
    rel_depth_diff: np.ndarray

    def consistent(self, max_reproj_error_px: float, max_rel_depth_diff: float) -> np.ndarray:
        return self.possible & (self.reproj_error < max_reproj_error_px) & (self.rel_depth_diff < max_rel_depth_diff)


def _round_trip(depth_ref: np.ndarray, K_ref: np.ndarray, depth_src: np.ndarray, K_src: np.ndarray, ref_to_src: np.ndarray) -> _RoundTrip:
    """The ref -> src -> ref round trip of ``depth_ref (h, w)`` against ``depth_src
    (hs, ws)`` (float32, 0 = none) in closed form (see the module docstring).

    ``K_ref``, ``K_src``: ``(3, 3)`` at their depth maps' resolutions; ``ref_to_src (4, 4)``.
    """
    height, width = depth_ref.shape
    height_src, width_src = depth_src.shape
    rotation, translation = ref_to_src[:3, :3], ref_to_src[:3, 3]
    # Eq. 1 per pixel: homogeneous source pixel = z * (M p~) + m
    pixel_to_src = K_src @ rotation @ np.linalg.inv(K_ref)
    offset = K_src @ translation
    center = -rotation.T @ translation  # the source camera's centre, reference camera frame
    center_px = K_ref @ center  # K c
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    z = depth_ref
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        projected = [z * _plane(pixel_to_src[row], u, v) + np.float32(offset[row]) for row in range(3)]
        z_src = projected[2]
        in_front = z_src > MIN_DEPTH
        inverse_z_src = np.float32(1.0) / z_src
        u_src = projected[0] * inverse_z_src
        v_src = projected[1] * inverse_z_src
        tol = _EDGE_TOLERANCE_PX
        inside = (np.abs(u_src - np.float32((width_src - 1) / 2)) <= (width_src - 1) / 2 + tol) & (
            np.abs(v_src - np.float32((height_src - 1) / 2)) <= (height_src - 1) / 2 + tol
        )
        possible = (z > 0) & in_front & inside
        # cv2.remap: bilinear with pixel centres at integers, 0 outside the map
        map_x = np.where(possible, u_src, np.float32(-2.0))
        map_y = np.where(possible, v_src, np.float32(-2.0))
        depth_sampled = cv2.remap(depth_src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        ratio = depth_sampled * inverse_z_src  # a
        shrink = np.float32(1.0) - ratio  # 1 - a
        to_center = np.float32(center[2]) - z  # c_z - D_r
        depth_back = z + shrink * to_center
        possible &= (depth_sampled > 0) & (depth_back > MIN_DEPTH)
        offset_x = (center_px[0] - u * center[2]).astype(np.float32)  # (K c - c_z p~), per column / row
        offset_y = (center_px[1] - v * center[2]).astype(np.float32)
        lever = np.sqrt(offset_x[None, :] ** 2 + offset_y[:, None] ** 2)
        reproj_error = np.abs(shrink) * lever / depth_back
        rel_depth_diff = np.abs(shrink * to_center) / z
    return _RoundTrip(possible, depth_back, reproj_error, rel_depth_diff)


def _plane(row: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``row · (u, v, 1)`` for every pixel: ``(h, w)`` float32 from ``u (w,)``, ``v (h,)``."""
    return (row[0] * u).astype(np.float32)[None, :] + (row[1] * v + row[2]).astype(np.float32)[:, None]


# --------------------------------------------------------------------------- helpers


def _fuse(pairs: ViewPairs, reference, source, config: FusionConfig, name: str) -> dict[str, Any]:
    """Fuse every reference view of ``pairs``: ``reference(view)`` gives a
    :class:`FusionView`, ``source(view)`` anything with ``world_to_cam``, ``K`` and
    ``depth``. See :func:`fuse_views` for the result."""
    points, colors, view_ids, pixels, stats = [], [], [], [], {}
    for ref in track(sorted(pairs), f"fusion {name}", "view", enabled=config.progress):
        sources = [src for src, _ in pairs[ref][: config.num_sources]]
        view = reference(ref)
        kept, depth, view_stats = _filter_view(view, [source(s) for s in sources], config)
        v, u = np.nonzero(kept)
        points.append(_lift(view, u, v, depth[v, u]).astype(np.float32))
        colors.append(view.colors_at(u, v))
        view_ids.append(np.full(len(u), ref, dtype=np.int32))
        pixels.append(np.stack([u, v], axis=1).astype(np.int32))
        stats[ref] = view_stats
        _log_view(name, ref, view_stats, len(sources))
        del view, kept, depth
    all_points = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    del points
    if len(all_points) == 0:
        log.warning("fusion %s kept no points: check confidence_threshold and min_consistent_views", name)
    return {
        "points": all_points,
        "colors": np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8),
        "views": np.concatenate(view_ids) if view_ids else np.zeros(0, np.int32),
        "pixels": np.concatenate(pixels) if pixels else np.zeros((0, 2), np.int32),
        "kept_per_view": {ref: s["kept"] for ref, s in stats.items()},
        "stats_per_view": stats,
        "num_points": len(all_points),
    }


def _log_view(name: str, ref: int, stats: dict, num_sources: int) -> None:
    log.info(
        "fusion %s view %d: %d of %d pixels kept (photometric %d, geometric %d, %d sources)",
        name,
        ref,
        stats["kept"],
        stats["valid"],
        stats["photometric"],
        stats["geometric"],
        num_sources,
    )


def _filter_view(ref: FusionView | _StreamedView, sources: list, config: FusionConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Kept mask ``(h, w)``, averaged depth ``(h, w)`` and pixel counts of one reference view."""
    depth_sum = ref.depth.copy()
    count = np.zeros(ref.depth.shape, dtype=np.int32)
    ref_cam_to_world = np.linalg.inv(ref.world_to_cam)
    for src in sources:
        trip = _round_trip(ref.depth, ref.K, src.depth, src.K, src.world_to_cam @ ref_cam_to_world)
        consistent = trip.consistent(config.max_reproj_error_px, config.max_rel_depth_diff)
        np.add(depth_sum, trip.depth_back, out=depth_sum, where=consistent)
        count += consistent
    valid = _valid_pixels(ref, config)
    photometric = _photometric_pixels(ref, config, valid)
    geometric = valid & (count >= config.min_consistent_views)
    kept = photometric & geometric
    averaged = depth_sum / (count + 1).astype(np.float32)  # mean of the reference and consistent sources
    stats = {"valid": int(valid.sum()), "photometric": int(photometric.sum()), "geometric": int(geometric.sum()), "kept": int(kept.sum())}
    return kept, averaged, stats


def _valid_pixels(view: FusionView | _StreamedView, config: FusionConfig) -> np.ndarray:
    """The view's pixels with depth (inside its object mask with ``use_object_masks``):
    what ``max_confidence_drop``'s share is of."""
    return (view.depth > 0) & _object_mask(view, config)


def _photometric_pixels(view: FusionView | _StreamedView, config: FusionConfig, valid: np.ndarray) -> np.ndarray:
    """The ``valid`` pixels that pass the confidence and certainty tests, then the
    texture test (after the confidence cap, whose share is of every valid pixel)."""
    photometric = valid & _photometric_mask(view, config, valid)
    if config.min_texture > 0:
        photometric &= view.contrast() > config.min_texture
    return photometric


def _photometric_mask(view: FusionView | _StreamedView, config: FusionConfig, valid: np.ndarray) -> np.ndarray:
    """Pixels passing the confidence and certainty tests; ``max_confidence_drop``'s
    quantile is taken over the view's ``valid`` pixels."""
    mask = np.ones(view.depth.shape, dtype=bool)
    if config.needs_confidence:
        if view.confidence is None:
            raise UMVSError("fusion: confidence_threshold > 0 needs confidence maps (set it to 0 to fuse without)")
        confidence = np.nan_to_num(view.confidence, nan=0.0)
        mask &= confidence > _confidence_threshold(confidence, valid, config)
    if config.needs_uncertainty:
        if view.uncertainty is None:
            raise UMVSError("fusion: min_certainty > 0 needs uncertainty maps (set it to 0 to fuse without)")
        mask &= np.exp(-np.nan_to_num(view.uncertainty, nan=np.inf)) > config.min_certainty  # Eq. 12's exp(-U) > xi
    return mask


def _confidence_threshold(confidence: np.ndarray, valid: np.ndarray, config: FusionConfig) -> float:
    """A view's confidence threshold: ``confidence_threshold``, lowered to the
    ``max_confidence_drop`` quantile of the view's ``confidence`` on its ``valid``
    pixels where that is lower (the pixels are gathered only when there is a cap)."""
    if config.max_confidence_drop >= 1.0:
        return config.confidence_threshold
    confidences = confidence[valid]
    if confidences.size == 0:
        return config.confidence_threshold
    # "lower" gives an existing confidence, so that ``>`` drops at most that share
    return min(config.confidence_threshold, float(np.quantile(confidences, config.max_confidence_drop, method="lower")))


def _object_mask(view: FusionView | _StreamedView, config: FusionConfig) -> np.ndarray:
    if not config.use_object_masks:
        return np.ones(view.depth.shape, dtype=bool)
    if view.mask is None:
        raise UMVSError("fusion: use_object_masks needs an object mask of every view (set it to false to fuse without)")
    return view.mask


class _SceneReader:
    """One scan's views from disk, for :func:`_fuse`: a reference view whole, a source
    view's depth map from a cache of :data:`_SOURCE_CACHE_VIEWS`.

    Every file a view needs is looked for, and every cam file read, when the reader is
    made, so a missing file fails before any view is fused.
    """

    def __init__(self, test_root, scan: str, predictions_root, config: FusionConfig, pair_path: Path, views: set[int]):
        self.layout = TestLayout(test_root)
        self.predictions = PredictionLayout(predictions_root)
        self.predictions_root = predictions_root
        self.scan, self.config, self.pair_path = scan, config, pair_path
        self.cameras = {view: read_cam(self.layout.cam(scan, view)) for view in sorted(views)}
        self.images = {view: self.layout.image(scan, view) for view in sorted(views)}
        for view in sorted(views):
            self._check_files(view)
        self.cache: collections.OrderedDict[int, _DepthView] = collections.OrderedDict()

    def reference(self, view: int) -> _StreamedView:
        prediction = read_depth_prediction(
            self.predictions_root,
            self.scan,
            view,
            require_confidence=self.config.needs_confidence,
            require_uncertainty=self.config.needs_uncertainty,
            referenced_by=self.pair_path,
        )
        image = load_image(self.images[view], cv2.IMREAD_COLOR)
        depth = _clean_depth(prediction.depth)
        camera = self.cameras[view]
        K = _scaled_K(camera, *_depth_scale(depth.shape, image.shape[:2]))
        self._remember(view, _DepthView(camera.world_to_cam, K, depth))
        mask = self._mask(view, image.shape[:2], depth.shape) if self.config.use_object_masks else None
        return _StreamedView(camera.world_to_cam, K, depth, image, prediction.confidence, prediction.uncertainty, mask)

    def _mask(self, view: int, image_shape: tuple[int, ...], depth_shape: tuple[int, ...]) -> np.ndarray:
        """The object mask at the depth map's pixels: nearest image pixel ``(u / s_x, v / s_y)``."""
        full = read_object_mask(self.layout.object_mask(self.scan, view), (image_shape[0], image_shape[1]))
        scale_x, scale_y = _depth_scale(depth_shape, image_shape, warn=False)
        rows = np.clip(np.floor(np.arange(depth_shape[0]) / scale_y + 0.5), 0, image_shape[0] - 1).astype(np.intp)
        cols = np.clip(np.floor(np.arange(depth_shape[1]) / scale_x + 0.5), 0, image_shape[1] - 1).astype(np.intp)
        return full[np.ix_(rows, cols)]

    def source(self, view: int) -> _DepthView:
        if view in self.cache:
            self.cache.move_to_end(view)
            return self.cache[view]
        depth = _clean_depth(read_pfm(self.predictions.depth(self.scan, view)))
        height, width = header_size(self.images[view])
        camera = self.cameras[view]
        return self._remember(
            view, _DepthView(camera.world_to_cam, _scaled_K(camera, depth.shape[1] / width, depth.shape[0] / height), depth)
        )

    def _remember(self, view: int, depth_view: _DepthView) -> _DepthView:
        self.cache[view] = depth_view
        self.cache.move_to_end(view)
        while len(self.cache) > _SOURCE_CACHE_VIEWS:
            self.cache.popitem(last=False)
        return depth_view

    def _check_files(self, view: int) -> None:
        why = f" ({self.pair_path} lists view {view})"
        required = [(self.predictions.depth(self.scan, view), "the predicted depth map"), (self.images[view], "the image")]
        if self.config.needs_confidence:
            required.append((self.predictions.confidence(self.scan, view), "the confidence map"))
        if self.config.needs_uncertainty:
            required.append((self.predictions.uncertainty(self.scan, view), "the uncertainty map"))
        if self.config.use_object_masks:
            required.append((self.layout.object_mask(self.scan, view), "the object mask (use_object_masks)"))
        for path, what in required:
            if not path.is_file():
                raise MissingFileError(path, f"{what} of view {view} of {self.scan}{why}")


def _needed_views(pairs: ViewPairs, num_sources: int) -> set[int]:
    return set(pairs) | {src for ref in pairs for src, _ in pairs[ref][:num_sources]}


def _lift(view: FusionView, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` of depth pixels ``(u, v)`` with ``depth``."""
    rays = np.linalg.inv(view.K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    camera_points = rays * depth[None]
    cam_to_world = np.linalg.inv(view.world_to_cam)
    return (cam_to_world[:3, :3] @ camera_points + cam_to_world[:3, 3:4]).T


def _scaled_K(camera: Camera, scale_x: float, scale_y: float) -> np.ndarray:
    return scale_intrinsics(torch.from_numpy(camera.K), scale_x, scale_y).numpy()


def _depth_scale(depth_shape: tuple[int, ...], image_shape: tuple[int, ...], warn: bool = True) -> tuple[float, float]:
    """``(s_x, s_y)``: depth map size over image size; warns where they differ (a crop?)."""
    (height, width), (image_height, image_width) = depth_shape[:2], image_shape[:2]
    scale_x, scale_y = width / image_width, height / image_height
    if warn and abs(scale_x - scale_y) > _ANISOTROPY_WARNING * scale_x:
        log.warning(
            "depth map %dx%d and image %dx%d have different x/y scales (%.4f, %.4f): "
            "fusion is right only if the depth map is a resize, not a crop, of the image",
            width,
            height,
            image_width,
            image_height,
            scale_x,
            scale_y,
        )
    return scale_x, scale_y


def _bilinear_uint8(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``image (H, W, C)`` uint8 sampled bilinearly at ``(x, y) (N,)`` (inside the image),
    rounded to uint8 ``(N, C)``."""
    height, width = image.shape[:2]
    x0 = np.clip(np.floor(x).astype(np.intp), 0, width - 1)
    y0 = np.clip(np.floor(y).astype(np.intp), 0, height - 1)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1.0 - wx) + image[y0, x1] * wx
    bottom = image[y1, x0] * (1.0 - wx) + image[y1, x1] * wx
    return np.clip(top * (1.0 - wy) + bottom * wy + 0.5, 0, 255).astype(np.uint8)


def _contrast(rgb: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """:func:`umvs.texture.local_contrast` of one ``(H, W, 3)`` RGB image in [0, 1] at ``shape``."""
    images = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)).permute(2, 0, 1)[None]
    return local_contrast(images, (int(shape[0]), int(shape[1])))[0].numpy()


def _to_uint8(colors: np.ndarray) -> np.ndarray:
    """Float colours in [0, 1] ``(N, 3)`` as the PLY's uint8 (rounded, as :func:`write_ply` does)."""
    return (np.clip(colors, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def _colors_at_depth_pixels(image: np.ndarray, height: int, width: int, scale_x: float, scale_y: float) -> np.ndarray:
    """The image ``(H, W, 3)`` sampled at ``(u / scale_x, v / scale_y)`` for every depth pixel: ``(h, w, 3)``."""
    if image.shape[:2] == (height, width):
        return image.astype(np.float32)
    grid = pixel_grid(height, width, dtype=torch.float64)[:2]
    positions = (grid / torch.tensor([[scale_x], [scale_y]], dtype=torch.float64)).reshape(1, 2, height, width)
    tensor = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)).astype(np.float64))[None]
    return sample(tensor, positions)[0].permute(1, 2, 0).numpy().astype(np.float32)


def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def _clean_depth(depth: Any) -> np.ndarray:
    array = as_map(depth, "depth").astype(np.float32)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(array) & (array > 0), array, 0.0).astype(np.float32)
