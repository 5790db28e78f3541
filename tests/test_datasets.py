"""Tests of umvs.data.datasets on tiny hand-built scenes in both layouts.

The fixtures write 64x48 images whose pixels encode where they are and what they are:
red = 4*u, green = 4*v (so resampling can be checked against K), blue = 10*view +
light + 1 (so the test knows which file a sample loaded); cameras on an arc 600 units
from the origin; depth maps 500 + u + v/2 + 10*view at full resolution.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from umvs.config import from_dict, replace, to_dict
from umvs.data.datasets import (
    NO_LIGHT,
    DatasetConfig,
    MVSDataset,
    build_dataset,
    dataset_summary,
    depth_hypotheses,
    resample_image,
    target_size,
)
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.geometry import scale_intrinsics
from umvs.io import layouts
from umvs.io.cams import Camera, read_cam, write_cam
from umvs.io.images import write_image, write_mask
from umvs.io.pairs import read_pairs, write_pairs
from umvs.io.pfm import write_pfm
from umvs.train.config import preset

WIDTH, HEIGHT = 64, 48
NUM_VIEWS = 6
LIGHTS = (0, 3)
K_FULL = np.array([[80.0, 0.0, 31.5], [0.0, 82.0, 23.5], [0.0, 0.0, 1.0]])
RADIUS = 600.0
DEPTH_MIN, DEPTH_INTERVAL = 425.0, 2.5
TEST_DEPTH_NUM, TEST_DEPTH_MAX = 64, 900.0
POINT = np.array([5.0, -3.0, 10.0])  # a world point every camera sees
COLOUR_STEP = 4.0  # red/green grow by 4 grey levels per pixel


# --------------------------------------------------------------------------- fixture scenes


def world_to_cam(view: int) -> np.ndarray:
    """Camera ``view`` on a horizontal arc, looking at the origin (y down)."""
    angle = np.deg2rad((view - 2.5) * 6.0)
    centre = np.array([RADIUS * np.sin(angle), -20.0, -RADIUS * np.cos(angle)])
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = -rotation @ centre
    return pose


def expected_pixel(view: int, K: np.ndarray = K_FULL) -> np.ndarray:
    camera_point = world_to_cam(view)[:3, :3] @ POINT + world_to_cam(view)[:3, 3]
    homogeneous = K @ camera_point
    return homogeneous[:2] / homogeneous[2]


def image_for(view: int, light: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width]
    blue = np.full_like(u, 10 * view + light + 1)
    return np.stack([COLOUR_STEP * u, COLOUR_STEP * v, blue], axis=-1).clip(0, 255).astype(np.uint8)


def full_depth(view: int) -> np.ndarray:
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    return (500.0 + u + 0.5 * v + 10.0 * view).astype(np.float32)


def full_mask(view: int) -> np.ndarray:
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    return (u + v + view) % 5 != 0


def pairs_for(num_views: int) -> dict:
    """Every other view as a source, nearest on the arc first."""
    pairs = {}
    for ref in range(num_views):
        others = sorted((s for s in range(num_views) if s != ref), key=lambda s: (abs(s - ref), s))
        pairs[ref] = [(s, 100.0 - abs(s - ref)) for s in others]
    return pairs


def write_dtu_train(root: Path, scans=("scan1", "scan2"), gt_scans=("scan1",)) -> Path:
    layout = layouts.DTUTrainLayout(root)
    write_pairs(layout.pair_file(), pairs_for(NUM_VIEWS))
    K_file = K_FULL.copy()
    K_file[:2] /= 4.0  # DTU training cam files hold K at 1/4 of the images
    for view in range(NUM_VIEWS):
        write_cam(layout.cam(view), Camera(world_to_cam(view), K_file, DEPTH_MIN, DEPTH_INTERVAL))
    for scan in scans:
        for view in range(NUM_VIEWS):
            for light in LIGHTS:
                write_image(layout.image(scan, view, light), image_for(view, light))
            if scan in gt_scans:
                write_pfm(layout.depth(scan, view), full_depth(view)[::4, ::4])
                write_mask(layout.mask(scan, view), full_mask(view)[::4, ::4])
    return root


def write_test_layout(root: Path, scans=("scan1", "scan2"), gt_scans=("scan1",)) -> Path:
    layout = layouts.TestLayout(root)
    for scan in scans:
        write_pairs(layout.pair_file(scan), pairs_for(NUM_VIEWS))
        for view in range(NUM_VIEWS):
            camera = Camera(world_to_cam(view), K_FULL, DEPTH_MIN, DEPTH_INTERVAL, TEST_DEPTH_NUM, TEST_DEPTH_MAX)
            write_cam(layout.cam(scan, view), camera)
            write_image(layout.image(scan, view, ".png"), image_for(view, 0))
            if scan in gt_scans:
                write_pfm(layout.gt_depth(scan, view), full_depth(view))
                write_mask(layout.gt_mask(scan, view), full_mask(view))
    return root


@pytest.fixture(scope="module")
def dtu_root(tmp_path_factory) -> Path:
    return write_dtu_train(tmp_path_factory.mktemp("dtu_train"))


@pytest.fixture(scope="module")
def tl_root(tmp_path_factory) -> Path:
    return write_test_layout(tmp_path_factory.mktemp("test_layout"))


@pytest.fixture
def dtu_copy(dtu_root, tmp_path) -> Path:
    return Path(shutil.copytree(dtu_root, tmp_path / "dtu"))


@pytest.fixture
def tl_copy(tl_root, tmp_path) -> Path:
    return Path(shutil.copytree(tl_root, tmp_path / "test"))


def dtu_config(root, **changes) -> DatasetConfig:
    base = dict(root=str(root), layout="dtu_train", num_views=4, num_depths=16, interval_scale=1.06, light=3, divisible_by=16)
    base.update(changes)
    return DatasetConfig(**base)


def tl_config(root, **changes) -> DatasetConfig:
    base = dict(root=str(root), layout="test", num_views=3, num_depths=16, divisible_by=16)
    base.update(changes)
    return DatasetConfig(**base)


def decode_blue(images: torch.Tensor) -> list[int]:
    """The 10*view + light + 1 code of each view of ``(V, 3, H, W)`` images."""
    return [int(round(float(x) * 255.0)) for x in images[:, 2, 0, 0]]


# --------------------------------------------------------------------------- shapes and matrices


def test_dtu_train_sample_shapes_and_dtypes(dtu_root):
    dataset = MVSDataset(dtu_config(dtu_root))
    sample = dataset[0]
    assert len(dataset) == 2 * NUM_VIEWS  # two scans, one item per reference view
    assert sample["images"].shape == (4, 3, HEIGHT, WIDTH) and sample["images"].dtype == torch.float32
    assert 0.0 <= float(sample["images"].min()) and float(sample["images"].max()) <= 1.0
    assert sample["K"].shape == (4, 3, 3) and sample["K"].dtype == torch.float32
    assert sample["K_stages"].shape == (1, 4, 3, 3)
    assert sample["world_to_cam"].shape == (4, 4, 4) and sample["world_to_cam"].dtype == torch.float32
    assert sample["depth_values"].shape == (16,)
    assert sample["depth_gt"].shape == (HEIGHT // 4, WIDTH // 4) and sample["depth_gt"].dtype == torch.float32
    assert sample["mask_gt"].shape == (HEIGHT // 4, WIDTH // 4) and sample["mask_gt"].dtype == torch.bool
    assert [m.shape for m in sample["depth_gt_stages"]] == [(HEIGHT // 4, WIDTH // 4)]
    assert sample["src_views"].dtype == torch.int64 and sample["src_views"].shape == (3,)
    assert sample["scene"] == "scan1" and sample["ref_view"] == 0 and sample["light"] == 3
    assert bool(sample["has_gt"])


def test_test_layout_cascade_shapes(tl_root):
    dataset = MVSDataset(tl_config(tl_root, num_stages=3))
    sample = dataset[0]
    assert sample["images"].shape == (3, 3, HEIGHT, WIDTH)
    assert sample["K_stages"].shape == (3, 3, 3, 3)
    assert [tuple(m.shape) for m in sample["depth_gt_stages"]] == [(12, 16), (24, 32), (48, 64)]
    assert [tuple(m.shape) for m in sample["mask_gt_stages"]] == [(12, 16), (24, 32), (48, 64)]
    assert sample["light"] == NO_LIGHT


def test_dtu_train_K_is_four_times_the_cam_file(dtu_root):
    dataset = MVSDataset(dtu_config(dtu_root))
    sample = dataset[3]
    for i, view in enumerate([sample["ref_view"], *sample["src_views"].tolist()]):
        cam = read_cam(layouts.DTUTrainLayout(dtu_root).cam(view))
        expected = cam.K.copy()
        expected[:2] *= 4.0
        np.testing.assert_allclose(sample["K"][i].numpy(), expected, rtol=1e-6)
        np.testing.assert_allclose(sample["world_to_cam"][i].numpy(), cam.world_to_cam, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("layout", ["dtu_train", "test"])
def test_placed_point_projects_to_the_fixture_pixel(layout, dtu_root, tl_root):
    config = dtu_config(dtu_root) if layout == "dtu_train" else tl_config(tl_root)
    sample = MVSDataset(config)[2]
    views = [sample["ref_view"], *sample["src_views"].tolist()]
    point = torch.tensor([*POINT, 1.0], dtype=torch.float64)
    for i, view in enumerate(views):
        camera_point = (sample["world_to_cam"][i].double() @ point)[:3]
        homogeneous = sample["K"][i].double() @ camera_point
        pixel = (homogeneous[:2] / homogeneous[2]).numpy()
        np.testing.assert_allclose(pixel, expected_pixel(view), atol=1e-3)


def test_K_stages_are_K_scaled_per_stage(tl_root):
    sample = MVSDataset(tl_config(tl_root, num_stages=3))[1]
    for stage, scale in enumerate((0.25, 0.5, 1.0)):
        torch.testing.assert_close(sample["K_stages"][stage], scale_intrinsics(sample["K"], scale))
    single = MVSDataset(tl_config(tl_root))[1]
    torch.testing.assert_close(single["K_stages"][0], scale_intrinsics(single["K"], 0.25))


def test_views_follow_pair_file_and_images_match_views(dtu_root):
    dataset = MVSDataset(dtu_config(dtu_root))
    pairs = read_pairs(layouts.DTUTrainLayout(dtu_root).pair_file())
    for index in (0, 4, 7):
        sample = dataset[index]
        expected_sources = [src for src, _ in pairs[sample["ref_view"]][:3]]
        assert sample["src_views"].tolist() == expected_sources
        views = [sample["ref_view"], *expected_sources]
        assert decode_blue(sample["images"]) == [10 * v + 3 + 1 for v in views]


# --------------------------------------------------------------------------- depth hypotheses


def test_depth_values_follow_mvsnet_formula_with_interval_scale(dtu_root):
    sample = MVSDataset(dtu_config(dtu_root, num_depths=192))[0]
    expected = DEPTH_MIN + np.arange(192) * DEPTH_INTERVAL * 1.06
    np.testing.assert_allclose(sample["depth_values"].numpy(), expected, rtol=1e-6)
    assert bool((sample["depth_values"][1:] > sample["depth_values"][:-1]).all())
    assert float(sample["depth_min"]) == pytest.approx(DEPTH_MIN)
    assert float(sample["depth_max"]) == pytest.approx(DEPTH_MIN + 191 * 2.5 * 1.06, rel=1e-6)
    assert float(sample["depth_interval"]) == pytest.approx(2.5 * 1.06, rel=1e-5)


@pytest.mark.parametrize("num_depths", [16, TEST_DEPTH_NUM])
def test_depth_values_keep_the_cam_files_far_end_when_it_gives_depth_num(tl_root, num_depths):
    sample = MVSDataset(tl_config(tl_root, num_depths=num_depths))[0]
    values = sample["depth_values"].numpy()
    np.testing.assert_allclose(values, np.linspace(DEPTH_MIN, TEST_DEPTH_MAX, num_depths), rtol=1e-6)
    scaled = MVSDataset(tl_config(tl_root, num_depths=num_depths, interval_scale=0.5))[0]["depth_values"]
    assert float(scaled[-1]) == pytest.approx(DEPTH_MIN + 0.5 * (TEST_DEPTH_MAX - DEPTH_MIN), rel=1e-6)


def test_depth_hypotheses_without_depth_num():
    cam = Camera(np.eye(4), np.eye(3), 100.0, 2.0)
    np.testing.assert_allclose(depth_hypotheses(cam, 4, 1.5), [100.0, 103.0, 106.0, 109.0])


# --------------------------------------------------------------------------- ground truth


def test_test_layout_gt_is_the_full_map_subsampled(tl_root):
    sample = MVSDataset(tl_config(tl_root, num_stages=3))[1]
    ref = sample["ref_view"]
    depth, mask = full_depth(ref), full_mask(ref)
    np.testing.assert_array_equal(sample["depth_gt"].numpy(), depth[::4, ::4])
    np.testing.assert_array_equal(sample["mask_gt"].numpy(), mask[::4, ::4])
    for stage, step in enumerate((4, 2, 1)):
        np.testing.assert_array_equal(sample["depth_gt_stages"][stage].numpy(), depth[::step, ::step])
        np.testing.assert_array_equal(sample["mask_gt_stages"][stage].numpy(), mask[::step, ::step])
    assert bool(sample["has_gt"])


def test_dtu_gt_from_depths_and_stages_from_depths_raw(dtu_copy):
    layout = layouts.DTUTrainLayout(dtu_copy)
    for view in range(NUM_VIEWS):
        write_pfm(layout.depth_raw("scan1", view), full_depth(view) + 1000.0)  # tell the sources apart
        write_mask(layout.mask_raw("scan1", view), full_mask(view))
    sample = MVSDataset(dtu_config(dtu_copy, num_stages=3))[2]
    ref = sample["ref_view"]
    np.testing.assert_array_equal(sample["depth_gt"].numpy(), full_depth(ref)[::4, ::4])
    for stage, step in enumerate((4, 2, 1)):
        np.testing.assert_array_equal(sample["depth_gt_stages"][stage].numpy(), full_depth(ref)[::step, ::step] + 1000.0)
        np.testing.assert_array_equal(sample["mask_gt_stages"][stage].numpy(), full_mask(ref)[::step, ::step])


def test_dtu_raw_1600x1200_maps_are_halved_and_cropped(tmp_path):
    # MVSNet's Depths_raw: 1600x1200 maps of the images that were halved and cropped to 640x512
    layout = layouts.DTUTrainLayout(tmp_path)
    write_pairs(layout.pair_file(), {0: [(1, 1.0)], 1: [(0, 1.0)]})
    for view in (0, 1):
        write_cam(layout.cam(view), Camera(world_to_cam(view), K_FULL, DEPTH_MIN, DEPTH_INTERVAL))
        write_image(layout.image("scan1", view, 3), np.zeros((512, 640, 3), np.uint8))
    rows, cols = np.mgrid[0:1200, 0:1600]
    raw = (1.0 + rows * 2000.0 + cols).astype(np.float32)
    write_pfm(layout.depth_raw("scan1", 0), raw)
    dataset = MVSDataset(dtu_config(tmp_path, num_views=2, num_stages=3, divisible_by=32))
    sample = dataset[0]
    expected = raw[88 : 88 + 1024 : 2, 160 : 160 + 1280 : 2]  # halve, then crop 44 rows and 80 columns
    np.testing.assert_array_equal(sample["depth_gt_stages"][2].numpy(), expected)
    np.testing.assert_array_equal(sample["depth_gt"].numpy(), expected[::4, ::4])
    assert bool(sample["has_gt"]) and not bool(dataset[1]["has_gt"])


def test_missing_gt_is_not_an_error(dtu_root, tl_root):
    mixed = MVSDataset(dtu_config(dtu_root))
    scan2 = mixed[len(mixed) - 1]
    assert scan2["scene"] == "scan2" and not bool(scan2["has_gt"])
    assert float(scan2["depth_gt"].abs().sum()) == 0.0 and not bool(scan2["mask_gt"].any())
    assert scan2["depth_gt"].shape == mixed[0]["depth_gt"].shape
    for config in (dtu_config(dtu_root, scans=("scan2",)), tl_config(tl_root, scans=("scan2",)), dtu_config(dtu_root, load_gt=False)):
        dataset = MVSDataset(config)
        sample = dataset[0]
        assert not dataset.provides_gt and not bool(sample["has_gt"])
        assert "depth_gt" not in sample and "mask_gt_stages" not in sample


def test_missing_mask_file_means_positive_depth(tl_copy):
    layout = layouts.TestLayout(tl_copy)
    depth = full_depth(0)
    depth[:8] = 0.0
    write_pfm(layout.gt_depth("scan1", 0), depth)
    layout.gt_mask("scan1", 0).unlink()
    sample = MVSDataset(tl_config(tl_copy, scans=("scan1",)))[0]
    np.testing.assert_array_equal(sample["mask_gt"].numpy(), depth[::4, ::4] > 0)


def test_gt_of_the_wrong_size_names_the_file(tl_copy, dtu_copy):
    bad = layouts.TestLayout(tl_copy).gt_depth("scan1", 0)
    write_pfm(bad, np.ones((HEIGHT // 4, WIDTH // 4), np.float32))
    with pytest.raises(DatasetFormatError, match="64x48") as info:
        MVSDataset(tl_config(tl_copy))[0]
    assert info.value.path == str(bad)
    bad_mask = layouts.DTUTrainLayout(dtu_copy).mask("scan1", 0)
    write_mask(bad_mask, np.ones((HEIGHT, WIDTH), bool))
    with pytest.raises(DatasetFormatError, match="mask") as info:
        MVSDataset(dtu_config(dtu_copy))[0]
    assert info.value.path == str(bad_mask)


# --------------------------------------------------------------------------- batching


def test_default_collate_batches_a_mixed_gt_batch(dtu_root):
    dataset = MVSDataset(dtu_config(dtu_root, num_stages=3))
    loader = DataLoader(dataset, batch_size=2, sampler=[0, len(dataset) - 1])
    batch = next(iter(loader))
    assert batch["images"].shape == (2, 4, 3, HEIGHT, WIDTH)
    assert batch["K"].shape == (2, 4, 3, 3) and batch["K_stages"].shape == (2, 3, 4, 3, 3)
    assert batch["depth_values"].shape == (2, 16) and batch["depth_gt"].shape == (2, 12, 16)
    assert [tuple(m.shape) for m in batch["depth_gt_stages"]] == [(2, 12, 16), (2, 24, 32), (2, 48, 64)]
    assert batch["has_gt"].tolist() == [True, False]
    assert batch["scene"] == ["scan1", "scan2"] and batch["light"].tolist() == [3, 3]
    copy = pickle.loads(pickle.dumps(dataset))  # what DataLoader workers receive
    torch.testing.assert_close(copy[0]["images"], dataset[0]["images"])


# --------------------------------------------------------------------------- lighting


def test_light_all_makes_one_item_per_light(dtu_root):
    fixed = MVSDataset(dtu_config(dtu_root, light=3))
    every = MVSDataset(dtu_config(dtu_root, light="all"))
    assert len(every) == len(LIGHTS) * len(fixed)
    assert sorted({every.light_of(i) for i in range(len(every))}) == list(LIGHTS)
    sample = every[1]
    assert decode_blue(sample["images"])[0] == 10 * sample["ref_view"] + sample["light"] + 1


def test_light_all_is_a_single_item_per_view_in_the_test_layout(tl_root):
    assert len(MVSDataset(tl_config(tl_root, light="all"))) == 2 * NUM_VIEWS


def test_random_light_is_reproducible_per_epoch_and_changes_across_epochs(dtu_root):
    first = MVSDataset(dtu_config(dtu_root, light="random", seed=7))
    second = MVSDataset(dtu_config(dtu_root, light="random", seed=7))
    draws = lambda ds: [ds.light_of(i) for i in range(len(ds))]  # noqa: E731
    epoch0 = draws(first)
    assert epoch0 == draws(second)
    assert set(epoch0) <= set(LIGHTS) and len(set(epoch0)) == 2
    first.set_epoch(1)
    assert draws(first) != epoch0
    second.set_epoch(1)
    assert draws(first) == draws(second)
    first.set_epoch(0)
    assert draws(first) == epoch0
    other_seed = MVSDataset(dtu_config(dtu_root, light="random", seed=8))
    assert draws(other_seed) != epoch0
    sample = first[5]
    assert sample["light"] == epoch0[5]
    assert decode_blue(sample["images"])[0] == 10 * sample["ref_view"] + epoch0[5] + 1


def test_random_light_draws_only_lights_on_disk(dtu_copy):
    layout = layouts.DTUTrainLayout(dtu_copy)
    for view in range(NUM_VIEWS):
        layout.image("scan2", view, 0).unlink()
    dataset = MVSDataset(dtu_config(dtu_copy, light="random"))
    for epoch in range(3):
        dataset.set_epoch(epoch)
        assert {dataset.light_of(i) for i, item in enumerate(dataset.items) if item.scene == "scan2"} == {3}
    assert len(MVSDataset(dtu_config(dtu_copy, light="all"))) == 3 * NUM_VIEWS


def test_fixed_light_loads_that_lights_images(dtu_root):
    sample = MVSDataset(dtu_config(dtu_root, light=0))[2]
    views = [sample["ref_view"], *sample["src_views"].tolist()]
    assert decode_blue(sample["images"]) == [10 * v + 0 + 1 for v in views]


# --------------------------------------------------------------------------- resizing


def test_resize_to_scales_K_images_and_gt_consistently(tl_root):
    config = tl_config(tl_root, resize_to=(32, 24), divisible_by=8)
    sample = MVSDataset(config)[0]
    assert sample["images"].shape == (3, 3, 24, 32)
    K_expected = scale_intrinsics(torch.from_numpy(K_FULL), 0.5).float()
    torch.testing.assert_close(sample["K"][0], K_expected)
    # the image content moved with K: resized pixel (u, v) shows original pixel (2u, 2v)
    red = sample["images"][0, 0].numpy() * 255.0 / COLOUR_STEP
    green = sample["images"][0, 1].numpy() * 255.0 / COLOUR_STEP
    v, u = np.mgrid[0:24, 0:32]
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(red[inner], 2.0 * u[inner], atol=0.05)
    np.testing.assert_allclose(green[inner], 2.0 * v[inner], atol=0.05)
    for i, view in enumerate([sample["ref_view"], *sample["src_views"].tolist()]):
        point = torch.tensor([*POINT, 1.0], dtype=torch.float64)
        projected = sample["K"][i].double() @ (sample["world_to_cam"][i].double() @ point)[:3]
        np.testing.assert_allclose((projected[:2] / projected[2]).numpy(), expected_pixel(view) * 0.5, atol=1e-3)
    np.testing.assert_array_equal(sample["depth_gt"].numpy(), full_depth(sample["ref_view"])[::8, ::8])


def test_divisible_by_shrinks_each_side_to_a_multiple(dtu_root):
    sample = MVSDataset(dtu_config(dtu_root, divisible_by=32))[0]  # 64x48 -> 64x32
    assert sample["images"].shape[-2:] == (32, 64)
    K_file = K_FULL.copy()
    np.testing.assert_allclose(sample["K"][0, 0].numpy(), K_file[0], rtol=1e-6)
    np.testing.assert_allclose(sample["K"][0, 1].numpy(), K_file[1] * 32 / 48, rtol=1e-6)
    green = sample["images"][0, 1].numpy() * 255.0 / COLOUR_STEP
    rows = np.arange(32)[:, None] * 48 / 32
    np.testing.assert_allclose(green[3:-3, :], np.broadcast_to(rows, (32, 64))[3:-3, :], atol=0.05)
    assert sample["depth_gt"].shape == (8, 16)


def test_max_size_keeps_the_aspect_ratio():
    assert target_size((48, 64), DatasetConfig(max_size=(32, 32), divisible_by=8)) == (24, 32)
    assert target_size((48, 64), DatasetConfig(max_size=(640, 512), divisible_by=16)) == (48, 64)
    assert target_size((48, 64), DatasetConfig(divisible_by=1)) == (48, 64)


def test_resample_image_follows_the_K_convention_not_half_pixel_centres():
    ramp = np.tile(np.arange(64, dtype=np.float32), (8, 1))
    shrunk = resample_image(ramp, 4, 32)
    np.testing.assert_allclose(shrunk[:, 3:-3], np.tile(2.0 * np.arange(32), (4, 1))[:, 3:-3], atol=0.05)
    colour = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    assert resample_image(colour, 8, 8) is colour
    assert resample_image(colour, 16, 12).shape == (16, 12, 3)


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize("layout", ["dtu_train", "test"])
def test_missing_root_names_it(tmp_path, layout):
    missing = tmp_path / "nowhere"
    with pytest.raises(MissingFileError) as info:
        MVSDataset(DatasetConfig(root=str(missing), layout=layout))
    assert info.value.path == str(missing)


def test_root_without_the_layout(tmp_path):
    with pytest.raises(MissingFileError, match="pair.txt"):
        MVSDataset(DatasetConfig(root=str(tmp_path), layout="dtu_train"))
    with pytest.raises(DatasetFormatError, match="scene folder"):
        MVSDataset(DatasetConfig(root=str(tmp_path), layout="test"))
    with pytest.raises(ConfigError, match="root"):
        build_dataset(DatasetConfig(layout="test"))


def test_missing_image_names_the_file(dtu_copy, tl_copy):
    gone = layouts.DTUTrainLayout(dtu_copy).image("scan2", 2, 3)
    gone.unlink()
    with pytest.raises(MissingFileError, match="under light 3") as info:
        MVSDataset(dtu_config(dtu_copy))
    assert info.value.path == str(gone)
    (tl_copy / "scan1" / "images" / "00000004.png").unlink()
    with pytest.raises(MissingFileError, match="view 4") as info:
        MVSDataset(tl_config(tl_copy))
    assert "scan1/images/00000004" in info.value.path


def test_image_removed_after_construction_fails_on_load_naming_it(tl_copy):
    dataset = MVSDataset(tl_config(tl_copy))
    gone = tl_copy / "scan1" / "images" / "00000001.png"
    gone.unlink()
    with pytest.raises(MissingFileError) as info:
        dataset[0]  # reference 0 uses source view 1
    assert info.value.path == str(gone)


def test_scene_folder_without_cams(tl_copy):
    shutil.rmtree(tl_copy / "scan2" / "cams")
    with pytest.raises(DatasetFormatError, match="cams/") as info:
        MVSDataset(tl_config(tl_copy))
    assert info.value.path == str(tl_copy / "scan2")
    with pytest.raises(DatasetFormatError, match="cams/"):
        MVSDataset(tl_config(tl_copy, scans=("scan2",)))


def test_missing_cam_file_names_it(dtu_copy):
    gone = layouts.DTUTrainLayout(dtu_copy).cam(1)
    gone.unlink()
    with pytest.raises(MissingFileError) as info:
        MVSDataset(dtu_config(dtu_copy))
    assert info.value.path == str(gone)


def test_too_few_source_views_in_pair_file(tl_copy):
    pair_file = layouts.TestLayout(tl_copy).pair_file("scan1")
    pairs = pairs_for(NUM_VIEWS)
    pairs[2] = [(1, 0.9)]
    write_pairs(pair_file, pairs)
    with pytest.raises(DatasetFormatError, match="reference view 2") as info:
        MVSDataset(tl_config(tl_copy, num_views=3))
    assert info.value.path == str(pair_file)
    repeated = MVSDataset(tl_config(tl_copy, num_views=3, repeat_sources=True))
    item = next(i for i, it in enumerate(repeated.items) if it.scene == "scan1" and it.ref_view == 2)
    assert repeated[item]["src_views"].tolist() == [1, 1]


def test_inconsistent_image_sizes_name_the_file(tl_copy):
    odd = tl_copy / "scan1" / "images" / "00000001.png"
    write_image(odd, image_for(1, 0, width=32, height=24))
    dataset = MVSDataset(tl_config(tl_copy))
    with pytest.raises(DatasetFormatError, match="64x48") as info:
        dataset[0]
    assert info.value.path == str(odd)


def test_scan_selection(dtu_root, tmp_path):
    listed = tmp_path / "train.txt"
    listed.write_text("# DTU training scans\nscan2\n\n")
    assert MVSDataset(dtu_config(dtu_root, scan_list=str(listed))).scans == ("scan2",)
    with pytest.raises(MissingFileError):
        MVSDataset(dtu_config(dtu_root, scan_list=str(tmp_path / "none.txt")))
    with pytest.raises(MissingFileError, match="scan9"):
        MVSDataset(dtu_config(dtu_root, scans=("scan9",)))


# --------------------------------------------------------------------------- config and helpers


def test_config_round_trips_and_presets_are_valid():
    config = dtu_config("/data", light="random", stage_scales=(0.25, 0.5, 1.0), num_stages=3, resize_to=(64, 48))
    assert from_dict(DatasetConfig, to_dict(config)) == config
    assert from_dict(DatasetConfig, {"light": 5}).light == 5
    # the datasets of the training presets (the one registry of recipes)
    mvsnet, casmvsnet, tiny = (preset(name).data for name in ("mvsnet_dtu", "casmvsnet_dtu", "tiny_cpu"))
    assert mvsnet.train.interval_scale == 1.06 and mvsnet.train.num_views == 7
    assert mvsnet.test.num_views == 5 and mvsnet.test.interval_scale == 1.0
    assert casmvsnet.train.stage_scale_values() == (0.25, 0.5, 1.0)
    assert replace(tiny.train, root="/x").root == "/x"


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"num_views": 1}, "num_views"),
        ({"light": "sometimes"}, "light"),
        ({"light": 7}, "light"),
        ({"num_stages": 2}, "stage_scales"),
        ({"num_stages": 3, "stage_scales": [0.5, 1.0]}, "stage_scales"),
        ({"resize_to": [60, 48]}, "resize_to"),
        ({"layout": "colmap"}, "layout"),
        ({"scans": ["scan1"], "scan_list": "x.txt"}, "scan_list"),
        ({"num_depth": 3}, "num_depth"),
    ],
)
def test_bad_config_names_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        from_dict(DatasetConfig, changes)


def test_build_dataset_and_summary(dtu_root, tl_root):
    summary = dataset_summary(build_dataset(dtu_config(dtu_root, light="all")))
    assert summary["num_items"] == 2 * NUM_VIEWS * len(LIGHTS)
    assert summary["scans"] == ["scan1", "scan2"] and summary["num_scans"] == 2
    assert (summary["image_height"], summary["image_width"], summary["num_views"]) == (HEIGHT, WIDTH, 4)
    assert summary["has_gt"] is True and summary["lights"] == list(LIGHTS)
    test_summary = dataset_summary(build_dataset(tl_config(tl_root, scans=("scan2",), divisible_by=32)))
    assert test_summary["has_gt"] is False and test_summary["image_height"] == 32
    assert test_summary["lights"] == [NO_LIGHT]


def test_pair_file_without_views_is_an_error(tl_copy):
    pair_file = layouts.TestLayout(tl_copy).pair_file("scan2")
    pair_file.write_text("0\n")
    with pytest.raises(DatasetFormatError, match="at least one reference view"):
        MVSDataset(tl_config(tl_copy, scans=("scan2",)))
