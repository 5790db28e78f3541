"""The cameras of the synthetic scenes: poses on the rings of a dome looking at the scene
centre (:func:`camera_poses`), intrinsics (:func:`intrinsics`), :func:`make_cameras`, and
the pixel-ray, projection and back-projection helpers that rendering builds on."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from umvs.data.synthetic._arrays import unit
from umvs.data.synthetic.presets import SyntheticConfig
from umvs.io.cams import Camera

# --------------------------------------------------------------------------- cameras


def make_cameras(config: SyntheticConfig, width: int, height: int, depth_range: tuple[float, float] | None = None) -> list[Camera]:
    """The cameras of every view with ``K`` for ``width x height`` images.

    ``depth_range`` ``(min, max)`` goes into the cameras with ``config.num_depths``
    hypotheses; without it a nominal range from the camera distance and the ground.
    """
    if depth_range is None:
        reach = config.ground_half_size_mm * math.sqrt(2.0)
        depth_range = (config.camera_distance_mm - reach, config.camera_distance_mm + reach)
    K = intrinsics(config, width, height)
    return [_camera(pose, K, depth_range, config.num_depths) for pose in camera_poses(config)]


def camera_poses(config: SyntheticConfig) -> list[np.ndarray]:
    """``world_to_cam (4, 4)`` of every view (OpenCV axes: x right, y down, z forward),
    ring by ring from the lowest, alternating direction so that consecutive views are
    neighbours (like DTU's robot path)."""
    look_at = np.asarray(config.look_at_mm, dtype=np.float64)
    poses = []
    for elevation, azimuth in _ring_angles(config):
        el, az = math.radians(elevation), math.radians(azimuth)
        offset = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        poses.append(_look_at(look_at + config.camera_distance_mm * offset, look_at))
    return poses


def intrinsics(config: SyntheticConfig, width: int, height: int) -> np.ndarray:
    """``K (3, 3)`` with the horizontal field of view ``config.fov_deg`` and the principal
    point at the image centre ``((W - 1) / 2, (H - 1) / 2)``."""
    focal = 0.5 * width / math.tan(math.radians(config.fov_deg) / 2.0)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- helpers: poses, rays, projection


def _ring_angles(config: SyntheticConfig) -> list[tuple[float, float]]:
    rings = len(config.elevations_deg)
    counts = [config.num_views // rings + (1 if r < config.num_views % rings else 0) for r in range(rings)]
    angles = []
    for ring, (elevation, count) in enumerate(zip(config.elevations_deg, counts)):
        if config.azimuth_span_deg >= 360.0:
            azimuths = [i * 360.0 / count for i in range(count)]
        else:
            step = config.azimuth_span_deg / max(count - 1, 1)
            azimuths = [-config.azimuth_span_deg / 2 + i * step for i in range(count)] if count > 1 else [0.0]
        if ring % 2:
            azimuths.reverse()
        angles += [(elevation, azimuth - 90.0) for azimuth in azimuths]  # cameras on the -y side
    return angles


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    forward = unit(target - eye)
    right = unit(np.cross(forward, [0.0, 0.0, 1.0]))
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = rotation
    world_to_cam[:3, 3] = -rotation @ eye
    return world_to_cam


def _camera(world_to_cam: np.ndarray, K: np.ndarray, depth_range: tuple[float, float], num_depths: int) -> Camera:
    low, high = depth_range
    return Camera(world_to_cam, K, low, (high - low) / (num_depths - 1), num_depths, high)


def with_depth_range(camera: Camera, depth_range: tuple[float, float], num_depths: int) -> Camera:
    return _camera(camera.world_to_cam, camera.K, depth_range, num_depths)


def supersampled(camera: Camera, factor: int) -> Camera:
    """The camera of an image ``factor`` times larger whose ``factor x factor`` blocks of
    pixel centres are spread evenly over each original pixel."""
    K = camera.K.copy()
    K[:2] *= factor
    K[:2, 2] += (factor - 1) / 2.0
    return dataclasses.replace(camera, K=K)


def pixel_directions(camera: Camera, width: int, height: int) -> np.ndarray:
    """World directions ``R^T K^{-1} [u, v, 1]`` of the pixel centres, row-major ``(H*W, 3)``."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    rays = np.linalg.inv(camera.K) @ pixels
    return (camera.world_to_cam[:3, :3].T @ rays).T


def project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel ``u, v`` and depth ``z`` (each ``(N,)``) of world points ``(N, 3)``."""
    cam = camera.world_to_cam[:3, :3] @ points.T + camera.world_to_cam[:3, 3:4]  # (3, N): fast layout
    z = cam[2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    pixels = camera.K @ cam
    return pixels[0] / safe, pixels[1] / safe, z


def backproject(depth: np.ndarray, camera: Camera, stride: int) -> np.ndarray:
    """World points ``(N, 3)`` of the pixels ``[::stride, ::stride]`` with depth > 0."""
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    d = depth[v, u].astype(np.float64)
    valid = d > 0
    pixels = np.stack([u[valid], v[valid], np.ones(valid.sum())]).astype(np.float64)
    cam = (np.linalg.inv(camera.K) @ pixels) * d[valid]
    return (cam - camera.world_to_cam[:3, 3:4]).T @ camera.world_to_cam[:3, :3]


def depth_agrees(points: np.ndarray, depth: np.ndarray, camera: Camera, rel_tol: float) -> np.ndarray:
    """Bool ``(N,)``: the points project into ``depth`` at a pixel whose depth matches theirs."""
    u, v, z = project(points, camera)
    col, row = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (z > 0) & (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
    agrees = np.zeros(len(points), dtype=bool)
    found = depth[row[inside], col[inside]]
    agrees[inside] = (found > 0) & (np.abs(z[inside] - found) <= rel_tol * found)
    return agrees
