"""Object masks used beyond scoring, only when a config switch asks: the photometric
loss (``loss.photometric.use_object_masks``: background pixels of the reference view
take no part) and fusion (``fusion.use_object_masks``: reference depth pixels outside
the mask are dropped). Off by default, and then nothing changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mvs_cases import slanted_plane_scene

from umvs.config import replace
from umvs.errors import DatasetFormatError, MissingFileError, ShapeError, UMVSError
from umvs.eval.config import FusionConfig
from umvs.eval.fusion import FusionView, fuse_scene, fuse_views
from umvs.io.cams import Camera, write_cam
from umvs.io.images import write_image
from umvs.io.layouts import TestLayout as Layout  # aliased: pytest would try to collect Test*
from umvs.io.masks import write_object_mask
from umvs.io.pairs import write_pairs
from umvs.io.predictions import write_depth_predictions
from umvs.losses.combined import reference_mask, self_supervised_loss
from umvs.losses.config import PhotometricConfig
from umvs.losses.photometric import downsample_views, photometric_loss
from umvs.train.config import preset
from umvs.train.stages import make_task

# --------------------------------------------------------------------------- the photometric loss


@pytest.fixture(scope="module")
def plane():
    images, K, world_to_cam, _, depth = slanted_plane_scene(height=32, width=32, views=3)
    return images, K, world_to_cam, depth * 1.03  # a wrong depth: the loss has something to say


def test_photometric_loss_scores_only_the_masked_reference_pixels(plane):
    images, K, world_to_cam, depth = plane
    plain = photometric_loss(depth, images, K, world_to_cam)
    everything = photometric_loss(depth, images, K, world_to_cam, ref_mask=torch.ones_like(depth, dtype=torch.bool))
    assert torch.equal(plain["total"], everything["total"])
    left = torch.zeros_like(depth, dtype=torch.bool)
    left[..., :16] = True
    masked = photometric_loss(depth, images, K, world_to_cam, ref_mask=left)
    assert not torch.isclose(masked["total"], plain["total"])
    assert masked["valid_ratio"] <= 0.5 < plain["valid_ratio"]
    # the masked loss is the loss of the left half: the right half's images do not matter
    noisy = images.clone()
    noisy[:, 0, :, :, 16:] = torch.rand_like(noisy[:, 0, :, :, 16:])
    assert torch.isclose(photometric_loss(depth, noisy, K, world_to_cam, ref_mask=left)["reconstr"], masked["reconstr"])
    with pytest.raises(ShapeError, match="ref_mask"):
        photometric_loss(depth, images, K, world_to_cam, ref_mask=left[..., :8])


def test_the_switch_takes_the_reference_mask_from_the_batch(plane):
    images, K, world_to_cam, depth = plane
    full_images = torch.nn.functional.interpolate(images[0], scale_factor=4, mode="nearest")[None]  # (1, V, 3, 128, 128)
    K_full = K.clone()
    K_full[..., :2, :] *= 4
    masks = torch.zeros(1, 3, 128, 128, dtype=torch.bool)
    masks[:, 0, :, :64] = True  # the reference's left half; the sources' masks are not used
    batch = {"images": full_images, "K": K_full, "world_to_cam": world_to_cam, "masks": masks}
    outputs = {"depth": depth}
    off = self_supervised_loss(outputs, batch, PhotometricConfig(), scale=0.25)
    on_config = PhotometricConfig(use_object_masks=True)
    on = self_supervised_loss(outputs, batch, on_config, scale=0.25)
    small, K_small = downsample_views(full_images, K_full, 0.25)
    expected = photometric_loss(depth, small, K_small, world_to_cam, on_config, ref_mask=masks[:, 0, ::4, ::4])
    assert torch.equal(on["pc/total"], expected["total"]) and not torch.isclose(on["total"], off["total"])
    assert torch.equal(reference_mask(batch, 0.25, (32, 32)), masks[:, 0, ::4, ::4])
    with pytest.raises(UMVSError, match="use_object_masks: the batch has no 'masks'"):
        self_supervised_loss(outputs, {k: v for k, v in batch.items() if k != "masks"}, on_config, scale=0.25)


def test_the_switch_makes_the_stage_load_masks():
    config = preset("tiny_cpu", "pretrain")
    task = make_task(config)
    assert not task.dataset_config(config.data.train, load_gt=False).load_masks
    switched = replace(config, loss={"photometric": {"use_object_masks": True}})
    assert make_task(switched).dataset_config(switched.data.train, load_gt=False).load_masks


# --------------------------------------------------------------------------- fusion

SIZE = (24, 32)  # (h, w) of the depth maps and images
K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])


def _depth() -> np.ndarray:
    return np.full(SIZE, 400.0, dtype=np.float32) + np.arange(SIZE[1], dtype=np.float32)


def _left_half() -> np.ndarray:
    mask = np.zeros(SIZE, dtype=bool)
    mask[:, : SIZE[1] // 2] = True
    return mask


def test_fusion_drops_depth_outside_the_mask_only_when_asked():
    """Two cameras with the same pose (the round trip keeps every pixel); view 0's mask
    is its left half, view 1's is empty."""
    colors = np.full((*SIZE, 3), 0.5, np.float32)
    views = {
        0: FusionView(np.eye(4), K, _depth(), colors, mask=_left_half()),
        1: FusionView(np.eye(4), K, _depth(), colors, mask=np.zeros(SIZE, bool)),
    }
    pairs = {0: [(1, 1.0)], 1: [(0, 1.0)]}
    config = FusionConfig(min_consistent_views=1, confidence_threshold=0.0)
    assert fuse_views(views, pairs, config)["kept_per_view"] == {0: 24 * 32, 1: 24 * 32}
    masked = fuse_views(views, pairs, replace(config, use_object_masks=True))
    assert masked["kept_per_view"] == {0: 24 * 16, 1: 0}
    assert masked["pixels"][:, 0].max() == 15
    views[1].mask = None
    with pytest.raises(UMVSError, match="use_object_masks needs an object mask"):
        fuse_views(views, pairs, replace(config, use_object_masks=True))


@pytest.fixture()
def two_view_scene(tmp_path):
    """A test layout of two views with the same pose at twice the depth maps'
    resolution, their predictions, and masks: left half, then all."""
    layout = Layout(tmp_path / "data")
    K_image = K.copy()
    K_image[:2] *= 2
    for view in range(2):
        write_cam(layout.cam("s", view), Camera(np.eye(4), K_image, 300.0, 1.0))
        write_image(layout.image("s", view, ".png"), np.full((48, 64, 3), 0.5))
        write_depth_predictions(tmp_path / "pred", "s", view, _depth(), np.ones(SIZE, np.float32))
    write_pairs(layout.pair_file("s"), {0: [(1, 1.0)], 1: [(0, 1.0)]})
    write_object_mask(layout.object_mask("s", 0), np.repeat(np.repeat(_left_half(), 2, 0), 2, 1))
    write_object_mask(layout.object_mask("s", 1), np.ones((48, 64), bool))
    return layout, tmp_path / "pred"


def test_fuse_scene_reads_the_masks_of_the_layout(two_view_scene):
    layout, predictions = two_view_scene
    config = FusionConfig(min_consistent_views=1, confidence_threshold=0.5)
    off = fuse_scene(layout.root, "s", predictions, config, write=False)
    on = fuse_scene(layout.root, "s", predictions, replace(config, use_object_masks=True), write=False)
    assert off["kept_per_view"] == {0: 24 * 32, 1: 24 * 32}
    assert on["kept_per_view"] == {0: 24 * 16, 1: 24 * 32}


def test_fuse_scene_names_a_missing_or_wrong_mask(two_view_scene):
    layout, predictions = two_view_scene
    config = FusionConfig(min_consistent_views=1, confidence_threshold=0.0, use_object_masks=True)
    write_object_mask(layout.object_mask("s", 1), np.ones((24, 64), bool))
    with pytest.raises(DatasetFormatError, match=r"masks/00000001.png: expected a 64x48 \(W x H\) mask"):
        fuse_scene(layout.root, "s", predictions, config, write=False)
    layout.object_mask("s", 1).unlink()
    with pytest.raises(MissingFileError, match=r"masks/00000001.png: expected the object mask \(use_object_masks\) of view 1"):
        fuse_scene(layout.root, "s", predictions, config, write=False)
    assert fuse_scene(layout.root, "s", predictions, replace(config, use_object_masks=False), write=False)["num_points"] > 0


def test_evaluation_scores_each_cloud_by_the_masks_of_the_layout_and_the_table_shows_it(two_view_scene, tmp_path):
    """View 0's mask is its left half, view 1's the whole image: the right half's points
    leave view 0's mask (hull consistency about a half, the 3 px dilation included),
    and every mask pixel is hit at the depth maps' resolution (coverage 1)."""
    from jobs.evaluate import _log_fused, fuse_scan
    from jobs.pipeline import final_table
    from umvs.config import to_dict
    from umvs.eval.config import DTUMetricConfig
    from umvs.train.tracking import NullTracker

    layout, predictions = two_view_scene
    fusion = to_dict(FusionConfig(min_consistent_views=1, confidence_threshold=0.0))
    args = (str(layout.root), "s", str(predictions), fusion, None, to_dict(DTUMetricConfig()), str(tmp_path / "figures"))
    real = fuse_scan(*args)["real"]
    assert real["mask_coverage"] == pytest.approx(1.0) and real["hull_seen"] == 1.0
    assert 16 / 32 < real["hull_consistency"] <= (16 + 3) / 32, real  # the left half's columns, and a few of the dilation
    metrics = _log_fused(["s"], [fuse_scan(*args)], NullTracker())["metrics"]
    assert metrics["cloud/mask_coverage"] == real["mask_coverage"] and metrics["cloud/hull_consistency"] == real["hull_consistency"]
    table = final_table({"evaluation": {"pretrain": metrics}})
    assert table.splitlines()[0].split() == ["model", "in", "hull", "mask", "cov.", "points"]  # no dashes of DTU's scores
    assert table.splitlines()[1].split()[-3:] == [f"{real['hull_consistency']:.3g}", "1", "1536"]

    layout.object_mask("s", 1).unlink()  # a view without its mask: no mask scores
    assert fuse_scan(*args)["real"] == {}


def test_the_evaluations_tradeoff_scores_each_drops_cloud_as_the_main_one(two_view_scene, tmp_path):
    """``fuse_scan``'s trade-off: at drop 0 the main cloud's count and mask scores (the
    main fusion has no confidence test either). The confidence grows with the column,
    so drop 0.5 keeps each view's right half: half the points, and those of view 0 lie
    outside its mask (its left half). Pooled over scans the counts add up and the
    scores are means; the masks' scores are what the curves are compared by."""
    from jobs.evaluate import _log_fused, fuse_scan, pool_tradeoff, tradeoff_measures
    from umvs.config import to_dict
    from umvs.eval.config import DTUMetricConfig
    from umvs.train.tracking import NullTracker

    layout, predictions = two_view_scene
    ramp = np.broadcast_to((np.arange(SIZE[1], dtype=np.float32) + 1) / (SIZE[1] + 1), SIZE).copy()
    for view in range(2):
        write_depth_predictions(predictions, "s", view, _depth(), ramp)
    fusion = to_dict(FusionConfig(min_consistent_views=1, confidence_threshold=0.0))
    args = (str(layout.root), "s", str(predictions), fusion, None, to_dict(DTUMetricConfig()), str(tmp_path / "figures"))
    result = fuse_scan(*args, drops=[0.0, 0.5])
    loose, strict = result["tradeoff"]
    assert loose == {"drop": 0.0, "num_points": result["num_points"], **result["real"]}
    assert (strict["drop"], strict["num_points"]) == (0.5, result["num_points"] // 2)
    assert set(strict) == {"drop", "num_points", "hull_consistency", "hull_seen", "mask_coverage"}
    assert strict["hull_consistency"] < loose["hull_consistency"]
    assert fuse_scan(*args)["tradeoff"] == []

    pooled = pool_tradeoff([result["tradeoff"], [{"drop": 0.0, "num_points": 10, "hull_consistency": 1.0}, {"drop": 0.5, "num_points": 0}]])
    assert [entry["num_points"] for entry in pooled] == [result["num_points"] + 10, result["num_points"] // 2]
    assert pooled[0]["hull_consistency"] == pytest.approx((loose["hull_consistency"] + 1.0) / 2)
    assert pooled[1]["hull_consistency"] == strict["hull_consistency"]  # the empty cloud has no score to average
    logged = _log_fused(["s"], [result], NullTracker())
    assert logged["tradeoff"] == pool_tradeoff([result["tradeoff"]])
    assert [m.key for m in tradeoff_measures({"pretrain": logged["tradeoff"]})] == ["hull_consistency", "mask_coverage"]
    assert tradeoff_measures({"pretrain": logged["tradeoff"], "posttrain": [{"drop": 0.0, "num_points": 5}]}) is None
