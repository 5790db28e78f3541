"""Camera geometry of U-MVS as plain functions over batched tensors.

Conventions used throughout the project:

* A pixel ``(u, v)`` is (column, row); pixel centres lie on integer coordinates, so
  the top-left pixel's centre is ``(0, 0)`` (OpenCV's and MVSNet's convention).
* ``K``: ``(B, 3, 3)`` intrinsics at the resolution of the tensor they go with.
  Rescaling an image by ``s`` scales ``fx, fy, cx, cy`` by ``s`` (the field's
  convention, see :func:`scale_intrinsics`).
* ``world_to_cam``: ``(B, 4, 4)`` extrinsics as stored in cam files.
  ``ref_to_src = src_world_to_cam @ inverse(ref_world_to_cam)`` maps reference-camera
  points into a source camera (:func:`relative_transform`).
* Depth is the camera-frame ``z`` of the surface point; ``0`` marks "no depth".

The paper's equations:

* Eq. 1 -- a reference pixel ``p`` with depth ``D(p)`` lands in source view ``j`` at
  ``p̂_j = K_j T_j (D(p) K_1^{-1} p)`` (:func:`project_to_source`).
* Eq. 2 -- the source image sampled there, ``Î_j(p) = I_j(p̂_j)``, is the reference
  image reconstructed from view ``j`` (:func:`inverse_warp`).
* Eq. 4 -- Depth2Flow: the flow that depth induces is ``F̂_1j(p) = p̂_j - p``
  (:func:`depth_to_flow`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from umvs.errors import ShapeError

#: Points closer to the camera than this (in scene units) are treated as behind it.
MIN_DEPTH = 1e-6

#: Normalised sampling coordinate for "outside the image": far beyond [-1, 1], so
#: ``grid_sample`` with zero padding returns 0 there.
OUTSIDE = -1e3


def pixel_grid(height: int, width: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres of an image, row-major.

    Returns:
        ``(3, H*W)``: rows ``u``, ``v``, ``1``.

    Example:
        >>> pixel_grid(2, 3)[:, :4].tolist()
        [[0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    """
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def relative_transform(ref_world_to_cam: torch.Tensor, src_world_to_cam: torch.Tensor) -> torch.Tensor:
    """``ref_to_src = src_world_to_cam @ ref_world_to_cam^{-1}``, ``(..., 4, 4)``."""
    return src_world_to_cam @ torch.linalg.inv(ref_world_to_cam)


def scale_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float | None = None) -> torch.Tensor:
    """Intrinsics for an image resized by ``scale_x`` (and ``scale_y``): rows 0 and 1
    of ``K`` are multiplied, as MVSNet and CasMVSNet do for their feature scales.

    Example:
        >>> K = torch.tensor([[100.0, 0, 80], [0, 100, 64], [0, 0, 1]])
        >>> scale_intrinsics(K, 0.25)[:2].tolist()
        [[25.0, 0.0, 20.0], [0.0, 25.0, 16.0]]
    """
    scale_y = scale_x if scale_y is None else scale_y
    scaled = K.clone()
    scaled[..., 0, :] = scaled[..., 0, :] * scale_x
    scaled[..., 1, :] = scaled[..., 1, :] * scale_y
    return scaled


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to its camera-frame 3-D point ``D(p) K^{-1} p``.

    Args:
        depth: ``(B, H, W)``; ``K``: ``(B, 3, 3)``.

    Returns:
        ``(B, 3, H, W)`` points in the camera frame.
    """
    _check(depth, 3, "depth", "(B, H, W)")
    batch, height, width = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    return (rays * depth.reshape(batch, 1, -1)).reshape(batch, 3, height, width)


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid ``(B, 4, 4)`` transform to ``(B, 3, N)`` points."""
    return transform[:, :3, :3] @ points + transform[:, :3, 3:4]


def project(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of camera-frame points.

    Args:
        points: ``(B, 3, N)`` in the camera frame; ``K``: ``(B, 3, 3)``.

    Returns:
        ``pixels (B, 2, N)`` and their depth ``z (B, N)``. Points with
        ``z <= MIN_DEPTH`` get their ``z`` clamped for the division; test ``z`` to
        know which are in front of the camera.
    """
    homogeneous = K @ points
    z = homogeneous[:, 2]
    pixels = homogeneous[:, :2] / z.clamp(min=MIN_DEPTH).unsqueeze(1)
    return pixels, z


def project_to_source(
    depth_ref: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor, ref_to_src: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1: where each reference pixel lands in the source view.

    Returns:
        ``pixels (B, 2, H, W)`` in the source image and the point's source-camera
        depth ``(B, H, W)``.
    """
    batch, height, width = depth_ref.shape
    points_src = transform_points(ref_to_src, backproject(depth_ref, K_ref).reshape(batch, 3, -1))
    pixels, z = project(points_src, K_src)
    return pixels.reshape(batch, 2, height, width), z.reshape(batch, height, width)


def depth_to_flow(depth_ref: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor, ref_to_src: torch.Tensor) -> torch.Tensor:
    """Eq. 4, Depth2Flow: the optical flow from the reference to a source view that the
    reference depth induces, ``p̂_j - p``.

    Args:
        depth_ref: ``(B, H, W)``.
        K_ref, K_src: ``(B, 3, 3)`` at the resolution of ``depth_ref``.
        ref_to_src: ``(B, 4, 4)``.

    Returns:
        ``(B, 2, H, W)`` flow ``(du, dv)``.
    """
    _check(depth_ref, 3, "depth_ref", "(B, H, W)")
    pixels, _ = project_to_source(depth_ref, K_ref, K_src, ref_to_src)
    _, height, width = depth_ref.shape
    grid = pixel_grid(height, width, device=depth_ref.device, dtype=depth_ref.dtype)[:2]
    return pixels - grid.reshape(1, 2, height, width)


def inverse_warp(
    src_image: torch.Tensor,
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    ref_to_src: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1-2: reconstruct the reference image from a source image and the
    reference depth, by bilinear sampling at the projected positions.

    Args:
        src_image: ``(B, C, Hs, Ws)``; may differ in size from the reference only if
            ``K_src`` is given at the source image's own resolution.
        depth_ref: ``(B, H, W)``.
        K_ref: ``(B, 3, 3)`` at ``(H, W)``; ``K_src`` at ``(Hs, Ws)``.
        ref_to_src: ``(B, 4, 4)``.

    Returns:
        ``warped (B, C, H, W)`` and ``valid (B, 1, H, W)`` (float 0/1): 1 where the
        reference pixel has positive depth, lands in front of the source camera and
        inside the source image.
    """
    _check(src_image, 4, "src_image", "(B, C, H, W)")
    _check(depth_ref, 3, "depth_ref", "(B, H, W)")
    pixels, z = project_to_source(depth_ref, K_ref, K_src, ref_to_src)
    height_src, width_src = src_image.shape[-2:]
    u, v = pixels[:, 0], pixels[:, 1]
    valid = (depth_ref > 0) & (z > MIN_DEPTH) & (u >= 0) & (u <= width_src - 1) & (v >= 0) & (v <= height_src - 1)
    warped = sample(src_image, pixels, in_front=z > MIN_DEPTH)
    return warped, valid.unsqueeze(1).to(src_image.dtype)


def flow_warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``image (B, C, H, W)`` by ``flow (B, 2, H, W)``: the output at
    ``p`` is ``image(p + flow(p))``, zero outside."""
    _, _, height, width = flow.shape
    grid = pixel_grid(height, width, device=flow.device, dtype=flow.dtype)[:2].reshape(1, 2, height, width)
    return sample(image, grid + flow)


def homography_warp(
    src_feature: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    ref_to_src: torch.Tensor,
    depth_hypotheses: torch.Tensor,
) -> torch.Tensor:
    """Plane-sweep warp of source features into the reference view: for every depth
    hypothesis of every reference pixel, the source feature at its projection.

    Args:
        src_feature: ``(B, C, Hs, Ws)``; ``K_src`` at ``(Hs, Ws)``.
        K_ref: ``(B, 3, 3)`` at the reference grid's resolution ``(H, W)``.
        ref_to_src: ``(B, 4, 4)``.
        depth_hypotheses: ``(B, D)`` fronto-parallel planes shared by all pixels
            (the reference grid is then ``(Hs, Ws)``), or ``(B, D, H, W)`` per pixel.

    Returns:
        ``(B, C, D, H, W)``; zero where a hypothesis projects outside the source
        image or behind its camera.
    """
    _check(src_feature, 4, "src_feature", "(B, C, H, W)")
    batch, channels = src_feature.shape[:2]
    if depth_hypotheses.dim() == 2:
        height, width = src_feature.shape[-2:]
        depth_hypotheses = depth_hypotheses[:, :, None, None].expand(-1, -1, height, width)
    elif depth_hypotheses.dim() == 4:
        height, width = depth_hypotheses.shape[-2:]
    else:
        raise ShapeError("depth_hypotheses", "(B, D) or (B, D, H, W)", tuple(depth_hypotheses.shape))
    num_depths = depth_hypotheses.shape[1]

    # K_src R K_ref^{-1} p and K_src t, so each hypothesis costs one multiply-add.
    rays = torch.linalg.inv(K_ref) @ pixel_grid(height, width, device=src_feature.device, dtype=src_feature.dtype)
    rotated = (K_src @ ref_to_src[:, :3, :3] @ rays).unsqueeze(2)  # (B, 3, 1, HW)
    translated = (K_src @ ref_to_src[:, :3, 3:4]).unsqueeze(2)  # (B, 3, 1, 1)
    points = rotated * depth_hypotheses.reshape(batch, 1, num_depths, -1) + translated  # (B, 3, D, HW)
    z = points[:, 2]
    pixels = points[:, :2] / z.clamp(min=MIN_DEPTH).unsqueeze(1)
    warped = sample(
        src_feature,
        pixels.reshape(batch, 2, num_depths * height, width),
        in_front=(z > MIN_DEPTH).reshape(batch, num_depths * height, width),
    )
    return warped.reshape(batch, channels, num_depths, height, width)


def sample(image: torch.Tensor, pixels: torch.Tensor, in_front: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinearly sample ``image (B, C, Hs, Ws)`` at pixel coordinates
    ``pixels (B, 2, H, W)``; zero outside the image and where ``in_front`` is False."""
    height_src, width_src = image.shape[-2:]
    grid = torch.stack(
        [
            _normalise(pixels[:, 0], width_src),
            _normalise(pixels[:, 1], height_src),
        ],
        dim=-1,
    )
    if in_front is not None:
        grid = torch.where(in_front.unsqueeze(-1), grid, torch.full_like(grid, OUTSIDE))
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def resampled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """Size of a map resampled at input coordinates ``i / scale`` (the project's
    convention: output pixel ``i`` is input pixel ``i / scale``).

    Example:
        >>> resampled_size(128, 160, 0.25)
        (32, 40)
    """
    return int(math.floor((height - 1) * scale + 1e-9)) + 1, int(math.floor((width - 1) * scale + 1e-9)) + 1


def tent_blur(images: torch.Tensor, radius: int) -> torch.Tensor:
    """Separable centred tent filter (weights ``radius − |k|``) of ``(N, C, H, W)``,
    replicate padding: the anti-aliasing of linear interpolation before a
    ``1/radius`` resample, which does not shift content."""
    if radius <= 1:
        return images
    offsets = torch.arange(-(radius - 1), radius, dtype=images.dtype, device=images.device)
    kernel = radius - offsets.abs()
    kernel = kernel / kernel.sum()
    channels = images.shape[1]
    padded = F.pad(images, [radius - 1] * 4, mode="replicate")
    horizontal = kernel.reshape(1, 1, 1, -1).expand(channels, 1, 1, -1)
    vertical = kernel.reshape(1, 1, -1, 1).expand(channels, 1, -1, 1)
    return F.conv2d(F.conv2d(padded, horizontal, groups=channels), vertical, groups=channels)


# --------------------------------------------------------------------------- helpers


def _normalise(coordinate: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate → ``grid_sample``'s [-1, 1] with ``align_corners=True``."""
    if size == 1:
        return torch.zeros_like(coordinate)
    return coordinate * (2.0 / (size - 1)) - 1.0


def _check(tensor: torch.Tensor, ndim: int, name: str, expected: str) -> None:
    if tensor.dim() != ndim:
        raise ShapeError(name, expected, tuple(tensor.shape))
