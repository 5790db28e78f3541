"""MVSNet with MC-Dropout: shapes, regression/confidence, dropout states, checkpoint
names of MVSNet_pytorch, bad inputs, refinement, and an overfit run on an analytic
scene (a textured slanted plane seen by three cameras)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from mvs_cases import expand_architecture, random_inputs, random_state_dict, slanted_plane_scene

from umvs.errors import ConfigError, DatasetFormatError, MissingFileError, ShapeError, UMVSError
from umvs.models import MVSNet, MVSNetConfig, build_model, load_backbone_checkpoint
from umvs.models.dropout import dropout_layers
from umvs.models.modules import (
    DepthHypothesesError,
    depth_regression,
    photometric_confidence,
    variance_volume,
)

pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize(
    "batch, views, height, width, num_depths",
    [(1, 2, 32, 32, 8), (2, 3, 64, 96, 16), (1, 5, 96, 64, 8)],
)
def test_output_shapes_over_resolutions_and_views(batch, views, height, width, num_depths):
    net = MVSNet(MVSNetConfig(num_depths=num_depths)).eval()
    inputs = random_inputs(batch, views, height, width, num_depths)
    with torch.no_grad():
        out = net(*inputs)
        with_prob = net(*inputs, return_prob_volume=True)
    h, w = height // 4, width // 4
    assert out["depth"].shape == (batch, h, w)
    assert out["confidence"].shape == (batch, h, w)
    assert "prob_volume" not in out
    assert with_prob["prob_volume"].shape == (batch, num_depths, h, w)
    assert torch.allclose(with_prob["prob_volume"].sum(1), torch.ones(batch, h, w), atol=1e-5)
    depth_values = inputs[3]
    assert (out["depth"] >= depth_values[:, :1, None] - 1e-3).all() and (out["depth"] <= depth_values[:, -1:, None] + 1e-3).all()
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1 + 1e-6)).all()


def test_soft_argmin_of_one_hot_volume_returns_that_depth():
    depth_values = torch.sort(torch.rand(2, 12) * 500 + 100, dim=1).values
    index = torch.randint(0, 12, (2, 5, 7))
    prob = F.one_hot(index, 12).permute(0, 3, 1, 2).float()
    expected = torch.gather(depth_values, 1, index.flatten(1)).reshape(2, 5, 7)
    assert torch.allclose(depth_regression(prob, depth_values), expected)
    per_pixel = depth_values[:, :, None, None].expand(-1, -1, 5, 7)
    assert torch.allclose(depth_regression(prob, per_pixel), expected)


def test_photometric_confidence_sums_the_four_bins_around_the_regressed_index():
    logits = torch.randn(2, 10, 3, 4) * 3
    prob = logits.softmax(dim=1)
    confidence = photometric_confidence(prob)
    index = (prob * torch.arange(10.0)[None, :, None, None]).sum(1).long()
    for b in range(2):
        for y in range(3):
            for x in range(4):
                i = int(index[b, y, x])
                expected = prob[b, max(i - 1, 0) : i + 3, y, x].sum()
                assert torch.isclose(confidence[b, y, x], expected, atol=1e-6)


def test_variance_volume_is_zero_where_all_views_agree():
    feature = torch.rand(1, 4, 8, 8)
    K = torch.tensor([[[10.0, 0, 4], [0, 10, 4], [0, 0, 1]]])
    identity = torch.eye(4)[None]
    volume = variance_volume(feature, [feature, feature], K, [K, K], [identity, identity], torch.tensor([[50.0, 60.0]]))
    assert volume.shape == (1, 4, 2, 8, 8)
    assert volume.abs().max() < 1e-6
    shifted = variance_volume(feature, [feature.flip(-1)], K, [K], [identity], torch.tensor([[50.0, 60.0]]))
    assert shifted.abs().max() > 1e-3


# --------------------------------------------------------------------------- dropout states


def test_dropout_sits_at_drop6_drop7_and_optionally_after_conv4():
    names = [name for name, _ in dropout_layers(MVSNet())]
    assert names == ["cost_regularization.drop6", "cost_regularization.drop7"]
    extra = [name for name, _ in dropout_layers(MVSNet(MVSNetConfig(extra_dropout_quarter=True)))]
    assert extra == ["cost_regularization.drop4", "cost_regularization.drop6", "cost_regularization.drop7"]
    assert all(layer.rate == 0.5 for _, layer in dropout_layers(MVSNet()))


def test_eval_mode_is_deterministic_and_train_mode_drops_out():
    torch.manual_seed(0)
    net = MVSNet(MVSNetConfig(num_depths=16))
    inputs = random_inputs(height=64, width=64, num_depths=16)  # BatchNorm needs > 1 voxel at 1/8
    net.eval()
    with torch.no_grad():
        first, second = net(*inputs)["depth"], net(*inputs)["depth"]
    assert torch.equal(first, second)
    net.train()  # BatchNorm's batch statistics are deterministic; dropout is not
    with torch.no_grad():
        noisy_a, noisy_b = net(*inputs)["depth"], net(*inputs)["depth"]
    assert not torch.equal(noisy_a, noisy_b)


def test_forward_equals_head_of_trunk():
    net = MVSNet(MVSNetConfig(num_depths=8, extra_dropout_quarter=True)).eval()
    inputs = random_inputs(batch=2)
    with torch.no_grad():
        direct = net(*inputs)
        split = net.head(net.trunk(*inputs))
    assert torch.equal(direct["depth"], split["depth"])


# --------------------------------------------------------------------------- checkpoints

#: MVSNet_pytorch (xy-guo), models/mvsnet.py, MVSNet(refine=False): (prefix, kind, shape).
#: "convbn" = prefix.conv.weight of `shape` plus prefix.bn.* of shape[0] channels.
MVSNET_PYTORCH_ARCHITECTURE = [
    ("feature.conv0", "convbn", (8, 3, 3, 3)),
    ("feature.conv1", "convbn", (8, 8, 3, 3)),
    ("feature.conv2", "convbn", (16, 8, 5, 5)),
    ("feature.conv3", "convbn", (16, 16, 3, 3)),
    ("feature.conv4", "convbn", (16, 16, 3, 3)),
    ("feature.conv5", "convbn", (32, 16, 5, 5)),
    ("feature.conv6", "convbn", (32, 32, 3, 3)),
    ("feature.feature.weight", "tensor", (32, 32, 3, 3)),
    ("feature.feature.bias", "tensor", (32,)),
    ("cost_regularization.conv0", "convbn", (8, 32, 3, 3, 3)),
    ("cost_regularization.conv1", "convbn", (16, 8, 3, 3, 3)),
    ("cost_regularization.conv2", "convbn", (16, 16, 3, 3, 3)),
    ("cost_regularization.conv3", "convbn", (32, 16, 3, 3, 3)),
    ("cost_regularization.conv4", "convbn", (32, 32, 3, 3, 3)),
    ("cost_regularization.conv5", "convbn", (64, 32, 3, 3, 3)),
    ("cost_regularization.conv6", "convbn", (64, 64, 3, 3, 3)),
    ("cost_regularization.conv7.0.weight", "tensor", (64, 32, 3, 3, 3)),
    ("cost_regularization.conv7.1", "bn", (32,)),
    ("cost_regularization.conv9.0.weight", "tensor", (32, 16, 3, 3, 3)),
    ("cost_regularization.conv9.1", "bn", (16,)),
    ("cost_regularization.conv11.0.weight", "tensor", (16, 8, 3, 3, 3)),
    ("cost_regularization.conv11.1", "bn", (8,)),
    ("cost_regularization.prob.weight", "tensor", (1, 8, 3, 3, 3)),
    ("cost_regularization.prob.bias", "tensor", (1,)),
]

#: MVSNet(refine=True) adds RefineNet: conv1..conv3 ConvBnReLU(4|32, 32), res ConvBnReLU(32, 1).
MVSNET_PYTORCH_REFINE = [
    ("refine_network.conv1", "convbn", (32, 4, 3, 3)),
    ("refine_network.conv2", "convbn", (32, 32, 3, 3)),
    ("refine_network.conv3", "convbn", (32, 32, 3, 3)),
    ("refine_network.res", "convbn", (1, 32, 3, 3)),
]


@pytest.mark.parametrize("refine, extra_dropout", [(False, False), (False, True), (True, False)])
def test_state_dict_has_exactly_mvsnet_pytorch_keys_and_shapes(refine, extra_dropout):
    expected = expand_architecture(MVSNET_PYTORCH_ARCHITECTURE + (MVSNET_PYTORCH_REFINE if refine else []))
    net = MVSNet(MVSNetConfig(refine=refine, extra_dropout_quarter=extra_dropout))
    ours = {key: tuple(value.shape) for key, value in net.state_dict().items()}
    assert ours == expected


def test_public_checkpoint_loads_strictly_with_ddp_prefix():
    expected = expand_architecture(MVSNET_PYTORCH_ARCHITECTURE)
    state = random_state_dict(expected)
    model = build_model("mvsnet")
    aleatoric_before = {k: v.clone() for k, v in model.aleatoric.state_dict().items()}
    checkpoint = {"epoch": 14, "model": {"module." + key: value for key, value in state.items()}}
    extras = load_backbone_checkpoint(checkpoint, model)
    assert extras == {"epoch": 14}
    loaded = model.backbone.state_dict()
    assert all(torch.equal(loaded[key], state[key]) for key in expected)
    assert all(torch.equal(model.aleatoric.state_dict()[k], v) for k, v in aleatoric_before.items())


def test_checkpoint_file_round_trip_and_missing_batch_counters(tmp_path):
    expected = expand_architecture(MVSNET_PYTORCH_ARCHITECTURE)
    state = random_state_dict(expected, seed=1)
    old_style = {key: value for key, value in state.items() if not key.endswith("num_batches_tracked")}
    path = tmp_path / "model_000014.ckpt"
    torch.save({"epoch": 14, "model": old_style, "optimizer": {"state": {}, "param_groups": []}}, path)
    net = MVSNet()
    extras = load_backbone_checkpoint(path, net)
    assert extras["epoch"] == 14
    assert torch.equal(net.state_dict()["feature.conv2.conv.weight"], state["feature.conv2.conv.weight"])
    assert int(net.state_dict()["feature.conv0.bn.num_batches_tracked"]) == 0


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    expected = expand_architecture(MVSNET_PYTORCH_ARCHITECTURE)
    state = random_state_dict(expected)
    with pytest.raises(MissingFileError):
        load_backbone_checkpoint(tmp_path / "nope.ckpt", MVSNet())
    del state["cost_regularization.prob.bias"]
    state["cost_regularization.extra.weight"] = torch.zeros(1)
    state["feature.feature.weight"] = torch.zeros(16, 32, 3, 3)
    with pytest.raises(DatasetFormatError) as info:
        load_backbone_checkpoint({"model": state}, MVSNet())
    message = str(info.value)
    assert "missing: cost_regularization.prob.bias" in message
    assert "unexpected: cost_regularization.extra.weight" in message
    assert "feature.feature.weight (16, 32, 3, 3) (expected (32, 32, 3, 3))" in message
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(DatasetFormatError):
        load_backbone_checkpoint(garbage, MVSNet())


# --------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_shape_errors():
    net = MVSNet(MVSNetConfig(num_depths=8)).eval()
    images, K, world_to_cam, depth_values = random_inputs(views=3)
    with pytest.raises(ShapeError, match="K: expected shape"):
        net(images, K[:, :2], world_to_cam, depth_values)
    with pytest.raises(ShapeError, match="world_to_cam"):
        net(images, K, world_to_cam[:, :2], depth_values)
    with pytest.raises(ShapeError, match="divisible by 32"):
        net(images[..., :28], K, world_to_cam, depth_values)
    with pytest.raises(ShapeError, match="D divisible by 8"):
        net(images, K, world_to_cam, depth_values[:, :6])
    with pytest.raises(ShapeError, match="V >= 2"):
        net(images[:, :1], K[:, :1], world_to_cam[:, :1], depth_values)
    with pytest.raises(ShapeError, match="depth_values"):
        net(images, K, world_to_cam, depth_values[0])


def test_depth_hypotheses_must_increase_unless_validation_is_off():
    images, K, world_to_cam, depth_values = random_inputs()
    decreasing = depth_values.flip(1)
    net = MVSNet(MVSNetConfig(num_depths=8)).eval()
    with pytest.raises(DepthHypothesesError, match="strictly increasing") as info:
        net(images, K, world_to_cam, decreasing)
    assert isinstance(info.value, UMVSError) and info.value.rows == [0]
    with pytest.raises(DepthHypothesesError):
        net(images, K, world_to_cam, depth_values - 400.0)  # non-positive planes
    unchecked = MVSNet(MVSNetConfig(num_depths=8, validate_inputs=False)).eval()
    with torch.no_grad():
        assert unchecked(images, K, world_to_cam, decreasing)["depth"].shape == (1, 8, 8)


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="num_depths"):
        MVSNetConfig(num_depths=12)
    with pytest.raises(ConfigError, match="dropout_rate"):
        MVSNetConfig(dropout_rate=1.0)
    with pytest.raises(ConfigError, match="feature_channels"):
        MVSNetConfig(feature_channels=30)


# --------------------------------------------------------------------------- refinement


def test_refine_network_runs_and_trains():
    torch.manual_seed(0)
    net = MVSNet(MVSNetConfig(num_depths=8, refine=True))
    inputs = random_inputs(batch=2)
    out = net(*inputs)
    assert out["depth"].shape == out["depth_unrefined"].shape == (2, 8, 8)
    out["depth"].mean().backward()
    assert net.refine_network.res.conv.weight.grad.abs().sum() > 0
    assert net.refine_network.conv1.conv.weight.grad.abs().sum() > 0


# --------------------------------------------------------------------------- overfit


@pytest.mark.slow
def test_overfits_one_synthetic_sample():
    """A few dozen supervised steps on the analytic plane cut the depth error > 5x."""
    torch.manual_seed(0)
    images, K, world_to_cam, depth_values, depth_gt = slanted_plane_scene(height=64, width=64, num_depths=16)
    target = depth_gt[:, ::4, ::4]  # depth at ¼ resolution == full resolution [::4, ::4]
    net = MVSNet(MVSNetConfig(num_depths=16, validate_inputs=False))

    def error() -> float:
        net.eval()
        with torch.no_grad():
            value = (net(images, K, world_to_cam, depth_values)["depth"] - target).abs().mean().item()
        net.train()
        return value

    initial = error()
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(OVERFIT_STEPS):
        loss = F.smooth_l1_loss(net(images, K, world_to_cam, depth_values)["depth"], target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    final = error()
    assert initial > 10.0  # the untrained net is far off (hypothesis interval ~14.7)
    assert final < initial / 5, (initial, final)


#: Steps of the overfit test (error falls ~10x by 50 steps, 70-90x by 150; ~0.07 s each).
OVERFIT_STEPS = 100


# --------------------------------------------------------------------------- mixed precision


def test_geometry_stays_full_precision_under_autocast():
    from umvs.models.modules import reference_to_source

    world_to_cam = torch.eye(4).expand(1, 3, 4, 4).clone()
    world_to_cam[0, 1, :3, 3] = torch.tensor([123.456, -7.25, 501.3])
    world_to_cam[0, 2, :3, 3] = torch.tensor([-88.8, 3.3, 499.9])
    exact = reference_to_source(world_to_cam)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = reference_to_source(world_to_cam)
        net = MVSNet(MVSNetConfig(num_depths=8)).eval()
        with torch.no_grad():
            depth = net(*random_inputs())["depth"]
    assert mixed.dtype == torch.float32 and torch.equal(mixed, exact)
    assert torch.isfinite(depth).all() and depth.dtype == torch.float32
