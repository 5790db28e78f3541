"""L_ssp / L'_ssp (Eq. 7, 9): full-resolution images, ¼-resolution depth and flows."""

import math

import pytest
import torch

from umvs import geometry
from umvs.errors import ShapeError, UMVSError
from umvs.losses.combined import self_supervised_loss
from umvs.losses.flow_depth import FlowDepthConfig
from umvs.losses.photometric import PhotometricConfig

H, W, FOCAL = 20, 24, 60.0  # depth resolution; images are 4x larger
SCALE = 0.25
PLANE_Z = 500.0
CENTERS = [(0.0, 0.0, 0.0), (50.0, 0.0, 0.0), (0.0, -50.0, 0.0), (-50.0, 50.0, 0.0)]  # 6-px disparities at ¼


def _texture(points):
    x, y = points[:, 0], points[:, 1]
    return torch.stack(
        [
            0.5 + 0.3 * torch.sin(0.09 * x + 0.04 * y),
            0.5 + 0.3 * torch.cos(0.07 * y - 0.05 * x + 0.5),
            0.5 + 0.2 * torch.sin(0.11 * x) * torch.cos(0.08 * y),
        ],
        dim=-1,
    )


def _scene(dtype=torch.float64):
    """A fronto-parallel textured plane at z = 500: the batch (full-resolution images)
    and the ¼-resolution GT depth (1, h, w)."""
    K_low = torch.tensor([[FOCAL, 0, 11.25], [0, FOCAL, 9.75], [0, 0, 1]], dtype=dtype)
    K_full = geometry.scale_intrinsics(K_low, 1 / SCALE)
    images, w2cs = [], []
    for center in CENTERS:
        w2c = torch.eye(4, dtype=dtype)
        w2c[:3, 3] = -torch.tensor(center, dtype=dtype)
        rays = torch.linalg.inv(K_full) @ geometry.pixel_grid(4 * H, 4 * W, dtype=dtype)
        points = torch.tensor(center, dtype=dtype).reshape(3, 1) + rays * PLANE_Z
        images.append(_texture(points.T).T.reshape(3, 4 * H, 4 * W))
        w2cs.append(w2c)
    V = len(CENTERS)
    batch = {
        "images": torch.stack(images)[None],
        "K": K_full.expand(1, V, 3, 3).clone(),
        "world_to_cam": torch.stack(w2cs)[None],
    }
    depth = torch.full((1, H, W), PLANE_Z, dtype=dtype)
    fw, bw = [], []
    K1 = K_low[None]
    for j in range(1, V):
        ref_to_src = geometry.relative_transform(batch["world_to_cam"][:, 0], batch["world_to_cam"][:, j])
        fw.append(geometry.depth_to_flow(depth, K1, K1, ref_to_src))
        bw.append(geometry.depth_to_flow(depth, K1, K1, torch.linalg.inv(ref_to_src)))
    batch["flow_fw"], batch["flow_bw"] = torch.stack(fw, 1), torch.stack(bw, 1)
    return batch, depth


EXACT = PhotometricConfig(downsample_antialias=False)


def test_total_is_eq7_and_terms_are_prefixed():
    batch, depth = _scene()
    out = self_supervised_loss({"depth": depth + 10.0}, batch, EXACT, FlowDepthConfig(weight=0.1), scale=SCALE)
    expected = {"pc/total", "pc/reconstr", "pc/ssim", "pc/smooth", "pc/valid_ratio", "fc/total", "fc/valid_ratio"}
    assert expected <= set(out)
    assert torch.allclose(out["total"], out["pc/total"] + 0.1 * out["fc/total"])
    assert out["fc/total"] > 0


def test_eq9_with_log_var():
    batch, depth = _scene()
    with_var = self_supervised_loss({"depth": depth + 10.0, "log_var": torch.zeros_like(depth)}, batch, EXACT, scale=SCALE)
    without = self_supervised_loss({"depth": depth + 10.0}, batch, EXACT, scale=SCALE)
    assert torch.allclose(with_var["pc/reconstr"], 0.5 * without["pc/reconstr"])
    assert torch.allclose(with_var["fc/total"], without["fc/total"])


def test_zero_at_the_true_depth_with_exact_downsampling():
    batch, depth = _scene()
    out = self_supervised_loss({"depth": depth}, batch, EXACT, scale=SCALE)
    assert out["pc/valid_ratio"] > 0.5
    assert out["total"] < 1e-9, {k: float(v) for k, v in out.items()}


@pytest.mark.parametrize("antialias", [True, False])
def test_true_depth_beats_two_planes_off(antialias):
    batch, depth = _scene()
    photometric = PhotometricConfig(downsample_antialias=antialias)
    at = lambda d: float(self_supervised_loss({"depth": d}, batch, photometric, scale=SCALE)["total"])  # noqa: E731
    assert at(depth) < at(depth - 20.0) and at(depth) < at(depth + 20.0)


def test_without_flows_it_is_the_photometric_loss():
    batch, depth = _scene()
    del batch["flow_fw"], batch["flow_bw"]
    out = self_supervised_loss({"depth": depth + 10.0}, batch, EXACT, scale=SCALE)
    assert "fc/total" not in out and torch.equal(out["total"], out["pc/total"])


@pytest.mark.parametrize("term", ["photometric", "flow"])
def test_gradients_reach_every_parameter_through_each_term(term):
    batch, _ = _scene()
    torch.manual_seed(0)
    net = torch.nn.Conv2d(3, 2, 3, padding=1, stride=4).to(torch.float64)  # 4x smaller: depth resolution
    out = net(batch["images"][:, 0])
    outputs = {"depth": PLANE_Z + 20 * torch.tanh(out[:, 0]), "log_var": out[:, 1]}
    if term == "photometric":
        photometric, flow = PhotometricConfig(), FlowDepthConfig(weight=0.0)
    else:
        photometric = PhotometricConfig(reconstr_weight=0.0, ssim_weight=0.0, smooth_weight=0.0)
        flow = FlowDepthConfig()
    self_supervised_loss(outputs, batch, photometric, flow, scale=SCALE)["total"].backward()
    for name, param in net.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0, name


def test_bad_input_stays_finite():
    batch, depth = _scene()
    batch["images"] = batch["images"].clone()
    batch["images"][0, 1, :, 10:20, 10:20] = math.nan
    batch["flow_fw"] = batch["flow_fw"].clone()
    batch["flow_fw"][0, 0, :, 2:4, 2:4] = math.inf
    depth = (depth + 5.0).requires_grad_(True)
    out = self_supervised_loss({"depth": depth, "log_var": torch.zeros_like(depth)}, batch, scale=SCALE)
    assert all(torch.isfinite(v) for v in out.values())
    out["total"].backward()
    assert torch.isfinite(depth.grad).all()


def test_errors():
    batch, depth = _scene()
    with pytest.raises(ShapeError, match="outputs\\['depth'\\]"):
        self_supervised_loss({"depth": depth[:, :-1]}, batch, scale=SCALE)
    with pytest.raises(UMVSError, match="flow_bw"):
        self_supervised_loss({"depth": depth}, {k: v for k, v in batch.items() if k != "flow_bw"}, scale=SCALE)
    with pytest.raises(UMVSError, match="world_to_cam"):
        self_supervised_loss({"depth": depth}, {k: v for k, v in batch.items() if k != "world_to_cam"}, scale=SCALE)
