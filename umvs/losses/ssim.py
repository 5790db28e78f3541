"""SSIM dissimilarity of two images, shared by L_pc (Eq. 3) and RGB2Flow's loss.

Per window: ``SSIM = (2 μ_x μ_y + C1)(2 σ_xy + C2) / ((μ_x² + μ_y² + C1)(σ_x² + σ_y² + C2))``
(Wang et al.), with the means and (co)variances of a ``window × window`` box, and the
dissimilarity ``clamp((1 − SSIM) / 2, 0, 1)``. Masking and reduction are the callers'.

Example:
    >>> x = torch.rand(1, 3, 8, 10)
    >>> tuple(ssim_dissimilarity(x, x).shape), float(ssim_dissimilarity(x, x).abs().max()) < 1e-6
    ((1, 3, 6, 8), True)
    >>> tuple(ssim_dissimilarity(x, x, padding="reflect").shape)
    (1, 3, 8, 10)
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from umvs.errors import ConfigError
from umvs.losses.config import SSIM_C1, SSIM_C2


def ssim_dissimilarity(
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    window: int = 3,
    padding: Literal["valid", "reflect"] = "valid",
    c1: float = SSIM_C1,
    c2: float = SSIM_C2,
) -> torch.Tensor:
    """``clamp((1 − SSIM) / 2, 0, 1)`` per pixel and channel.

    Args:
        x, y: ``(B, C, H, W)``, same shape.
        window: side of the square box the statistics are taken over (odd).
        padding: ``"valid"``: no padding, the output is ``(B, C, H − window + 1,
            W − window + 1)``; ``"reflect"``: ``window // 2`` pixels of reflect padding,
            the output is ``(B, C, H, W)`` (needs ``H, W > window // 2``).
    """
    if window < 1 or window % 2 == 0:
        raise ConfigError("window", "an odd integer >= 1", window)
    if padding not in ("valid", "reflect"):
        raise ConfigError("padding", "'valid' or 'reflect'", repr(padding))
    pad = window // 2
    if padding == "reflect" and pad:
        x = F.pad(x, [pad] * 4, mode="reflect")
        y = F.pad(y, [pad] * 4, mode="reflect")
    mu_x = F.avg_pool2d(x, window, 1)
    mu_y = F.avg_pool2d(y, window, 1)
    sigma_x = F.avg_pool2d(x * x, window, 1) - mu_x.square()
    sigma_y = F.avg_pool2d(y * y, window, 1) - mu_y.square()
    sigma_xy = F.avg_pool2d(x * y, window, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    denominator = (mu_x.square() + mu_y.square() + c1) * (sigma_x + sigma_y + c2)
    return ((1 - numerator / denominator) / 2).clamp(0, 1)
