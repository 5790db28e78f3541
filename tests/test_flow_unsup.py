"""The unsupervised flow loss of RGB2Flow: occlusion, census, smoothness, switches, gradients."""

import pytest
import torch
import torch.nn.functional as F

from umvs.config import from_dict, to_dict
from umvs.errors import ConfigError, ShapeError
from umvs.losses.flow_unsup import (
    FlowLossConfig,
    census_loss,
    census_transform,
    edge_aware_smoothness,
    unsupervised_flow_loss,
)
from umvs.losses.occlusion import forward_backward_occlusion
from umvs.losses.ssim import ssim_dissimilarity
from umvs.models.pwcnet import PWCLite, PWCLiteConfig

ONE_LEVEL = {"level_weights": (1.0,), "smooth_level_weights": (1.0,)}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _texture(height, width, margin=0, seed=0):
    """A smooth random RGB texture (B=1) in [0, 1], ``margin`` pixels larger on every side."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, height + 2 * margin, width + 2 * margin, generator=generator)
    return F.avg_pool2d(F.pad(noise, [2, 2, 2, 2], mode="reflect"), 5, stride=1)


def _shifted_pair(height, width, du, dv):
    """``image2(p + (du, dv)) = image1(p)``, cropped from one larger texture."""
    margin = max(abs(du), abs(dv)) + 1
    texture = _texture(height, width, margin)
    image1 = texture[..., margin : margin + height, margin : margin + width]
    image2 = texture[..., margin - dv : margin - dv + height, margin - du : margin - du + width]
    return image1, image2


def _constant_flow(u, v, height, width, batch=1):
    return torch.tensor([u, v], dtype=torch.float32).view(1, 2, 1, 1).expand(batch, 2, height, width).clone()


# --------------------------------------------------------------------------- occlusion


def _occluded(flow_fw, flow_bw, outside_is_occluded=True):
    """The occlusion mask as the flow loss computes it (flows used as they are), as floats."""
    return forward_backward_occlusion(flow_fw, flow_bw, outside_is_occluded=outside_is_occluded, require_finite=False).float()


def test_occlusion_marks_pixels_that_move_out_of_the_image():
    flow_fw = _constant_flow(2.0, 0.0, 6, 8)
    occluded = _occluded(flow_fw, -flow_fw)
    expected = torch.zeros(1, 1, 6, 8)
    expected[..., 6:] = 1.0  # u + 2 > 7
    torch.testing.assert_close(occluded, expected)


def test_occlusion_of_sub_pixel_exits_needs_the_outside_test():
    flow_fw = _constant_flow(0.5, 0.0, 4, 6)
    assert _occluded(flow_fw, -flow_fw, outside_is_occluded=False).sum() == 0
    assert _occluded(flow_fw, -flow_fw)[..., -1].eq(1).all()


def test_occlusion_marks_background_covered_by_a_moving_square():
    """A 4×4 square at columns 4..7 moves 3 px right over a static background: the
    background at columns 8..10 is covered in image 2 (forward occlusion), the one at
    4..6 is uncovered (backward occlusion); everything else is consistent."""
    height, width, top, left, size, move = 12, 16, 4, 4, 4, 3
    flow_fw = torch.zeros(1, 2, height, width)
    flow_fw[0, 0, top : top + size, left : left + size] = move
    flow_bw = torch.zeros(1, 2, height, width)
    flow_bw[0, 0, top : top + size, left + move : left + move + size] = -move

    covered = torch.zeros(1, 1, height, width)
    covered[..., top : top + size, left + size : left + size + move] = 1.0
    uncovered = torch.zeros(1, 1, height, width)
    uncovered[..., top : top + size, left : left + move] = 1.0
    torch.testing.assert_close(_occluded(flow_fw, flow_bw), covered)
    torch.testing.assert_close(_occluded(flow_bw, flow_fw), uncovered)


def test_occlusion_threshold_grows_with_the_flow_magnitude():
    # 1 px of inconsistency is occluded for small flows, tolerated for 10 px flows
    small, large = _constant_flow(1.0, 0.0, 4, 40), _constant_flow(10.0, 0.0, 4, 40)
    assert _occluded(small, -small + _constant_flow(1.0, 0, 4, 40))[..., :8].eq(1).all()
    assert _occluded(large, -large + _constant_flow(1.0, 0, 4, 40))[..., :8].eq(0).all()


def test_occlusion_checks_its_inputs():
    with pytest.raises(ShapeError, match="flow_fw"):
        forward_backward_occlusion(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4))
    with pytest.raises(ShapeError, match="flow_bw"):
        forward_backward_occlusion(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 5))


# --------------------------------------------------------------------------- photometric blocks


def test_census_of_an_image_with_itself_is_zero_and_ignores_brightness_offsets():
    image = _texture(16, 20)
    assert census_loss(image, image).abs().max() == 0
    brighter = image + 0.1  # the census transform compares neighbours only
    assert census_loss(image, brighter).max() < 1e-5
    assert (image - brighter).abs().mean() > 0.09
    assert census_loss(image, _texture(16, 20, seed=1)).mean() > 0.1
    assert census_transform(image).shape == (1, 9, 16, 20)


def test_ssim_dissimilarity_is_zero_for_identical_images_only():
    image = _texture(10, 12)
    assert ssim_dissimilarity(image, image).abs().max() < 1e-6
    assert ssim_dissimilarity(image, _texture(10, 12, seed=1)).mean() > 0.05


def test_ssim_dissimilarity_reflect_padding_only_adds_the_border():
    image1, image2 = _texture(10, 12), _texture(10, 12, seed=1)
    padded = ssim_dissimilarity(image1, image2, padding="reflect")
    assert padded.shape == image1.shape
    torch.testing.assert_close(padded[..., 1:-1, 1:-1], ssim_dissimilarity(image1, image2))
    with pytest.raises(ConfigError, match="window"):
        ssim_dissimilarity(image1, image2, window=4)


# --------------------------------------------------------------------------- smoothness


def _linear_flow(height, width):
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij")
    return torch.stack([0.3 * u - 0.2 * v + 1.0, 0.1 * u + 0.5 * v - 2.0]).unsqueeze(0)


def test_second_order_smoothness_of_a_linear_flow_is_zero():
    image = _texture(12, 16)
    flow = _linear_flow(12, 16)
    assert edge_aware_smoothness(flow, image, edge_constant=10.0, order=2) < 1e-6
    assert edge_aware_smoothness(flow, image, edge_constant=10.0, order=1) > 0.05
    assert edge_aware_smoothness(flow.square(), image, edge_constant=10.0, order=2) > 0.01


def test_first_order_smoothness_of_a_constant_flow_is_zero_and_edges_lower_the_cost():
    image = _texture(12, 16)
    assert edge_aware_smoothness(_constant_flow(1.0, 2.0, 12, 16), image, 10.0, order=1) == 0
    flow = torch.randn(1, 2, 12, 16)
    flat = torch.full_like(image, 0.5)
    edges = torch.zeros_like(image)
    edges[..., ::2] = 1.0  # a strong edge between every pair of columns
    assert edge_aware_smoothness(flow, edges, 10.0, order=1) < 0.6 * edge_aware_smoothness(flow, flat, 10.0, order=1)


# --------------------------------------------------------------------------- the loss


def test_the_true_flow_scores_better_than_zero_flow():
    image1, image2 = _shifted_pair(24, 32, 3, -2)
    config = FlowLossConfig(occlusion_from_step=0, census_from_step=None, **ONE_LEVEL)
    for step, census in ((0, None), (10, 5)):
        config_step = FlowLossConfig(occlusion_from_step=0, census_from_step=census, **ONE_LEVEL)
        true = {"flow_fw": [_constant_flow(3.0, -2.0, 24, 32)], "flow_bw": [_constant_flow(-3.0, 2.0, 24, 32)]}
        zero = {"flow_fw": [_constant_flow(0.0, 0.0, 24, 32)], "flow_bw": [_constant_flow(0.0, 0.0, 24, 32)]}
        at_true = unsupervised_flow_loss(true, image1, image2, config_step, step)
        at_zero = unsupervised_flow_loss(zero, image1, image2, config_step, step)
        assert at_true["photometric"] < 1e-3 < at_zero["photometric"]
    # the true flows leave the image in a 3 (resp. 2) px band: that is what the mask drops
    terms = unsupervised_flow_loss(true, image1, image2, config, 0)
    torch.testing.assert_close(terms["occlusion_ratio"], torch.tensor(1 - 29 * 22 / (24 * 32)))


def test_terms_add_up_and_the_occlusion_ratio_is_detached():
    image1, image2 = _shifted_pair(32, 32, 1, 1)
    flows = {"flow_fw": [torch.randn(1, 2, 32, 32, requires_grad=True)], "flow_bw": [torch.randn(1, 2, 32, 32)]}
    terms = unsupervised_flow_loss(flows, image1, image2, FlowLossConfig(**ONE_LEVEL), step=0)
    assert set(terms) == {"total", "photometric", "smoothness", "occlusion_ratio"}
    torch.testing.assert_close(terms["total"], terms["photometric"] + terms["smoothness"])
    assert terms["total"].requires_grad and not terms["occlusion_ratio"].requires_grad
    assert terms["smoothness"] > 0


def test_census_switch_changes_the_photometric_term():
    image1 = _texture(24, 24)
    image2 = image1 + 0.2  # same structure, other brightness: L1 sees it, census does not
    zero = {"flow_fw": [torch.zeros(1, 2, 24, 24)], "flow_bw": [torch.zeros(1, 2, 24, 24)]}
    config = FlowLossConfig(census_from_step=100, **ONE_LEVEL)
    before = unsupervised_flow_loss(zero, image1, image2, config, step=99)["photometric"]
    after = unsupervised_flow_loss(zero, image1, image2, config, step=100)["photometric"]
    assert before > 0.02 and after < 1e-4
    never = FlowLossConfig(census_from_step=None, **ONE_LEVEL)
    torch.testing.assert_close(unsupervised_flow_loss(zero, image1, image2, never, step=10**6)["photometric"], before)


def test_occlusion_switch_and_an_all_occluded_pair_stay_finite():
    image1, image2 = _texture(16, 16), _texture(16, 16, seed=1)
    same = torch.full((1, 2, 16, 16), 0.0)
    same[:, 0] = 2.0  # both directions move right: inconsistent almost everywhere
    flows = {"flow_fw": [same.clone().requires_grad_()], "flow_bw": [same.clone()]}
    config = FlowLossConfig(occlusion_from_step=10, **ONE_LEVEL)
    before = unsupervised_flow_loss(flows, image1, image2, config, step=9)
    after = unsupervised_flow_loss(flows, image1, image2, config, step=10)
    torch.testing.assert_close(before["occlusion_ratio"], torch.tensor(2 / 16))  # only the 2 columns leaving
    assert after["occlusion_ratio"] == 1.0
    assert torch.isfinite(after["total"])
    off = FlowLossConfig(occlusion=False, **ONE_LEVEL)
    torch.testing.assert_close(unsupervised_flow_loss(flows, image1, image2, off, step=10)["occlusion_ratio"], before["occlusion_ratio"])


@pytest.mark.parametrize("step", [0, 60_000])  # L1 + SSIM / census + occlusion
def test_loss_of_the_network_is_finite_with_gradients_for_all_parameters(step):
    torch.manual_seed(0)
    model = PWCLite(PWCLiteConfig())
    image1, image2 = _shifted_pair(64, 64, 2, 1)
    # occlusion is left off here: an untrained net's two directions disagree everywhere
    config = FlowLossConfig(occlusion_from_step=10**9) if step else FlowLossConfig()
    terms = unsupervised_flow_loss(model(image1, image2), image1, image2, config, step)
    assert all(torch.isfinite(value) for value in terms.values())
    terms["total"].backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


@pytest.mark.parametrize("census_from", [None, 0])
def test_decoded_levels_scored_at_their_own_resolution_skip_those_under_three_pixels(census_from):
    """A 96×64 pair scored at the decoded resolutions: the 1/32 level is 2×3 pixels,
    too small for SSIM's or census's 3×3 window, and contributes no photometric term."""
    torch.manual_seed(0)
    model = PWCLite(PWCLiteConfig(pyramid_channels=(8, 8, 16, 16, 24, 24), upsample=False))
    image1, image2 = _shifted_pair(64, 96, 2, 1)
    output = model(image1, image2)
    assert tuple(output["flow_fw"][3].shape[-2:]) == (2, 3)
    config = FlowLossConfig(census_from_step=census_from, occlusion=False)
    terms = unsupervised_flow_loss(output, image1, image2, config, step=0)
    assert torch.isfinite(terms["total"])
    # changing the 2x3 level's flow changes nothing; changing the 4x6 level's does
    tiny = {k: [f if i != 3 else f + 5.0 for i, f in enumerate(v)] for k, v in output.items()}
    small = {k: [f if i != 2 else f + 5.0 for i, f in enumerate(v)] for k, v in output.items()}
    assert torch.equal(unsupervised_flow_loss(tiny, image1, image2, config, step=0)["photometric"], terms["photometric"])
    assert not torch.equal(unsupervised_flow_loss(small, image1, image2, config, step=0)["photometric"], terms["photometric"])


def test_forward_only_needs_no_backward_flows():
    image1, image2 = _shifted_pair(16, 16, 1, 0)
    forward = {"flow_fw": [torch.zeros(1, 2, 16, 16)]}
    config = FlowLossConfig(occlusion=False, with_backward=False, **ONE_LEVEL)
    assert torch.isfinite(unsupervised_flow_loss(forward, image1, image2, config, step=0)["total"])
    with pytest.raises(ShapeError, match="flow_bw"):
        unsupervised_flow_loss(forward, image1, image2, FlowLossConfig(**ONE_LEVEL), step=0)


def test_bad_inputs_and_configs_are_named():
    image = _texture(16, 16)
    flows = {"flow_fw": [torch.zeros(1, 2, 16, 16)], "flow_bw": [torch.zeros(1, 2, 16, 16)]}
    with pytest.raises(ConfigError, match="level_weights"):
        unsupervised_flow_loss(flows, image, image, FlowLossConfig(), step=0)  # 5 weights, 1 level
    with pytest.raises(ShapeError, match="image2"):
        unsupervised_flow_loss(flows, image, image[..., :8], FlowLossConfig(**ONE_LEVEL), step=0)
    with pytest.raises(ShapeError, match=r"output\['flow_bw'\]\[0\]"):
        bad = {"flow_fw": flows["flow_fw"], "flow_bw": [torch.zeros(1, 2, 8, 8)]}
        unsupervised_flow_loss(bad, image, image, FlowLossConfig(**ONE_LEVEL), step=0)
    with pytest.raises(ConfigError, match="smoothness_order"):
        FlowLossConfig(smoothness_order=3)
    with pytest.raises(ConfigError, match="w_smooth"):
        FlowLossConfig(w_smooth=-1.0)


def test_config_round_trips_through_a_dict():
    config = FlowLossConfig(census_from_step=None, level_weights=(1.0, 0.5), smooth_level_weights=(1.0, 0.0))
    assert from_dict(FlowLossConfig, to_dict(config)) == config
    with pytest.raises(ConfigError, match="w_censuss"):
        from_dict(FlowLossConfig, {"w_censuss": 1.0})


@pytest.fixture(scope="module")
def flow_data(micro_data):
    """The micro set's training views with GT depth, as the flow stage reads them."""
    from test_train import tiny_config

    from umvs.config import replace
    from umvs.data.datasets import build_dataset
    from umvs.io.layouts import DTUTrainLayout

    config = tiny_config(micro_data, micro_data, "flow", "epe").data.train
    config = replace(config, load_gt=True, light=DTUTrainLayout(config.root).standard_light())
    return build_dataset(config), config


def test_flow_epe_of_zero_flow_is_the_baseline_and_of_the_gt_flow_is_zero(flow_data, monkeypatch):
    from umvs.eval import flow_metrics

    dataset, config = flow_data
    reader = flow_metrics.gt_depth_reader(config)
    model = PWCLite(PWCLiteConfig(pyramid_channels=(8, 8, 16, 16, 24, 24)))

    def zero(flow_model, images, scale):
        shape = (images.shape[0], images.shape[1] - 1, 2, images.shape[-2] // 4, images.shape[-1] // 4)
        return torch.zeros(shape), torch.zeros(shape)

    monkeypatch.setattr(flow_metrics, "flows_for_views", zero)
    baseline = flow_metrics.flow_epe(model, dataset, 0.25, reader, max_items=3)
    assert baseline["pixels"] > 1000 and baseline["zero_epe_px"] > 1.0 and baseline["ratio"] == pytest.approx(1.0)
    assert sum(baseline[f"share_{name}"] for name in ("gt_0_2px", "gt_2_4px", "gt_4_6px", "gt_over_6px")) == pytest.approx(1.0)

    def truth(flow_model, images, scale):  # the flow the GT geometry induces: what a perfect model predicts
        sample = next(dataset[i] for i in range(len(dataset)) if torch.equal(dataset[i]["images"], images[0]))
        flows = torch.stack([flow_metrics.gt_flow(sample, sample["K_stages"][0], j, reader)[0] for j in range(1, images.shape[1])])
        return flows.unsqueeze(0), -flows.unsqueeze(0)

    monkeypatch.setattr(flow_metrics, "flows_for_views", truth)
    perfect = flow_metrics.flow_epe(model, dataset, 0.25, reader, max_items=3)
    assert perfect["epe_px"] < 1e-4 and perfect["zero_epe_px"] == pytest.approx(baseline["zero_epe_px"]) and perfect["ratio"] > 1e3
