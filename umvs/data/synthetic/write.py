"""Writing a synthetic dataset: :func:`generate` renders every scan and writes the DTU
training, test and evaluation layouts plus ``synthetic.json``; :func:`summarize` prints
a summary."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from umvs.config import to_dict
from umvs.data.synthetic._arrays import sum_in_order
from umvs.data.synthetic.cameras import make_cameras, with_depth_range
from umvs.data.synthetic.presets import DEPTH_DOWNSCALE, SyntheticConfig
from umvs.data.synthetic.render import Renderer, covisibility_scores
from umvs.data.synthetic.scene import (
    EVAL_STREAM,
    Scene,
    ground_plane,
    make_scene,
    obs_mask_from_points,
    sample_surface_points,
    scene_albedo,
)
from umvs.errors import ConfigError, DatasetFormatError
from umvs.io.atomic import atomic_dir, atomic_path, atomic_write_text
from umvs.io.cams import write_cam
from umvs.io.dtu_eval import DTUEvalLayout, write_obs_mask, write_plane, write_stl
from umvs.io.images import write_image, write_mask
from umvs.io.layouts import DTUTrainLayout, TestLayout, scan_number
from umvs.io.pairs import write_pairs
from umvs.io.pfm import write_pfm
from umvs.io.view_selection import select_views
from umvs.progress import Progress


def generate(config: SyntheticConfig, out_dir: str | Path, *, progress: bool = False) -> dict[str, Any]:
    """Write the synthetic dataset of ``config`` to ``out_dir`` and return its summary.

    ``out_dir`` is built aside and renamed at the end; an existing ``out_dir`` is
    replaced only if it is empty or an earlier output (it holds ``synthetic.json``).
    Same config, same bytes (``synthetic.json``'s ``timing_s`` and the ``.mat`` headers'
    creation time aside).
    """
    out_dir = Path(out_dir)
    _check_output_dir(out_dir)
    started = time.perf_counter()
    with atomic_dir(out_dir) as root:
        layouts = _Layouts(DTUTrainLayout(root / "dtu_train"), TestLayout(root / "test"), DTUEvalLayout(root / "eval"))
        train_cams = make_cameras(config, *config.train_size)
        test_cams = make_cameras(config, *config.test_size)
        results = []
        with Progress(len(config.scans) * config.num_views, "synthetic views", "view", enabled=progress) as bar:
            for index in range(len(config.scans)):
                results.append(_generate_scan(config, index, train_cams, test_cams, layouts, bar))
        depth_range = _depth_range(config, results)
        _write_cameras(config, layouts, train_cams, test_cams, depth_range)
        _write_train_pairs(config, layouts, results)
        summary = _summary(config, results, depth_range, root, time.perf_counter() - started)
        atomic_write_text(root / "synthetic.json", json.dumps(summary, indent=2) + "\n")
    summary["root"] = str(out_dir)
    return summary


def summarize(summary: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`generate` summary (for the CLI)."""
    config = summary["config"]
    train, holdout = summary["scans"]["train"], summary["scans"]["holdout"]
    depth = summary["depth_range"]
    sizes = summary["sizes"]
    counts = ", ".join(f"{name} {count}" for name, count in summary["file_counts"].items())
    lines = [
        f"synthetic DTU-layout dataset at {summary.get('root', '?')} (seed {config['seed']})",
        f"  scans: {len(train)} for training ({_span(train)}), {len(holdout)} held out ({_span(holdout)})",
        f"  views: {summary['views']} on {len(config['elevations_deg'])} ring(s) at elevations "
        + ", ".join(f"{e:g}" for e in config["elevations_deg"])
        + f" deg, {config['camera_distance_mm']:g} mm from the centre",
        f"  lights: {', '.join(summary['lights'])} (test images: {summary['lights'][summary['test_light']]})",
        f"  sizes: train {_wh(sizes['train_image'])} (depth {_wh(sizes['train_depth'])}), test {_wh(sizes['test_image'])}",
        f"  depth range: {depth['min']:.1f} .. {depth['max']:.1f} mm, {depth['num_depths']} hypotheses every {depth['interval']:.3f} mm",
        f"  files: {counts}",
        f"  time: {summary['timing_s']['total']:.1f} s ({summary['timing_s']['per_scene']:.2f} s per scan)",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- per scan, per view


@dataclasses.dataclass(frozen=True)
class _Layouts:
    train: DTUTrainLayout
    test: TestLayout
    eval: DTUEvalLayout


@dataclasses.dataclass
class _ScanResult:
    scene: Scene
    is_train: bool
    scores: np.ndarray
    depth_low: float
    depth_high: float
    eval_points: int


def _generate_scan(config, index, train_cams, test_cams, layouts, bar) -> _ScanResult:
    scene = make_scene(config, index)
    renderer = Renderer(scene)
    is_train = index < config.num_scenes
    quarter_depths, low, high = [], math.inf, -math.inf
    for view in range(config.num_views):
        depths = _write_view(config, renderer, view, train_cams[view], test_cams[view], layouts, is_train)
        quarter_depths.append(depths[0][::DEPTH_DOWNSCALE, ::DEPTH_DOWNSCALE])
        for depth in depths:
            if depth.any():
                low, high = min(low, float(depth[depth > 0].min())), max(high, float(depth.max()))
        bar.update(1)
    quarter_cams = [c.scaled(1.0 / DEPTH_DOWNSCALE) for c in train_cams]
    scores = covisibility_scores(quarter_depths, quarter_cams, config.covisibility_rel_tol, config.covisibility_stride)
    write_pairs(layouts.test.pair_file(scene.name), select_views(scores, _num_sources(config)))
    eval_points = _write_eval(config, index, scene, renderer, train_cams, layouts.eval)
    return _ScanResult(scene, is_train, scores, low, high, eval_points)


def _write_view(config, renderer, view, train_cam, test_cam, layouts, is_train) -> tuple[np.ndarray, np.ndarray]:
    """Render and write one view of one scan; returns its train and test depth."""
    scan = renderer.scene.name
    width, height = config.train_size
    test_light = config.lights[config.test_light]
    if is_train:
        train, images = renderer.render(train_cam, width, height, config.lights, config.supersample)
        _write_train_view(layouts.train, scan, view, train.depth, images)
    else:
        train = renderer.trace(train_cam, width, height, shading=False)
    if config.test_size == config.train_size and is_train:
        test, test_image = train, images[config.test_light]
    else:
        test, (test_image,) = renderer.render(test_cam, *config.test_size, (test_light,), config.supersample)
    _write_test_image(layouts.test.image(scan, view, config.test_image_ext), test_image, config.jpeg_quality)
    write_pfm(layouts.test.gt_depth(scan, view), test.depth)
    write_mask(layouts.test.gt_mask(scan, view), test.depth > 0)
    return train.depth, test.depth


def _write_train_view(layout: DTUTrainLayout, scan: str, view: int, depth: np.ndarray, images: list[np.ndarray]) -> None:
    for light, image in enumerate(images):
        write_image(layout.image(scan, view, light), image)
    quarter = depth[::DEPTH_DOWNSCALE, ::DEPTH_DOWNSCALE]
    write_pfm(layout.depth(scan, view), quarter)
    write_mask(layout.mask(scan, view), quarter > 0)
    write_pfm(layout.depth_raw(scan, view), depth)
    write_mask(layout.mask_raw(scan, view), depth > 0)


def _write_test_image(path: Path, image: np.ndarray, quality: int) -> None:
    if path.suffix != ".jpg":
        write_image(path, image)
        return
    pixels = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise DatasetFormatError(path, "a JPEG that OpenCV can write")


def _write_eval(config, index, scene, renderer, cameras, layout: DTUEvalLayout) -> int:
    """stl points (the surface points some camera sees), ObsMask and Plane of one scan."""
    rng = np.random.default_rng([config.seed, index, EVAL_STREAM])
    points, object_id = sample_surface_points(scene, config.eval_point_spacing_mm, rng)
    seen = np.zeros(len(points), dtype=bool)
    for camera in cameras:
        seen |= renderer.visible(points, camera, *config.train_size)
    points, object_id = points[seen], object_id[seen]
    number = scan_number(scene.name)
    write_stl(layout.stl(number), points, scene_albedo(scene, points, object_id))
    write_obs_mask(layout.obs_mask(number), obs_mask_from_points(points, config.obs_mask_resolution_mm, config.obs_mask_dilation))
    write_plane(layout.plane(number), ground_plane(scene, config.plane_height_mm))
    return len(points)


# --------------------------------------------------------------------------- whole dataset: cameras, pairs, summary


def _depth_range(config: SyntheticConfig, results: list[_ScanResult]) -> tuple[float, float]:
    """Covers every visible depth of every view and scan, with ``depth_margin``."""
    low = min(r.depth_low for r in results)
    high = max(r.depth_high for r in results)
    if not math.isfinite(low):
        raise ConfigError("look_at_mm", "cameras that see part of the scene", "views that see nothing")
    return math.floor(low * (1 - config.depth_margin) * 10) / 10, math.ceil(high * (1 + config.depth_margin) * 10) / 10


def _write_cameras(config, layouts: _Layouts, train_cams, test_cams, depth_range) -> None:
    for view, camera in enumerate(train_cams):
        write_cam(layouts.train.cam(view), with_depth_range(camera.scaled(1.0 / DEPTH_DOWNSCALE), depth_range, config.num_depths))
    for scan in config.scans:
        for view, camera in enumerate(test_cams):
            write_cam(layouts.test.cam(scan, view), with_depth_range(camera, depth_range, config.num_depths))


def _write_train_pairs(config, layouts: _Layouts, results: list[_ScanResult]) -> None:
    scores = sum_in_order([r.scores for r in results if r.is_train])
    write_pairs(layouts.train.pair_file(), select_views(scores, _num_sources(config)))


def _summary(config, results, depth_range, root: Path, seconds: float) -> dict[str, Any]:
    low, high = depth_range
    width, height = config.train_size
    return {
        "generator": "umvs.data.synthetic",
        "config": to_dict(config),
        "scans": {"train": config.train_scans, "holdout": config.holdout_scans},
        "views": config.num_views,
        "lights": list(config.lights),
        "test_light": config.test_light,
        "sizes": {
            "train_image": [width, height],
            "train_depth": [width // DEPTH_DOWNSCALE, height // DEPTH_DOWNSCALE],
            "test_image": list(config.test_size),
        },
        "depth_range": {"min": low, "max": high, "num_depths": config.num_depths, "interval": (high - low) / (config.num_depths - 1)},
        "scenes": [
            {
                "name": r.scene.name,
                "split": "train" if r.is_train else "holdout",
                "visible_depth": [round(r.depth_low, 3), round(r.depth_high, 3)],
                "eval_points": r.eval_points,
                "objects": r.scene.describe(),
            }
            for r in results
        ],
        "file_counts": {name: sum(1 for p in (root / name).rglob("*") if p.is_file()) for name in ("dtu_train", "test", "eval")},
        "timing_s": {"total": round(seconds, 3), "per_scene": round(seconds / len(results), 3)},
    }


# --------------------------------------------------------------------------- helpers: config, output


def _num_sources(config: SyntheticConfig) -> int:
    return min(config.num_sources, config.num_views - 1)


def _check_output_dir(out_dir: Path) -> None:
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise DatasetFormatError(out_dir, "a folder to write the synthetic dataset into", found="a file")
    if any(out_dir.iterdir()) and not (out_dir / "synthetic.json").is_file():
        raise DatasetFormatError(
            out_dir, "an empty folder or an earlier synthetic output (with synthetic.json) to replace", found="other files"
        )


def _span(scans: list[str]) -> str:
    if not scans:
        return "none"
    return scans[0] if len(scans) == 1 else f"{scans[0]}..{scans[-1]}"


def _wh(size: list[int]) -> str:
    return f"{size[0]}x{size[1]}"
