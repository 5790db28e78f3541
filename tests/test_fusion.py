"""Depth filtering + fusion (umvs.eval.fusion) on a tiny hand-built scene with exact depth.

The scene: a textured ground square (z = 0, |x|, |y| <= 150) with a box on it, seen by
five cameras on an arc 500 units away. Depth is ray-cast analytically (ray-plane and
slab intersections), so the ground-truth depth maps, their back-projections (the
"stl" reference cloud, rendered at twice the resolution) and the colours (a texture of
the 3-D point) are exact.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch

from jobs.cli import main as cli_main
from umvs.config import from_dict, to_dict
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError, UMVSError
from umvs.eval.config import FusionConfig
from umvs.eval.fusion import (
    FusionView,
    fuse_confidence_sweep,
    fuse_scene,
    fuse_scene_and_sweep,
    fuse_views,
    geometric_consistency,
    sweep_config,
)
from umvs.eval.pointcloud import (
    DTUMetricConfig,
    cloud_to_cloud,
    evaluate_ply,
    nearest_distances,
)
from umvs.geometry import relative_transform
from umvs.io.cams import Camera, write_cam
from umvs.io.dtu_eval import (
    DTUEvalLayout,
    ObsMask,
    write_obs_mask,
    write_plane,
    write_stl,
)
from umvs.io.images import read_image, write_image
from umvs.io.layouts import TestLayout
from umvs.io.pairs import write_pairs
from umvs.io.pfm import read_pfm, write_pfm
from umvs.io.ply import read_ply, write_ply
from umvs.io.predictions import DepthPrediction, PredictionLayout, read_depth_predictions, write_depth_predictions
from umvs.texture import CONTRAST_WINDOW

WIDTH, HEIGHT = 128, 96
NUM_VIEWS = 5
SCAN = "scan7"
GROUND_HALF = 150.0
BOX_LOW, BOX_HIGH = np.array([-35.0, -25.0, 0.0]), np.array([35.0, 25.0, 50.0])
SCENE_SIZE = 2 * GROUND_HALF  # the scene's scale, for "a small fraction of it"
PIXEL_FOOTPRINT = 500.0 * np.tan(np.radians(22.0)) / (WIDTH / 2)  # units per pixel at the look-at distance


# --------------------------------------------------------------------------- the scene


def _look_at(eye, target):
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3], world_to_cam[:3, 3] = R, -R @ eye
    return world_to_cam


def _cameras(width=WIDTH, height=HEIGHT):
    focal = 0.5 * width / np.tan(np.radians(22.0))
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    cams = []
    for azimuth in np.radians(np.linspace(-50, 50, NUM_VIEWS) - 90):
        elevation = np.radians(40.0)
        eye = 500.0 * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        cams.append(Camera(_look_at(eye, np.array([0.0, 0.0, 15.0])), K, 300.0, 4.0, 64))
    return cams


def _render(camera, width, height):
    """Exact depth (z_cam, 0 = background) and texture colour of every pixel centre."""
    R, t = camera.world_to_cam[:3, :3], camera.world_to_cam[:3, 3]
    origin = -R.T @ t
    v, u = np.mgrid[0:height, 0:width]
    rays = (R.T @ np.linalg.solve(camera.K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))).T  # z_cam = 1
    hit = np.full(len(rays), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = -origin[2] / rays[:, 2]
        at = origin + t_ground[:, None] * rays
        on_ground = (t_ground > 0) & (np.abs(at[:, 0]) <= GROUND_HALF) & (np.abs(at[:, 1]) <= GROUND_HALF)
        hit = np.where(on_ground, t_ground, hit)
        t1, t2 = (BOX_LOW - origin) / rays, (BOX_HIGH - origin) / rays
        near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
        on_box = (near <= far) & (near > 0)
        hit = np.where(on_box & (near < hit), near, hit)
    depth = np.where(np.isfinite(hit), hit, 0.0)
    points = origin + np.where(np.isfinite(hit), hit, 0.0)[:, None] * rays
    colors = np.where(depth[:, None] > 0, _texture(points), 0.02)
    return depth.reshape(height, width).astype(np.float32), colors.reshape(height, width, 3).astype(np.float32)


def _texture(points):
    x, y, z = points.T
    return np.stack(
        [
            0.5 + 0.3 * np.sin(x / 6.0 + z / 9.0),
            0.5 + 0.3 * np.sin(y / 5.0 + 1.0 + z / 7.0),
            0.5 + 0.3 * np.sin((x + y) / 8.0 + 2.0),
        ],
        axis=1,
    )


def _backproject(depth, camera):
    v, u = np.nonzero(depth > 0)
    rays = np.linalg.solve(camera.K, np.stack([u, v, np.ones_like(u)]).astype(np.float64)) * depth[v, u]
    cam_to_world = np.linalg.inv(camera.world_to_cam)
    return (cam_to_world[:3, :3] @ rays + cam_to_world[:3, 3:4]).T


def _obs_mask(points, resolution=4.0):
    low = np.floor(points.min(0) / resolution) * resolution - 2 * resolution
    high = np.ceil(points.max(0) / resolution) * resolution + 2 * resolution
    mask = np.zeros(tuple(np.around((high - low) / resolution).astype(int) + 1), dtype=bool)
    index = np.around((points - low) / resolution).astype(int)
    for dx in (-1, 0, 1):  # grown by one voxel, like DTU's mask around its stl points
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                mask[index[:, 0] + dx, index[:, 1] + dy, index[:, 2] + dz] = True
    return ObsMask(mask, np.stack([low, high]), resolution)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The scene in the test layout, its GT depth as predictions, and DTU eval files."""
    root = tmp_path_factory.mktemp("fusion")
    layout = TestLayout(root / "test")
    cams = _cameras()
    depths, images = [], []
    for view, camera in enumerate(cams):
        depth, image = _render(camera, WIDTH, HEIGHT)
        write_image(layout.image(SCAN, view, ".png"), image)
        write_cam(layout.cam(SCAN, view), camera)
        depths.append(depth)
        images.append(read_image(layout.image(SCAN, view)))  # what fusion will read (8 bit)
    pairs = {
        ref: [(src, 1.0 / (1 + abs(src - ref))) for src in sorted(range(NUM_VIEWS), key=lambda s: abs(s - ref)) if src != ref]
        for ref in range(NUM_VIEWS)
    }
    write_pairs(layout.pair_file(SCAN), pairs)
    # reference cloud: GT depth of every view at twice the resolution, back-projected
    stl = np.concatenate([_backproject(_render(c.scaled(2.0), 2 * WIDTH, 2 * HEIGHT)[0], c.scaled(2.0)) for c in cams])
    eval_layout = DTUEvalLayout(root / "eval")
    write_stl(eval_layout.stl(7), stl)
    write_obs_mask(eval_layout.obs_mask(7), _obs_mask(stl))
    write_plane(eval_layout.plane(7), np.array([0.0, 0.0, 1.0, -1.0]))  # above z = 1: the box, not the ground
    return {
        "root": root,
        "layout": layout,
        "cams": cams,
        "depths": depths,
        "images": images,
        "pairs": pairs,
        "stl": stl,
        "eval": root / "eval",
    }


def _write_gt_predictions(out, scene, scale=1, confidence=1.0):
    for view, depth in enumerate(scene["depths"]):
        low = depth[::scale, ::scale]
        write_depth_predictions(out, SCAN, view, low, np.full_like(low, confidence))
    return out


# --------------------------------------------------------------------------- fusing ground truth


def test_fusing_gt_depth_reproduces_the_gt_cloud(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene)
    result = fuse_scene(scene["root"] / "test", SCAN, out)
    assert result["ply_path"] == out / "mvsnet007_l3.ply" and result["ply_path"].is_file()
    metrics = evaluate_ply(result["ply_path"], SCAN, scene["eval"])
    print(f"GT fusion full res: {metrics}")
    # DTU accuracy / completeness below 0.1 % / 1 % of the 300-unit scene; a pixel
    # spans about 3.2 units on the box, so completeness is about half a pixel
    assert metrics["accuracy"] < 0.001 * SCENE_SIZE
    assert metrics["completeness"] < 0.01 * SCENE_SIZE
    box_stl = scene["stl"][scene["stl"][:, 2] > 1.0]
    near = nearest_distances(box_stl, result["points"]) < PIXEL_FOOTPRINT
    print(f"box stl points within a pixel footprint of the fused cloud: {near.mean():.3f}")
    assert near.mean() > 0.8  # the rest: box sides that fewer than 4 views see (k = 3 sources + the reference)
    assert metrics["num_points_in_mask"] > 0.9 * metrics["num_points_downsampled"]
    # every view contributes most of its pixels
    for view, kept in result["kept_per_view"].items():
        assert kept > 0.6 * (scene["depths"][view] > 0).sum()


def test_quarter_resolution_depth_scales_K_and_samples_colours(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=4)
    result = fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(confidence_threshold=0.5))
    # points lie on the surface: distance to the dense reference cloud stays small
    accuracy = cloud_to_cloud(result["points"], scene["stl"])
    print(f"GT fusion at 1/4 resolution: accuracy {accuracy:.4f}, {result['num_points']} points")
    assert accuracy < 0.003 * SCENE_SIZE
    # the colour of depth pixel (u, v) is the image at (4u, 4v), as the PLY's uint8
    u, v = result["pixels"][:, 0], result["pixels"][:, 1]
    images = np.stack(scene["images"])
    assert result["colors"].dtype == np.uint8
    np.testing.assert_array_equal(result["colors"], (images[result["views"], 4 * v, 4 * u] * 255 + 0.5).astype(np.uint8))
    # and the PLY holds the same points and colours, as xyz float32 + rgb uint8
    xyz, rgb = read_ply(result["ply_path"])
    np.testing.assert_allclose(xyz, result["points"], atol=1e-4)
    np.testing.assert_array_equal(rgb, result["colors"])
    header = result["ply_path"].read_bytes()[:400]
    assert b"binary_little_endian" in header and b"property float x" in header and b"property uchar red" in header
    cloud = o3d.io.read_point_cloud(str(result["ply_path"]))  # what open3d-based DTU tools read
    np.testing.assert_array_equal(np.asarray(cloud.points), xyz.astype(np.float64))
    np.testing.assert_allclose(np.asarray(cloud.colors), rgb / 255.0, atol=1e-12)
    assert not [p for p in result["ply_path"].parent.iterdir() if ".tmp" in p.name]


def test_in_memory_fusion_matches_disk_fusion(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    disk = fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    assert disk["ply_path"] is None and not any(out.glob("*.ply"))
    views = {
        v: FusionView.from_image(c, scene["images"][v], DepthPrediction(d[::2, ::2], np.ones_like(d[::2, ::2])))
        for v, (c, d) in enumerate(zip(scene["cams"], scene["depths"]))
    }
    memory = fuse_views(views, scene["pairs"])
    np.testing.assert_array_equal(memory["points"], disk["points"])
    assert memory["kept_per_view"] == disk["kept_per_view"]


# --------------------------------------------------------------------------- the consistency check


def _pair_tensors(scene, ref, src):
    def as_t(a):
        return torch.from_numpy(np.asarray(a, dtype=np.float64))[None]

    cam_r, cam_s = scene["cams"][ref], scene["cams"][src]
    return (
        as_t(scene["depths"][ref]),
        as_t(cam_r.K),
        as_t(scene["depths"][src]),
        as_t(cam_s.K),
        relative_transform(as_t(cam_r.world_to_cam), as_t(cam_s.world_to_cam)),
    )


def test_round_trip_of_exact_depth_is_exact_where_covisible(scene):
    depth_ref, K_ref, depth_src, K_src, ref_to_src = _pair_tensors(scene, 2, 3)
    check = geometric_consistency(depth_ref, K_ref, depth_src, K_src, ref_to_src)
    consistent = check["consistent"][0]
    assert consistent[depth_ref[0] > 0].float().mean() > 0.8
    # interior pixels of smooth surfaces come back to themselves to a small fraction of a pixel
    assert torch.quantile(check["reproj_error"][0][consistent], 0.9) < 0.05
    assert torch.quantile(check["rel_depth_diff"][0][consistent], 0.9) < 1e-3
    # the mask is exactly the two thresholds
    strict = geometric_consistency(depth_ref, K_ref, depth_src, K_src, ref_to_src, 0.01, 1e-4)["consistent"][0]
    expected = (check["reproj_error"][0] < 0.01) & (check["rel_depth_diff"][0] < 1e-4)
    assert torch.equal(strict, expected) and strict.sum() < consistent.sum()
    # no reference depth -> never consistent, error inf
    assert not consistent[depth_ref[0] == 0].any()
    assert torch.isinf(check["reproj_error"][0][depth_ref[0] == 0]).all()


def test_closed_form_round_trip_equals_the_explicit_one(scene):
    """d' and |p' - p| against the round trip written out: lift, project, sample, lift, project."""
    ref, src = 1, 3
    depth_ref, K_ref, depth_src, K_src, ref_to_src = _pair_tensors(scene, ref, src)
    noisy = depth_src * (1 + 0.003 * torch.sin(torch.arange(depth_src.numel(), dtype=torch.float64)).reshape(depth_src.shape))
    check = geometric_consistency(depth_ref, K_ref, noisy, K_src, ref_to_src)
    K_r, K_s, T = K_ref[0].numpy(), K_src[0].numpy(), ref_to_src[0].numpy()
    v, u = np.nonzero(np.isfinite(check["reproj_error"][0].numpy()))
    z = depth_ref[0].numpy()[v, u]
    points = T[:3, :3] @ (np.linalg.inv(K_r) @ np.stack([u, v, np.ones_like(u)]) * z) + T[:3, 3:]
    pixels = (K_s @ points)[:2] / points[2]
    sampled = cv2.remap(noisy[0].numpy().astype(np.float32), *pixels[:, None].astype(np.float32), cv2.INTER_LINEAR)[0]
    lifted = np.linalg.inv(K_s) @ np.vstack([pixels, np.ones(len(u))]) * sampled
    back = np.linalg.inv(T)[:3, :3] @ lifted + np.linalg.inv(T)[:3, 3:]
    projected = (K_r @ back)[:2] / back[2]
    # within 1 % of the thresholds (0.01 relative, 1 px): float32, and cv2.remap's 1/32 px
    # sampling grid, which a position's last bits can move to the next step
    np.testing.assert_allclose(check["depth_reprojected"][0].numpy()[v, u], back[2], rtol=1e-4)
    error = np.hypot(projected[0] - u, projected[1] - v)
    np.testing.assert_allclose(check["reproj_error"][0].numpy()[v, u], error, atol=1e-2)


def test_streamed_fusion_does_not_depend_on_the_cache(scene, tmp_path, monkeypatch):
    from umvs.eval import fusion

    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    cached = fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    monkeypatch.setattr(fusion, "_SOURCE_CACHE_VIEWS", 1)  # every source view read again
    reread = fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    np.testing.assert_array_equal(cached["points"], reread["points"])
    np.testing.assert_array_equal(cached["colors"], reread["colors"])


def _twin_views(scale_src):
    """Two cameras with the same pose: the round trip keeps the pixel, so only the
    depth ratio decides."""
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    depth = np.full((24, 32), 400.0, dtype=np.float32) + np.arange(32, dtype=np.float32)
    colors = np.full((24, 32, 3), 0.5, np.float32)
    ref = FusionView(np.eye(4), K, depth, colors, np.ones_like(depth))
    src = FusionView(np.eye(4), K, depth * scale_src, colors, np.ones_like(depth))
    return {0: ref, 1: src}, {0: [(1, 1.0)], 1: [(0, 1.0)]}


def test_depth_is_averaged_over_consistent_views():
    views, pairs = _twin_views(1.004)  # relative difference 0.004 < 0.01: consistent
    result = fuse_views(views, pairs, FusionConfig(min_consistent_views=1))
    from_ref = result["views"] == 0
    z = result["points"][from_ref][:, 2]  # camera frame = world frame
    u = result["pixels"][from_ref][:, 0]
    np.testing.assert_allclose(z, (400.0 + u) * (1 + 1.004) / 2, rtol=1e-6)
    assert result["kept_per_view"] == {0: 24 * 32, 1: 24 * 32}


def test_relative_depth_threshold_rejects():
    views, pairs = _twin_views(1.02)
    assert fuse_views(views, pairs, FusionConfig(min_consistent_views=1))["num_points"] == 0
    loose = FusionConfig(min_consistent_views=1, max_rel_depth_diff=0.03)
    assert fuse_views(views, pairs, loose)["num_points"] == 2 * 24 * 32


def test_k_views_and_confidence_filter(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    half = [d[::2, ::2] for d in scene["depths"]]
    # view 0 is confident only on its left half
    confidence = np.ones_like(half[0])
    confidence[:, half[0].shape[1] // 2 :] = 0.5
    write_depth_predictions(out, SCAN, 0, half[0], confidence)
    strict = fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    assert not (strict["pixels"][strict["views"] == 0][:, 0] >= half[0].shape[1] // 2).any()
    off = fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(confidence_threshold=0.0), write=False)
    assert off["kept_per_view"][0] > strict["kept_per_view"][0]
    assert off["kept_per_view"][1] == strict["kept_per_view"][1]
    # more consistent views than there are sources: nothing survives
    none = fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(min_consistent_views=NUM_VIEWS), write=False)
    assert none["num_points"] == 0
    # fewer required views keep more
    one = fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(min_consistent_views=1), write=False)
    assert one["num_points"] > strict["num_points"]


def test_wrong_depth_in_one_view_is_filtered(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    wrong = scene["depths"][2][::2, ::2].copy()
    rows = slice(0, wrong.shape[0] // 2)
    wrong[rows] *= 1.05  # top half of view 2 is 5 % too far
    write_depth_predictions(out, SCAN, 2, wrong, np.ones_like(wrong))
    result = fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    from_2 = result["pixels"][result["views"] == 2]
    assert not (from_2[:, 1] < wrong.shape[0] // 2).any()  # the wrong half is gone
    assert len(from_2) > 0.3 * (wrong > 0).sum()  # the right half stays
    assert cloud_to_cloud(result["points"], scene["stl"]) < 0.003 * SCENE_SIZE


def test_uncertainty_filter(scene, tmp_path):
    out = tmp_path / "pred"
    for view, depth in enumerate(scene["depths"]):
        low = depth[::2, ::2]
        uncertainty = np.zeros_like(low)
        uncertainty[: low.shape[0] // 2] = 5.0  # exp(-5) < 0.3: top half uncertain
        write_depth_predictions(out, SCAN, view, low, np.ones_like(low), uncertainty)
    config = FusionConfig(min_certainty=0.3)
    result = fuse_scene(scene["root"] / "test", SCAN, out, config, write=False)
    assert result["num_points"] > 0
    assert not (result["pixels"][:, 1] < HEIGHT // 4).any()
    assert read_depth_predictions(out, SCAN, [1], require_uncertainty=True)[1].uncertainty.max() == 5.0


def test_max_confidence_drop_lowers_the_threshold_only_where_it_would_drop_more(scene, tmp_path):
    """A model confident nowhere (every confidence under the threshold, as a
    self-supervised model's on real photographs) keeps its most confident share; one
    whose confidence clears the threshold is fused as without the cap."""
    low, high = tmp_path / "low", tmp_path / "high"
    for view, depth in enumerate(scene["depths"]):
        small = depth[::2, ::2]
        ramp = np.linspace(0.1, 0.2, small.shape[0], dtype=np.float32)[:, None] * np.ones_like(small)  # rows: less to more confident
        write_depth_predictions(low, SCAN, view, small, ramp)
        write_depth_predictions(high, SCAN, view, small, ramp + 0.7)
    capped = FusionConfig(confidence_threshold=0.3, max_confidence_drop=0.6)
    assert fuse_scene(scene["root"] / "test", SCAN, low, FusionConfig(confidence_threshold=0.3), write=False)["num_points"] == 0
    result = fuse_scene(scene["root"] / "test", SCAN, low, capped, write=False)
    for view, stats in result["stats_per_view"].items():
        assert 0.3 * stats["valid"] <= stats["photometric"] <= 0.4 * stats["valid"], view  # at most 60 % dropped
    rows = result["pixels"][:, 1]
    assert rows.min() >= 0.55 * (HEIGHT // 2)  # the kept pixels are the most confident rows
    plain = fuse_scene(scene["root"] / "test", SCAN, high, FusionConfig(confidence_threshold=0.3), write=False)
    np.testing.assert_array_equal(fuse_scene(scene["root"] / "test", SCAN, high, capped, write=False)["points"], plain["points"])
    with pytest.raises(ConfigError, match="max_confidence_drop"):
        FusionConfig(max_confidence_drop=0.0)
    ply = tmp_path / "cli.ply"
    argv = ["fuse", "--data", str(scene["root"] / "test"), "--predictions", str(low), "--scan", SCAN, "--ply", str(ply)]
    assert cli_main([*argv, "--confidence", "0.3", "--min-views", "3", "--max-drop", "0.6"]) == 0  # umvs fuse
    assert len(read_ply(ply)[0]) == result["num_points"]


def test_a_confidence_sweep_gives_the_clouds_of_fusing_at_each_drop(scene, tmp_path):
    """One fusion without the confidence test, subset per drop, is fusion at each drop:
    the same points in the same order, each view's test dropping that share of its
    pixels with depth (the lowest confidences; a depth error in one view makes the
    geometric test matter)."""
    out = tmp_path / "pred"
    rng = np.random.default_rng(3)
    for view, depth in enumerate(scene["depths"]):
        small = depth[::2, ::2].copy()
        if view == 1:
            small[:, : small.shape[1] // 2] *= 1.05
        write_depth_predictions(out, SCAN, view, small, rng.uniform(0.05, 0.95, small.shape).astype(np.float32))
    base = FusionConfig(min_consistent_views=2, confidence_threshold=0.3, max_confidence_drop=0.6)
    drops = (0.0, 0.25, 0.6)
    swept = fuse_confidence_sweep(scene["root"] / "test", SCAN, out, base, drops)
    assert set(swept) == set(drops)
    for drop in drops:
        fused = fuse_scene(scene["root"] / "test", SCAN, out, sweep_config(base, drop), write=False)
        for key in ("points", "colors", "views", "pixels"):
            np.testing.assert_array_equal(swept[drop][key], fused[key], err_msg=f"{key} at drop {drop}")
        assert swept[drop]["num_points"] == fused["num_points"] > 0
        for view, stats in fused["stats_per_view"].items():
            assert stats["photometric"] == pytest.approx((1 - drop) * stats["valid"], abs=1), (drop, view)
    assert swept[0.0]["num_points"] > swept[0.25]["num_points"] > swept[0.6]["num_points"]
    assert sweep_config(base, 0.0).confidence_threshold == 0.0  # no test
    with pytest.raises(UMVSError, match=r"in \[0, 1\), got 1.0"):
        sweep_config(base, 1.0)
    with pytest.raises(UMVSError, match=r"got -0.1"):  # any drop of the list, before fusing
        fuse_confidence_sweep(scene["root"] / "test", SCAN, out, base, (0.5, -0.1))
    bare = tmp_path / "bare"
    for view, depth in enumerate(scene["depths"]):
        write_depth_predictions(bare, SCAN, view, depth[::2, ::2])
    with pytest.raises(MissingFileError, match="confidence/00000000.pfm"):
        fuse_confidence_sweep(scene["root"] / "test", SCAN, bare, base, drops)


@pytest.mark.parametrize(
    "base",
    [
        FusionConfig(min_consistent_views=2, confidence_threshold=0.3, max_confidence_drop=0.6, min_texture=0.12),
        FusionConfig(min_consistent_views=2, confidence_threshold=0.0),  # no confidence test but the sweep's
    ],
    ids=["capped-textured", "no-confidence-test"],
)
def test_one_pass_gives_the_main_cloud_and_the_sweep_as_two_fusions_do(scene, tmp_path, base):
    """The evaluation's one pass: the main cloud, its PLY and its per-view counts, and
    the sweep's clouds, equal to :func:`fuse_scene` and :func:`fuse_confidence_sweep`
    fusing on their own."""
    out = tmp_path / "pred"
    rng = np.random.default_rng(5)
    for view, depth in enumerate(scene["depths"]):
        small = depth[::2, ::2].copy()
        if view == 2:
            small[small.shape[0] // 2 :] *= 0.97
        write_depth_predictions(out, SCAN, view, small, rng.uniform(0.05, 0.95, small.shape).astype(np.float32))
    root, drops = scene["root"] / "test", (0.0, 0.5)
    fused, swept = fuse_scene_and_sweep(root, SCAN, out, base, drops, ply_path=tmp_path / "one.ply")
    alone = fuse_scene(root, SCAN, out, base, ply_path=tmp_path / "alone.ply")
    for key in ("points", "colors", "views", "pixels"):
        np.testing.assert_array_equal(fused[key], alone[key], err_msg=key)
    assert fused["num_points"] == alone["num_points"] > 0
    assert fused["stats_per_view"] == alone["stats_per_view"] and fused["kept_per_view"] == alone["kept_per_view"]
    assert (tmp_path / "one.ply").read_bytes() == (tmp_path / "alone.ply").read_bytes()
    reference = fuse_confidence_sweep(root, SCAN, out, base, drops)
    assert set(swept) == set(reference) == set(drops)
    for drop in drops:
        for key in ("points", "views", "pixels"):
            np.testing.assert_array_equal(swept[drop][key], reference[drop][key], err_msg=f"{key} at drop {drop}")
    assert swept[0.0]["num_points"] > swept[0.5]["num_points"]
    if base.min_texture:  # the texture test drops some of the points here
        assert fuse_scene(root, SCAN, out, dataclasses.replace(base, min_texture=0.0), write=False)["num_points"] > fused["num_points"]
    bare = tmp_path / "bare"  # no confidence maps: the main test needs them, the drop-0 sweep does not
    for view, depth in enumerate(scene["depths"]):
        write_depth_predictions(bare, SCAN, view, depth[::2, ::2])
    if base.needs_confidence:
        with pytest.raises(MissingFileError, match="confidence/00000000.pfm"):
            fuse_scene_and_sweep(root, SCAN, bare, base, (0.0,), write=False)
    else:
        assert fuse_scene_and_sweep(root, SCAN, bare, base, (0.0,), write=False)[0]["num_points"] > 0


def test_min_texture_drops_what_a_flat_image_cannot_measure(scene, tmp_path):
    """Exact depth on every pixel, but the top third of every image painted one grey:
    with ``min_texture`` nothing is fused there beyond the window's reach of the
    texture, on disk and in memory, and the textured pixels are fused as without it."""
    flat_rows = HEIGHT // 3
    layout = TestLayout(tmp_path / "test")
    images = []
    for view, camera in enumerate(scene["cams"]):
        image = scene["images"][view].copy()
        image[:flat_rows] = 0.1
        write_image(layout.image(SCAN, view, ".png"), image)
        write_cam(layout.cam(SCAN, view), camera)
        images.append(read_image(layout.image(SCAN, view)))
    write_pairs(layout.pair_file(SCAN), scene["pairs"])
    out = _write_gt_predictions(tmp_path / "pred", scene)
    gate = FusionConfig(min_texture=0.01)
    plain = fuse_scene(layout.root, SCAN, out, write=False)
    gated = fuse_scene(layout.root, SCAN, out, gate, write=False)
    reach = CONTRAST_WINDOW // 2
    assert (plain["pixels"][:, 1] < flat_rows - reach).sum() > 100  # without the test the flat rows are fused
    assert gated["pixels"][:, 1].min() >= flat_rows - reach
    below = {(v, u, r) for v, (u, r) in zip(plain["views"], plain["pixels"]) if r >= flat_rows + reach}
    kept = {(v, u, r) for v, (u, r) in zip(gated["views"], gated["pixels"])}
    assert len(below & kept) >= 0.95 * len(below) and kept <= {(v, u, r) for v, (u, r) in zip(plain["views"], plain["pixels"])}
    views = {
        v: FusionView.from_image(c, images[v], DepthPrediction(d, np.ones_like(d)))
        for v, (c, d) in enumerate(zip(scene["cams"], scene["depths"]))
    }
    assert fuse_views(views, scene["pairs"], gate)["kept_per_view"] == gated["kept_per_view"]
    with pytest.raises(ConfigError, match="min_texture"):
        FusionConfig(min_texture=1.0)
    ply = tmp_path / "cli.ply"
    assert (
        cli_main(
            ["fuse", "--data", str(layout.root), "--predictions", str(out), "--scan", SCAN, "--ply", str(ply), "--min-texture", "0.01"]
        )
        == 0
    )
    assert len(read_ply(ply)[0]) < plain["num_points"]


# --------------------------------------------------------------------------- files and errors


def test_prediction_round_trip_and_layout(tmp_path):
    depth = np.arange(12, dtype=np.float32).reshape(3, 4) + 500
    paths = write_depth_predictions(tmp_path, "scan3", 4, torch.from_numpy(depth), np.full((3, 4), 0.9))
    assert paths == {"depth": tmp_path / "scan3/depth_est/00000004.pfm", "confidence": tmp_path / "scan3/confidence/00000004.pfm"}
    back = read_depth_predictions(tmp_path, "scan3")
    assert list(back) == [4]
    np.testing.assert_array_equal(back[4].depth, depth)
    assert back[4].uncertainty is None and np.allclose(back[4].confidence, 0.9)
    assert PredictionLayout(tmp_path).point_cloud("office").name == "office.ply"
    assert PredictionLayout(tmp_path).views("scan3") == [4]


def test_missing_view_names_the_file_and_view(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    (out / SCAN / "depth_est" / "00000003.pfm").unlink()
    with pytest.raises(MissingFileError) as info:
        fuse_scene(scene["root"] / "test", SCAN, out)
    message = str(info.value)
    assert "00000003.pfm" in message and "view 3" in message and "pair.txt" in message
    assert not any(out.glob("*.ply"))


def test_missing_confidence_is_an_error_only_when_needed(scene, tmp_path):
    out = tmp_path / "pred"
    for view, depth in enumerate(scene["depths"]):
        write_depth_predictions(out, SCAN, view, depth[::2, ::2])
    with pytest.raises(MissingFileError, match="confidence/00000000.pfm"):
        fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    assert fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(confidence_threshold=0.0), write=False)["num_points"] > 0


def test_bad_prediction_files(scene, tmp_path):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=2)
    write_pfm(out / SCAN / "confidence" / "00000001.pfm", np.ones((5, 5), np.float32))
    with pytest.raises(DatasetFormatError, match="00000001.pfm"):
        fuse_scene(scene["root"] / "test", SCAN, out, write=False)
    with pytest.raises(MissingFileError, match="depth_est"):
        read_depth_predictions(tmp_path / "nothing", SCAN)
    views, _ = _twin_views(1.0)
    with pytest.raises(UMVSError, match=r"views \[2\]"):
        fuse_views(views, {0: [(2, 1.0)]})


def test_empty_fusion_writes_an_empty_cloud_that_evaluation_rejects(scene, tmp_path, caplog):
    out = _write_gt_predictions(tmp_path / "pred", scene, scale=4)
    with caplog.at_level(logging.WARNING):
        result = fuse_scene(scene["root"] / "test", SCAN, out, FusionConfig(min_consistent_views=NUM_VIEWS))
    assert result["num_points"] == 0 and "kept no points" in caplog.text
    assert read_ply(result["ply_path"])[0].shape == (0, 3)
    with pytest.raises(DatasetFormatError, match="mvsnet007_l3.ply"):
        evaluate_ply(result["ply_path"], SCAN, scene["eval"])


def test_fusion_config_is_strict():
    config = from_dict(FusionConfig, {"min_consistent_views": 2, "confidence_threshold": 0.3})
    assert to_dict(config)["min_consistent_views"] == 2
    with pytest.raises(ConfigError, match="min_consistent"):
        from_dict(FusionConfig, {"min_consistent": 2})
    with pytest.raises(ConfigError, match="confidence_threshold"):
        FusionConfig(confidence_threshold=1.5)


def test_fused_cloud_writer_output_reads_in_open3d(tmp_path):
    rng = np.random.default_rng(3)
    xyz = (rng.normal(size=(200, 3)) * 100).astype(np.float32)
    colors = rng.random((200, 3))  # floats in [0, 1], as fusion gives them
    path = write_ply(tmp_path / "mvsnet001_l3.ply", xyz, colors)
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(cloud.points), xyz.astype(np.float64))
    expected = (np.clip(colors, 0, 1) * 255 + 0.5).astype(np.uint8)
    np.testing.assert_allclose(np.asarray(cloud.colors), expected / 255.0, atol=1e-12)
    empty = write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    assert read_ply(empty)[0].shape == (0, 3)
    with pytest.raises(UMVSError):
        write_ply(tmp_path / "x.ply", np.zeros((3, 3)), np.zeros((2, 3)))


# --------------------------------------------------------------------------- the synthetic generator


def test_fusing_gt_of_a_synthetic_micro_scene(tmp_path):
    from umvs.data import synthetic

    summary = synthetic.generate(synthetic.micro, tmp_path / "micro")
    root = Path(summary["root"])
    layout = TestLayout(root / "test")
    scan = synthetic.micro.scans[0]
    for view in layout.views(scan):
        depth = read_pfm(layout.gt_depth(scan, view))
        write_depth_predictions(tmp_path / "pred", scan, view, depth)
    # micro has 5 views, so 4 sources: ask for 2 consistent ones (3 of 4 drops the edges)
    config = FusionConfig(confidence_threshold=0.0, min_consistent_views=2)
    result = fuse_scene(root / "test", scan, tmp_path / "pred", config)
    metrics = evaluate_ply(result["ply_path"], scan, root / "eval", DTUMetricConfig())
    scale = 2 * synthetic.micro.ground_half_size_mm
    print(f"synthetic micro {scan} GT fusion: {metrics}")
    # both are bounded by the stl's sampling (one point per 3x3 mm): ~1.5 mm
    assert metrics["accuracy"] < 0.01 * scale
    assert metrics["completeness"] < 0.015 * scale
