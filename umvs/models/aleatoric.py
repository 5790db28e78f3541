"""The aleatoric-uncertainty head (Eq. 8) and the backbone + head wrapper.

:class:`AleatoricNet` is the paper's 6-layer CNN (five 3×3 conv+BN+ReLU layers, then
a 3×3 convolution to one channel) predicting ``log Σ²`` per pixel from the reference
image at the depth map's resolution.

:class:`UncertaintyMVS` pairs a depth backbone (MVSNet or CasMVSNet) with the head;
its ``backbone`` attribute holds exactly the public network, so public checkpoints
load into it with ``strict=True`` and the head's weights travel separately.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from umvs.errors import ShapeError
from umvs.models.modules import ConvBnReLU, resize_image

#: Output channels of Conv_0 .. Conv_4 in the paper's table.
PAPER_CHANNELS = (16, 32, 128, 256, 32)


class AleatoricNet(nn.Module):
    """``image (B, 3, h, w) → log Σ² (B, h, w)``.

    The last convolution starts at zero, so training starts from ``Σ² = 1``
    everywhere (Eq. 8 then begins as the plain photometric loss).

    Example:
        >>> AleatoricNet()(torch.rand(2, 3, 8, 12)).shape
        torch.Size([2, 8, 12])
    """

    def __init__(self, channels: tuple[int, ...] = PAPER_CHANNELS):
        super().__init__()
        widths = (3, *channels)
        self.conv0 = ConvBnReLU(widths[0], widths[1])
        self.conv1 = ConvBnReLU(widths[1], widths[2])
        self.conv2 = ConvBnReLU(widths[2], widths[3])
        self.conv3 = ConvBnReLU(widths[3], widths[4])
        self.conv4 = ConvBnReLU(widths[4], widths[5])
        self.conv5 = nn.Conv2d(widths[5], 1, 3, stride=1, padding=1)
        nn.init.zeros_(self.conv5.weight)
        nn.init.zeros_(self.conv5.bias)  # type: ignore[arg-type]  # created with bias=True

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ShapeError("image", "(B, 3, h, w)", tuple(image.shape))
        x = self.conv4(self.conv3(self.conv2(self.conv1(self.conv0(image)))))
        return self.conv5(x).squeeze(1)


class UncertaintyMVS(nn.Module):
    """A depth backbone plus the aleatoric head.

    ``forward`` returns the backbone's dict plus ``log_var (B, h, w)`` of the reference
    image resized to the depth map's resolution.

    Attributes:
        backbone: :class:`~umvs.models.mvsnet.MVSNet` or
            :class:`~umvs.models.casmvsnet.CasMVSNet`.
    """

    def __init__(self, backbone: nn.Module, aleatoric: nn.Module):
        super().__init__()
        self.backbone = backbone
        self.aleatoric = aleatoric

    def forward(self, images, K, world_to_cam, depth_values, log_var_images=None, **kwargs) -> dict:
        """The backbone's outputs plus ``log_var`` of the reference view.

        ``log_var_images`` (default ``images``): the views the aleatoric head reads, so
        post-training can predict depth from augmented views while the uncertainty of
        the photometric term belongs to the clean images that term compares.
        """
        out = dict(self.backbone(images, K, world_to_cam, depth_values, **kwargs))
        out["log_var"] = self.log_var(images if log_var_images is None else log_var_images, tuple(out["depth"].shape[-2:]))
        return out

    def log_var(self, images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """``log Σ² (B, h, w)`` of the reference view ``images[:, 0]`` at ``size``."""
        return self.aleatoric(resize_image(images[:, 0], size))
