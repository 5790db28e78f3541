"""Photometric consistency, L_pc (Eq. 3) and its aleatoric form L'_pc (Eq. 8).

Every source view ``j`` is inverse-warped into the reference view with the predicted
depth (Eq. 1-2, :func:`umvs.geometry.inverse_warp`); the reconstruction is compared
with the reference image where the warp is valid (``M_j``):

* per pixel and view, ``image_weight · smoothL1(I_1·M_j − Î_1^j·M_j)`` plus
  ``gradient_weight · (smoothL1 of the x and y forward differences of those masked
  images)``, averaged over the colour channels;
* per pixel, only the ``top_k`` best (lowest-error) valid source views count, which
  rejects views where the pixel is occluded or lit differently;
* SSIM dissimilarity (3×3 windows) on the first ``ssim_views`` source views;
* a first-order edge-aware depth smoothness term.

``total = reconstr_weight·reconstr + ssim_weight·ssim + smooth_weight·smooth`` with the
defaults of the authors' code (24, 6, 0.18). With ``log_var`` (log Σ² from the
aleatoric head) the per-pixel reconstruction error ``e`` becomes
``½·exp(−log Σ²)·e + ½·w·log Σ²`` (Eq. 8, ``w = aleatoric_log_var_weight``).

Every mask is normalised with ``clamp(min=1)``, and non-finite images, depths or
cameras are sanitised and masked out, so an all-invalid input gives a finite 0 and
gradients are never NaN.

Deviations from the authors' code, on purpose:

* the top-k selection is per pixel (their code ranks per-view scalar means);
* the reconstruction and SSIM terms are normalised by the valid mask (Eq. 3's
  ``‖M_j‖₁``), not by the full image size;
* ``topk_reduction="sum"`` sums the selected views as they do, but rescales pixels
  with fewer than ``k`` valid views by ``k / n_valid`` so that warping a pixel out of
  the source images never lowers its loss;
* the log Σ² term only counts where an error exists (their mean over all pixels drives
  log Σ² to −∞ where no view is valid).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from umvs import geometry
from umvs.errors import ConfigError, ShapeError
from umvs.losses.config import PhotometricConfig
from umvs.losses.ssim import ssim_dissimilarity

#: A warped "finite" indicator below this means a non-finite source pixel took part
#: in the bilinear sample (exactly 1 up to float rounding otherwise).
FINITE_SAMPLE_THRESHOLD = 0.999

#: Depths at or beyond this (scene units) are treated as invalid: far past any scene,
#: and it keeps ``K·T·X`` finite in float32 (a depth near 3e38 would overflow).
MAX_DEPTH = 1e12

#: ``log Σ²`` is clamped to ±this in Eq. 8's value, with the gradient passed straight
#: through: where the error is 0 Eq. 8 drives log Σ² to −∞, and a hard clamp would
#: freeze the head under a huge ``exp(-log Σ²)`` weight once an error appears.
LOG_VAR_LIMIT = 10.0


def photometric_loss(
    depth: torch.Tensor,
    images: torch.Tensor,
    K: torch.Tensor,
    world_to_cam: torch.Tensor,
    config: PhotometricConfig = PhotometricConfig(),
    log_var: torch.Tensor | None = None,
    *,
    sample_mask: torch.Tensor | None = None,
    ref_mask: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """L_pc (Eq. 3), or L'_pc (Eq. 8) when ``log_var`` is given.

    Args:
        depth: ``(B, h, w)`` predicted reference depth.
        images: ``(B, V, 3, h, w)`` at the depth's resolution, view 0 the reference
            (see :func:`downsample_views`).
        K: ``(B, V, 3, 3)`` at the depth's resolution.
        world_to_cam: ``(B, V, 4, 4)``.
        log_var: ``(B, h, w)`` log Σ² of the aleatoric head, or None.
        sample_mask: ``(B,)`` bool; samples where it is False contribute nothing
            (used by the semi-supervised mix). None: all samples.
        ref_mask: ``(B, h, w)`` bool, the reference view's object mask at the depth's
            resolution: background pixels take no part in any term. None: every pixel.

    Returns:
        ``"total"``, ``"reconstr"``, ``"ssim"``, ``"smooth"`` (scalars, differentiable)
        and ``"valid_ratio"`` (detached: share of reference pixels with at least one
        valid source view).

    Example:
        >>> B, V, h, w = 1, 3, 8, 10
        >>> K = torch.tensor([[10.0, 0, 4.5], [0, 10, 3.5], [0, 0, 1]]).expand(B, V, 3, 3)
        >>> w2c = torch.eye(4).expand(B, V, 4, 4).clone()
        >>> w2c[:, 1, 0, 3], w2c[:, 2, 0, 3] = -1.0, 1.0
        >>> out = photometric_loss(torch.full((B, h, w), 10.0), torch.rand(B, V, 3, h, w), K, w2c)
        >>> sorted(out)
        ['reconstr', 'smooth', 'ssim', 'total', 'valid_ratio']
    """
    batch, num_views, height, width = _check_inputs(depth, images, K, world_to_cam)
    if log_var is not None and tuple(log_var.shape) != (batch, height, width):
        raise ShapeError("log_var", f"(B, h, w) = {(batch, height, width)}", tuple(log_var.shape))

    depth, depth_ok = finite_depth(depth)
    K, world_to_cam, cams_ok = finite_cameras(K, world_to_cam)
    if sample_mask is not None:
        cams_ok = cams_ok & as_sample_mask(sample_mask, batch, depth.device)
    image_ok = torch.isfinite(images).all(dim=2)  # (B, V, h, w)
    images = torch.nan_to_num(images, nan=0.0, posinf=0.0, neginf=0.0)
    ref = images[:, 0]
    ref_ok = depth_ok & image_ok[:, 0] & cams_ok[:, None, None]
    if ref_mask is not None:
        if tuple(ref_mask.shape) != (batch, height, width):
            raise ShapeError("ref_mask", f"(B, h, w) = {(batch, height, width)}", tuple(ref_mask.shape))
        ref_ok = ref_ok & ref_mask.to(device=depth.device, dtype=torch.bool)

    errors, valids, ssim_terms = [], [], []
    for view in range(1, num_views):
        ref_to_src = geometry.relative_transform(world_to_cam[:, 0], world_to_cam[:, view])
        warped, valid = _warp_view(images[:, view], image_ok[:, view], depth, K[:, 0], K[:, view], ref_to_src)
        valid = valid & ref_ok  # M_j of Eq. 3
        mask = valid.unsqueeze(1).to(ref.dtype)
        errors.append(_reconstruction_error(ref * mask, warped * mask, config))
        valids.append(valid)
        if view <= config.ssim_views:
            ssim_terms.append(_masked_ssim(ref * mask, warped * mask, mask, config))

    pixel_error, pixel_valid = _best_k(torch.stack(errors, 1), torch.stack(valids, 1), config)
    if log_var is not None and config.use_aleatoric:
        # Eq. 8: M'_j = ½ exp(−log Σ²) M_j, plus ½ log Σ².
        log_var_ok = torch.isfinite(log_var)
        log_var = torch.nan_to_num(log_var, nan=0.0, posinf=0.0, neginf=0.0)
        log_var = log_var + (log_var.clamp(-LOG_VAR_LIMIT, LOG_VAR_LIMIT) - log_var).detach()  # straight-through
        pixel_error = 0.5 * torch.exp(-log_var) * pixel_error + 0.5 * config.aleatoric_log_var_weight * log_var
        pixel_valid = pixel_valid & log_var_ok
    reconstr = _masked_mean(pixel_error, pixel_valid)
    ssim = torch.stack(ssim_terms).sum(0) if ssim_terms else reconstr.new_zeros(())
    smooth = edge_aware_smoothness(depth, ref, ref_ok, config)

    total = config.reconstr_weight * reconstr + config.ssim_weight * ssim + config.smooth_weight * smooth
    return {
        "total": total,
        "reconstr": reconstr,
        "ssim": ssim,
        "smooth": smooth,
        "valid_ratio": pixel_valid.to(depth.dtype).mean().detach(),
    }


def downsample_views(images: torch.Tensor, K: torch.Tensor, scale: float, *, antialias: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Images and intrinsics at ``scale`` of their resolution, under the project's
    convention: output pixel ``i`` is input coordinate ``i / scale`` exactly (so that
    depth at ¼ resolution is full-resolution depth ``[::4, ::4]``), and ``K`` rows 0, 1
    are multiplied by ``scale``.

    With ``antialias`` and ``scale < 1`` the images are first blurred with a centred
    tent of radius ``floor(1/scale)``, which (unlike ``F.interpolate``'s area resize,
    1.5 px off at ``scale = ¼``) does not move content.

    Args:
        images: ``(B, V, C, H, W)``.
        K: ``(B, V, 3, 3)`` at ``(H, W)``.

    Returns:
        ``images (B, V, C, h, w)`` with ``h = floor((H − 1)·scale) + 1`` (likewise
        ``w``), and ``K (B, V, 3, 3)`` at that resolution.

    Example:
        >>> images, K = downsample_views(torch.rand(1, 2, 3, 16, 20), torch.eye(3).expand(1, 2, 3, 3), 0.25)
        >>> tuple(images.shape), K[0, 0, 0, 0].item()
        ((1, 2, 3, 4, 5), 0.25)
    """
    if images.dim() != 5:
        raise ShapeError("images", "(B, V, C, H, W)", tuple(images.shape))
    if tuple(K.shape) != tuple(images.shape[:2]) + (3, 3):
        raise ShapeError("K", f"(B, V, 3, 3) = {tuple(images.shape[:2]) + (3, 3)}", tuple(K.shape))
    if not scale > 0:
        raise ConfigError("scale", "a number > 0", scale)
    if scale == 1:
        return images, K
    batch, views, channels, height, width = images.shape
    flat = images.reshape(batch * views, channels, height, width)
    if antialias and scale < 1:
        flat = geometry.tent_blur(flat, int(math.floor(1.0 / scale)))
    small = _resample(flat, scale).reshape(batch, views, channels, *geometry.resampled_size(height, width, scale))
    return small, geometry.scale_intrinsics(K, scale)


def edge_aware_smoothness(
    depth: torch.Tensor, image: torch.Tensor, valid: torch.Tensor, config: PhotometricConfig = PhotometricConfig()
) -> torch.Tensor:
    """First-order edge-aware smoothness: mean over neighbouring valid pixel pairs of
    ``|∂D| · exp(−c · mean_channels |∂I|)`` in x plus the same in y.

    Args:
        depth: ``(B, h, w)``, finite.
        image: ``(B, 3, h, w)``, finite (the reference image).
        valid: ``(B, h, w)`` bool.
    """
    if config.smooth_normalise_depth:
        mean = _masked_mean_per_sample(depth, valid)
        depth = depth / mean.clamp(min=geometry.MIN_DEPTH)[:, None, None]
    total = depth.new_zeros(())
    for dim in (2, 1):  # x (columns), then y (rows)
        depth_grad = _forward_diff(depth, dim).abs()
        image_grad = _forward_diff(image, dim + 1).abs().mean(1)
        pair_ok = _narrow_pair(valid, dim)
        weight = torch.exp(-config.smooth_edge_constant * image_grad)
        total = total + _masked_mean(depth_grad * weight, pair_ok)
    return total


def finite_depth(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mask of usable depths ``(B, h, w)`` (finite, in ``(0, MAX_DEPTH)``) and
    ``depth`` with every other value set to 0 (no gradient flows there). Shared by the
    losses of this package."""
    ok = torch.isfinite(depth) & (depth > 0) & (depth < MAX_DEPTH)
    return torch.where(ok, depth, torch.zeros_like(depth)), ok


def finite_cameras(K: torch.Tensor, world_to_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cameras with every non-finite sample replaced by identities, and ``(B,)`` True
    where all of a sample's cameras were finite (no host sync)."""
    ok = torch.isfinite(K).flatten(1).all(1) & torch.isfinite(world_to_cam).flatten(1).all(1)
    eye3 = torch.eye(3, dtype=K.dtype, device=K.device).expand_as(K)
    eye4 = torch.eye(4, dtype=world_to_cam.dtype, device=world_to_cam.device).expand_as(world_to_cam)
    K = torch.where(ok[:, None, None, None], K, eye3)
    world_to_cam = torch.where(ok[:, None, None, None], world_to_cam, eye4)
    return K, world_to_cam, ok


def as_sample_mask(sample_mask, batch: int, device) -> torch.Tensor:
    """``sample_mask`` as a bool ``(B,)`` tensor, checked. Shared by this package's losses."""
    sample_mask = torch.as_tensor(sample_mask, device=device)
    if tuple(sample_mask.shape) != (batch,):
        raise ShapeError("sample_mask", f"(B,) = ({batch},)", tuple(sample_mask.shape))
    return sample_mask.to(torch.bool)


# --------------------------------------------------------------------------- helpers


def _check_inputs(depth, images, K, world_to_cam) -> tuple[int, int, int, int]:
    if depth.dim() != 3:
        raise ShapeError("depth", "(B, h, w)", tuple(depth.shape))
    batch, height, width = depth.shape
    if images.dim() != 5 or images.shape[0] != batch or images.shape[2] != 3 or tuple(images.shape[-2:]) != (height, width):
        raise ShapeError(
            "images",
            f"(B, V, 3, h, w) with B, h, w = {batch}, {height}, {width} (images at the depth's resolution: see downsample_views)",
            tuple(images.shape),
        )
    num_views = images.shape[1]
    if num_views < 2:
        raise ShapeError("images", "(B, V, 3, h, w) with V >= 2 (a reference and a source view)", tuple(images.shape))
    if tuple(K.shape) != (batch, num_views, 3, 3):
        raise ShapeError("K", f"(B, V, 3, 3) = {(batch, num_views, 3, 3)}", tuple(K.shape))
    if tuple(world_to_cam.shape) != (batch, num_views, 4, 4):
        raise ShapeError("world_to_cam", f"(B, V, 4, 4) = {(batch, num_views, 4, 4)}", tuple(world_to_cam.shape))
    return batch, num_views, height, width


def _warp_view(src_image, src_ok, depth, K_ref, K_src, ref_to_src) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1-2 for one source view; the source's finite-pixel indicator is warped
    along, so a reconstruction touched by a non-finite pixel is invalid."""
    stacked = torch.cat([src_image, src_ok.unsqueeze(1).to(src_image.dtype)], dim=1)
    warped, valid = geometry.inverse_warp(stacked, depth, K_ref, K_src, ref_to_src)
    valid = (valid[:, 0] > 0) & (warped[:, -1] > FINITE_SAMPLE_THRESHOLD)
    return warped[:, :-1], valid


def _reconstruction_error(ref_masked, warped_masked, config) -> torch.Tensor:
    """Eq. 3's numerator per pixel ``(B, h, w)``: smooth-L1 of the masked images and
    of their x/y forward differences, mean over channels."""
    beta = config.smooth_l1_beta
    error = config.image_weight * F.smooth_l1_loss(warped_masked, ref_masked, reduction="none", beta=beta)
    for dim in (3, 2):
        gradient_error = F.smooth_l1_loss(
            _pad_diff(_forward_diff(warped_masked, dim), dim),
            _pad_diff(_forward_diff(ref_masked, dim), dim),
            reduction="none",
            beta=beta,
        )
        error = error + config.gradient_weight * gradient_error
    return error.mean(1)


def _best_k(errors, valid, config) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, the ``top_k`` lowest errors over the valid source views.

    Args:
        errors, valid: ``(B, V-1, h, w)``.

    Returns:
        the per-pixel error ``(B, h, w)`` and the pixels with any valid view.
    """
    k = min(config.top_k, errors.shape[1])
    keyed = torch.where(valid, errors, torch.full_like(errors, math.inf))
    values, index = torch.topk(keyed, k, dim=1, largest=False)
    chosen_valid = torch.gather(valid, 1, index)
    count = chosen_valid.sum(1)
    summed = torch.where(chosen_valid, values, torch.zeros_like(values)).sum(1)
    per_view = summed / count.clamp(min=1).to(summed.dtype)
    pixel_error = per_view * k if config.topk_reduction == "sum" else per_view
    return pixel_error, count > 0


def _masked_ssim(x, y, mask, config) -> torch.Tensor:
    """SSIM dissimilarity (reflect-padded, so one value per pixel) of two masked
    images, mean over channels, weighted by the window's share of valid pixels and
    normalised by the mask."""
    window, pad = config.ssim_window, config.ssim_window // 2
    dissimilarity = ssim_dissimilarity(x, y, window=window, padding="reflect", c1=config.ssim_c1, c2=config.ssim_c2).mean(1)
    window_share = F.avg_pool2d(mask, window, 1, padding=pad, count_include_pad=True)[:, 0]
    return (dissimilarity * window_share).sum() / mask.sum().clamp(min=1)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (finite) for an empty mask."""
    selected = torch.where(mask, values, torch.zeros_like(values))
    return selected.sum() / mask.sum().clamp(min=1).to(values.dtype)


def _masked_mean_per_sample(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    selected = torch.where(mask, values, torch.zeros_like(values))
    return selected.flatten(1).sum(1) / mask.flatten(1).sum(1).clamp(min=1).to(values.dtype)


def _forward_diff(tensor: torch.Tensor, dim: int) -> torch.Tensor:
    """``t[i+1] − t[i]`` along ``dim`` (one element shorter)."""
    size = tensor.shape[dim]
    return tensor.narrow(dim, 1, size - 1) - tensor.narrow(dim, 0, size - 1)


def _pad_diff(diff: torch.Tensor, dim: int) -> torch.Tensor:
    """Zero-pad a forward difference back to full size at the far end of ``dim``."""
    pad = [0, 0] * (diff.dim() - 1 - dim) + [0, 1]
    return F.pad(diff, pad)


def _narrow_pair(valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Both pixels of each forward-difference pair are valid."""
    size = valid.shape[dim]
    return valid.narrow(dim, 1, size - 1) & valid.narrow(dim, 0, size - 1)


def _resample(images: torch.Tensor, scale: float) -> torch.Tensor:
    """Sample ``(N, C, H, W)`` at input coordinates ``i / scale``."""
    height, width = images.shape[-2:]
    out_height, out_width = geometry.resampled_size(height, width, scale)
    step = 1.0 / scale
    if abs(step - round(step)) < 1e-9:
        step = int(round(step))
        return images[..., ::step, ::step][..., :out_height, :out_width]
    v, u = torch.meshgrid(
        torch.arange(out_height, dtype=images.dtype, device=images.device) * step,
        torch.arange(out_width, dtype=images.dtype, device=images.device) * step,
        indexing="ij",
    )
    pixels = torch.stack([u.clamp(max=width - 1), v.clamp(max=height - 1)]).expand(images.shape[0], 2, -1, -1)
    return geometry.sample(images, pixels)
