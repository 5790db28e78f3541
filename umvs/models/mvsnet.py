"""MVSNet with Monte-Carlo Dropout, the default backbone of U-MVS (Sec. 3.1).

``forward`` follows the paper's backbone: :class:`FeatureNet` (¼-resolution
features), the variance cost volume, :class:`~umvs.models.modules.CostRegNet` with
MC-Dropout, softmax + soft-argmin depth and photometric confidence, optionally
:class:`RefineNet`. ``forward == head ∘ trunk``, split at the first dropout layer so
the MC sampler (:mod:`umvs.models.mc_dropout`) runs the trunk once.

Parameter names are MVSNet_pytorch's (xy-guo), so its ``{'model': state_dict}``
checkpoints load with ``strict=True``. Unlike MVSNet_pytorch, RefineNet gets the
reference image resized to the depth resolution and depth normalised by the
hypothesis range (as in TF MVSNet), and its last block has no ReLU so residuals can
be negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from umvs.geometry import scale_intrinsics
from umvs.models.config import MVSNET_FEATURE_STRIDE as FEATURE_STRIDE
from umvs.models.config import STAGE_SCALES, UNET_STRIDE, MVSNetConfig
from umvs.models.modules import (
    ConvBn,
    ConvBnReLU,
    CostRegNet,
    check_mvs_inputs,
    depth_regression,
    photometric_confidence,
    reference_to_source,
    repeat_samples,
    resize_image,
    validate_depth_values,
    variance_volume,
)

#: Floats per full-resolution cost-volume voxel that :meth:`MVSNet.head` holds at its
#: peak for one sample (see bench/RESULTS.md, "Memory").
HEAD_FLOATS_PER_VOXEL = 24


class FeatureNet(nn.Module):
    """MVSNet's 2-D feature extractor: 8 convolutions, two of them stride 2.

    ``(N, 3, H, W) → (N, C, H/4, W/4)`` with ``C = channels`` (32).
    """

    def __init__(self, channels: int = 32):
        super().__init__()
        quarter, half = channels // 4, channels // 2
        self.conv0 = ConvBnReLU(3, quarter, 3, 1, 1)
        self.conv1 = ConvBnReLU(quarter, quarter, 3, 1, 1)
        self.conv2 = ConvBnReLU(quarter, half, 5, 2, 2)
        self.conv3 = ConvBnReLU(half, half, 3, 1, 1)
        self.conv4 = ConvBnReLU(half, half, 3, 1, 1)
        self.conv5 = ConvBnReLU(half, channels, 5, 2, 2)
        self.conv6 = ConvBnReLU(channels, channels, 3, 1, 1)
        self.feature = nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.conv1(self.conv0(image))
        x = self.conv4(self.conv3(self.conv2(x)))
        return self.feature(self.conv6(self.conv5(x)))


class RefineNet(nn.Module):
    """MVSNet's depth refinement: a residual from the reference image and the depth,
    both at the depth map's resolution; depth is normalised by the hypothesis range.

    ``image (B, 3, h, w), depth (B, h, w), depth_values (B, D) → (B, h, w)``.
    """

    def __init__(self, hidden: int = 32):
        super().__init__()
        self.conv1 = ConvBnReLU(4, hidden)
        self.conv2 = ConvBnReLU(hidden, hidden)
        self.conv3 = ConvBnReLU(hidden, hidden)
        self.res = ConvBn(hidden, 1)

    def forward(self, image: torch.Tensor, depth: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
        depth_min = depth_values[:, :1, None]  # (B, 1, 1)
        depth_span = depth_values[:, -1:, None] - depth_min
        normalised = (depth - depth_min) / depth_span
        x = torch.cat([image, normalised.unsqueeze(1)], dim=1)
        residual = self.res(self.conv3(self.conv2(self.conv1(x)))).squeeze(1)
        return depth_min + (normalised + residual) * depth_span


@dataclass
class MVSNetTrunk:
    """What :meth:`MVSNet.trunk` computes once: the U-Net state above the first
    dropout layer (batch ``B``), the hypotheses and the reference image."""

    unet: dict[str, torch.Tensor]
    depth_values: torch.Tensor  # (B, D)
    reference_image: torch.Tensor  # (B, 3, H, W)


class MVSNet(nn.Module):
    """MVSNet with MC-Dropout. Attributes ``feature``, ``cost_regularization`` and
    (if ``config.refine``) ``refine_network`` as in MVSNet_pytorch.

    Example:
        >>> net = MVSNet(MVSNetConfig(num_depths=8)).eval()
        >>> images = torch.rand(1, 3, 3, 32, 32)
        >>> K = torch.tensor([[30.0, 0, 16], [0, 30, 16], [0, 0, 1]]).expand(1, 3, 3, 3)
        >>> world_to_cam = torch.eye(4).expand(1, 3, 4, 4).clone()
        >>> world_to_cam[0, 1:, 0, 3] = torch.tensor([-5.0, 5.0])
        >>> out = net(images, K, world_to_cam, torch.linspace(100, 200, 8)[None])
        >>> tuple(out["depth"].shape), tuple(out["confidence"].shape)
        ((1, 8, 8), (1, 8, 8))
    """

    #: image sizes must be multiples of this: feature stride × U-Net stride.
    stride = FEATURE_STRIDE * UNET_STRIDE
    #: the resolution contract (:mod:`umvs.models.outputs`): one output, ``depth`` at ¼.
    stage_scales = STAGE_SCALES["mvsnet"]

    def __init__(self, config: MVSNetConfig = MVSNetConfig()):
        super().__init__()
        self.config = config
        self.feature = FeatureNet(config.feature_channels)
        self.cost_regularization = CostRegNet(
            config.feature_channels,
            config.unet_base_channels,
            dropout_rate=config.dropout_rate,
            extra_dropout_quarter=config.extra_dropout_quarter,
            sequential_deconv=True,
            prob_bias=True,
        )
        if config.refine:
            self.refine_network = RefineNet()

    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        world_to_cam: torch.Tensor,
        depth_values: torch.Tensor,
        *,
        return_prob_volume: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Depth of the reference view (view 0) at ¼ resolution.

        Args:
            images: ``(B, V, 3, H, W)`` in [0, 1], ``H, W`` multiples of 32.
            K: ``(B, V, 3, 3)`` at image resolution.
            world_to_cam: ``(B, V, 4, 4)``.
            depth_values: ``(B, D)`` increasing hypotheses, ``D`` a multiple of 8.
            return_prob_volume: also return the ``(B, D, h, w)`` probability volume.

        Returns:
            ``depth`` and ``confidence`` ``(B, H/4, W/4)``; ``prob_volume`` if asked;
            with ``refine``, ``depth`` is refined and ``depth_unrefined`` is kept.
        """
        if self.config.validate_inputs:
            self.validate_inputs(images, K, world_to_cam, depth_values)
        trunk = self.trunk(images, K, world_to_cam, depth_values)
        return self.head(trunk, return_prob_volume=return_prob_volume)

    def validate_inputs(self, images, K, world_to_cam, depth_values) -> None:
        """Shape checks plus the value check of the hypotheses (reads values: one
        device sync; ``forward`` calls it only if ``config.validate_inputs``)."""
        check_mvs_inputs(images, K, world_to_cam, depth_values, stride=self.stride, depth_multiple=UNET_STRIDE)
        validate_depth_values(depth_values)

    def trunk(self, images, K, world_to_cam, depth_values) -> MVSNetTrunk:
        """Steps 1-3a, everything above the first dropout layer."""
        batch, views = check_mvs_inputs(images, K, world_to_cam, depth_values, stride=self.stride, depth_multiple=UNET_STRIDE)[:2]
        features = self.feature(images.flatten(0, 1)).unflatten(0, (batch, views))
        K_feature = scale_intrinsics(K, 1.0 / FEATURE_STRIDE)
        ref_to_src = reference_to_source(world_to_cam)  # (B, V-1, 4, 4)
        volume = variance_volume(
            features[:, 0],
            [features[:, j] for j in range(1, views)],
            K_feature[:, 0],
            [K_feature[:, j] for j in range(1, views)],
            [ref_to_src[:, j - 1] for j in range(1, views)],
            depth_values,
        )
        del features
        return MVSNetTrunk(self.cost_regularization.trunk(volume), depth_values, images[:, 0])

    def head(self, trunk: MVSNetTrunk, num_samples: int = 1, *, return_prob_volume: bool = False) -> dict[str, torch.Tensor]:
        """Steps 3b-5 for ``num_samples`` stacked samples: outputs have batch
        ``num_samples * B``, sample-major."""
        cost = self.cost_regularization.head(trunk.unet, num_samples).squeeze(1)  # (S*B, D, h, w)
        prob_volume = F.softmax(cost, dim=1)
        del cost
        depth_values = repeat_samples(trunk.depth_values, num_samples)
        depth = depth_regression(prob_volume, depth_values)
        out = {"depth": depth, "confidence": photometric_confidence(prob_volume)}
        if self.config.refine:
            image = repeat_samples(resize_image(trunk.reference_image, tuple(depth.shape[-2:])), num_samples)
            out["depth_unrefined"] = depth
            out["depth"] = self.refine_network(image, depth, depth_values)
        if return_prob_volume:
            out["prob_volume"] = prob_volume
        return out

    def head_bytes_per_sample(self, trunk: MVSNetTrunk) -> int:
        """Estimated peak memory of :meth:`head` per stacked sample (chunking)."""
        conv0 = trunk.unet["conv0"]
        voxels = conv0.numel() // conv0.shape[1]
        return HEAD_FLOATS_PER_VOXEL * voxels * conv0.element_size()

    def depth_resolution(self, height: int, width: int) -> tuple[int, int]:
        """``(h, w)`` of the depth map for ``(H, W)`` images."""
        return height // FEATURE_STRIDE, width // FEATURE_STRIDE
