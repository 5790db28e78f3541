"""L_pc / L'_pc (Eq. 3, 8) on analytic textured planes seen by 5 cameras."""

import math

import pytest
import torch

from umvs import config as cfg
from umvs import geometry
from umvs.errors import ConfigError, ShapeError
from umvs.losses.photometric import PhotometricConfig, downsample_views, photometric_loss

H, W, FOCAL = 40, 48, 60.0  # depth resolution ("1/4")
PLANE_Z = 500.0
# Source cameras translated parallel to the image plane: with R = I, FOCAL * 50 / 500
# = 6 pixels of disparity, a whole number, so warping at the true depth is exact.
OFFSETS = [(0.0, 0.0), (50.0, 0.0), (-50.0, 0.0), (0.0, 50.0), (0.0, -50.0)]
DEPTH_VALUES = torch.linspace(400.0, 600.0, 21)  # hypothesis planes, 10 mm apart


def _intrinsics(width=W, height=H, focal=FOCAL, dtype=torch.float64):
    return torch.tensor([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], dtype=dtype)


def _world_to_cam(center, dtype=torch.float64):
    T = torch.eye(4, dtype=dtype)
    T[:3, 3] = -torch.tensor(center, dtype=dtype)
    return T


def _texture(points):
    """Procedural colour of world points ``(N, 3)``, periods of ~6-12 pixels at z = 500."""
    x, y = points[:, 0], points[:, 1]
    return torch.stack(
        [
            0.5 + 0.3 * torch.sin(0.09 * x + 0.04 * y) + 0.1 * torch.cos(0.2 * y),
            0.5 + 0.3 * torch.cos(0.07 * y - 0.05 * x + 0.5),
            0.5 + 0.2 * torch.sin(0.11 * x) * torch.cos(0.08 * y),
        ],
        dim=-1,
    )


def _render(world_to_cam, K, height, width, normal=(0.0, 0.0, 1.0), plane_z=PLANE_Z):
    """Image (3, h, w) and depth (h, w) of the textured plane n·X = n·(0, 0, plane_z)."""
    normal = torch.tensor(normal, dtype=K.dtype)
    offset = normal[2] * plane_z
    cam_to_world = torch.linalg.inv(world_to_cam)
    rays = cam_to_world[:3, :3] @ (torch.linalg.inv(K) @ geometry.pixel_grid(height, width, dtype=K.dtype))
    origin = cam_to_world[:3, 3:4]
    t = (offset - normal @ origin) / (normal @ rays)  # camera z, since rays have z = 1 and R = I
    points = origin + rays * t
    return _texture(points.T).T.reshape(3, height, width), t.reshape(height, width)


def _scene(normal=(0.0, 0.0, 1.0), height=H, width=W, focal=FOCAL, dtype=torch.float64, offsets=OFFSETS):
    """A batch of one: images (1, V, 3, h, w), K, world_to_cam, reference depth (1, h, w)."""
    K = _intrinsics(width, height, focal, dtype)
    w2cs = [_world_to_cam((dx, dy, 0.0), dtype) for dx, dy in offsets]
    images, depths = zip(*(_render(w2c, K, height, width, normal) for w2c in w2cs))
    V = len(offsets)
    return (
        torch.stack(images).unsqueeze(0),
        K.expand(1, V, 3, 3).clone(),
        torch.stack(w2cs).unsqueeze(0),
        depths[0].unsqueeze(0),
    )


class TinyDepthNet(torch.nn.Module):
    """A "depth network" of one conv: depth and log Σ² from the reference image."""

    def __init__(self, dtype=torch.float64):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 2, 3, padding=1).to(dtype)

    def forward(self, image):
        out = self.conv(image)
        return PLANE_Z + 20.0 * torch.tanh(out[:, 0]), out[:, 1]


def _assert_grads(net):
    for name, param in net.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


class TestAnalyticPlanes:
    def test_zero_at_true_depth_on_fronto_parallel_plane(self):
        images, K, w2c, depth = _scene()
        out = photometric_loss(depth, images, K, w2c, PhotometricConfig())
        assert out["valid_ratio"] > 0.8
        assert out["total"].abs() < 1e-9, {k: float(v) for k, v in out.items()}
        assert out["reconstr"].abs() < 1e-10 and out["ssim"].abs() < 1e-10 and out["smooth"] == 0

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_true_depth_beats_two_planes_off_on_slanted_plane(self, dtype):
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0), dtype=dtype)
        interval = float(DEPTH_VALUES[1] - DEPTH_VALUES[0])
        outs = {shift: photometric_loss(depth + shift * interval, images, K, w2c) for shift in (-2, 0, 2)}
        losses = {shift: float(out["total"]) for shift, out in outs.items()}
        assert losses[0] < losses[-2] and losses[0] < losses[2], losses
        # the smoothness of a slanted plane is the same at every shift; the image terms
        # at the true depth are only the bilinear-interpolation error
        image_terms = {shift: float(24 * out["reconstr"] + 6 * out["ssim"]) for shift, out in outs.items()}
        assert image_terms[0] < 0.5 * min(image_terms[-2], image_terms[2]), image_terms

    def test_reconstruction_term_alone_also_prefers_the_true_depth(self):
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0))
        only = PhotometricConfig(ssim_weight=0.0, smooth_weight=0.0)
        at = lambda d: float(photometric_loss(d, images, K, w2c, only)["total"])  # noqa: E731
        assert at(depth) < at(depth + 20.0) and at(depth) < at(depth - 20.0)

    def test_valid_ratio_drops_when_warps_leave_the_images(self):
        images, K, w2c, depth = _scene()
        near = photometric_loss(depth * 0.2, images, K, w2c)["valid_ratio"]  # 30 px disparity
        assert near < photometric_loss(depth, images, K, w2c)["valid_ratio"]


class TestBestKViews:
    """Lighting changes: keeping the 3 best of 4 source views beats averaging them
    (2-pixel disparities, so that most pixels see all four views)."""

    OFFSETS = [(0.0, 0.0), (50 / 3, 0.0), (-50 / 3, 0.0), (0.0, 50 / 3), (0.0, -50 / 3)]

    @staticmethod
    def _mean_over(k):
        return PhotometricConfig(top_k=k, topk_reduction="mean", ssim_weight=0.0, smooth_weight=0.0)

    def test_brightness_change_in_one_view(self):
        images, K, w2c, depth = _scene(offsets=self.OFFSETS)
        images[:, 3] = images[:, 3] * 0.4  # a strong lighting change in source view 3
        best3 = float(photometric_loss(depth, images, K, w2c, self._mean_over(3))["total"])
        average = float(photometric_loss(depth, images, K, w2c, self._mean_over(4))["total"])
        assert best3 < 0.25 * average, (best3, average)

    def test_corrupted_region_in_one_view(self):
        images, K, w2c, depth = _scene(offsets=self.OFFSETS)
        generator = torch.Generator().manual_seed(0)
        images[:, 1, :, 5:30, 10:40] = torch.rand(3, 25, 30, generator=generator, dtype=images.dtype)
        best3 = float(photometric_loss(depth, images, K, w2c, self._mean_over(3))["total"])
        average = float(photometric_loss(depth, images, K, w2c, self._mean_over(4))["total"])
        assert best3 < 0.25 * average, (best3, average)

    def test_sum_reduction_is_k_times_mean_where_all_views_valid(self):
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0))
        depth = depth + 7.0
        base = dict(ssim_weight=0.0, smooth_weight=0.0, reconstr_weight=1.0, top_k=2)
        total_sum = photometric_loss(depth, images, K, w2c, PhotometricConfig(topk_reduction="sum", **base))["total"]
        total_mean = photometric_loss(depth, images, K, w2c, PhotometricConfig(topk_reduction="mean", **base))["total"]
        assert torch.allclose(total_sum, 2 * total_mean)

    def test_ssim_counts_only_the_first_source_views(self):
        images, K, w2c, depth = _scene()
        corrupted = images.clone()
        corrupted[:, 4] = 1.0 - corrupted[:, 4]  # not among the first 2 source views
        ssim_only = PhotometricConfig(reconstr_weight=0.0, smooth_weight=0.0, ssim_views=2)
        assert photometric_loss(depth, corrupted, K, w2c, ssim_only)["total"] < 1e-10
        corrupted[:, 2] = 1.0 - corrupted[:, 2]
        assert photometric_loss(depth, corrupted, K, w2c, ssim_only)["total"] > 1e-3


class TestAleatoric:
    def test_zero_log_var_halves_the_reconstruction_term(self):
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0))
        depth = depth + 10.0
        plain = photometric_loss(depth, images, K, w2c)
        weighted = photometric_loss(depth, images, K, w2c, log_var=torch.zeros_like(depth))
        assert torch.allclose(weighted["reconstr"], 0.5 * plain["reconstr"])
        assert torch.allclose(weighted["ssim"], plain["ssim"]) and torch.allclose(weighted["smooth"], plain["smooth"])

    def test_eq8_is_minimised_at_log_of_the_error(self):
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0))
        depth = depth + 10.0
        error = float(photometric_loss(depth, images, K, w2c, PhotometricConfig(top_k=3))["reconstr"])

        def at(s):
            return float(photometric_loss(depth, images, K, w2c, log_var=torch.full_like(depth, s))["reconstr"])

        best = math.log(error)
        assert at(best) < at(best - 0.5) and at(best) < at(best + 0.5)

    def test_log_var_far_below_the_limit_is_still_pushed_back_up(self):
        """A head that drove log Σ² far below the clamp (as on zero-error background)
        must still get the gradient that raises it once the error is real; a hard clamp
        gave it none, and the exp(limit) weight then blew post-training up."""
        images, K, w2c, depth = _scene(normal=(0.25, -0.15, 1.0))
        log_var = torch.full_like(depth, -50.0, requires_grad=True)
        out = photometric_loss(depth + 10.0, images, K, w2c, log_var=log_var)
        out["total"].backward()
        assert torch.isfinite(out["total"]) and float(out["reconstr"].detach()) < 1e5
        assert float(log_var.grad.sum()) < 0  # descending raises log Σ²

    def test_use_aleatoric_false_ignores_log_var(self):
        images, K, w2c, depth = _scene()
        off = PhotometricConfig(use_aleatoric=False)
        a = photometric_loss(depth + 5, images, K, w2c, off, log_var=torch.full_like(depth, 3.0))
        b = photometric_loss(depth + 5, images, K, w2c, off)
        assert torch.equal(a["total"], b["total"])


class TestGradients:
    def test_every_parameter_of_the_depth_net_gets_a_gradient(self):
        images, K, w2c, _ = _scene(normal=(0.25, -0.15, 1.0))
        net = TinyDepthNet()
        depth, log_var = net(images[:, 0])
        out = photometric_loss(depth, images, K, w2c, log_var=log_var)
        out["total"].backward()
        _assert_grads(net)
        assert not out["valid_ratio"].requires_grad


class TestBadInput:
    def _check_finite(self, depth, images, K, w2c, log_var=None):
        depth = depth.clone().requires_grad_(True)
        log_var = None if log_var is None else log_var.clone().requires_grad_(True)
        out = photometric_loss(depth, images, K, w2c, log_var=log_var)
        for name, value in out.items():
            assert torch.isfinite(value), name
        out["total"].backward()
        assert torch.isfinite(depth.grad).all()
        if log_var is not None:
            assert torch.isfinite(log_var.grad).all()
        return out

    def test_nan_and_inf_in_images(self):
        images, K, w2c, depth = _scene()
        images[:, 0, :, 3, 4] = math.nan
        images[:, 2, 1, 10:14, 20:30] = math.inf
        images[:, 3, 2, 0, :] = -math.inf
        out = self._check_finite(depth + 3, images, K, w2c, log_var=torch.zeros_like(depth))
        assert 0.5 < out["valid_ratio"] < 1
        # at the true depth, the non-finite pixels are masked out, not averaged in
        assert self._check_finite(depth, images, K, w2c)["total"] < 1e-9

    def test_nan_in_depth_and_log_var(self):
        images, K, w2c, depth = _scene()
        depth = depth.clone()
        depth[:, 5:9, 5:9] = math.nan
        depth[:, 0, 0] = math.inf
        log_var = torch.zeros_like(depth)
        log_var[:, 20, 20] = math.nan
        log_var[:, 21, 21] = -1e4  # would overflow exp(-log_var)
        self._check_finite(depth, images, K, w2c, log_var)

    @pytest.mark.parametrize("bad_depth", [-500.0, 0.0, 1e-3, 1e8, 3e38])
    def test_depth_outside_the_hypothesis_range(self, bad_depth):
        images, K, w2c, depth = _scene(dtype=torch.float32)  # float32: 3e38 would overflow K·T·X
        self._check_finite(torch.full_like(depth, bad_depth), images, K, w2c, torch.zeros_like(depth))

    def test_all_invalid_gives_a_finite_zero_reconstruction(self):
        images, K, w2c, depth = _scene()
        out = self._check_finite(-torch.ones_like(depth), images, K, w2c, torch.zeros_like(depth))
        assert out["valid_ratio"] == 0 and out["reconstr"] == 0 and out["ssim"] == 0 and out["total"] == 0

    def test_non_finite_cameras_mask_the_sample(self):
        images, K, w2c, depth = _scene()
        K = K.clone()
        K[0, 2, 0, 0] = math.nan
        out = self._check_finite(depth + 3, images, K, w2c)
        assert out["valid_ratio"] == 0

    def test_all_nan_images(self):
        images, K, w2c, depth = _scene()
        out = self._check_finite(depth, torch.full_like(images, math.nan), K, w2c)
        assert out["total"] == 0

    def test_shape_errors(self):
        images, K, w2c, depth = _scene()
        with pytest.raises(ShapeError, match="images"):
            photometric_loss(depth[:, ::2, ::2], images, K, w2c)
        with pytest.raises(ShapeError, match="V >= 2"):
            photometric_loss(depth, images[:, :1], K[:, :1], w2c[:, :1])
        with pytest.raises(ShapeError, match="log_var"):
            photometric_loss(depth, images, K, w2c, log_var=depth[0])
        with pytest.raises(ShapeError, match="K"):
            photometric_loss(depth, images, K[:, :3], w2c)


class TestDownsampleViews:
    def test_plain_subsampling_matches_a_direct_low_resolution_render(self):
        K_full = _intrinsics(4 * W, 4 * H, 4 * FOCAL).clone()
        K_full[0, 2], K_full[1, 2] = 93.0, 77.0
        w2c = _world_to_cam((50.0, 0.0, 0.0))
        full, _ = _render(w2c, K_full, 4 * H, 4 * W, normal=(0.25, -0.15, 1.0))
        small, K_small = downsample_views(full[None, None], K_full[None, None], 0.25, antialias=False)
        direct, _ = _render(w2c, K_small[0, 0], H, W, normal=(0.25, -0.15, 1.0))
        assert small.shape == (1, 1, 3, H, W)
        assert torch.allclose(small[0, 0], direct, atol=1e-9)
        assert torch.allclose(K_small[0, 0], geometry.scale_intrinsics(K_full, 0.25))

    @pytest.mark.parametrize("scale", [0.25, 0.5, 0.4])
    def test_antialiasing_does_not_shift_the_image(self, scale):
        """A linear ramp survives the centred tent blur: output pixel i is input i/scale."""
        height, width = 41, 53
        rows, cols = torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64)
        v, u = torch.meshgrid(rows, cols, indexing="ij")
        ramp = torch.stack([0.01 * u, 0.02 * v, 0.01 * u + 0.005 * v])[None, None]
        small, _ = downsample_views(ramp, torch.eye(3, dtype=torch.float64)[None, None], scale, antialias=True)
        h, w = small.shape[-2:]
        assert (h, w) == (math.floor((height - 1) * scale) + 1, math.floor((width - 1) * scale) + 1)
        vs, us = torch.meshgrid(torch.arange(h) / scale, torch.arange(w) / scale, indexing="ij")
        expected = torch.stack([0.01 * us, 0.02 * vs, 0.01 * us + 0.005 * vs]).to(torch.float64)
        margin = 2  # replicate padding bends the ramp within the blur radius of the border
        inner = (slice(None), slice(margin, -margin), slice(margin, -margin))
        assert torch.allclose(small[0, 0][inner], expected[inner], atol=1e-9)

    def test_identity_scale_and_errors(self):
        images, K = torch.rand(1, 2, 3, 8, 8), torch.eye(3).expand(1, 2, 3, 3)
        assert downsample_views(images, K, 1.0)[0] is images
        with pytest.raises(ShapeError):
            downsample_views(images[0], K, 0.5)
        with pytest.raises(ConfigError):
            downsample_views(images, K, 0.0)


class TestConfig:
    def test_defaults_are_the_authors(self):
        c = PhotometricConfig()
        assert (c.reconstr_weight, c.ssim_weight, c.smooth_weight, c.top_k, c.ssim_views) == (24.0, 6.0, 0.18, 3, 2)
        assert (c.image_weight, c.gradient_weight, c.ssim_c1, c.ssim_c2) == (0.5, 0.5, 0.01**2, 0.03**2)

    def test_round_trip_and_validation(self):
        c = PhotometricConfig(top_k=2, topk_reduction="mean")
        assert cfg.from_dict(PhotometricConfig, cfg.to_dict(c)) == c
        with pytest.raises(ConfigError, match="top_k"):
            PhotometricConfig(top_k=0)
        with pytest.raises(ConfigError, match="ssim_window"):
            PhotometricConfig(ssim_window=4)
        with pytest.raises(ConfigError, match="topk_reduction"):
            cfg.from_dict(PhotometricConfig, {"topk_reduction": "max"})
