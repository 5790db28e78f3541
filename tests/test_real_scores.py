"""Scores of fused clouds without ground truth (umvs.eval.real_scores) on constructed
cases with known answers: a sphere seen by cameras whose masks are its exact
silhouettes, points off it, and a mask covered by a known fraction."""

from __future__ import annotations

import numpy as np
import pytest

from umvs.errors import DatasetFormatError, ShapeError
from umvs.eval.real_scores import (
    mask_coverage,
    read_scan_views,
    real_scores,
    share_inside_box,
    share_inside_ellipsoid,
    visual_hull_consistency,
)
from umvs.io.cams import Camera, write_cam
from umvs.io.images import write_image
from umvs.io.layouts import TestLayout as Layout  # aliased: pytest would try to collect Test*
from umvs.io.masks import write_object_mask

WIDTH, HEIGHT = 64, 48
CENTER = np.array([10.0, -5.0, 300.0])
RADIUS = 40.0
NUM_VIEWS = 6


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = np.stack([right, down, forward])
    world_to_cam[:3, 3] = -world_to_cam[:3, :3] @ eye
    return world_to_cam


def _ring():
    """``K (V, 3, 3)`` and ``world_to_cam (V, 4, 4)``: cameras on a ring 300 units from
    the sphere, looking at its centre."""
    K = np.array([[60.0, 0, (WIDTH - 1) / 2], [0, 60.0, (HEIGHT - 1) / 2], [0, 0, 1]])
    poses = []
    for azimuth in np.radians(np.arange(NUM_VIEWS) * 360.0 / NUM_VIEWS):
        eye = CENTER + 300.0 * np.array([np.cos(azimuth), np.sin(azimuth), 0.4])
        poses.append(_look_at(eye, CENTER))
    return np.repeat(K[None], NUM_VIEWS, axis=0), np.stack(poses)


def _silhouette(K: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """The sphere's exact mask: pixels whose ray passes within RADIUS of its centre."""
    u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    center = world_to_cam[:3, :3] @ CENTER + world_to_cam[:3, 3]
    along = rays @ center
    distance = np.linalg.norm(center - along[..., None] * rays, axis=-1)
    return distance <= RADIUS


def _sphere_points(count: int, radius: float = RADIUS, seed: int = 0) -> np.ndarray:
    directions = np.random.default_rng(seed).normal(size=(count, 3))
    return CENTER + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def ring():
    K, world_to_cam = _ring()
    masks = [_silhouette(k, w) for k, w in zip(K, world_to_cam)]
    return K, world_to_cam, masks


def test_points_on_the_object_are_hull_consistent(ring):
    K, world_to_cam, masks = ring
    inner = _sphere_points(500, radius=0.8 * RADIUS)  # well inside every silhouette, so no rounding at its rim
    result = visual_hull_consistency(inner, K, world_to_cam, masks, dilation_px=0)
    assert result["consistency"] == 1.0 and result["seen"] == 1.0
    assert result["mean_views"] == NUM_VIEWS and result["num_points"] == 500
    # on the surface: the rim's projections round to pixels up to 0.71 px outside the silhouette
    assert visual_hull_consistency(_sphere_points(500), K, world_to_cam, masks)["consistency"] == 1.0


def test_points_off_the_object_lower_hull_consistency_by_their_share(ring):
    K, world_to_cam, masks = ring
    on = _sphere_points(300)
    # a small ball 2 radii above it: in every view, outside the visual hull (whose top is 1.08 radii up)
    off = _sphere_points(100, radius=5.0, seed=1) + np.array([0.0, 0.0, 2.0 * RADIUS])
    result = visual_hull_consistency(np.concatenate([on, off]), K, world_to_cam, masks)
    assert result["seen"] == 1.0
    assert result["consistency"] == pytest.approx(300 / 400)


def test_a_point_outside_the_mask_in_one_view_only_is_inconsistent(ring):
    K, world_to_cam, masks = ring
    point = _sphere_points(1)
    masks = [m.copy() for m in masks]
    masks[2][:] = False  # view 2 says: no object anywhere
    assert visual_hull_consistency(point, K, world_to_cam, masks)["consistency"] == 0.0


def test_unseen_points_and_dilation(ring):
    K, world_to_cam, masks = ring
    behind_every_camera = np.array([[1e6, 1e6, 1e6]])
    result = visual_hull_consistency(behind_every_camera, K, world_to_cam, masks)
    assert result["consistency"] == 0.0 and result["seen"] == 0.0
    # one view, a 1-pixel mask, a point projecting 2 px from it: inside once dilated by 3
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[20, 30] = True
    camera = np.eye(4)
    pixel_x = 32.0
    point = np.array([[(pixel_x - K[0, 0, 2]) / K[0, 0, 0] * 100.0, (20 - K[0, 1, 2]) / K[0, 1, 1] * 100.0, 100.0]])
    assert visual_hull_consistency(point, K[:1], camera[None], [mask], dilation_px=0)["consistency"] == 0.0
    assert visual_hull_consistency(point, K[:1], camera[None], [mask], dilation_px=1)["consistency"] == 0.0
    assert visual_hull_consistency(point, K[:1], camera[None], [mask], dilation_px=3)["consistency"] == 1.0


def _pixel_points(K: np.ndarray, pixels: np.ndarray, depth: float = 100.0) -> np.ndarray:
    """World points (camera = world frame) that project onto ``pixels (N, 2)`` (u, v)."""
    homogeneous = np.hstack([pixels.astype(np.float64), np.ones((len(pixels), 1))])
    return depth * homogeneous @ np.linalg.inv(K).T


def test_mask_coverage_of_a_known_fraction():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[10:30, 20:40] = True  # 400 pixels
    rows, cols = np.nonzero(mask)
    left = cols < 30  # half of them
    points = _pixel_points(K, np.stack([cols[left], rows[left]], axis=1))
    points = np.concatenate([points, points])  # a pixel hit twice counts once
    empty = np.zeros_like(mask)
    result = mask_coverage(points, K[None].repeat(2, 0), np.eye(4)[None].repeat(2, 0), [mask, empty])
    assert result["coverage"] == 0.5 and result["per_view"][0] == 0.5 and np.isnan(result["per_view"][1])


def test_mask_coverage_at_a_lower_resolution():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    mask = np.zeros((HEIGHT, WIDTH), bool)
    mask[8:32, 16:40] = True
    # the points of a cloud fused at half resolution: one per pixel of the half-size grid
    v, u = np.mgrid[0:HEIGHT:2, 0:WIDTH:2]
    points = _pixel_points(K, np.stack([u.ravel(), v.ravel()], axis=1))
    full = mask_coverage(points, K[None], np.eye(4)[None], [mask])["coverage"]
    half = mask_coverage(points, K[None], np.eye(4)[None], [mask], scale=0.5)["coverage"]
    assert full == pytest.approx(0.25) and half == 1.0


def test_bounding_box_and_sphere_shares():
    points = np.array([[0.0, 0, 0], [1.0, 1, 1], [2.0, 0, 0], [0.5, -0.5, 0.2]])
    assert share_inside_box(points, [[0, 0, 0], [1, 1, 1]]) == 0.5  # faces count as inside
    assert share_inside_ellipsoid(points, np.zeros(3), np.eye(3)) == 0.5
    assert share_inside_ellipsoid(points, np.zeros(3), np.diag([2.0, 1.0, 1.0])) == 0.75
    assert np.isnan(share_inside_box(np.zeros((0, 3)), [[0, 0, 0], [1, 1, 1]]))


def test_real_scores_gathers_what_the_data_allows(ring):
    K, world_to_cam, masks = ring
    points = _sphere_points(200)
    only_box = real_scores(points, box=np.stack([CENTER - RADIUS, CENTER + RADIUS]))
    assert only_box == {"num_points": 200, "inside_box": 1.0}
    scores = real_scores(points, K, world_to_cam, masks, ellipsoid=(CENTER, 1.01 * RADIUS * np.eye(3)))
    assert scores["inside_sphere"] == 1.0 and scores["hull_consistency"] == 1.0
    assert 0 < scores["mask_coverage"] < 1


def test_bad_shapes_are_errors(ring):
    K, world_to_cam, masks = ring
    with pytest.raises(ShapeError, match="points"):
        visual_hull_consistency(np.zeros((4, 2)), K, world_to_cam, masks)
    with pytest.raises(ShapeError, match="K"):
        mask_coverage(np.zeros((4, 3)), K[:2], world_to_cam, masks)


def test_read_scan_views_reads_cameras_and_checks_masks(ring, tmp_path):
    K, world_to_cam, masks = ring
    layout = Layout(tmp_path)
    for view in range(2):
        write_cam(layout.cam("s", view), Camera(world_to_cam[view], K[view], 100.0, 1.0))
        write_image(layout.image("s", view, ".png"), np.zeros((HEIGHT, WIDTH, 3)))
    assert read_scan_views(tmp_path, "s")["masks"] is None  # no masks/: scores without them
    for view in range(2):
        write_object_mask(layout.object_mask("s", view), masks[view])
    views = read_scan_views(tmp_path, "s")
    assert views["views"] == [0, 1] and all(np.array_equal(a, b) for a, b in zip(views["masks"], masks[:2]))
    np.testing.assert_allclose(views["world_to_cam"], world_to_cam[:2])
    write_object_mask(layout.object_mask("s", 1), masks[1][:, :-1])
    with pytest.raises(DatasetFormatError, match=r"masks/00000001.png: expected a 64x48 \(W x H\) mask"):
        read_scan_views(tmp_path, "s")
