"""Inputs shared by the model tests: random batches, an analytic slanted-plane scene,
and state dicts built from (prefix, kind, shape) architecture tables.

A plain module, not a test module (tests import it through ``pythonpath = ["tests"]``
in pyproject.toml); it holds no tests and no doctests.
"""

from __future__ import annotations

import math

import torch

from umvs.geometry import backproject, transform_points

#: The state_dict entries of one BatchNorm layer.
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


# --------------------------------------------------------------------------- inputs


def random_inputs(batch=1, views=3, height=32, width=32, num_depths=8, dtype=torch.float32, seed=0):
    """Random images, cameras translated along x, hypotheses 300..600."""
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, views, 3, height, width, generator=generator, dtype=dtype)
    K = torch.tensor([[1.2 * width, 0, width / 2], [0, 1.2 * width, height / 2], [0, 0, 1]], dtype=dtype)
    K = K.expand(batch, views, 3, 3).clone()
    world_to_cam = torch.eye(4, dtype=dtype).expand(batch, views, 4, 4).clone()
    for view in range(1, views):
        world_to_cam[:, view, 0, 3] = 20.0 * (-1) ** view * ((view + 1) // 2)
    depth_values = torch.linspace(300.0, 600.0, num_depths, dtype=dtype).expand(batch, num_depths).clone()
    return images, K, world_to_cam, depth_values


# --------------------------------------------------------------------------- analytic scene


def look_at(centre: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """world_to_cam of a camera at ``centre`` looking at ``target`` (y down)."""
    forward = (target - centre) / torch.linalg.norm(target - centre)
    right = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=centre.dtype), forward)
    right = right / torch.linalg.norm(right)
    down = torch.linalg.cross(forward, right)
    rotation = torch.stack([right, down, forward])
    world_to_cam = torch.eye(4, dtype=centre.dtype)
    world_to_cam[:3, :3] = rotation
    world_to_cam[:3, 3] = -rotation @ centre
    return world_to_cam


def procedural_texture(points: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] of world points ``(1, 3, H, W)``: sums of plane waves with
    periods of 35-140 scene units (2-8 quarter-resolution pixels at depth 500)."""
    generator = torch.Generator().manual_seed(7)
    channels = []
    for _ in range(3):
        value = torch.zeros(points.shape[2:], dtype=points.dtype)
        for period in (35.0, 55.0, 90.0, 140.0):
            direction = torch.randn(3, generator=generator, dtype=points.dtype)
            direction = direction / torch.linalg.norm(direction)
            phase = float(torch.rand(1, generator=generator)) * 2 * math.pi
            value = value + torch.sin(2 * math.pi / period * torch.einsum("c,chw->hw", direction, points[0]) + phase)
        channels.append(0.5 + 0.12 * value)
    return torch.stack(channels).clamp(0, 1)


def slanted_plane_scene(height=64, width=64, views=3, num_depths=16, baseline=100.0):
    """A textured plane tilted against the reference camera (depths ~436..586),
    rendered analytically in every view: each pixel's ray meets the plane and takes
    the texture colour of that world point. World frame = reference camera frame.

    Returns:
        images (1, V, 3, H, W), K (1, V, 3, 3), world_to_cam (1, V, 4, 4),
        depth_values (1, D) over 400..620, reference depth (1, H, W).
    """
    f64 = torch.float64
    K = torch.tensor([[1.2 * width, 0, (width - 1) / 2], [0, 1.2 * width, (height - 1) / 2], [0, 0, 1]], dtype=f64)
    target = torch.tensor([0.0, 0.0, 500.0], dtype=f64)
    normal = torch.tensor([0.25, -0.15, -1.0], dtype=f64)
    centres = [torch.zeros(3, dtype=f64)]
    centres += [torch.tensor([baseline * (-1) ** i * (1 + i // 2), 0.0, 0.0], dtype=f64) for i in range(views - 1)]
    world_to_cam = torch.stack([torch.eye(4, dtype=f64)] + [look_at(c, target) for c in centres[1:]])
    u, v = torch.meshgrid(torch.arange(width, dtype=f64), torch.arange(height, dtype=f64), indexing="xy")
    rays = torch.linalg.inv(K) @ torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    images, depths = [], []
    for transform in world_to_cam:
        normal_cam = transform[:3, :3] @ normal  # plane n·X = n·target, in this camera
        offset_cam = normal @ target + normal_cam @ transform[:3, 3]
        depth = (offset_cam / (normal_cam @ rays)).reshape(1, height, width)
        points_world = transform_points(torch.linalg.inv(transform)[None], backproject(depth, K[None]).reshape(1, 3, -1))
        images.append(procedural_texture(points_world.reshape(1, 3, height, width)))
        depths.append(depth)
    f32 = torch.float32
    return (
        torch.stack(images)[None].to(f32),
        K.expand(1, views, 3, 3).to(f32).clone(),
        world_to_cam[None].to(f32),
        torch.linspace(400.0, 620.0, num_depths, dtype=f32)[None],
        depths[0].to(f32),
    )


# --------------------------------------------------------------------------- checkpoints


def expand_architecture(architecture) -> dict[str, tuple[int, ...]]:
    """(prefix, kind, shape) rows → {state_dict key: shape}.

    ``kind`` is ``"tensor"`` (the key ``prefix`` itself), ``"bn"`` (``prefix.*`` of a
    BatchNorm with ``shape[0]`` channels) or ``"convbn"`` (``prefix.conv.weight`` of
    ``shape`` plus ``prefix.bn.*`` of ``shape[0]`` channels).
    """
    keys: dict[str, tuple[int, ...]] = {}
    for prefix, kind, shape in architecture:
        if kind == "tensor":
            keys[prefix] = shape
            continue
        bn_prefix = prefix if kind == "bn" else prefix + ".bn"
        channels = shape[0]
        if kind == "convbn":
            keys[prefix + ".conv.weight"] = shape
        for name in BN:
            keys[f"{bn_prefix}.{name}"] = () if name == "num_batches_tracked" else (channels,)
    return keys


def random_state_dict(expected: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    """Seeded random tensors of the ``expected`` shapes (positive running variances,
    batch counters at 17)."""
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in expected.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(17)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[key] = torch.randn(shape, generator=generator)
    return state
