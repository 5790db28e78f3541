"""Local image contrast: where a photometric depth can be a measurement at all.

On a patch of constant colour (the black backdrop of Middlebury's rings, DTU's dark
background, a synthetic sky) every depth reconstructs the reference image equally
well, so the photometric loss says nothing there and a self-supervised depth is the
network's extrapolation from the nearest texture. MC-Dropout does not flag it: its
passes extrapolate alike, so ``U`` (Eq. 10) is no higher there than on the object
(lower, on the real sets of ``bench/RESULTS.md``).
:func:`local_contrast` measures the texture a depth pixel sees; post-training's
``min_texture`` (labels only where it is textured) and fusion's (points only there)
use it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from umvs.data.augment import LUMA_WEIGHTS
from umvs.errors import ShapeError

#: Side (pixels of the output resolution) of the square window the contrast is taken
#: over: 5 pixels of a 1/4-resolution depth map span 20 image pixels.
CONTRAST_WINDOW = 5


def local_contrast(images: torch.Tensor, size: tuple[int, int], window: int = CONTRAST_WINDOW) -> torch.Tensor:
    """Standard deviation of the luminance over ``window x window`` pixels of the
    images area-resized to ``size``.

    Args:
        images: ``(B, 3, H, W)`` RGB in [0, 1].
        size: ``(h, w)`` of the result (a depth map's).
        window: odd side of the window; at the borders it covers the pixels inside.

    Returns:
        ``(B, h, w)`` in the units of ``images`` (1/255 is one grey level of 8 bits).

    Example:
        >>> flat = torch.full((1, 3, 8, 8), 0.5)
        >>> float(local_contrast(flat, (4, 4)).max())
        0.0
        >>> stripes = torch.zeros(1, 3, 8, 8); stripes[..., ::2] = 1.0
        >>> round(float(local_contrast(stripes, (8, 8), window=3)[0, 4, 4]), 3)
        0.471
    """
    if images.dim() != 4 or images.shape[1] != 3:
        raise ShapeError("images", "(B, 3, H, W)", tuple(images.shape))
    if window < 1 or window % 2 == 0:
        raise ValueError(f"local_contrast: window must be an odd number >= 1, got {window}")
    luma = (images * images.new_tensor(LUMA_WEIGHTS).view(1, 3, 1, 1)).sum(1, keepdim=True)
    luma = F.interpolate(luma, size=tuple(size), mode="area")
    mean = F.avg_pool2d(luma, window, stride=1, padding=window // 2, count_include_pad=False)
    mean_square = F.avg_pool2d(luma * luma, window, stride=1, padding=window // 2, count_include_pad=False)
    return (mean_square - mean * mean).clamp(min=0).sqrt().squeeze(1)


def textured(images: torch.Tensor, size: tuple[int, int], min_contrast: float) -> torch.Tensor:
    """``(B, h, w)`` bool: :func:`local_contrast` above ``min_contrast``; every pixel
    when ``min_contrast`` is 0 (the test off)."""
    if min_contrast <= 0:
        return torch.ones((images.shape[0], *size), dtype=torch.bool, device=images.device)
    return local_contrast(images, size) > min_contrast
