"""CasMVSNet with MC-Dropout in stage 1: shapes per stage, cascade hypotheses,
checkpoint names of cascade-stereo, dropout placement, bad inputs, and an overfit
run on the analytic slanted-plane scene."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from mvs_cases import expand_architecture, random_inputs, random_state_dict, slanted_plane_scene

from umvs.errors import ConfigError, ShapeError
from umvs.models import CasMVSNet, CasMVSNetConfig, build_model, load_backbone_checkpoint
from umvs.models.casmvsnet import centred_hypotheses, upsample_depth
from umvs.models.dropout import dropout_layers
from umvs.models.modules import DepthHypothesesError

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = CasMVSNetConfig(ndepths=(16, 8, 8))


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize(
    "batch, views, height, width",
    [(1, 2, 32, 32), (2, 3, 64, 96), (1, 4, 96, 64)],
)
def test_output_shapes_per_stage(batch, views, height, width):
    net = CasMVSNet(SMALL).eval()
    inputs = random_inputs(batch, views, height, width, num_depths=64)
    with torch.no_grad():
        out = net(*inputs)
    assert out["depth"].shape == out["confidence"].shape == (batch, height, width)
    for stage, stride, planes in zip(("stage1", "stage2", "stage3"), (4, 2, 1), SMALL.ndepths):
        h, w = height // stride, width // stride
        assert out[stage]["depth"].shape == (batch, h, w)
        assert out[stage]["confidence"].shape == (batch, h, w)
        assert out[stage]["depth_values"].shape == (batch, planes, h, w)
        assert (out[stage]["depth_values"].diff(dim=1) > 0).all()
    assert torch.equal(out["depth"], out["stage3"]["depth"])


def test_stage_hypotheses_follow_the_previous_stage():
    net = CasMVSNet(SMALL).eval()
    images, K, world_to_cam, depth_values = random_inputs(1, 3, 64, 64, num_depths=64)
    with torch.no_grad():
        out = net(images, K, world_to_cam, depth_values)
    interval = (depth_values[0, -1] - depth_values[0, 0]) / depth_values.shape[1]
    stage1 = out["stage1"]["depth_values"]
    assert torch.allclose(stage1[0, :, 0, 0], torch.linspace(300.0, 600.0, 16))
    for stage, previous, ratio, planes in (("stage2", "stage1", 2.0, 8), ("stage3", "stage2", 1.0, 8)):
        hypotheses = out[stage]["depth_values"]
        centre = upsample_depth(out[previous]["depth"], tuple(hypotheses.shape[-2:]))
        assert torch.allclose(hypotheses.mean(dim=1), centre, atol=1e-3)
        span = hypotheses[:, -1] - hypotheses[:, 0]
        assert torch.allclose(span, torch.full_like(span, planes * ratio * float(interval)), atol=1e-3)


def test_centred_hypotheses_and_upsampling_follow_the_pixel_convention():
    hypotheses = centred_hypotheses(torch.full((2, 3, 4), 500.0), 8, torch.tensor([2.0, 1.0]))
    assert hypotheses.shape == (2, 8, 3, 4)
    assert torch.allclose(hypotheses[0, :, 0, 0], torch.linspace(492.0, 508.0, 8))
    coarse = torch.rand(2, 5, 6) * 100 + 400
    fine = upsample_depth(coarse, (10, 12))
    assert torch.allclose(fine[:, ::2, ::2], coarse, atol=1e-4)  # pixel j of the fine map sits on j/2
    assert torch.allclose(fine[:, 1::2, 0][:, :-1], (coarse[:, :-1, 0] + coarse[:, 1:, 0]) / 2, atol=1e-4)


def test_forward_equals_head_of_trunk():
    net = CasMVSNet(SMALL).eval()
    inputs = random_inputs(2, 3, 64, 64, num_depths=64)
    with torch.no_grad():
        assert torch.equal(net(*inputs)["depth"], net.head(net.trunk(*inputs))["depth"])


# --------------------------------------------------------------------------- dropout


def test_mc_dropout_only_in_stage_one():
    names = [name for name, _ in dropout_layers(CasMVSNet())]
    assert names == ["cost_regularization.0.drop6", "cost_regularization.0.drop7"]
    extra = [name for name, _ in dropout_layers(CasMVSNet(CasMVSNetConfig(extra_dropout_quarter=True)))]
    assert extra == ["cost_regularization.0.drop4", "cost_regularization.0.drop6", "cost_regularization.0.drop7"]


def test_eval_mode_is_deterministic():
    net = CasMVSNet(SMALL).eval()
    inputs = random_inputs(1, 3, 64, 64, num_depths=64)
    with torch.no_grad():
        assert torch.equal(net(*inputs)["depth"], net(*inputs)["depth"])


# --------------------------------------------------------------------------- checkpoints

#: cascade-stereo (alibaba), CasMVSNet/models: CascadeMVSNet(arch_mode="fpn",
#: ndepths=[48, 32, 8], cr_base_chs=[8, 8, 8], share_cr=False, refine=False) with
#: FeatureNet(base_channels=8): (prefix, kind, shape) as in mvs_cases.expand_architecture.
_FPN = [
    ("feature.conv0.0", "convbn", (8, 3, 3, 3)),
    ("feature.conv0.1", "convbn", (8, 8, 3, 3)),
    ("feature.conv1.0", "convbn", (16, 8, 5, 5)),
    ("feature.conv1.1", "convbn", (16, 16, 3, 3)),
    ("feature.conv1.2", "convbn", (16, 16, 3, 3)),
    ("feature.conv2.0", "convbn", (32, 16, 5, 5)),
    ("feature.conv2.1", "convbn", (32, 32, 3, 3)),
    ("feature.conv2.2", "convbn", (32, 32, 3, 3)),
    ("feature.out1.weight", "tensor", (32, 32, 1, 1)),
    ("feature.inner1.weight", "tensor", (32, 16, 1, 1)),
    ("feature.inner1.bias", "tensor", (32,)),
    ("feature.inner2.weight", "tensor", (32, 8, 1, 1)),
    ("feature.inner2.bias", "tensor", (32,)),
    ("feature.out2.weight", "tensor", (16, 32, 3, 3)),
    ("feature.out3.weight", "tensor", (8, 32, 3, 3)),
]


def _cost_regnet(index: int, in_channels: int) -> list:
    prefix = f"cost_regularization.{index}"
    return [
        (f"{prefix}.conv0", "convbn", (8, in_channels, 3, 3, 3)),
        (f"{prefix}.conv1", "convbn", (16, 8, 3, 3, 3)),
        (f"{prefix}.conv2", "convbn", (16, 16, 3, 3, 3)),
        (f"{prefix}.conv3", "convbn", (32, 16, 3, 3, 3)),
        (f"{prefix}.conv4", "convbn", (32, 32, 3, 3, 3)),
        (f"{prefix}.conv5", "convbn", (64, 32, 3, 3, 3)),
        (f"{prefix}.conv6", "convbn", (64, 64, 3, 3, 3)),
        # Deconv3d: ConvTranspose3d weight is (in, out, k, k, k); its bn has `out` channels.
        (f"{prefix}.conv7.conv.weight", "tensor", (64, 32, 3, 3, 3)),
        (f"{prefix}.conv7.bn", "bn", (32,)),
        (f"{prefix}.conv9.conv.weight", "tensor", (32, 16, 3, 3, 3)),
        (f"{prefix}.conv9.bn", "bn", (16,)),
        (f"{prefix}.conv11.conv.weight", "tensor", (16, 8, 3, 3, 3)),
        (f"{prefix}.conv11.bn", "bn", (8,)),
        (f"{prefix}.prob.weight", "tensor", (1, 8, 3, 3, 3)),  # bias=False
    ]


CASCADE_STEREO_ARCHITECTURE = _FPN + _cost_regnet(0, 32) + _cost_regnet(1, 16) + _cost_regnet(2, 8)


@pytest.mark.parametrize("extra_dropout", [False, True])
def test_state_dict_has_exactly_cascade_stereo_keys_and_shapes(extra_dropout):
    expected = expand_architecture(CASCADE_STEREO_ARCHITECTURE)
    net = CasMVSNet(CasMVSNetConfig(extra_dropout_quarter=extra_dropout))
    assert {key: tuple(value.shape) for key, value in net.state_dict().items()} == expected


def test_public_checkpoint_loads_strictly(tmp_path):
    expected = expand_architecture(CASCADE_STEREO_ARCHITECTURE)
    state = random_state_dict(expected, seed=3)
    path = tmp_path / "casmvsnet.ckpt"
    torch.save({"epoch": 15, "model": {"module." + k: v for k, v in state.items()}}, path)
    model = build_model("casmvsnet")
    assert load_backbone_checkpoint(path, model) == {"epoch": 15}
    loaded = model.backbone.state_dict()
    assert all(torch.equal(loaded[key], state[key]) for key in expected)


# --------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_clear_errors():
    net = CasMVSNet(SMALL).eval()
    images, K, world_to_cam, depth_values = random_inputs(1, 3, 64, 64, num_depths=64)
    with pytest.raises(ShapeError, match="K"):
        net(images, K[:, :2], world_to_cam, depth_values)
    with pytest.raises(ShapeError, match="world_to_cam"):
        net(images[:, :2], K[:, :2], world_to_cam, depth_values)
    with pytest.raises(ShapeError, match="divisible by 32"):
        net(images[..., :48, :], K, world_to_cam, depth_values)
    with pytest.raises(DepthHypothesesError):
        net(images, K, world_to_cam, depth_values.flip(1))


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="ndepths"):
        CasMVSNetConfig(ndepths=(48, 32))
    with pytest.raises(ConfigError, match="ndepths"):
        CasMVSNetConfig(ndepths=(48, 30, 8))
    with pytest.raises(ConfigError, match="depth_interval_ratios"):
        CasMVSNetConfig(depth_interval_ratios=(4.0, 0.0, 1.0))


# --------------------------------------------------------------------------- overfit


@pytest.mark.slow
def test_overfits_one_synthetic_sample():
    """Supervised steps on the analytic plane (all stages, cascade-stereo's stage
    weights 0.5/1/2) cut the final depth error > 5x."""
    torch.manual_seed(0)
    images, K, world_to_cam, depth_values, depth_gt = slanted_plane_scene(height=64, width=64, num_depths=64)
    targets = {"stage1": depth_gt[:, ::4, ::4], "stage2": depth_gt[:, ::2, ::2], "stage3": depth_gt}
    net = CasMVSNet(CasMVSNetConfig(ndepths=(16, 8, 8), validate_inputs=False))

    def error() -> float:
        net.eval()
        with torch.no_grad():
            value = (net(images, K, world_to_cam, depth_values)["depth"] - depth_gt).abs().mean().item()
        net.train()
        return value

    initial = error()
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(OVERFIT_STEPS):
        out = net(images, K, world_to_cam, depth_values)
        loss = sum(w * F.smooth_l1_loss(out[s]["depth"], targets[s]) for s, w in STAGE_LOSS_WEIGHTS.items())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    final = error()
    assert initial > 10.0
    assert final < initial / 5, (initial, final)


#: cascade-stereo's dlossw.
STAGE_LOSS_WEIGHTS = {"stage1": 0.5, "stage2": 1.0, "stage3": 2.0}

#: Steps of the overfit test: some margin over the ~50 it needs.
OVERFIT_STEPS = 60
