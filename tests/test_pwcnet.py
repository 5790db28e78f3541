"""RGB2Flow's PWC-Lite: shapes, the correlation layer, both directions, upsampling, a short fit."""

import math

import pytest
import torch
import torch.nn.functional as F

from umvs.errors import ConfigError, ShapeError
from umvs.losses.flow_unsup import FlowLossConfig, unsupervised_flow_loss
from umvs.models.pwcnet import (
    Correlation,
    PWCLite,
    PWCLiteConfig,
    estimate_flow,
    full_resolution,
    network_images,
    network_size,
    normalize_features,
    upsample_flow,
)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PWCLite(PWCLiteConfig())


def _texture(height, width, margin=0, seed=0):
    """A smooth random RGB texture (B=1) in [0, 1], ``margin`` pixels larger on every side."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, height + 2 * margin, width + 2 * margin, generator=generator)
    taps = torch.arange(-6, 7, dtype=torch.float32)
    kernel = torch.exp(-(taps**2) / (2 * 2.0**2))
    kernel = kernel / kernel.sum()
    blurred = F.conv2d(F.pad(noise, [6, 6, 0, 0], mode="reflect"), kernel.view(1, 1, 1, -1).repeat(3, 1, 1, 1), groups=3)
    blurred = F.conv2d(F.pad(blurred, [0, 0, 6, 6], mode="reflect"), kernel.view(1, 1, -1, 1).repeat(3, 1, 1, 1), groups=3)
    return (blurred - blurred.min()) / (blurred.max() - blurred.min())


def _shifted_pair(height, width, du, dv, seed=0):
    """``image2(p + (du, dv)) = image1(p)``: cropped from one larger texture, no wrap-around."""
    margin = max(abs(du), abs(dv)) + 1
    texture = _texture(height, width, margin, seed)
    image1 = texture[..., margin : margin + height, margin : margin + width]
    image2 = texture[..., margin - dv : margin - dv + height, margin - du : margin - du + width]
    return image1, image2


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("size", [(64, 64), (128, 64), (64, 192), (48, 80), (50, 70)])
def test_output_shapes_at_several_sizes(model, size):
    height, width = size
    out = model(torch.rand(2, 3, height, width), torch.rand(2, 3, height, width))
    assert set(out) == {"flow_fw", "flow_bw"}
    expected = [(math.ceil(height / 2**k), math.ceil(width / 2**k)) for k in range(5)]  # full, 1/2 ... 1/16
    for flows in (out["flow_fw"], out["flow_bw"]):
        assert [tuple(f.shape) for f in flows] == [(2, 2, h, w) for h, w in expected]
        assert all(torch.isfinite(f).all() for f in flows)


def test_without_upsampling_returns_the_decoded_levels():
    model = PWCLite(PWCLiteConfig(upsample=False))
    out = model(torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96))
    assert [tuple(f.shape[-2:]) for f in out["flow_fw"]] == [(16, 24), (8, 12), (4, 6), (2, 3), (1, 2)]


def test_fewer_decoded_levels_with_a_coarser_output_level():
    model = PWCLite(PWCLiteConfig(output_level=3))
    out = model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64), with_backward=False)
    assert set(out) == {"flow_fw"}
    assert [tuple(f.shape[-2:]) for f in out["flow_fw"]] == [(64, 64), (32, 32), (16, 16), (8, 8)]  # ×8 from 1/8


def test_bad_inputs_raise_shape_errors(model):
    with pytest.raises(ShapeError, match="image1: expected shape \\(B, 3, H, W\\)"):
        model(torch.rand(1, 1, 64, 64), torch.rand(1, 1, 64, 64))
    with pytest.raises(ShapeError, match="image2"):
        model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 128))


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"output_level": 6}, "output_level"),
        ({"search_range": -1}, "search_range"),
        ({"dropout": 1.5}, "dropout"),
        ({"pyramid_channels": ()}, "pyramid_channels"),
    ],
)
def test_bad_configs_raise_config_errors(changes, field):
    with pytest.raises(ConfigError, match=field):
        PWCLiteConfig(**changes)


def test_parameter_names_and_size_match_arflow(model):
    names = set(model.state_dict())
    for name in [
        "feature_pyramid_extractor.convs.5.1.0.weight",
        "flow_estimators.conv1.0.weight",
        "flow_estimators.predict_flow.0.bias",
        "context_networks.convs.6.0.weight",
        "conv_1x1.4.0.weight",
    ]:
        assert name in names
    assert model.flow_estimators.conv1[0].in_channels == 81 + 32 + 2
    assert model.context_networks.convs[4][0].dilation == (16, 16)
    # ARFlow reports 2.24 M parameters for PWC-Lite
    assert round(sum(p.numel() for p in model.parameters()) / 1e4) == 224


# --------------------------------------------------------------------------- correlation


def _naive_correlation(feature1, feature2, r):
    batch, channels, height, width = feature1.shape
    out = torch.zeros(batch, (2 * r + 1) ** 2, height, width, dtype=feature1.dtype)
    for b in range(batch):
        for y in range(height):
            for x in range(width):
                for dy in range(-r, r + 1):
                    for dx in range(-r, r + 1):
                        if 0 <= y + dy < height and 0 <= x + dx < width:
                            value = sum(feature1[b, c, y, x] * feature2[b, c, y + dy, x + dx] for c in range(channels))
                            out[b, (dy + r) * (2 * r + 1) + (dx + r), y, x] = value / channels
    return out


@pytest.mark.parametrize("r", [1, 4])
def test_correlation_equals_a_naive_loop(r):
    torch.manual_seed(1)
    feature1 = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    feature2 = torch.randn(2, 3, 5, 6, dtype=torch.float64)
    torch.testing.assert_close(Correlation(r)(feature1, feature2), _naive_correlation(feature1, feature2, r))


def test_correlation_peaks_at_the_true_displacement():
    torch.manual_seed(2)
    feature1 = torch.randn(1, 64, 12, 12)
    feature2 = torch.roll(feature1, shifts=(-1, 2), dims=(2, 3))  # f2[y, x] = f1[y + 1, x - 2]: f2(p + (2, -1)) = f1(p)
    cost = Correlation(4)(feature1, feature2)[0, :, 4:8, 4:8]
    dx, dy = 2, -1
    assert (cost.argmax(dim=0) == (dy + 4) * 9 + (dx + 4)).all()


def test_feature_normalisation_is_joint_and_ignores_a_common_scale_and_offset():
    torch.manual_seed(3)
    feature1, feature2 = torch.randn(2, 8, 6, 7, dtype=torch.float64), torch.randn(2, 8, 6, 7, dtype=torch.float64)
    reference = normalize_features(feature1, feature2)
    for got, want in zip(normalize_features(40.0 * feature1 + 3.0, 40.0 * feature2 + 3.0), reference):
        torch.testing.assert_close(got, want)
    # one scale for both images: their relative contrast survives (per-image scaling would erase it)
    half1, half2 = normalize_features(feature1, 0.5 * feature2)
    ratio = half2.std() / half1.std()
    assert 0.45 < float(ratio) < 0.55
    assert torch.isfinite(torch.cat(normalize_features(torch.ones(1, 4, 3, 3), torch.ones(1, 4, 3, 3)))).all()


def test_arflow_unnormalised_correlation_is_an_option():
    torch.manual_seed(0)
    normalised = PWCLite(PWCLiteConfig(pyramid_channels=(8, 16, 24, 32, 48, 64)))
    plain = PWCLite(PWCLiteConfig(pyramid_channels=(8, 16, 24, 32, 48, 64), normalize_features=False))
    plain.load_state_dict(normalised.state_dict(), strict=True)
    image1, image2 = torch.rand(1, 3, 64, 80), torch.rand(1, 3, 64, 80)
    with torch.no_grad():
        a, b = normalised(image1, image2, with_backward=False), plain(image1, image2, with_backward=False)
    assert not torch.allclose(a["flow_fw"][0], b["flow_fw"][0])


# --------------------------------------------------------------------------- both directions


def test_backward_flow_is_the_forward_flow_of_the_swapped_pair(model):
    image1, image2 = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    both = model(image1, image2)
    forward_only = model(image1, image2, with_backward=False)
    swapped = model(image2, image1, with_backward=False)
    for level in range(5):
        torch.testing.assert_close(both["flow_fw"][level], forward_only["flow_fw"][level], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(both["flow_bw"][level], swapped["flow_fw"][level], atol=1e-4, rtol=1e-4)
    assert not torch.allclose(both["flow_fw"][0], both["flow_bw"][0])


@pytest.mark.parametrize("channels", [(16, 32, 64, 96, 128, 192), (8, 16, 24, 32, 48, 64)])
def test_every_pyramid_level_sees_the_image_at_initialisation(channels):
    """With PyTorch's default conv init the 1/64 features of two different images
    differed by ~1e-5 of their size (biases dominate, the cost volumes carry nothing
    and both directions learn one bias-driven flow); He init keeps them apart."""
    torch.manual_seed(0)
    model = PWCLite(PWCLiteConfig(pyramid_channels=channels))
    image1, image2 = torch.rand(1, 3, 128, 160), torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        levels = model.feature_pyramid_extractor(torch.cat([image1, image2]))
        for level in levels:
            relative = (level[0] - level[1]).norm() / level.norm()
            assert relative > 0.1, (tuple(level.shape), float(relative))
        out = model(image1, torch.roll(image1, 8, dims=-1))
    difference = (out["flow_fw"][0] - out["flow_bw"][0]).abs().mean()
    assert difference > 0.1 * out["flow_fw"][0].abs().mean()
    assert all(float(conv.bias.detach().abs().max()) == 0 for conv in model.modules() if isinstance(conv, torch.nn.Conv2d))


def test_estimate_flow_is_full_resolution_without_gradients_and_keeps_the_mode():
    torch.manual_seed(3)
    image1, image2 = torch.rand(1, 3, 64, 80), torch.rand(1, 3, 64, 80)
    for config in (PWCLiteConfig(), PWCLiteConfig(upsample=False)):
        model = PWCLite(config).train()
        flow_fw, flow_bw = estimate_flow(model, image1, image2)
        assert tuple(flow_fw.shape) == tuple(flow_bw.shape) == (1, 2, 64, 80)
        assert not flow_fw.requires_grad and model.training
    out = model(image1, image2)  # upsample=False: estimate_flow upsamples the 1/4 flow itself
    torch.testing.assert_close(flow_fw, upsample_flow(out["flow_fw"][0], 4, (64, 80)))


def test_dropout_is_active_in_training_only():
    torch.manual_seed(4)
    model = PWCLite(PWCLiteConfig(dropout=0.5))
    image1, image2 = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    model.train()
    assert not torch.allclose(model(image1, image2)["flow_fw"][0], model(image1, image2)["flow_fw"][0])
    model.eval()
    torch.testing.assert_close(model(image1, image2)["flow_fw"][0], model(image1, image2)["flow_fw"][0])


# --------------------------------------------------------------------------- upsampling


def test_upsample_flow_follows_the_pixel_centre_convention():
    # a coarse field equal to its own coarse column / row index becomes the fine index
    coarse = torch.stack(torch.meshgrid(torch.arange(5.0), torch.arange(7.0), indexing="ij")[::-1]).unsqueeze(0)
    fine = upsample_flow(coarse, 4, (20, 28))  # pixels 0 .. 16 / 24 are inside the coarse grid
    grid = torch.stack(torch.meshgrid(torch.arange(20.0), torch.arange(28.0), indexing="ij")[::-1])
    torch.testing.assert_close(fine[0, :, :17, :25], grid[:, :17, :25])
    torch.testing.assert_close(fine[0, 0, :, 25:], torch.full((20, 3), 24.0))  # clamped beyond the last coarse pixel


def test_upsample_flow_scales_a_constant_flow():
    flow = torch.tensor([1.5, -0.25]).view(1, 2, 1, 1).expand(3, 2, 4, 5)
    fine = upsample_flow(flow, 2, (8, 9))
    torch.testing.assert_close(fine, torch.tensor([3.0, -0.5]).view(1, 2, 1, 1).expand(3, 2, 8, 9))


# --------------------------------------------------------------------------- a short fit


@pytest.mark.slow
def test_recovers_a_known_global_translation_after_a_short_fit():
    """A smooth texture and its copy shifted by (u, v) = (3, -2) px; 90 Adam steps of
    the unsupervised loss (L1 + SSIM, smoothness, forward direction) bring the mean
    interior flow within 0.5 px of the shift (seeds 0-5 on an AMD EPYC: 0.02-0.17 px).
    After 60 steps seed 0 was 0.94 px off there and 0.02-0.16 on a Xeon: where the
    short fit lands depends on the CPU's kernels."""
    torch.manual_seed(0)
    shift = torch.tensor([3.0, -2.0])
    image1, image2 = _shifted_pair(48, 64, 3, -2)
    model = PWCLite(PWCLiteConfig())
    config = FlowLossConfig(census_from_step=None, occlusion=False, with_backward=False)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step in range(90):
        terms = unsupervised_flow_loss(model(image1, image2, with_backward=False), image1, image2, config, step)
        optimizer.zero_grad()
        terms["total"].backward()
        optimizer.step()
    with torch.no_grad():
        flow = model(image1, image2, with_backward=False)["flow_fw"][0]
    mean_flow = flow[0, :, 8:-8, 8:-8].mean(dim=(1, 2))
    error = (mean_flow - shift).norm()
    assert error < 0.5, mean_flow
    assert error < 0.25 * shift.norm()  # clearly better than zero flow


def test_the_flow_stage_predicts_full_resolution_flows_when_trained_on_decoded_levels():
    from umvs.train.config import preset
    from umvs.train.stages import make_task

    config = preset("tiny_cpu", "flow")
    assert not config.model.flow.upsample  # scored at the decoded resolutions in training
    task = make_task(config)
    torch.manual_seed(0)
    model = task.build_model()
    images = torch.rand(1, 3, 3, 64, 80)
    with torch.no_grad():
        flow = task.predict(model, {"images": images})["flow_fw"]
        decoded = model(images[:, 0], images[:, 1], with_backward=False)["flow_fw"][0]
    assert tuple(decoded.shape) == (1, 2, 16, 20) and tuple(flow.shape) == (1, 2, 64, 80)
    torch.testing.assert_close(flow, upsample_flow(decoded, 4, (64, 80)))
    assert full_resolution(flow, config.model.flow, (64, 80)) is flow


def test_image_scale_runs_the_network_on_smaller_images_and_returns_flows_at_the_images_size():
    from umvs.config import replace
    from umvs.train.config import preset
    from umvs.train.stages import make_task

    config = replace(preset("tiny_cpu", "flow"), model={"flow": {"image_scale": 0.5}})
    flow_config = config.model.flow
    task = make_task(config)
    torch.manual_seed(0)
    model = task.build_model()
    images = torch.rand(1, 3, 3, 64, 80)
    assert network_size((64, 80), flow_config) == (32, 40)
    with torch.no_grad():
        flow = task.predict(model, {"images": images})["flow_fw"]
        decoded = model(network_images(images[:, 0], flow_config), network_images(images[:, 1], flow_config), with_backward=False)
    assert tuple(decoded["flow_fw"][0].shape) == (1, 2, 8, 10) and tuple(flow.shape) == (1, 2, 64, 80)
    torch.testing.assert_close(flow, upsample_flow(upsample_flow(decoded["flow_fw"][0], 4, (32, 40)), 2, (64, 80)))
    batched = estimate_flow(model, images[:, 0], images[:, 1])[0]  # batched with the backward pass: float noise
    torch.testing.assert_close(batched, flow, atol=1e-4, rtol=1e-3)
    # 1.5 px at the decoded 1/4 of the network's 32x40 is 6 px there, 12 px at the images' 64x80
    constant = torch.full((1, 2, 8, 10), 1.5)
    torch.testing.assert_close(full_resolution(constant, flow_config, (64, 80)), torch.full((1, 2, 64, 80), 12.0))
    terms = task.step(model, {"images": images}, 0)  # the unsupervised loss on the half-size pair
    assert torch.isfinite(terms["total"]) and terms["total"].requires_grad
    with pytest.raises(ConfigError, match="image_scale"):
        PWCLiteConfig(image_scale=0.0)
