"""L_fc (Eq. 4-6) and the forward-backward occlusion mask (Eq. 5) on analytic scenes:
a fronto-parallel plane, and a box in front of a background plane."""

import math

import pytest
import torch

from umvs import config as cfg
from umvs import geometry
from umvs.errors import ConfigError, ShapeError
from umvs.losses.flow_depth import FlowDepthConfig, flow_depth_loss
from umvs.losses.occlusion import forward_backward_occlusion

H, W, FOCAL = 40, 48, 60.0
BACKGROUND_Z, BOX_Z, BOX_HALF = 600.0, 400.0, 40.0  # the box's front face: |x|, |y| <= 40 at z = 400


def _intrinsics(dtype=torch.float64):
    return torch.tensor([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]], dtype=dtype)


def _world_to_cam(center, dtype=torch.float64):
    T = torch.eye(4, dtype=dtype)
    T[:3, 3] = -torch.tensor(center, dtype=dtype)
    return T


def _rays(K):
    return torch.linalg.inv(K) @ geometry.pixel_grid(H, W, dtype=K.dtype)  # (3, HW), z = 1, R = I


def _box_depth(center, K):
    """Depth (h, w) of the box-over-background scene from a camera at ``center`` (R = I)."""
    rays, origin = _rays(K), torch.tensor(center, dtype=K.dtype).reshape(3, 1)
    at_box = origin + rays * (BOX_Z - origin[2])
    on_box = (at_box[0].abs() <= BOX_HALF) & (at_box[1].abs() <= BOX_HALF)
    return torch.where(on_box, BOX_Z - origin[2], BACKGROUND_Z - origin[2]).reshape(H, W)


def _geometric_occlusion(ref_center, src_center, K):
    """Reference pixels whose surface point is hidden from the source camera by the box,
    and those whose point projects inside the source image."""
    depth = _box_depth(ref_center, K).reshape(1, -1)
    points = torch.tensor(ref_center, dtype=K.dtype).reshape(3, 1) + _rays(K) * depth  # world
    src = torch.tensor(src_center, dtype=K.dtype).reshape(3, 1)
    t = (BOX_Z - src[2]) / (points[2] - src[2])  # where the segment source -> point crosses z = 400
    crossing = src + (points - src) * t
    hidden = (points[2] > BOX_Z + 1e-6) & (crossing[0].abs() <= BOX_HALF) & (crossing[1].abs() <= BOX_HALF)
    pixels, _ = geometry.project((points - src).unsqueeze(0), K.unsqueeze(0))
    u, v = pixels[0]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return hidden.reshape(H, W), inside.reshape(H, W)


def _scene(centers, depth_fn, dtype=torch.float64):
    """GT depth (1, h, w), K (1, V, 3, 3), world_to_cam (1, V, 4, 4) and the flows that the
    GT depths induce (Depth2Flow of each view's own GT depth), (1, V-1, 2, h, w)."""
    K = _intrinsics(dtype)
    w2c = torch.stack([_world_to_cam(c, dtype) for c in centers])
    depths = [depth_fn(c, K) for c in centers]
    fw, bw = [], []
    for j in range(1, len(centers)):
        ref_to_src = geometry.relative_transform(w2c[:1], w2c[j : j + 1])
        fw.append(geometry.depth_to_flow(depths[0][None], K[None], K[None], ref_to_src))
        bw.append(geometry.depth_to_flow(depths[j][None], K[None], K[None], torch.linalg.inv(ref_to_src)))
    V = len(centers)
    return depths[0][None], K.expand(1, V, 3, 3).clone(), w2c[None], torch.stack(fw, 1), torch.stack(bw, 1)


def _plane_depth(z):
    return lambda center, K: torch.full((H, W), z - center[2], dtype=K.dtype)


class TinyDepthNet(torch.nn.Module):
    def __init__(self, dtype=torch.float64):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 1, 3, padding=1).to(dtype)

    def forward(self, image):
        return 500.0 + 30.0 * torch.tanh(self.conv(image)[:, 0])


def _nonoccluded(flow_fw, flow_bw, **alphas):
    """Eq. 5's mask as L_fc computes it (non-finite flows occluded, no separate inside test), True = kept."""
    return ~forward_backward_occlusion(flow_fw, flow_bw, **alphas, outside_is_occluded=False, require_finite=True)


class TestOcclusionMask:
    def test_marks_the_geometrically_occluded_pixels(self):
        ref, src = (0.0, 0.0, 0.0), (100.0, 0.0, 0.0)
        _, _, _, fw, bw = _scene([ref, src], _box_depth)
        nonoccluded = _nonoccluded(fw[:, 0], bw[:, 0])[0, 0]
        hidden, inside = _geometric_occlusion(ref, src, _intrinsics())
        assert hidden.sum() >= 40  # a real occlusion band: 5 px wide, 12 rows
        predicted = ~nonoccluded & inside
        truth = hidden & inside
        iou = (predicted & truth).sum() / (predicted | truth).sum()
        assert iou > 0.5, float(iou)
        assert iou > 0.9, float(iou)  # in fact almost exact on this scene

    def test_matches_outside_the_source_are_occluded(self):
        fw = torch.ones(1, 2, 4, 4)  # one pixel right and down
        assert _nonoccluded(fw, -fw)[0, 0].int().tolist() == [[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]]
        assert not _nonoccluded(fw, fw)[0, 0, 1, 1]

    def test_consistent_flows_are_not_occluded(self):
        fw = torch.zeros(2, 2, 8, 9)
        fw[:, 0] = 1.5
        assert _nonoccluded(fw, -fw)[..., :, :7].all()

    def test_threshold_is_eq5(self):
        """|F + B|² > alpha1 (|F|² + |B|²) + alpha2, with B sampled at p + F (here F = 0)."""
        fw = torch.zeros(1, 2, 4, 4)
        bw = torch.zeros(1, 2, 4, 4)
        bw[:, 0] = 0.7  # |F + B|² = 0.49 <= 0.01 * 0.49 + 0.5
        assert _nonoccluded(fw, bw).all()
        bw[:, 0] = 0.72  # 0.5184 > 0.505
        assert not _nonoccluded(fw, bw).any()
        assert _nonoccluded(fw, bw, alpha1=0.01, alpha2=0.6).all()

    def test_batched_views_shape_and_non_finite_flows(self):
        fw = torch.zeros(2, 3, 2, 6, 7)
        bw = torch.zeros(2, 3, 2, 6, 7)
        fw[0, 1, 0, 2, 2] = math.nan
        bw[1, 2, 1, 4, 4] = math.inf
        mask = _nonoccluded(fw, bw)
        assert mask.shape == (2, 3, 1, 6, 7) and mask.dtype == torch.bool
        assert not mask[0, 1, 0, 2, 2] and not mask[1, 2, 0, 4, 4]
        assert mask.sum() == mask.numel() - 2

    def test_shape_errors(self):
        with pytest.raises(ShapeError, match="flow_fw"):
            forward_backward_occlusion(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4))
        with pytest.raises(ShapeError, match="flow_bw"):
            forward_backward_occlusion(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 5))


class TestFlowDepthLoss:
    CENTERS = [(0.0, 0.0, 0.0), (100.0, 0.0, 0.0), (-60.0, 30.0, 0.0), (0.0, -80.0, 20.0)]

    def test_zero_with_gt_flow_and_gt_depth(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        out = flow_depth_loss(depth, K, w2c, fw, bw)
        assert out["valid_ratio"] > 0.8
        assert out["total"] < 1e-9

    def test_grows_with_the_depth_error(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        losses = [float(flow_depth_loss(depth + delta, K, w2c, fw, bw)["total"]) for delta in (0.0, 10.0, 40.0)]
        assert losses[0] < losses[1] < losses[2]

    def test_min_over_source_views_rejects_a_wrong_view(self):
        """View 2's flows are self-consistent but belong to a plane at 550, not 500: the
        per-pixel minimum keeps view 1 wherever it is valid."""
        centers = [(0.0, 0.0, 0.0), (40.0, 0.0, 0.0), (-40.0, 0.0, 0.0)]
        depth, K, w2c, fw, bw = _scene(centers, _plane_depth(500.0))
        _, _, _, fw_wrong, bw_wrong = _scene(centers, _plane_depth(550.0))
        fw[:, 1], bw[:, 1] = fw_wrong[:, 1], bw_wrong[:, 1]
        both = float(flow_depth_loss(depth, K, w2c, fw, bw)["total"])
        wrong_only = float(flow_depth_loss(depth, K[:, [0, 2]], w2c[:, [0, 2]], fw[:, 1:], bw[:, 1:])["total"])
        assert wrong_only > 0.3  # 4.8 px vs 4.4 px of disparity
        assert both < 0.15 * wrong_only, (both, wrong_only)

    def test_every_parameter_of_the_depth_net_gets_a_gradient(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        net = TinyDepthNet()
        image = torch.rand(1, 3, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        flow_depth_loss(net(image), K, w2c, fw, bw)["total"].backward()
        for name, param in net.named_parameters():
            assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0, name

    def test_sample_mask_drops_samples(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        two = lambda t: torch.cat([t, t])  # noqa: E731
        wrong = torch.cat([depth, depth + 30.0])
        out = flow_depth_loss(wrong, two(K), two(w2c), two(fw), two(bw), sample_mask=torch.tensor([True, False]))
        assert out["total"] < 1e-9

    def test_config_defaults_and_validation(self):
        c = FlowDepthConfig()
        assert (c.weight, c.alpha1, c.alpha2) == (0.1, 0.01, 0.5)
        assert cfg.from_dict(FlowDepthConfig, cfg.to_dict(c)) == c
        with pytest.raises(ConfigError, match="alpha2"):
            FlowDepthConfig(alpha2=-1.0)


class TestBadInput:
    CENTERS = TestFlowDepthLoss.CENTERS

    def _finite(self, depth, K, w2c, fw, bw):
        depth = depth.clone().requires_grad_(True)
        out = flow_depth_loss(depth, K, w2c, fw, bw)
        assert all(torch.isfinite(v) for v in out.values())
        out["total"].backward()
        assert torch.isfinite(depth.grad).all()
        return out

    def test_nan_and_inf_in_flows_and_depth(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        fw, bw, depth = fw.clone(), bw.clone(), depth.clone()
        fw[0, 0, :, 3:6, 3:6] = math.nan
        bw[0, 1, 0, 10:12, :] = math.inf
        fw[0, 2, 1, 0, 0] = -math.inf
        depth[0, 20, 20] = math.nan
        out = self._finite(depth + 5.0, K, w2c, fw, bw)
        assert 0 < out["valid_ratio"] < 1
        assert self._finite(depth, K, w2c, fw, bw)["total"] < 1e-9

    @pytest.mark.parametrize("bad_depth", [-500.0, 0.0, 1e-3, 1e8, 3e38])
    def test_depth_outside_the_hypothesis_range(self, bad_depth):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth, dtype=torch.float32)
        self._finite(torch.full_like(depth, bad_depth), K, w2c, fw, bw)

    def test_all_invalid_gives_a_finite_zero(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        out = self._finite(depth, K, w2c, torch.full_like(fw, math.nan), bw)
        assert out["total"] == 0 and out["valid_ratio"] == 0

    def test_shape_errors(self):
        depth, K, w2c, fw, bw = _scene(self.CENTERS, _box_depth)
        full_res = torch.zeros(1, 3, 2, 4 * H, 4 * W, dtype=fw.dtype)
        with pytest.raises(ShapeError, match="depth's resolution"):
            flow_depth_loss(depth, K, w2c, full_res, full_res)
        with pytest.raises(ShapeError, match="flow_bw"):
            flow_depth_loss(depth, K, w2c, fw, bw[:, :2])
        with pytest.raises(ShapeError, match="world_to_cam"):
            flow_depth_loss(depth, K, w2c[:, :2], fw, bw)
