"""DTU-style accuracy / completeness (umvs.eval.pointcloud) on point sets with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from umvs.config import from_dict
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError, UMVSError
from umvs.eval.pointcloud import (
    DTUMetricConfig,
    cloud_to_cloud,
    downsample,
    dtu_metrics,
    evaluate_ply,
    nearest_distances,
)
from umvs.io.dtu_eval import (
    DTUEvalLayout,
    ObsMask,
    write_obs_mask,
    write_plane,
    write_stl,
)
from umvs.io.ply import write_ply

SCAN = 9
SIDE = 40  # the stl plane: a 40 x 40 grid of spacing 1 at z = 0


def _grid(side=SIDE, spacing=1.0, z=0.0):
    x, y = np.meshgrid(np.arange(side) * spacing, np.arange(side) * spacing)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


@pytest.fixture()
def eval_root(tmp_path):
    """DTU evaluation files for a plane: stl grid, ObsMask over [-10, 50]^2 x [-10, 10],
    and a ground plane at z = -5 (every stl point is above it)."""
    layout = DTUEvalLayout(tmp_path / "eval")
    write_stl(layout.stl(SCAN), _grid())
    resolution = 2.0
    bounds = np.array([[-10.0, -10.0, -10.0], [50.0, 50.0, 10.0]])
    shape = tuple(np.around((bounds[1] - bounds[0]) / resolution).astype(int) + 1)
    write_obs_mask(layout.obs_mask(SCAN), ObsMask(np.ones(shape, dtype=bool), bounds, resolution))
    write_plane(layout.plane(SCAN), np.array([0.0, 0.0, 1.0, 5.0]))
    return tmp_path / "eval"


def test_shifted_plane_accuracy_equals_the_shift(eval_root):
    for shift in (0.5, 1.5, 3.0):
        metrics = dtu_metrics(_grid() + [0, 0, shift], SCAN, eval_root)
        assert metrics["accuracy"] == pytest.approx(shift, abs=1e-6)
        assert metrics["completeness"] == pytest.approx(shift, abs=1e-6)
        assert metrics["overall"] == pytest.approx(shift, abs=1e-6)
    assert metrics["num_points"] == SIDE * SIDE == metrics["num_points_in_mask"] == metrics["num_stl_evaluated"]


def test_missing_half_hurts_completeness_not_accuracy(eval_root):
    half = _grid() + [0, 0, 0.5]
    half = half[half[:, 0] < SIDE / 2]
    metrics = dtu_metrics(half, SCAN, eval_root)
    assert metrics["accuracy"] == pytest.approx(0.5, abs=1e-6)
    # stl points at x = 20..39 are sqrt(0.5^2 + (x - 19)^2) from the cloud, all < 20
    dx = np.arange(SIDE) - (SIDE / 2 - 1)
    per_column = np.sqrt(0.25 + np.maximum(dx, 0) ** 2)
    per_column = per_column[per_column < 20.0]  # x = 39 is 20.006 away: beyond max_dist, left out
    assert metrics["completeness"] == pytest.approx(per_column.mean(), rel=1e-6)


def test_outliers_outside_the_mask_or_beyond_max_dist_do_not_count(eval_root):
    cloud = _grid() + [0, 0, 0.5]
    base = dtu_metrics(cloud, SCAN, eval_root)["accuracy"]
    outside = np.array([[20.0, 20.0, 300.0], [-400.0, 0.0, 0.0], [20.0, 60.0, 0.0]])  # outside ObsMask's BB
    with_outside = dtu_metrics(np.concatenate([cloud, outside]), SCAN, eval_root)
    assert with_outside["accuracy"] == pytest.approx(base, abs=1e-9)
    assert with_outside["num_points_in_mask"] == len(cloud)
    # inside the mask: 9.5 from the plane counts, DTU's max_dist 20 keeps it in the mean
    near = dtu_metrics(np.concatenate([cloud, [[20.0, 20.0, 9.5]]]), SCAN, eval_root)
    assert near["accuracy"] == pytest.approx((base * len(cloud) + 9.5) / (len(cloud) + 1), rel=1e-9)
    # with max_dist 5 the same point is an outlier and drops out of the mean
    strict = dtu_metrics(np.concatenate([cloud, [[20.0, 20.0, 9.5]]]), SCAN, eval_root, DTUMetricConfig(max_dist=5.0))
    assert strict["accuracy"] == pytest.approx(base, abs=1e-9)


def test_points_below_the_ground_plane_are_not_asked_for(tmp_path, eval_root):
    layout = DTUEvalLayout(eval_root)
    write_plane(layout.plane(SCAN), np.array([0.0, -1.0, 0.0, 19.5]))  # above: y < 19.5
    half = _grid() + [0, 0, 0.5]
    half = half[half[:, 1] < 20]
    metrics = dtu_metrics(half, SCAN, eval_root)
    assert metrics["num_stl_evaluated"] == SIDE * 20
    assert metrics["completeness"] == pytest.approx(0.5, abs=1e-6)


def test_stl_in_obs_mask_option(eval_root):
    layout = DTUEvalLayout(eval_root)
    mask = np.ones((31, 31, 11), dtype=bool)
    mask[15:] = False  # voxels of x >= 20 are unobserved
    write_obs_mask(layout.obs_mask(SCAN), ObsMask(mask, np.array([[-10.0, -10.0, -10.0], [50.0, 50.0, 10.0]]), 2.0))
    cloud = _grid() + [0, 0, 0.5]
    default = dtu_metrics(cloud, SCAN, eval_root)
    masked = dtu_metrics(cloud, SCAN, eval_root, DTUMetricConfig(stl_in_obs_mask=True))
    assert default["num_stl_evaluated"] == SIDE * SIDE > masked["num_stl_evaluated"]
    assert default["num_points_in_mask"] < SIDE * SIDE  # the estimate is masked either way


def test_evaluate_ply_reads_the_file(eval_root, tmp_path):
    path = write_ply(tmp_path / "mvsnet009_l3.ply", _grid() + [0, 0, 2.0], np.zeros((SIDE * SIDE, 3), np.uint8))
    assert evaluate_ply(path, "scan9", eval_root)["accuracy"] == pytest.approx(2.0, abs=1e-5)


def test_empty_cloud_is_a_clear_error(eval_root, tmp_path):
    with pytest.raises(UMVSError, match="empty"):
        dtu_metrics(np.zeros((0, 3)), SCAN, eval_root)
    empty = write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    with pytest.raises(DatasetFormatError, match="empty.ply"):
        evaluate_ply(empty, SCAN, eval_root)
    with pytest.raises(UMVSError, match="observation mask"):
        dtu_metrics(np.array([[500.0, 500.0, 500.0]]), SCAN, eval_root, name="far.ply")
    with pytest.raises(UMVSError, match="empty"):
        cloud_to_cloud(np.zeros((0, 3)), _grid())


def test_missing_evaluation_files(eval_root):
    with pytest.raises(MissingFileError, match="ObsMask12_10.mat"):
        dtu_metrics(_grid(), 12, eval_root)
    (eval_root / "Points" / "stl" / f"stl{SCAN:03d}_total.ply").unlink()
    with pytest.raises(MissingFileError, match="stl009_total.ply"):
        dtu_metrics(_grid(), SCAN, eval_root)


def test_cloud_to_cloud_and_nearest_distances():
    plane = _grid(10)
    assert cloud_to_cloud(plane + [0, 0, 0.25], plane) == pytest.approx(0.25)
    far = nearest_distances(np.array([[0.0, 0.0, 30.0]]), plane, max_dist=20.0)
    assert math.isinf(far[0])
    assert math.isnan(cloud_to_cloud(np.array([[0.0, 0.0, 30.0]]), plane, max_dist=20.0))
    assert nearest_distances(np.array([[0.0, 0.0, 30.0]]), plane)[0] == pytest.approx(30.0)
    with pytest.raises(UMVSError):
        cloud_to_cloud(np.zeros((4, 2)), plane)


def test_radius_downsampling_is_dtus_greedy_thinning():
    dense = _grid(40, spacing=0.05)  # 2 x 2 units at 0.05 spacing
    thinned = downsample(dense, 0.2, "radius", seed=3)
    assert 50 < len(thinned) < len(dense) / 10
    pair_distances, _ = cKDTree(thinned).query(thinned, k=2)
    assert pair_distances[:, 1].min() > 0.2  # no two kept points within the radius
    assert nearest_distances(dense, thinned).max() <= 0.2 + 1e-9  # every point has a kept one nearby
    again = downsample(dense, 0.2, "radius", seed=3)
    np.testing.assert_array_equal(thinned, again)  # seeded: deterministic
    voxel = downsample(dense, 0.2, "voxel")
    assert abs(len(voxel) - 100) <= 21  # one centroid per 0.2-voxel of the 2 x 2 square
    assert len(downsample(dense, 0.2, "none")) == len(dense)


def _sequential_thinning(points, radius, seed):
    """DTU's reducePts as written: one point at a time, in the seeded random order."""
    order = np.random.default_rng(seed).permutation(len(points))
    tree = cKDTree(points)
    alive = np.ones(len(points), dtype=bool)
    kept = []
    for index in order:
        if alive[index]:
            kept.append(index)
            alive[tree.query_ball_point(points[index], radius)] = False
    return np.sort(kept)


@pytest.mark.parametrize("batches", ["one", "many"])
def test_thinning_equals_the_sequential_visit(batches, monkeypatch):
    from umvs.eval import pointcloud

    if batches == "many":  # tiny budgets: the batched path, with the kept-point queries
        monkeypatch.setattr(pointcloud, "_THIN_PROBE", 64)
        monkeypatch.setattr(pointcloud, "_THIN_PAIR_BUDGET", 256)
        monkeypatch.setattr(pointcloud, "_THIN_QUERY_CHUNK", 100)
    rng = np.random.default_rng(4)
    clouds = {
        "uniform": rng.uniform(0, 2.0, (3000, 3)),
        "clustered": np.repeat(rng.uniform(0, 3.0, (400, 3)), 6, axis=0) + rng.normal(0, 0.01, (2400, 3)),
        "line": np.stack([np.linspace(0, 3.0, 2000), np.zeros(2000), np.zeros(2000)], axis=1),
    }
    for name, cloud in clouds.items():
        for seed in (0, 1):
            expected = _sequential_thinning(cloud, 0.2, seed)
            np.testing.assert_array_equal(pointcloud._radius_thinning(cloud, 0.2, seed), expected, err_msg=name)


def test_nearest_distances_keep_the_query_order():
    rng = np.random.default_rng(2)
    query, reference = rng.uniform(0, 10, (500, 3)), rng.uniform(0, 10, (300, 3))
    brute = np.linalg.norm(query[:, None] - reference[None], axis=2).min(axis=1)
    np.testing.assert_allclose(nearest_distances(query, reference), brute, rtol=1e-12)
    bounded = nearest_distances(query, reference, max_dist=0.5)
    np.testing.assert_array_equal(np.isinf(bounded), brute >= 0.5)


def test_sparse_clouds_are_not_thinned(eval_root):
    # a cloud already sparser than 0.2 is left alone by either method
    cloud = _grid() + [0, 0, 1.0]
    assert dtu_metrics(cloud, SCAN, eval_root)["num_points_downsampled"] == len(cloud)
    assert dtu_metrics(cloud, SCAN, eval_root, DTUMetricConfig(downsample="voxel"))["num_points_downsampled"] == len(cloud)


def test_config_is_strict():
    assert from_dict(DTUMetricConfig, {"max_dist": 10}).max_dist == 10.0
    with pytest.raises(ConfigError, match="downsample"):
        from_dict(DTUMetricConfig, {"downsample": "grid"})
    with pytest.raises(ConfigError, match="max_dist"):
        DTUMetricConfig(max_dist=0.0)
