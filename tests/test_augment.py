"""Post-training augmentations: seeded photometric ops that leave K alone, and
crop / resize that move K (and the pseudo label) with the pixels."""

import pytest
import torch

from umvs import config as cfg
from umvs import geometry
from umvs.data.augment import (
    AugmentConfig,
    CropBox,
    augment_views,
    crop_map,
    crop_views,
    random_crop_box,
    resize_map,
    resize_views,
)
from umvs.errors import ConfigError, ShapeError

V, H, W = 3, 32, 40
ONLY_MASK = AugmentConfig(
    brightness=0.0,
    contrast=0.0,
    saturation=0.0,
    gamma_range=(1.0, 1.0),
    noise_std=0.0,
    mask_probability=1.0,
    mask_size_range=(0.25, 0.25),
    mask_fill=0.0,
)


def _views(batch=None, seed=0):
    generator = torch.Generator().manual_seed(seed)
    shape = (V, 3, H, W) if batch is None else (batch, V, 3, H, W)
    return 0.1 + 0.8 * torch.rand(shape, generator=generator), torch.eye(3).expand(*shape[:-3], 3, 3).clone()


def _content(u, v):
    """A smooth image function of continuous pixel coordinates, 3 channels."""
    return torch.stack([0.5 + 0.4 * torch.sin(0.11 * u + 0.05 * v), 0.3 + 0.01 * u, 0.2 + 0.015 * v])


def _image(height, width, linear=False, dtype=torch.float64):
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    if linear:
        return torch.stack([0.01 * u, 0.02 * v, 0.3 + 0.004 * u - 0.003 * v])
    return _content(u, v)


def _points_and_K(dtype=torch.float64):
    """3-D points in front of a camera and a K with skew-free, off-centre principal point."""
    K = torch.tensor([[55.0, 0, 37.3], [0, 52.0, 29.1], [0, 0, 1]], dtype=dtype)
    generator = torch.Generator().manual_seed(4)
    uv = torch.rand(2, 50, generator=generator, dtype=dtype) * torch.tensor([[60.0], [44.0]], dtype=dtype) + 10
    z = 300 + 200 * torch.rand(1, 50, generator=generator, dtype=dtype)
    points = torch.linalg.inv(K) @ torch.cat([uv, torch.ones_like(z)]) * z
    return points, K


def _project(points, K):
    return geometry.project(points.unsqueeze(0), K.unsqueeze(0))[0][0]  # (2, N)


def _inside(pixels, height, width, margin):
    u, v = pixels
    return (u >= margin) & (u <= width - 1 - margin) & (v >= margin) & (v <= height - 1 - margin)


def _sample(image, pixels):
    return geometry.sample(image.unsqueeze(0), pixels.reshape(1, 2, 1, -1))[0, :, 0]  # (C, N)


class TestPhotometric:
    def test_same_seed_same_output_and_k_unchanged(self):
        images, K = _views()
        a, K_a = augment_views(images, K, AugmentConfig(), seed=11)
        b, K_b = augment_views(images, K, AugmentConfig(), seed=11)
        assert torch.equal(a, b) and torch.equal(K_a, K) and torch.equal(K_b, K)
        assert a.shape == images.shape and a.dtype == images.dtype
        assert a.min() >= 0 and a.max() <= 1

    def test_different_seeds_and_views_differ(self):
        images, K = _views()
        a, _ = augment_views(images, K, AugmentConfig(), seed=1)
        b, _ = augment_views(images, K, AugmentConfig(), seed=2)
        assert not torch.equal(a, b)
        same = images[:1].expand(V, 3, H, W)
        c, _ = augment_views(same, K, AugmentConfig(), seed=1)
        assert not torch.equal(c[0], c[1]) and not torch.equal(c[1], c[2])
        assert not torch.equal(a, augment_views(images, K, AugmentConfig(seed=9), seed=1)[0])

    def test_batch_samples_match_single_calls(self):
        images, K = _views(batch=2)
        batched, _ = augment_views(images, K, AugmentConfig(), seed=5)
        assert torch.equal(batched[0], augment_views(images[0], K[0], AugmentConfig(), seed=5)[0])
        assert torch.equal(batched[1], augment_views(images[1], K[1], AugmentConfig(), seed=6)[0])
        explicit, _ = augment_views(images, K, AugmentConfig(), seed=[6, 5])
        assert torch.equal(explicit[0], augment_views(images[0], K[0], AugmentConfig(), seed=6)[0])

    def test_masking_touches_one_rectangle_only(self):
        images, K = _views()
        out, K_out = augment_views(images, K, ONLY_MASK, seed=3)
        assert torch.equal(K_out, K)
        for view in range(V):
            changed = (out[view] != images[view]).any(0)
            rows, cols = changed.any(1).nonzero(), changed.any(0).nonzero()
            assert changed.sum() == 8 * 10  # 0.25 H x 0.25 W
            assert rows.max() - rows.min() + 1 == 8 and cols.max() - cols.min() + 1 == 10
            assert (out[view][:, changed] == 0).all()

    def test_reference_can_be_left_alone(self):
        images, K = _views()
        out, _ = augment_views(images, K, AugmentConfig(augment_reference=False), seed=3)
        assert torch.equal(out[0], images[0]) and not torch.equal(out[1], images[1])

    def test_jitter_ops_do_what_they_say(self):
        images, K = _views()
        bright = AugmentConfig(brightness=0.5, contrast=0.0, saturation=0.0, gamma_range=(1.0, 1.0), noise_std=0.0, mask_probability=0.0)
        out, _ = augment_views(images * 0.5, K, bright, seed=0)
        ratio = out / (images * 0.5)  # a single factor per view, in [0.5, 1.5]
        for view in range(V):
            assert torch.allclose(ratio[view], ratio[view].flatten()[0].expand_as(ratio[view]), atol=1e-5)
            assert 0.5 <= ratio[view].flatten()[0] <= 1.5
        grey = AugmentConfig(brightness=0.0, contrast=0.0, saturation=0.0, gamma_range=(2.0, 2.0), noise_std=0.0, mask_probability=0.0)
        assert torch.allclose(augment_views(images, K, grey, seed=0)[0], images**2, atol=1e-6)

    def test_errors(self):
        images, K = _views()
        with pytest.raises(ShapeError, match="K"):
            augment_views(images, K[:2], AugmentConfig())
        with pytest.raises(ShapeError, match="images"):
            augment_views(images[:, :2], K, AugmentConfig())
        with pytest.raises(ConfigError, match="seed"):
            augment_views(images.unsqueeze(0), K.unsqueeze(0), AugmentConfig(), seed=[1, 2])


class TestGeometric:
    def test_crop_reprojects_points_onto_the_same_content(self):
        points, K = _points_and_K()
        image = _image(64, 80)
        box = CropBox(top=5, left=7, height=50, width=66)
        cropped, K_crop = crop_views(image, K, box)
        before = _sample(image, _project(points, K))
        after_pixels = _project(points, K_crop)
        inside = _inside(after_pixels, box.height, box.width, 0)
        assert inside.sum() > 30
        after = _sample(cropped, after_pixels)
        assert torch.allclose(before[:, inside], after[:, inside], atol=1e-9)
        assert torch.equal(K_crop[:, :2][[0, 1], [0, 1]], K[[0, 1], [0, 1]])  # focal lengths unchanged

    @pytest.mark.parametrize("scale,antialias", [(0.5, False), (0.5, True), (0.25, True), (0.6, False), (1.5, False)])
    def test_resize_reprojects_points_onto_the_same_content(self, scale, antialias):
        """Linear content: bilinear sampling and the centred tent blur reproduce it
        exactly, so any shift of the pixel grid against K would show."""
        points, K = _points_and_K()
        image = _image(64, 80, linear=True)
        resized, K_resized = resize_views(image, K, scale, antialias=antialias)
        assert resized.shape[-2:] == (int((64 - 1) * scale) + 1, int((80 - 1) * scale) + 1)
        before = _sample(image, _project(points, K))
        pixels = _project(points, K_resized)
        margin = 4 * scale + 1  # the blur's replicate padding bends the ramp near the border
        h, w = resized.shape[-2:]
        inside = _inside(pixels, h, w, margin)
        assert inside.sum() > 20
        assert torch.allclose(before[:, inside], _sample(resized, pixels)[:, inside], atol=1e-9)

    def test_resize_of_smooth_content_is_close(self):
        points, K = _points_and_K()
        image = _image(64, 80)
        resized, K_resized = resize_views(image, K, 0.5, antialias=False)
        pixels = _project(points, K_resized)
        assert torch.allclose(_sample(image, _project(points, K)), _sample(resized, pixels), atol=0.02)

    def test_pseudo_label_follows_the_crop(self):
        """A ¼-resolution map cropped with the image box equals the full map of the
        cropped image at ¼: crop then subsample == subsample then crop_map."""
        generator = torch.Generator().manual_seed(0)
        depth_full = 400 + 100 * torch.rand(2, 64, 80, generator=generator)
        box = random_crop_box(64, 80, 48, 56, seed=3, multiple=4)
        assert box.top % 4 == 0 and box.left % 4 == 0
        cropped_then_quarter = depth_full[:, box.top : box.top + 48, box.left : box.left + 56][:, ::4, ::4]
        assert torch.equal(crop_map(depth_full[:, ::4, ::4], box, 0.25), cropped_then_quarter)
        with pytest.raises(ConfigError, match="whole pixels"):
            crop_map(depth_full[:, ::4, ::4], CropBox(2, 0, 48, 56), 0.25)

    def test_pseudo_label_follows_the_resize(self):
        generator = torch.Generator().manual_seed(0)
        depth_full = 400 + 100 * torch.rand(1, 64, 80, generator=generator)
        # the ¼ map of the half-size image is the full map at 1/8
        assert torch.equal(resize_map(depth_full[:, ::4, ::4], 0.5), depth_full[:, ::8, ::8])
        assert resize_map(depth_full, 0.6).shape == (1, 38, 48)
        assert resize_map(depth_full, 2.0, size=(128, 160)).shape == (1, 128, 160)

    def test_random_crop_box_is_seeded_and_inside(self):
        boxes = {random_crop_box(64, 80, 40, 40, seed=s, multiple=4) for s in range(20)}
        assert len(boxes) > 3
        assert random_crop_box(64, 80, 40, 40, seed=7) == random_crop_box(64, 80, 40, 40, seed=7)
        for box in boxes:
            assert 0 <= box.top <= 24 and 0 <= box.left <= 40
        with pytest.raises(ConfigError):
            random_crop_box(64, 80, 70, 40, seed=0)

    def test_crop_errors(self):
        with pytest.raises(ShapeError):
            crop_views(torch.rand(3, 10, 10), torch.eye(3), CropBox(5, 5, 6, 2))


def test_config_round_trip_and_validation():
    c = AugmentConfig(gamma_range=(0.9, 1.1), seed=4)
    assert cfg.from_dict(AugmentConfig, cfg.to_dict(c)) == c
    with pytest.raises(ConfigError, match="gamma_range"):
        AugmentConfig(gamma_range=(1.5, 1.0))
    with pytest.raises(ConfigError, match="mask_probability"):
        AugmentConfig(mask_probability=2.0)
    with pytest.raises(ConfigError, match="brightness"):
        cfg.from_dict(AugmentConfig, {"brightness": 1.5})
