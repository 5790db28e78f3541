"""CasMVSNet (cascade cost volumes) with Monte-Carlo Dropout in its first stage.

An FPN gives features at ¼, ½ and full resolution; stage 1 sweeps ``ndepths[0]``
planes uniformly over the given range at ¼ resolution, and each later stage sweeps
``ndepths[s]`` per-pixel hypotheses, ``ndepths[s] · ratio_s · interval`` wide, around
the upsampled (detached) previous depth. MC-Dropout is only in stage 1's U-Net, as
in the paper. ``interval`` is ``(d_max - d_min) / D`` of the given ``depth_values
(B, D)``, so pass the cam file's full hypothesis list (e.g. D = 192 on DTU).

For MC sampling, :meth:`CasMVSNet.trunk` runs once (all features, stage 1 down to
its first dropout layer) and :meth:`CasMVSNet.head` runs per sample (stage 1's
decoder, then stages 2-3, whose hypotheses follow the sampled depth).

Parameter names are cascade-stereo's (``arch_mode="fpn"``, ``share_cr=False``), so
its checkpoints load with ``strict=True``. Unlike it, the previous depth is
upsampled with this project's pixel-centre convention (see :func:`upsample_depth`)
and refinement is not offered.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn as nn
import torch.nn.functional as F

from umvs.geometry import scale_intrinsics
from umvs.models.config import CASMVSNET_STAGE_STRIDES as STAGE_STRIDES
from umvs.models.config import CASMVSNET_STAGES as STAGES
from umvs.models.config import STAGE_SCALES, UNET_STRIDE, CasMVSNetConfig
from umvs.models.modules import (
    ConvBnReLU,
    CostRegNet,
    check_mvs_inputs,
    depth_regression,
    photometric_confidence,
    reference_to_source,
    repeat_samples,
    validate_depth_values,
    variance_volume,
)
from umvs.models.mvsnet import HEAD_FLOATS_PER_VOXEL

#: Variance-volume construction holds about this many volumes of a stage's feature
#: channels at once (sum, sum of squares, one warped source).
VOLUME_COPIES = 3


class FeatureNet(nn.Module):
    """CasMVSNet's FPN feature extractor.

    ``(N, 3, H, W) → {"stage1": (N, 4b, H/4, W/4), "stage2": (N, 2b, H/2, W/2),
    "stage3": (N, b, H, W)}``.
    """

    def __init__(self, base_channels: int = 8):
        super().__init__()
        b = base_channels
        self.conv0 = nn.Sequential(ConvBnReLU(3, b, 3, 1, 1), ConvBnReLU(b, b, 3, 1, 1))
        self.conv1 = nn.Sequential(ConvBnReLU(b, 2 * b, 5, 2, 2), ConvBnReLU(2 * b, 2 * b, 3, 1, 1), ConvBnReLU(2 * b, 2 * b, 3, 1, 1))
        self.conv2 = nn.Sequential(ConvBnReLU(2 * b, 4 * b, 5, 2, 2), ConvBnReLU(4 * b, 4 * b, 3, 1, 1), ConvBnReLU(4 * b, 4 * b, 3, 1, 1))
        self.out1 = nn.Conv2d(4 * b, 4 * b, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * b, 4 * b, 1, bias=True)
        self.inner2 = nn.Conv2d(b, 4 * b, 1, bias=True)
        self.out2 = nn.Conv2d(4 * b, 2 * b, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(4 * b, b, 3, padding=1, bias=False)
        self.out_channels = (4 * b, 2 * b, b)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        conv0 = self.conv0(image)
        conv1 = self.conv1(conv0)
        conv2 = self.conv2(conv1)
        top_down = conv2
        stage1 = self.out1(top_down)
        top_down = F.interpolate(top_down, scale_factor=2, mode="nearest") + self.inner1(conv1)
        stage2 = self.out2(top_down)
        top_down = F.interpolate(top_down, scale_factor=2, mode="nearest") + self.inner2(conv0)
        stage3 = self.out3(top_down)
        return {"stage1": stage1, "stage2": stage2, "stage3": stage3}


@dataclass
class CasMVSNetTrunk:
    """What :meth:`CasMVSNet.trunk` computes once per input (batch ``B``)."""

    features: dict[str, torch.Tensor]  # stage -> (B, V, C_s, H_s, W_s)
    K: torch.Tensor  # (B, V, 3, 3) at image resolution
    ref_to_src: torch.Tensor  # (B, V-1, 4, 4)
    stage1_unet: dict[str, torch.Tensor]  # stage 1's U-Net above its first dropout
    stage1_hypotheses: torch.Tensor  # (B, ndepths[0])
    depth_interval: torch.Tensor  # (B,) the input's interval, (d_max - d_min) / D


class CasMVSNet(nn.Module):
    """CasMVSNet with MC-Dropout in stage 1. Attributes ``feature`` and
    ``cost_regularization`` (a ``ModuleList`` of one CostRegNet per stage) as in
    cascade-stereo.

    Example:
        >>> net = CasMVSNet(CasMVSNetConfig(ndepths=(16, 8, 8))).eval()
        >>> images = torch.rand(1, 3, 3, 32, 32)
        >>> K = torch.tensor([[30.0, 0, 16], [0, 30, 16], [0, 0, 1]]).expand(1, 3, 3, 3)
        >>> world_to_cam = torch.eye(4).expand(1, 3, 4, 4).clone()
        >>> world_to_cam[0, 1:, 0, 3] = torch.tensor([-5.0, 5.0])
        >>> out = net(images, K, world_to_cam, torch.linspace(100, 200, 64)[None])
        >>> tuple(out["depth"].shape), tuple(out["stage2"]["depth_values"].shape)
        ((1, 32, 32), (1, 8, 16, 16))
    """

    #: image sizes must be multiples of this: stage 1's feature stride × U-Net stride.
    stride = STAGE_STRIDES[0] * UNET_STRIDE
    #: the resolution contract (:mod:`umvs.models.outputs`): ``stage1..3`` at ¼, ½, 1;
    #: the top-level ``depth`` / ``confidence`` are stage 3's.
    stage_scales = STAGE_SCALES["casmvsnet"]

    def __init__(self, config: CasMVSNetConfig = CasMVSNetConfig()):
        super().__init__()
        self.config = config
        self.feature = FeatureNet(config.feature_base_channels)
        self.cost_regularization = nn.ModuleList(
            [
                CostRegNet(
                    self.feature.out_channels[index],
                    config.stage_channels[index],
                    dropout_rate=config.dropout_rate if index == 0 else None,  # MC-Dropout in stage 1 only
                    extra_dropout_quarter=config.extra_dropout_quarter,
                    sequential_deconv=False,
                    prob_bias=False,
                )
                for index in range(len(STAGES))
            ]
        )

    def forward(self, images, K, world_to_cam, depth_values) -> dict:
        """Depth of the reference view (view 0) at full resolution.

        Args:
            images: ``(B, V, 3, H, W)`` in [0, 1], ``H, W`` multiples of 32.
            K: ``(B, V, 3, 3)`` at image resolution.
            world_to_cam: ``(B, V, 4, 4)``.
            depth_values: ``(B, D)`` increasing hypotheses spanning the depth range
                (``D`` sets the base interval; stage 1 resamples the range).

        Returns:
            ``depth`` and ``confidence`` ``(B, H, W)`` (stage 3's), and per stage
            ``"stage1"``.. ``"stage3"``: dicts of ``depth``, ``confidence``
            ``(B, H_s, W_s)`` and ``depth_values`` ``(B, D_s, H_s, W_s)``.
        """
        if self.config.validate_inputs:
            self.validate_inputs(images, K, world_to_cam, depth_values)
        return self.head(self.trunk(images, K, world_to_cam, depth_values))

    def validate_inputs(self, images, K, world_to_cam, depth_values) -> None:
        """Shape checks plus the hypotheses' value check (one device sync)."""
        check_mvs_inputs(images, K, world_to_cam, depth_values, stride=self.stride)
        validate_depth_values(depth_values)

    def trunk(self, images, K, world_to_cam, depth_values) -> CasMVSNetTrunk:
        """Features of all stages and stage 1 down to its first dropout layer."""
        batch, views = check_mvs_inputs(images, K, world_to_cam, depth_values, stride=self.stride)[:2]
        features = {stage: feature.unflatten(0, (batch, views)) for stage, feature in self.feature(images.flatten(0, 1)).items()}
        ref_to_src = reference_to_source(world_to_cam)
        depth_min, depth_max = depth_values[:, 0], depth_values[:, -1]
        stage1_hypotheses = _uniform_hypotheses(depth_min, depth_max, self.config.ndepths[0])
        volume = _variance_volume_for_stage(features["stage1"], K, ref_to_src, stage1_hypotheses, STAGE_STRIDES[0])
        return CasMVSNetTrunk(
            features=features,
            K=K,
            ref_to_src=ref_to_src,
            stage1_unet=self._stage1_unet().trunk(volume),
            stage1_hypotheses=stage1_hypotheses,
            depth_interval=(depth_max - depth_min) / depth_values.shape[1],
        )

    def head(self, trunk: CasMVSNetTrunk, num_samples: int = 1) -> dict:
        """Stage 1's decoder and stages 2-3 for ``num_samples`` stacked samples
        (outputs have batch ``num_samples * B``, sample-major)."""
        return self.refine(trunk, self.stage1_head(trunk, num_samples), num_samples)

    def stage1_head(self, trunk: CasMVSNetTrunk, num_samples: int = 1) -> dict[str, torch.Tensor]:
        """Stage 1's U-Net decoder (where the dropout is) and regression for
        ``num_samples`` stacked samples: ``depth``, ``confidence`` ``(num_samples·B, h/4, w/4)``
        and ``depth_values``."""
        cost = self._stage1_unet().head(trunk.stage1_unet, num_samples).squeeze(1)
        return _regress(cost, repeat_samples(trunk.stage1_hypotheses, num_samples))

    def refine(self, trunk: CasMVSNetTrunk, stage1: dict[str, torch.Tensor], num_samples: int = 1) -> dict:
        """Stages 2-3 (no dropout) around the stage-1 depth of ``stage1`` (batch
        ``num_samples·B``); returns the outputs of :meth:`forward`."""
        stage = stage1
        outputs: dict = {"stage1": stage}
        K = repeat_samples(trunk.K, num_samples)
        ref_to_src = repeat_samples(trunk.ref_to_src, num_samples)
        interval = repeat_samples(trunk.depth_interval, num_samples)
        for index in range(1, len(STAGES)):
            name = STAGES[index]
            features = repeat_samples(trunk.features[name], num_samples)
            previous = stage["depth"].detach()  # cascade-stereo's grad_method="detach"
            centre = upsample_depth(previous, tuple(features.shape[-2:]))
            hypotheses = centred_hypotheses(centre, self.config.ndepths[index], self.config.depth_interval_ratios[index] * interval)
            volume = _variance_volume_for_stage(features, K, ref_to_src, hypotheses, STAGE_STRIDES[index])
            del features
            stage = _regress(self.cost_regularization[index](volume).squeeze(1), hypotheses)
            outputs[name] = stage
        outputs["depth"] = stage["depth"]
        outputs["confidence"] = stage["confidence"]
        return outputs

    def _stage1_unet(self) -> CostRegNet:
        return cast(CostRegNet, self.cost_regularization[0])

    def stage1_bytes_per_sample(self, trunk: CasMVSNetTrunk) -> int:
        """Estimated peak memory of :meth:`stage1_head` per stacked sample."""
        conv0 = trunk.stage1_unet["conv0"]
        return HEAD_FLOATS_PER_VOXEL * (conv0.numel() // conv0.shape[1]) * conv0.element_size()

    def head_bytes_per_sample(self, trunk: CasMVSNetTrunk) -> int:
        """Estimated peak memory of :meth:`head` per stacked sample (chunking)."""
        conv0 = trunk.stage1_unet["conv0"]
        batch = conv0.shape[0]
        floats = self.stage1_bytes_per_sample(trunk) // conv0.element_size()
        for index in range(1, len(STAGES)):
            features = trunk.features[STAGES[index]]
            channels, height, width = features.shape[-3:]
            voxels = batch * self.config.ndepths[index] * height * width
            floats = max(floats, (VOLUME_COPIES * channels + HEAD_FLOATS_PER_VOXEL) * voxels)
        floats += sum(features.numel() for features in trunk.features.values())
        return floats * conv0.element_size()

    def depth_resolution(self, height: int, width: int) -> tuple[int, int]:
        """``(h, w)`` of the final depth map for ``(H, W)`` images."""
        return height, width


def centred_hypotheses(centre: torch.Tensor, num_depths: int, interval: torch.Tensor) -> torch.Tensor:
    """cascade-stereo's per-pixel hypotheses: ``num_depths`` values spread uniformly
    over ``centre ± num_depths/2 · interval`` (endpoints included).

    Args:
        centre: ``(B, H, W)`` depth to search around.
        num_depths: ``D``.
        interval: ``(B,)`` spacing unit.

    Returns:
        ``(B, D, H, W)``.

    Example:
        >>> centred_hypotheses(torch.full((1, 1, 1), 10.0), 3, torch.tensor([1.0])).flatten().tolist()
        [8.5, 10.0, 11.5]
    """
    half_width = (num_depths / 2) * interval[:, None, None, None]
    steps = torch.arange(num_depths, device=centre.device, dtype=centre.dtype).reshape(1, -1, 1, 1)
    return centre.unsqueeze(1) - half_width + steps * (2 * half_width / (num_depths - 1))


def upsample_depth(depth: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    """Bilinear upsampling of ``depth (B, h, w)`` to ``size`` with the project's
    pixel-centre convention: output pixel ``j`` samples input coordinate
    ``j · h / H`` (so ``output[::s, ::s] == input`` for integer ``s``), edges clamped.

    Example:
        >>> upsample_depth(torch.tensor([[[0.0, 2.0]]]), (1, 4)).flatten().tolist()
        [0.0, 1.0, 2.0, 2.0]
    """
    height, width = depth.shape[-2:]
    out_height, out_width = size
    device, dtype = depth.device, depth.dtype
    rows = torch.arange(out_height, device=device, dtype=dtype) * (height / out_height)
    cols = torch.arange(out_width, device=device, dtype=dtype) * (width / out_width)
    grid = torch.stack(
        [
            (_to_normalised(cols, width)).expand(out_height, out_width),
            (_to_normalised(rows, height))[:, None].expand(out_height, out_width),
        ],
        dim=-1,
    ).expand(depth.shape[0], out_height, out_width, 2)
    return F.grid_sample(depth.unsqueeze(1), grid, mode="bilinear", padding_mode="border", align_corners=True).squeeze(1)


# --------------------------------------------------------------------------- helpers


def _uniform_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num_depths: int) -> torch.Tensor:
    """``(B, D)`` planes from ``depth_min`` to ``depth_max`` (stage 1)."""
    steps = torch.arange(num_depths, device=depth_min.device, dtype=depth_min.dtype) / (num_depths - 1)
    return depth_min[:, None] + steps[None] * (depth_max - depth_min)[:, None]


def _variance_volume_for_stage(features, K, ref_to_src, hypotheses, stride) -> torch.Tensor:
    """Variance volume of one stage: ``features (N, V, C, h, w)``, ``K`` at image
    resolution (scaled here), ``hypotheses (N, D)`` or ``(N, D, h, w)``."""
    views = features.shape[1]
    K_stage = scale_intrinsics(K, 1.0 / stride)
    return variance_volume(
        features[:, 0],
        [features[:, j] for j in range(1, views)],
        K_stage[:, 0],
        [K_stage[:, j] for j in range(1, views)],
        [ref_to_src[:, j - 1] for j in range(1, views)],
        hypotheses,
    )


def _regress(cost: torch.Tensor, hypotheses: torch.Tensor) -> dict[str, torch.Tensor]:
    """Softmax over depth, soft-argmin, photometric confidence for one stage."""
    prob_volume = F.softmax(cost, dim=1)
    if hypotheses.dim() == 2:
        hypotheses = hypotheses[:, :, None, None].expand(-1, -1, *cost.shape[-2:])
    return {
        "depth": depth_regression(prob_volume, hypotheses),
        "confidence": photometric_confidence(prob_volume),
        "depth_values": hypotheses,
    }


def _to_normalised(coordinate: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate → ``grid_sample``'s [-1, 1] with ``align_corners=True``."""
    return coordinate * (2.0 / max(size - 1, 1)) - 1.0
