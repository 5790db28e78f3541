"""Uncertainty mask (Eq. 11) and L_uc (Eq. 12)."""

import math

import pytest
import torch

from umvs import config as cfg
from umvs.errors import ConfigError, ShapeError
from umvs.losses.self_training import SelfTrainingConfig, uncertainty_loss, uncertainty_mask

XI = 0.3
U_LIMIT = -math.log(XI)  # exp(-U) > xi  <=>  U < -log(xi) ~ 1.204


def _data(seed=0, shape=(2, 12, 16)):
    generator = torch.Generator().manual_seed(seed)
    pseudo = 500 + 20 * torch.rand(shape, generator=generator, dtype=torch.float64)
    pred = pseudo + 3 * torch.randn(shape, generator=generator, dtype=torch.float64)
    U = 2.5 * torch.rand(shape, generator=generator, dtype=torch.float64)  # about half above the limit
    return pred, pseudo, U


class TestUncertaintyMask:
    def test_threshold_is_eq11(self):
        U = torch.tensor([0.0, U_LIMIT - 1e-6, U_LIMIT + 1e-6, 10.0], dtype=torch.float64)
        assert uncertainty_mask(U, XI).tolist() == [True, True, False, False]

    def test_non_finite_uncertainty_is_uncertain(self):
        U = torch.tensor([math.nan, math.inf, -math.inf, 0.5])
        assert uncertainty_mask(U, XI).tolist() == [False, False, False, True]

    def test_in_interval_units_each_sample_is_measured_in_its_own_plane_spacing(self):
        # sample 0: planes 2 apart, U = 4 is one squared interval; sample 1: 10 apart
        U = torch.tensor([[[4.0, 4.0 * (U_LIMIT + 0.01)]], [[100.0 * (U_LIMIT - 0.01), 200.0]]], dtype=torch.float64)
        interval = torch.tensor([2.0, 10.0])
        assert uncertainty_mask(U, XI, interval).tolist() == [[[True, False]], [[True, False]]]
        assert not uncertainty_mask(U, XI).any()  # in squared depth units every pixel is uncertain


class TestUncertaintyLoss:
    def test_value_is_masked_smooth_l1_normalised_by_the_mask(self):
        pred, pseudo, U = _data()
        mask = U < U_LIMIT
        diff = (pred - pseudo).abs()
        expected = torch.where(diff < 1, 0.5 * diff**2, diff - 0.5)[mask].mean()
        out = uncertainty_loss(pred, pseudo, U, SelfTrainingConfig(xi=XI))
        assert torch.allclose(out["uc"], expected)
        assert torch.allclose(out["mask_ratio"], mask.double().mean())
        assert torch.equal(out["total"], out["uc"])

    def test_ignores_pixels_above_the_uncertainty_threshold(self):
        pred, pseudo, U = _data()
        uncertain = U >= U_LIMIT
        assert 0.2 < uncertain.double().mean() < 0.8
        changed = torch.where(uncertain, pred + 1e3 * torch.randn_like(pred), pred).requires_grad_(True)
        base = uncertainty_loss(pred, pseudo, U)["total"]
        out = uncertainty_loss(changed, pseudo, U)["total"]
        assert torch.equal(out, base)
        out.backward()
        assert (changed.grad[uncertain] == 0).all() and (changed.grad[~uncertain] != 0).any()

    def test_stage1_loss_is_added_at_its_weight(self):
        pred, pseudo, U = _data()
        stage1 = torch.tensor(2.5, dtype=torch.float64, requires_grad=True)
        out = uncertainty_loss(pred, pseudo, U, SelfTrainingConfig(stage1_weight=0.1), stage1_loss=stage1)
        assert torch.allclose(out["total"], out["uc"] + 0.25)
        assert out["stage1"] == 2.5 and not out["stage1"].requires_grad
        out["total"].backward()
        assert stage1.grad == pytest.approx(0.1)

    def test_interval_units_supervise_what_the_planes_resolve(self):
        pred, pseudo, U = _data()
        interval = torch.tensor([3.0, 0.5])
        out = uncertainty_loss(pred, pseudo, U, SelfTrainingConfig(uncertainty_unit="interval"), depth_interval=interval)
        expected = (U / interval.double().reshape(2, 1, 1) ** 2 < U_LIMIT).double().mean()
        assert torch.allclose(out["mask_ratio"], expected)
        assert out["mask_ratio"] > uncertainty_loss(pred, pseudo, U)["mask_ratio"]  # sample 0's 3-unit planes admit more
        with pytest.raises(ValueError, match="depth_interval"):
            uncertainty_loss(pred, pseudo, U, SelfTrainingConfig(uncertainty_unit="interval"))

    def test_supervised_mask_narrows_eq11s(self):
        pred, pseudo, U = _data()
        supervised = torch.zeros(pred.shape, dtype=torch.bool)
        supervised[:, :6] = True  # the top half of every map
        out = uncertainty_loss(pred, pseudo, U, supervised=supervised)
        assert torch.allclose(out["mask_ratio"], ((U < U_LIMIT) & supervised).double().mean())
        with pytest.raises(ShapeError, match="supervised"):
            uncertainty_loss(pred, pseudo, U, supervised=supervised[:, :-1])

    def test_pseudo_label_gets_no_gradient(self):
        pred, pseudo, U = _data()
        pseudo.requires_grad_(True)
        pred.requires_grad_(True)
        uncertainty_loss(pred, pseudo, U)["total"].backward()
        assert pseudo.grad is None and pred.grad is not None

    def test_every_parameter_of_the_depth_net_gets_a_gradient(self):
        torch.manual_seed(0)
        net = torch.nn.Conv2d(3, 1, 3, padding=1).to(torch.float64)
        image = torch.rand(2, 3, 12, 16, dtype=torch.float64)
        _, pseudo, U = _data()
        depth = 510 + 20 * torch.tanh(net(image)[:, 0])
        uncertainty_loss(depth, pseudo, U)["total"].backward()
        for name, param in net.named_parameters():
            assert torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0, name


class TestBadInput:
    def test_nan_and_inf_everywhere_stay_finite(self):
        pred, pseudo, U = _data()
        pred, pseudo, U = pred.clone(), pseudo.clone(), U.clone()
        pred[0, 0, :4] = math.nan
        pred[1, 3, 3] = math.inf
        pseudo[0, 5, :] = math.nan
        pseudo[1, 6, :] = -math.inf
        U[0, 7, :] = math.nan
        U[1, 8, :] = -math.inf
        pred.requires_grad_(True)
        out = uncertainty_loss(pred, pseudo, U, stage1_loss=torch.tensor(math.nan, dtype=torch.float64))
        assert all(torch.isfinite(out[k]) for k in ("total", "uc", "mask_ratio"))
        out["total"].backward()
        assert torch.isfinite(pred.grad).all()
        assert torch.isnan(out["stage1"])  # reported as it came, kept out of the total

    def test_all_uncertain_gives_a_finite_zero(self):
        pred, pseudo, U = _data()
        pred.requires_grad_(True)
        out = uncertainty_loss(pred, pseudo, torch.full_like(U, 100.0))
        assert out["total"] == 0 and out["mask_ratio"] == 0
        out["total"].backward()
        assert (pred.grad == 0).all()

    def test_depth_outside_the_range_and_missing_labels(self):
        pred, pseudo, U = _data()
        pred = torch.full_like(pred, 1e9).requires_grad_(True)
        pseudo = pseudo.clone()
        pseudo[0] = 0.0  # no label on sample 0
        out = uncertainty_loss(pred, pseudo, U)
        assert torch.isfinite(out["total"])
        out["total"].backward()
        assert torch.isfinite(pred.grad).all() and (pred.grad[0] == 0).all()

    def test_shape_errors(self):
        pred, pseudo, U = _data()
        with pytest.raises(ShapeError, match="U"):
            uncertainty_loss(pred, pseudo, U[:, :-1])
        with pytest.raises(ShapeError, match="depth_pred"):
            uncertainty_loss(pred[0], pseudo[0], U[0].unsqueeze(0))


def test_config_defaults_and_validation():
    c = SelfTrainingConfig()
    assert (c.xi, c.stage1_weight) == (0.3, 0.1)
    assert cfg.from_dict(SelfTrainingConfig, cfg.to_dict(c)) == c
    with pytest.raises(ConfigError, match="xi"):
        SelfTrainingConfig(xi=1.5)
    with pytest.raises(ConfigError, match="smooth_l1_beta"):
        SelfTrainingConfig(smooth_l1_beta=0.0)
    with pytest.raises(ConfigError, match="uncertainty_unit"):
        SelfTrainingConfig(uncertainty_unit="mm")
    with pytest.raises(ConfigError, match="min_texture"):
        SelfTrainingConfig(min_texture=-0.1)
