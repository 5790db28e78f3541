"""Augmentations for pseudo-label post-training (the ``τ_1, τ_j`` of Eq. 12).

Photometric ops (:func:`augment_views`) are seeded per view and move no pixel, so ``K``
and the pseudo label stay as they are. Geometric ops move ``K`` with the pixels; the
pseudo label and its uncertainty follow with :func:`crop_map` and :func:`resize_map`.

Example:
    >>> images, K = torch.rand(3, 3, 16, 20), torch.eye(3).expand(3, 3, 3)
    >>> out, K_out = augment_views(images, K, AugmentConfig(), seed=7)
    >>> torch.equal(out, augment_views(images, K, AugmentConfig(), seed=7)[0]), torch.equal(K_out, K)
    (True, True)
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Sequence

import torch

from umvs import geometry
from umvs.data.config import AugmentConfig
from umvs.errors import ConfigError, ShapeError

#: ITU-R BT.601 luma weights, the grey of the saturation and contrast jitter.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class CropBox:
    """A crop in image pixels: rows ``top .. top+height-1``, columns ``left .. left+width-1``."""

    top: int
    left: int
    height: int
    width: int


def augment_views(
    images: torch.Tensor,
    K: torch.Tensor,
    config: AugmentConfig = AugmentConfig(),
    seed: int | Sequence[int] = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric augmentation of every view, independently and reproducibly.

    Args:
        images: ``(V, 3, H, W)`` or ``(B, V, 3, H, W)`` in [0, 1].
        K: ``(V, 3, 3)`` or ``(B, V, 3, 3)``; returned unchanged (no op moves pixels).
        seed: the sample's seed; for a batch one int (sample ``b`` uses ``seed + b``)
            or one per sample. View ``v`` draws from ``(config.seed, seed, v)``, so a
            sample gives the same images whatever batch it is in.

    Returns:
        ``(images, K)``: augmented images in [0, 1] of the input's shape; ``K`` itself.
    """
    batched = images.dim() == 5
    if (not batched and images.dim() != 4) or images.shape[-3] != 3:
        raise ShapeError("images", "(V, 3, H, W) or (B, V, 3, H, W)", tuple(images.shape))
    if tuple(K.shape) != tuple(images.shape[:-3]) + (3, 3):
        raise ShapeError("K", f"{tuple(images.shape[:-3]) + (3, 3)} (one K per view)", tuple(K.shape))
    views = images if batched else images.unsqueeze(0)
    sample_seeds = _sample_seeds(seed, views.shape[0])
    with torch.no_grad():
        out = views.clone()
        for b, sample_seed in enumerate(sample_seeds):
            for v in range(views.shape[1]):
                if v == 0 and not config.augment_reference:
                    continue
                out[b, v] = _augment_view(views[b, v], config, view_generator(config.seed, sample_seed, v))
    return (out if batched else out[0]), K


def view_generator(base_seed: int, sample_seed: int, view: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded from ``(base_seed, sample_seed, view)`` by a
    hash, so neighbouring seeds give unrelated streams."""
    digest = hashlib.sha256(f"umvs-augment:{base_seed}:{sample_seed}:{view}".encode()).digest()
    generator = torch.Generator()
    generator.manual_seed(int.from_bytes(digest[:8], "little") >> 1)
    return generator


def random_crop_box(height: int, width: int, out_height: int, out_width: int, seed: int, multiple: int = 1) -> CropBox:
    """A seeded random crop of ``out_height × out_width`` inside ``height × width``
    whose offsets are multiples of ``multiple`` (use the inverse depth scale, e.g. 4,
    so the ¼-resolution pseudo label can be cropped with it exactly)."""
    if not (0 < out_height <= height and 0 < out_width <= width):
        raise ConfigError("crop size", f"at most the image size {height}x{width}", f"{out_height}x{out_width}")
    if multiple < 1:
        raise ConfigError("multiple", "an integer >= 1", multiple)
    generator = view_generator(seed, -1, -1)
    tops = (height - out_height) // multiple + 1
    lefts = (width - out_width) // multiple + 1
    top = int(torch.randint(tops, (), generator=generator)) * multiple
    left = int(torch.randint(lefts, (), generator=generator)) * multiple
    return CropBox(top, left, out_height, out_width)


def crop_views(images: torch.Tensor, K: torch.Tensor, box: CropBox) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop ``images (..., C, H, W)`` to ``box`` and shift the principal point of
    ``K (..., 3, 3)`` with it (``cx -= left``, ``cy -= top``).

    Example:
        >>> K = torch.tensor([[50.0, 0, 40], [0, 50, 30], [0, 0, 1]])
        >>> _, K_crop = crop_views(torch.rand(3, 64, 80), K, CropBox(8, 16, 32, 48))
        >>> K_crop[:2, 2].tolist()
        [24.0, 22.0]
    """
    _check_box(box, images.shape[-2], images.shape[-1], "images")
    cropped = images[..., box.top : box.top + box.height, box.left : box.left + box.width]
    K = K.clone()
    K[..., 0, 2] = K[..., 0, 2] - box.left
    K[..., 1, 2] = K[..., 1, 2] - box.top
    return cropped, K


def crop_map(values: torch.Tensor, box: CropBox, scale: float = 1.0) -> torch.Tensor:
    """Crop a per-pixel map ``(..., h, w)`` that lives at ``scale`` of the image
    resolution (e.g. the ¼-resolution pseudo label and its uncertainty) consistently
    with :func:`crop_views` of the images by ``box``.

    The box offsets times ``scale`` must be whole pixels (see ``random_crop_box``'s
    ``multiple``); the result has ``floor((box.height − 1)·scale) + 1`` rows (likewise
    columns), the size the cropped images' depth has.
    """
    top, left = box.top * scale, box.left * scale
    if abs(top - round(top)) > 1e-9 or abs(left - round(left)) > 1e-9:
        expected = f"offsets that are whole pixels at scale {scale}"
        raise ConfigError("crop box", expected, f"top={box.top}, left={box.left}")
    height, width = geometry.resampled_size(box.height, box.width, scale)
    scaled = CropBox(int(round(top)), int(round(left)), height, width)
    _check_box(scaled, values.shape[-2], values.shape[-1], "values")
    return values[..., scaled.top : scaled.top + height, scaled.left : scaled.left + width]


def resize_views(images: torch.Tensor, K: torch.Tensor, scale: float, *, antialias: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize ``images (..., C, H, W)`` by ``scale`` under the project's convention —
    output pixel ``i`` is input coordinate ``i / scale``, size ``floor((H − 1)·scale) + 1``
    — and scale rows 0, 1 of ``K (..., 3, 3)``. When shrinking, a centred tent blur
    (radius ``floor(1/scale)``) anti-aliases first without moving content.

    Example:
        >>> out, K_out = resize_views(torch.rand(2, 3, 17, 21), torch.eye(3).expand(2, 3, 3), 0.5)
        >>> tuple(out.shape), K_out[0, 0, 0].item()
        ((2, 3, 9, 11), 0.5)
    """
    if images.dim() < 3:
        raise ShapeError("images", "(..., C, H, W)", tuple(images.shape))
    if not scale > 0:
        raise ConfigError("scale", "a number > 0", scale)
    lead, (channels, height, width) = images.shape[:-3], images.shape[-3:]
    flat = images.reshape(-1, channels, height, width)
    if antialias and scale < 1:
        flat = geometry.tent_blur(flat, int(math.floor(1.0 / scale)))
    out_height, out_width = geometry.resampled_size(height, width, scale)
    if _is_integer(1.0 / scale):
        step = int(round(1.0 / scale))
        resized = flat[..., ::step, ::step][..., :out_height, :out_width]
    else:
        v, u = _positions(out_height, out_width, scale, height, width, images)
        pixels = torch.stack(torch.meshgrid(v, u, indexing="ij")[::-1]).expand(flat.shape[0], 2, -1, -1)
        resized = geometry.sample(flat, pixels)
    return resized.reshape(*lead, channels, out_height, out_width), geometry.scale_intrinsics(K, scale)


def resize_map(values: torch.Tensor, scale: float, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Resize a per-pixel map ``(..., h, w)`` (depth, uncertainty, masks) consistently
    with :func:`resize_views` by ``scale``: nearest sample at ``i / scale`` (depth must
    not be interpolated across edges). ``size`` overrides the output size
    ``floor((h − 1)·scale) + 1``; positions past the map are clamped to its border."""
    if values.dim() < 2:
        raise ShapeError("values", "(..., h, w)", tuple(values.shape))
    if not scale > 0:
        raise ConfigError("scale", "a number > 0", scale)
    height, width = values.shape[-2:]
    out_height, out_width = size if size is not None else geometry.resampled_size(height, width, scale)
    rows = torch.floor(torch.arange(out_height, dtype=torch.float64) / scale + 0.5).long().clamp(max=height - 1)
    cols = torch.floor(torch.arange(out_width, dtype=torch.float64) / scale + 0.5).long().clamp(max=width - 1)
    return values[..., rows.to(values.device), :][..., cols.to(values.device)]


# --------------------------------------------------------------------------- helpers


def _augment_view(image: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """One view ``(3, H, W)``. The scalar draws come first and always in the same
    order, so disabling one op does not change the others' parameters."""
    draws = torch.rand(9, generator=generator, dtype=torch.float64).tolist()
    brightness = 1 + config.brightness * (2 * draws[0] - 1)
    contrast = 1 + config.contrast * (2 * draws[1] - 1)
    saturation = 1 + config.saturation * (2 * draws[2] - 1)
    low, high = config.gamma_range
    gamma = low + (high - low) * draws[3]

    # a zero range skips its op so disabled ops leave the image bit-exact
    if config.brightness > 0:
        image = (image * brightness).clamp(0, 1)
    if config.contrast > 0:
        mean_grey = _grey(image).mean()
        image = ((image - mean_grey) * contrast + mean_grey).clamp(0, 1)
    if config.saturation > 0:
        grey = _grey(image)
        image = (grey + saturation * (image - grey)).clamp(0, 1)
    if gamma != 1:
        image = image.clamp(min=0).pow(gamma)
    if config.noise_std > 0:
        noise = torch.randn(image.shape, generator=generator, dtype=torch.float32)
        image = (image + config.noise_std * noise.to(image.device, image.dtype)).clamp(0, 1)
    if draws[4] < config.mask_probability:
        image = _mask_rectangle(image, config, draws[5:9])
    return image


def _mask_rectangle(image: torch.Tensor, config: AugmentConfig, draws: list[float]) -> torch.Tensor:
    height, width = image.shape[-2:]
    low, high = config.mask_size_range
    mask_height = int(round((low + (high - low) * draws[0]) * height))
    mask_width = int(round((low + (high - low) * draws[1]) * width))
    top = int(draws[2] * (height - mask_height + 1))
    left = int(draws[3] * (width - mask_width + 1))
    image = image.clone()
    image[:, top : top + mask_height, left : left + mask_width] = config.mask_fill
    return image


def _grey(image: torch.Tensor) -> torch.Tensor:
    weights = torch.tensor(LUMA_WEIGHTS, dtype=image.dtype, device=image.device).reshape(3, 1, 1)
    return (image * weights).sum(0, keepdim=True)


def _sample_seeds(seed: int | Sequence[int], batch: int) -> list[int]:
    if isinstance(seed, int):
        seeds = [seed + b for b in range(batch)]
    else:
        seeds = [int(s) for s in seed]
        if len(seeds) != batch:
            raise ConfigError("seed", f"one int or {batch} ints (one per sample)", f"{len(seeds)} ints")
    return seeds


def _check_box(box: CropBox, height: int, width: int, name: str) -> None:
    if not (
        box.top >= 0
        and box.left >= 0
        and box.height > 0
        and box.width > 0
        and box.top + box.height <= height
        and box.left + box.width <= width
    ):
        raise ShapeError(name, f"a crop box inside {height}x{width}", f"{box}")


def _is_integer(value: float) -> bool:
    return abs(value - round(value)) < 1e-9


def _positions(out_height, out_width, scale, height, width, like) -> tuple[torch.Tensor, torch.Tensor]:
    """Input rows ``v`` and columns ``u`` that the output pixels sample (clamped)."""
    v = (torch.arange(out_height, dtype=like.dtype, device=like.device) / scale).clamp(max=height - 1)
    u = (torch.arange(out_width, dtype=like.dtype, device=like.device) / scale).clamp(max=width - 1)
    return v, u
