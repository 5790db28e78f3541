"""MC-Dropout: the dropout layer and its switches, seeded masks, Eq. 10 statistics,
and the fast shared-trunk sampler against T independent full forward passes."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn
from mvs_cases import random_inputs

from umvs.errors import ConfigError, ShapeError
from umvs.models import CasMVSNetConfig, MVSNetConfig, build_model, mc_sample, mc_sample_naive
from umvs.models.dropout import MCDropout, dropout_layers, mask_seed, mc_mode, seeded_dropout, set_mc_mode

pytestmark = pytest.mark.usefixtures("one_thread")


def perturbed_model(name: str, config, dtype=torch.float32, seed: int = 0):
    """A model whose BatchNorm statistics and aleatoric head are not at their
    defaults, so that a BN left in training mode or a skipped head would show."""
    torch.manual_seed(seed)
    model = build_model(name, config).to(dtype)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (nn.BatchNorm2d, nn.BatchNorm3d)):
                module.running_mean.copy_(torch.rand(module.running_mean.shape, generator=generator, dtype=dtype) * 0.2 - 0.1)
                module.running_var.copy_(torch.rand(module.running_var.shape, generator=generator, dtype=dtype) * 0.01 + 1e-3)
        model.aleatoric.conv5.bias.fill_(-2.0)
    return model


MVSNET_SMALL = MVSNetConfig(num_depths=16)
CASES = {
    "mvsnet": ("mvsnet", MVSNET_SMALL, 16),
    "mvsnet-extra-dropout": ("mvsnet", MVSNetConfig(num_depths=16, extra_dropout_quarter=True), 16),
    "casmvsnet": ("casmvsnet", CasMVSNetConfig(ndepths=(16, 8, 8)), 64),
}


# --------------------------------------------------------------------------- the layer


def test_dropout_layer_has_no_state_and_follows_modes():
    layer = MCDropout(0.5)
    assert list(layer.parameters()) == [] and list(layer.buffers()) == [] and layer.state_dict() == {}
    x = torch.ones(4, 1000)
    layer.eval()
    assert torch.equal(layer(x), x)
    layer.train()
    dropped = layer(x)
    assert set(dropped.unique().tolist()) <= {0.0, 2.0}
    assert 0.4 < (dropped == 0).float().mean() < 0.6
    layer.eval()
    layer.mc_enabled = True
    assert not torch.equal(layer(x), x)
    with pytest.raises(ConfigError):
        MCDropout(1.0)


def test_seeded_masks_do_not_depend_on_stacking():
    net = nn.Sequential(MCDropout(0.5))
    x = torch.ones(6, 3, 5)
    with mc_mode(net), seeded_dropout(net, seed=4, samples=[0, 1, 2], batch_size=2):
        stacked = net(x)
    for t in range(3):
        with mc_mode(net), seeded_dropout(net, seed=4, samples=[t], batch_size=2):
            alone = net(x[:2])
        assert torch.equal(stacked[2 * t : 2 * t + 2], alone)
    with mc_mode(net), seeded_dropout(net, seed=[4, 9], samples=[0], batch_size=2):
        per_item = net(x[:2])
    with mc_mode(net), seeded_dropout(net, seed=9, samples=[0], batch_size=1):
        item_one = net(x[:1])
    assert torch.equal(per_item[1:], item_one) and not torch.equal(per_item[:1], item_one)
    with mc_mode(net), seeded_dropout(net, seed=4, samples=[0, 1]), pytest.raises(ShapeError):
        net(x[:3])
    with pytest.raises(ShapeError):
        with seeded_dropout(net, seed=[1, 2, 3], samples=[0], batch_size=2):
            pass
    assert net[0].row_seeds is None  # restored


def test_mask_seed_separates_seed_sample_and_layer():
    seeds = {mask_seed(s, t, layer) for s in range(3) for t in range(20) for layer in ("a.drop6", "a.drop7")}
    assert len(seeds) == 3 * 20 * 2
    assert all(0 <= value < 2**63 for value in seeds)


# --------------------------------------------------------------------------- MC mode


def test_mc_mode_turns_on_dropout_only_and_restores_every_flag():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    model.train()
    model.aleatoric.eval()
    before = {name: module.training for name, module in model.named_modules()}
    with mc_mode(model):
        assert all(not module.training for module in model.modules())
        assert all(layer.mc_enabled for _, layer in dropout_layers(model))
    assert {name: module.training for name, module in model.named_modules()} == before
    assert not any(layer.mc_enabled for _, layer in dropout_layers(model))
    set_mc_mode(model, True)
    assert not model.training and all(layer.mc_enabled for _, layer in dropout_layers(model))
    set_mc_mode(model, False)
    assert not any(layer.mc_enabled for _, layer in dropout_layers(model))


@pytest.mark.parametrize("case", ["mvsnet", "casmvsnet"])
def test_mc_mode_changes_nothing_but_dropout(case):
    name, config, num_depths = CASES[case]
    inputs = random_inputs(1, 3, 64, 64, num_depths=num_depths)
    model = perturbed_model(name, config).eval()
    bn_state = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        reference = model(*inputs)
        for _, layer in dropout_layers(model):  # rate 0: MC mode must then equal eval exactly
            layer.rate = 0.0
        with mc_mode(model):
            no_drop = model(*inputs)
        for _, layer in dropout_layers(model):
            layer.rate = 0.5
        with mc_mode(model):
            sampled = model(*inputs)
    assert torch.equal(no_drop["depth"], reference["depth"])
    assert torch.equal(no_drop["log_var"], reference["log_var"])
    assert not torch.equal(sampled["depth"], reference["depth"])
    assert torch.equal(sampled["log_var"], reference["log_var"])  # the head has no dropout
    assert all(torch.equal(v, bn_state[k]) for k, v in model.state_dict().items())  # BN statistics untouched


# --------------------------------------------------------------------------- fast == naive


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("chunk_size", [2, None])
def test_fast_sampling_equals_naive_passes_with_the_same_masks(case, chunk_size):
    name, config, num_depths = CASES[case]
    model = perturbed_model(name, config, dtype=torch.float64)
    height = 32 if name == "casmvsnet" else 64  # CasMVSNet's later stages are the costly part
    inputs = random_inputs(2, 3, height, 64, num_depths=num_depths, dtype=torch.float64)
    fast = mc_sample(model, *inputs, T=5, seed=11, return_samples=True, chunk_size=chunk_size)
    naive = mc_sample_naive(model, *inputs, T=5, seed=11, return_samples=True)
    assert fast.samples.shape == (5, *fast.mean.shape)
    assert (fast.samples - naive.samples).abs().max() < 1e-5
    for field in ("mean", "epistemic_var", "aleatoric_var", "uncertainty", "confidence"):
        assert (getattr(fast, field) - getattr(naive, field)).abs().max() < 1e-5, field
    assert fast.epistemic_var.max() > 0  # the samples do differ


def test_fast_sampling_matches_in_float32_too():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    inputs = random_inputs(1, 3, 64, 64, num_depths=16)
    fast = mc_sample(model, *inputs, T=4, seed=2, return_samples=True, chunk_size=3)
    naive = mc_sample_naive(model, *inputs, T=4, seed=2, return_samples=True)
    assert torch.allclose(fast.samples, naive.samples, rtol=1e-5, atol=1e-5 * 600)


def test_fast_sampling_computes_the_trunk_once():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    inputs = random_inputs(1, 3, 64, 64, num_depths=16)
    calls = {"feature": 0, "conv0": 0, "prob": 0}
    hooks = [
        getattr_path(model.backbone, path).register_forward_hook(lambda *_, key=key: calls.__setitem__(key, calls[key] + 1))
        for key, path in (("feature", "feature"), ("conv0", "cost_regularization.conv0"), ("prob", "cost_regularization.prob"))
    ]
    mc_sample(model, *inputs, T=6, chunk_size=4)
    assert calls == {"feature": 1, "conv0": 1, "prob": 2}  # 6 samples in chunks of 4 + 2
    calls.update(feature=0, conv0=0, prob=0)
    mc_sample_naive(model, *inputs, T=6)
    assert calls == {"feature": 6, "conv0": 6, "prob": 6}
    for hook in hooks:
        hook.remove()


def getattr_path(module: nn.Module, path: str) -> nn.Module:
    for part in path.split("."):
        module = getattr(module, part)
    return module


# --------------------------------------------------------------------------- results


def test_results_are_reproducible_and_chunking_invariant():
    model = perturbed_model("casmvsnet", CASES["casmvsnet"][1])
    inputs = random_inputs(1, 3, 64, 64, num_depths=64)
    a = mc_sample(model, *inputs, T=4, seed=5, return_samples=True, chunk_size=1)
    b = mc_sample(model, *inputs, T=4, seed=5, return_samples=True, chunk_size=4)
    c = mc_sample(model, *inputs, T=4, seed=6, return_samples=True)
    assert torch.allclose(a.samples, b.samples, rtol=1e-6, atol=1e-4)
    assert not torch.allclose(a.samples, c.samples)
    assert a.mean.shape == (1, 64, 64)


def test_results_follow_eq_10():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    inputs = random_inputs(2, 3, 64, 64, num_depths=16)
    result = mc_sample(model, *inputs, T=6, seed=0, return_samples=True)
    samples = result.samples.double()
    assert torch.allclose(result.mean.double(), samples.mean(0), atol=1e-4)
    # Eq. 10: (1/T) Σ D_t² - D̄² (population variance).
    assert torch.allclose(result.epistemic_var.double(), (samples**2).mean(0) - samples.mean(0) ** 2, atol=1e-3)
    with torch.no_grad():
        model.eval()
        log_var = model(*inputs)["log_var"]
    assert torch.allclose(result.aleatoric_var, torch.exp(log_var), rtol=1e-5)
    assert torch.allclose(result.uncertainty, result.epistemic_var + result.aleatoric_var)
    assert result.confidence.shape == result.mean.shape
    assert not result.mean.requires_grad
    assert mc_sample(model, *inputs, T=2).samples is None


def test_model_state_is_restored_and_bad_counts_rejected():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    model.train()
    inputs = random_inputs(1, 3, 64, 64, num_depths=16)
    mc_sample(model, *inputs, T=2)
    assert model.training and model.backbone.cost_regularization.conv0.bn.training
    assert not any(layer.mc_enabled or layer.row_seeds is not None for _, layer in dropout_layers(model))
    with pytest.raises(ConfigError, match="T"):
        mc_sample(model, *inputs, T=0)
    with pytest.raises(ConfigError, match="chunk_size"):
        mc_sample(model, *inputs, T=2, chunk_size=0)


def test_memory_budget_sets_the_chunk_size():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    inputs = random_inputs(1, 3, 64, 64, num_depths=16)
    calls = []
    hook = model.backbone.cost_regularization.prob.register_forward_hook(lambda _m, args, _o: calls.append(args[0].shape[0]))
    with torch.no_grad():
        trunk = model.backbone.trunk(*inputs)
    per_sample = model.backbone.head_bytes_per_sample(trunk)
    mc_sample(model, *inputs, T=5, memory_budget_bytes=2 * per_sample)
    assert calls == [2, 2, 1]
    calls.clear()
    mc_sample(model, *inputs, T=5, memory_budget_bytes=1)  # at least one sample per chunk
    assert calls == [1] * 5
    hook.remove()


# --------------------------------------------------------------------------- cascade="stage1"


def test_stage1_cascade_mode_refines_the_mean_of_stage1_samples_once():
    """The approximate CasMVSNet mode: T stage-1 samples (the same masks as full
    passes), stages 2-3 once around their mean, stage 1's variance upsampled."""
    from umvs.models.casmvsnet import upsample_depth

    model = perturbed_model("casmvsnet", CASES["casmvsnet"][1], dtype=torch.float64)
    inputs = random_inputs(2, 3, 32, 64, num_depths=64, dtype=torch.float64)
    calls = []
    hook = model.backbone.cost_regularization[1].register_forward_hook(lambda _m, args, _o: calls.append(args[0].shape[0]))
    result = mc_sample(model, *inputs, T=5, seed=3, chunk_size=2, cascade="stage1", return_samples=True)
    hook.remove()
    assert calls == [2]  # stage 2 ran once, for the 2 batch items, not per sample

    stage1 = []
    with torch.no_grad(), mc_mode(model):
        for t in range(5):
            with seeded_dropout(model.backbone, 3, [t], 2):
                stage1.append(model(*inputs)["stage1"]["depth"])
        stage1 = torch.stack(stage1)
        trunk = model.backbone.trunk(*inputs)
        refined = model.backbone.refine(trunk, {"depth": stage1.mean(0)})
    size = tuple(result.mean.shape[-2:])
    assert size == (32, 64)
    assert (result.mean - refined["depth"]).abs().max() < 1e-6
    expected_var = upsample_depth(((stage1 - stage1.mean(0)) ** 2).mean(0), size)
    assert (result.epistemic_var - expected_var).abs().max() < 1e-6
    assert result.epistemic_var.max() > 0
    assert torch.allclose(result.uncertainty, result.epistemic_var + result.aleatoric_var)
    assert result.samples.shape == (5, 2, 32, 64)
    assert (result.samples[:, :, ::4, ::4] - stage1).abs().max() < 1e-6


def test_stage1_cascade_mode_is_rejected_where_it_means_nothing():
    model = perturbed_model("mvsnet", MVSNET_SMALL)
    inputs = random_inputs(1, 3, 64, 64, num_depths=16)
    with pytest.raises(ConfigError, match="cascade.*MVSNet"):
        mc_sample(model, *inputs, T=2, cascade="stage1")
    with pytest.raises(ConfigError, match="cascade"):
        mc_sample(model, *inputs, T=2, cascade="all")
