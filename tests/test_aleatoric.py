"""The aleatoric head (paper's 6-layer CNN), the UncertaintyMVS wrapper and build_model."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from mvs_cases import random_inputs

from umvs.errors import ConfigError, ShapeError
from umvs.models import AleatoricNet, CasMVSNetConfig, MVSNetConfig, UncertaintyMVS, build_model
from umvs.models.aleatoric import PAPER_CHANNELS

pytestmark = pytest.mark.usefixtures("one_thread")


def test_layers_follow_the_papers_table():
    """Conv_0..Conv_4: 3x3 ConvBR with 16, 32, 128, 256, 32 filters; Conv_5: 3x3 conv to 1."""
    net = AleatoricNet()
    assert PAPER_CHANNELS == (16, 32, 128, 256, 32)
    widths = (3, *PAPER_CHANNELS)
    for index in range(5):
        block = getattr(net, f"conv{index}")
        assert block.conv.weight.shape == (widths[index + 1], widths[index], 3, 3)
        assert block.conv.stride == (1, 1) and block.conv.padding == (1, 1)
        assert isinstance(block.bn, nn.BatchNorm2d)
    assert net.conv5.weight.shape == (1, 32, 3, 3) and net.conv5.bias is not None
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) == 6


@pytest.mark.parametrize("size", [(8, 8), (16, 24), (33, 17)])
def test_output_is_one_log_variance_per_pixel(size):
    net = AleatoricNet().eval()
    out = net(torch.rand(2, 3, *size))
    assert out.shape == (2, *size)
    assert torch.equal(out, torch.zeros_like(out))  # starts at Σ² = 1


def test_head_learns_from_an_eq8_style_loss():
    torch.manual_seed(0)
    net = AleatoricNet()
    image = torch.rand(1, 3, 16, 16)
    error = torch.full((1, 16, 16), 0.1)
    error[:, :, 8:] = 1.0  # noisy right half; the optimum is log Σ² = log(error)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(30):
        log_var = net(image)
        loss = (0.5 * torch.exp(-log_var) * error + 0.5 * log_var).mean()  # Eq. 8's weighting
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        log_var = net(image)  # train-mode BatchNorm: the statistics it was fitted with
    assert log_var[:, :, 10:].mean() > log_var[:, :, :6].mean() + 1.0


def test_bad_image_shape():
    with pytest.raises(ShapeError):
        AleatoricNet()(torch.rand(1, 4, 8, 8))


@pytest.mark.parametrize(
    "name, config, num_depths, stride",
    [
        ("mvsnet", MVSNetConfig(num_depths=8), 8, 4),
        ("casmvsnet", CasMVSNetConfig(ndepths=(16, 8, 8)), 64, 1),
    ],
)
def test_wrapper_adds_log_var_at_the_depth_resolution(name, config, num_depths, stride):
    model = build_model(name, config).eval()
    assert isinstance(model, UncertaintyMVS)
    with torch.no_grad():
        model.aleatoric.conv5.weight.normal_(0, 0.1)
    images, K, world_to_cam, depth_values = random_inputs(2, 3, 32, 64, num_depths=num_depths)
    with torch.no_grad():
        out = model(images, K, world_to_cam, depth_values)
        expected = model.aleatoric(F.interpolate(images[:, 0], size=(32 // stride, 64 // stride), mode="area"))
    assert out["log_var"].shape == out["depth"].shape == (2, 32 // stride, 64 // stride)
    assert torch.allclose(out["log_var"], expected)


def test_log_var_can_come_from_other_images_than_the_depth():
    """Post-training: depth from augmented views, log Σ² from the clean reference."""
    model = build_model("mvsnet", MVSNetConfig(num_depths=8)).eval()
    with torch.no_grad():
        model.aleatoric.conv5.weight.normal_(0, 0.1)
    images, K, world_to_cam, depth_values = random_inputs(1, 3, 32, 64, num_depths=8)
    augmented = images.clone()
    augmented[..., 8:24, 16:48] = 0.0  # a masked rectangle
    with torch.no_grad():
        plain = model(augmented, K, world_to_cam, depth_values)
        split = model(augmented, K, world_to_cam, depth_values, log_var_images=images)
        clean = model(images, K, world_to_cam, depth_values)
    assert torch.equal(split["depth"], plain["depth"])
    assert torch.allclose(split["log_var"], clean["log_var"])
    assert not torch.allclose(split["log_var"], plain["log_var"])


def test_build_model_checks_names_and_configs():
    assert isinstance(build_model("mvsnet").backbone.config, MVSNetConfig)
    model = build_model("mvsnet", {"num_depths": 64, "extra_dropout_quarter": True})
    assert model.backbone.config.num_depths == 64 and model.backbone.cost_regularization.drop4 is not None
    with pytest.raises(ConfigError, match="model.name"):
        build_model("pwcnet")
    with pytest.raises(ConfigError, match="model.config"):
        build_model("casmvsnet", MVSNetConfig())
    with pytest.raises(ConfigError, match="model.num_depth"):
        build_model("mvsnet", {"num_depth": 64})
