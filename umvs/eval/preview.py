"""Pictures of point clouds: PNG previews rendered off-screen from a few viewpoints.

Two renderers draw the same pinhole cameras (``world_to_cam``, ``K``; pixel centres at
integer coordinates, as in :mod:`umvs.geometry`):

* ``"points"``: the points projected and splatted into a z-buffer with numpy (each
  point a ``(2r+1)²`` square, the nearest point wins a pixel). Needs nothing but numpy.
* ``"open3d"``: open3d's ``OffscreenRenderer`` (Filament over EGL); it needs a working
  GL, which :func:`gl_available` probes in a child process, since a failed EGL start
  can abort the process that tries it.

``renderer="auto"`` takes open3d where the probe succeeds, else the projected points.
A preview is one row of views per cloud; every row uses the cameras of the first
cloud, so a fused cloud and its error clouds line up view by view.

Example:
    >>> import numpy as np
    >>> camera = Camera(K=np.array([[10.0, 0, 2], [0, 10, 2], [0, 0, 1]]), world_to_cam=np.eye(4), width=5, height=5)
    >>> image = render_points(np.array([[0.0, 0.0, 1.0]]), np.array([[255, 0, 0]], np.uint8), camera, point_radius=0)
    >>> image[2, 2].tolist(), image[0, 0].tolist()
    ([255, 0, 0], [40, 40, 40])
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import matplotlib
import numpy as np

from umvs.errors import ShapeError, UMVSError
from umvs.eval.plots import DEPTH_CMAP, save_png
from umvs.eval.pointcloud import check_points

__all__ = [
    "BACKGROUND_RGB",
    "Camera",
    "Renderer",
    "gl_available",
    "hints_from_cameras",
    "orbit_cameras",
    "preview",
    "render_points",
    "render_views",
    "view_clouds",
    "write_preview",
]

Renderer = Literal["auto", "open3d", "points"]

#: Size ``(width, height)`` of one view of a preview, in pixels.
VIEW_SIZE = (320, 240)
#: Views per cloud, and the azimuth range (degrees, about the up axis) they spread over.
NUM_VIEWS = 3
AZIMUTH_SPAN_DEG = 90.0
#: Field of view (degrees) across the shorter image side, and how much farther than
#: needed to fit the cloud's radius in it the cameras stand (a margin around it).
FOV_DEG = 40.0
FRAME_MARGIN = 1.15
#: The cloud's radius is this percentile of its points' distances to their median,
#: so a few stray points do not shrink the picture.
RADIUS_PERCENTILE = 98.0
#: Points drawn per view at most: a bigger cloud is drawn from a seeded random subset.
MAX_POINTS = 2_000_000
#: Largest splat radius (pixels) chosen automatically.
MAX_AUTO_RADIUS = 3
#: Dark grey: white (zero error) and the colours of fused clouds both show on it.
BACKGROUND_RGB = (40, 40, 40)
#: Rows of a preview are separated by this many white pixels; views likewise.
GAP_PX = 2
#: Height of the caption strip above a row, pixels.
CAPTION_PX = 18
#: What the point checks' errors say a cloud is for.
RENDER = " to render"
#: Seconds the GL probe may take (importing open3d included).
GL_PROBE_TIMEOUT_S = 60.0


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera: ``K (3, 3)``, ``world_to_cam (4, 4)``, image ``width`` x ``height``."""

    K: np.ndarray
    world_to_cam: np.ndarray
    width: int
    height: int


def preview(
    clouds: Mapping[str, tuple[Any, Any]],
    *,
    num_views: int = NUM_VIEWS,
    size: tuple[int, int] = VIEW_SIZE,
    view_from: Any = None,
    up: Any = None,
    renderer: Renderer = "auto",
    point_radius: int | None = None,
) -> np.ndarray:
    """One captioned row of ``num_views`` views per cloud, ``uint8 (H, W, 3)``.

    Args:
        clouds: ``caption -> (points (N, 3), colours (N, 3) uint8 or None)``; the first
            cloud places the cameras (:func:`orbit_cameras`), the others are seen by the
            same cameras. Clouds without colours are coloured by depth.
        view_from, up: hints for :func:`orbit_cameras` (world directions).
        renderer: ``"auto"``, ``"open3d"`` or ``"points"`` (see the module docstring).

    Raises:
        UMVSError: no cloud, or an empty first cloud.
    """
    if not clouds:
        raise UMVSError("preview: expected at least one point cloud")
    (first_points, _), *_ = clouds.values()
    cameras = orbit_cameras(first_points, num_views, size, view_from=view_from, up=up)
    rows = []
    for caption, (points, colors) in clouds.items():
        views = render_views(points, colors, cameras, renderer=renderer, point_radius=point_radius, name=caption)
        rows.append(_caption(caption, _join(views, axis=1)))
    return _join(rows, axis=0)


def write_preview(path: str | os.PathLike, clouds: Mapping[str, tuple[Any, Any]], **options: Any) -> Path:
    """:func:`preview` written as a PNG (atomically); ``options`` as :func:`preview`'s."""
    return save_png(path, preview(clouds, **options))


def view_clouds(
    plys: Sequence[str | os.PathLike],
    out: str | os.PathLike | None = None,
    *,
    window: bool | None = None,
    **options: Any,
) -> Path | None:
    """Show PLY clouds (``umvs view``): in an open3d window where a display exists and
    no ``out`` is given, else as a preview PNG (:func:`preview`: one row per cloud, the
    first placing the cameras) at ``out``, default the first PLY's name with ``.png``.

    Args:
        window: open a window (True) or write the PNG (False); None: a window where
            ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set and ``out`` is None.
        options: :func:`preview`'s keyword arguments.

    Returns:
        The PNG's path, or None where a window was shown.
    """
    from umvs.io.ply import read_ply

    if not plys:
        raise UMVSError("umvs view: expected at least one PLY file")
    clouds: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    for ply in plys:
        points, colors = read_ply(ply)
        if not clouds and len(points) == 0:
            raise UMVSError(f"{ply}: expected at least one point to show, found an empty point cloud")
        clouds[Path(ply).name if Path(ply).name not in clouds else str(ply)] = (points, colors)
    if window is None:
        window = out is None and bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if window:
        _open_window(list(clouds.values()), title=", ".join(clouds))
        return None
    target = Path(out) if out is not None else Path(plys[0]).with_suffix(".png")
    return write_preview(target, clouds, **options)


def orbit_cameras(
    points: Any,
    num_views: int = NUM_VIEWS,
    size: tuple[int, int] = VIEW_SIZE,
    *,
    view_from: Any = None,
    up: Any = None,
    fov_deg: float = FOV_DEG,
    azimuth_span_deg: float = AZIMUTH_SPAN_DEG,
) -> list[Camera]:
    """Cameras around ``points (N, 3)`` that frame the whole cloud, looking at its median.

    The views look from ``view_from`` (a world direction from the cloud toward the
    viewer, e.g. toward the dataset's mean camera centre) turned about ``up`` by
    azimuths spread evenly over ``azimuth_span_deg`` (one view: none). Without hints, the cloud's
    principal axes choose: the viewer along the axis of least spread (the normal of a
    2.5-D scan), up along the middle one.
    """
    cloud = check_points(points, "point cloud", RENDER)
    if num_views < 1:
        raise UMVSError(f"preview: expected at least 1 view, got {num_views}")
    width, height = int(size[0]), int(size[1])
    if width < 1 or height < 1:
        raise UMVSError(f"preview: expected a positive (width, height) in pixels, got {size}")
    centre = np.median(cloud, axis=0)
    radius = float(np.percentile(np.linalg.norm(cloud - centre, axis=1), RADIUS_PERCENTILE)) or 1.0
    axes = _principal_axes(cloud)
    front = _unit(axes[2] if view_from is None else np.asarray(view_from, dtype=np.float64), "view_from")
    up_axis = _unit(axes[1] if up is None else np.asarray(up, dtype=np.float64), "up")
    up_axis = _orthogonal_to(up_axis, front, fallback=axes[0])
    focal = 0.5 * min(width, height) / math.tan(math.radians(fov_deg) / 2.0)
    K = np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    distance = FRAME_MARGIN * radius / math.sin(math.radians(fov_deg) / 2.0)
    azimuths = [0.0] if num_views == 1 else np.linspace(-azimuth_span_deg / 2.0, azimuth_span_deg / 2.0, num_views)
    cameras = []
    for azimuth in azimuths:
        direction = _rotate(front, up_axis, math.radians(float(azimuth)))
        cameras.append(Camera(K, _look_at(centre + distance * direction, centre, up_axis), width, height))
    return cameras


def hints_from_cameras(world_to_cams: Any, points: Any) -> dict[str, np.ndarray]:
    """:func:`orbit_cameras`' ``view_from`` and ``up`` from a dataset's cameras
    ``world_to_cams (M, 4, 4)``: toward their mean centre from the median of
    ``points (N, 3)``, and up as their images' mean up (minus camera y)."""
    matrices = np.asarray(world_to_cams, dtype=np.float64)
    if matrices.ndim != 3 or matrices.shape[1:] != (4, 4) or len(matrices) == 0:
        raise ShapeError("world_to_cams", "(M, 4, 4), M >= 1", matrices.shape)
    rotations = matrices[:, :3, :3]
    centres = -np.einsum("mji,mj->mi", rotations, matrices[:, :3, 3])  # -R^T t
    up = -rotations[:, 1, :].mean(axis=0)  # row 1 of world_to_cam: the camera's y (down) in world
    return {"view_from": centres.mean(axis=0) - np.median(check_points(points, "point cloud", RENDER), axis=0), "up": up}


def render_views(
    points: Any,
    colors: Any,
    cameras: Sequence[Camera],
    *,
    renderer: Renderer = "auto",
    point_radius: int | None = None,
    name: str = "point cloud",
) -> list[np.ndarray]:
    """``points (N, 3)`` with ``colors (N, 3)`` (uint8, or None: by depth) seen by each
    camera: ``uint8 (height, width, 3)`` per camera. An empty cloud gives background
    images (a later row of a preview may be empty: e.g. no stl point was evaluated).
    ``point_radius`` None picks one per view from the points' density on screen."""
    if renderer not in ("auto", "open3d", "points"):
        raise UMVSError(f"preview: expected the renderer 'auto', 'open3d' or 'points', got {renderer!r}")
    cloud = np.zeros((0, 3)) if len(np.asarray(points)) == 0 else check_points(points, name, RENDER)
    rgb = None if colors is None else _check_colors(colors, len(cloud), name)
    cloud, rgb = _subsample(cloud, rgb)
    if rgb is None and len(cloud) and cameras:  # one colour per point in every view: its depth in the first
        rgb = _depth_colors(cloud @ cameras[0].world_to_cam[2, :3] + cameras[0].world_to_cam[2, 3])
    if renderer == "open3d" and not gl_available():
        raise UMVSError("preview: open3d's offscreen renderer does not start here (no working GL); the renderer 'points' needs none")
    if renderer != "points" and gl_available():
        return _render_open3d(cloud, rgb, cameras, point_radius)
    return [render_points(cloud, rgb, camera, point_radius=point_radius) for camera in cameras]


def render_points(
    points: np.ndarray,
    colors: np.ndarray | None,
    camera: Camera,
    *,
    point_radius: int | None = None,
    background: tuple[int, int, int] = BACKGROUND_RGB,
) -> np.ndarray:
    """The projected-point renderer: ``uint8 (height, width, 3)``.

    Each point in front of the camera covers the ``(2r+1) x (2r+1)`` pixels around its
    projection (``r = point_radius``); of the points covering a pixel, the nearest one
    (smallest camera z) gives its colour.
    """
    image = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    image[:] = background
    if len(points) == 0:
        return image
    cam = points @ camera.world_to_cam[:3, :3].T + camera.world_to_cam[:3, 3]
    uvw = cam @ camera.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    # in front of the camera, and near enough the image that a splat can reach it
    shown = (cam[:, 2] > 0) & (np.abs(u - camera.width / 2) < camera.width) & (np.abs(v - camera.height / 2) < camera.height)
    if not shown.any():
        return image
    col, row = np.rint(u[shown]).astype(np.int64), np.rint(v[shown]).astype(np.int64)
    depth = cam[shown, 2]
    rgb = _depth_colors(depth) if colors is None else colors[shown]
    radius = _auto_radius(col, row, camera) if point_radius is None else int(point_radius)
    nearest = np.full(camera.height * camera.width, np.inf)
    owner = np.full(camera.height * camera.width, -1, dtype=np.int64)
    points_index = np.arange(len(depth))
    for dy in range(-radius, radius + 1):  # one splat offset at a time: memory stays O(N)
        for dx in range(-radius, radius + 1):
            r, c = row + dy, col + dx
            inside = (r >= 0) & (r < camera.height) & (c >= 0) & (c < camera.width)
            pixel, candidate = r[inside] * camera.width + c[inside], points_index[inside]
            order = np.lexsort((depth[candidate], pixel))  # by pixel, nearest first within a pixel
            pixel, candidate = pixel[order], candidate[order]
            first = np.ones(len(pixel), dtype=bool)
            first[1:] = pixel[1:] != pixel[:-1]
            pixel, candidate = pixel[first], candidate[first]
            closer = depth[candidate] < nearest[pixel]
            nearest[pixel[closer]] = depth[candidate[closer]]
            owner[pixel[closer]] = candidate[closer]
    drawn = owner >= 0
    image.reshape(-1, 3)[drawn] = rgb[owner[drawn]]
    return image


@functools.lru_cache(maxsize=1)
def gl_available() -> bool:
    """Whether open3d's offscreen renderer works here: tried once per process, in a
    child process (an EGL that fails to start can abort the process trying it)."""
    probe = (
        "import numpy as np\n"
        "from open3d.visualization import rendering\n"
        "image = np.asarray(rendering.OffscreenRenderer(8, 8).render_to_image())\n"
        "assert image.shape == (8, 8, 3)\n"
    )
    try:
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=GL_PROBE_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


# --------------------------------------------------------------------------- helpers


def _render_open3d(points: np.ndarray, colors: np.ndarray | None, cameras: Sequence[Camera], point_radius: int | None) -> list[np.ndarray]:
    """The views of :func:`render_views` through open3d's ``OffscreenRenderer``."""
    import open3d as o3d
    from open3d.visualization import rendering

    if not cameras:
        return []
    width, height = cameras[0].width, cameras[0].height
    if len(points) == 0:
        return [render_points(points, colors, camera) for camera in cameras]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    shown = _depth_colors(points[:, 2]) if colors is None else colors
    cloud.colors = o3d.utility.Vector3dVector(shown.astype(np.float64) / 255.0)
    renderer = rendering.OffscreenRenderer(width, height)
    renderer.scene.set_background(np.array([*BACKGROUND_RGB, 255], dtype=np.float32) / 255.0)
    material = rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    views = []
    for camera in cameras:
        if (camera.width, camera.height) != (width, height):
            raise UMVSError("preview: every camera of one rendering has the same image size")
        cam = points @ camera.world_to_cam[:3, :3].T + camera.world_to_cam[:3, 3]
        front = cam[:, 2] > 0
        uvw = cam[front] @ camera.K.T
        col, row = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        radius = _auto_radius(col, row, camera) if point_radius is None else int(point_radius)
        material.point_size = float(2 * radius + 1)
        renderer.scene.clear_geometry()
        renderer.scene.add_geometry("cloud", cloud, material)
        renderer.setup_camera(camera.K, camera.world_to_cam, width, height)
        views.append(np.ascontiguousarray(np.asarray(renderer.render_to_image())[..., :3], dtype=np.uint8))
    return views


def _open_window(clouds: Sequence[tuple[np.ndarray, np.ndarray | None]], title: str) -> None:
    """open3d's interactive viewer of ``(points, colours)`` clouds (blocks until closed)."""
    import open3d as o3d

    geometries = []
    for points, colors in clouds:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        if colors is not None:
            cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64) / 255.0)
        geometries.append(cloud)
    o3d.visualization.draw_geometries(geometries, window_name=title)


def _auto_radius(col: np.ndarray, row: np.ndarray, camera: Camera) -> int:
    """Half the mean spacing (pixels) of the points on screen, as if they covered
    their on-screen bounding box evenly; at most :data:`MAX_AUTO_RADIUS`."""
    on_screen = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    count = int(on_screen.sum())
    if count == 0:
        return 0
    area = max(float(np.ptp(col[on_screen])) * float(np.ptp(row[on_screen])), 1.0)
    return int(min(MAX_AUTO_RADIUS, round(0.5 * math.sqrt(area / count))))


def _depth_colors(depth: np.ndarray) -> np.ndarray:
    """``uint8 (N, 3)``: :data:`umvs.eval.plots.DEPTH_CMAP` over the depths' 2-98 % range."""
    low, high = np.percentile(depth, (2.0, 98.0)) if len(depth) else (0.0, 1.0)
    scaled = np.clip((depth - low) / max(float(high - low), 1e-12), 0.0, 1.0)
    return (matplotlib.colormaps[DEPTH_CMAP](scaled)[:, :3] * 255.0 + 0.5).astype(np.uint8)


def _subsample(points: np.ndarray, colors: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    if len(points) <= MAX_POINTS:
        return points, colors
    keep = np.sort(np.random.default_rng(0).choice(len(points), MAX_POINTS, replace=False))
    return points[keep], None if colors is None else colors[keep]


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """Rows: the unit principal axes of ``points``, from most to least spread; the
    world axes where there are too few points to tell."""
    if len(points) < 3:
        return np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    centred = points - points.mean(axis=0)
    _, _, rows = np.linalg.svd(centred[:: max(1, len(centred) // 100_000)], full_matrices=False)
    return rows


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``world_to_cam (4, 4)`` of a camera at ``eye`` looking at ``target`` (camera
    x right, y down, z forward) with ``up`` pointing up in the image."""
    forward = _unit(target - eye, "view direction")
    down = _orthogonal_to(-up, forward, fallback=np.array([0.0, 0.0, 1.0]))
    right = np.cross(down, forward)
    rotation = np.stack([right, down, forward])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = rotation
    world_to_cam[:3, 3] = -rotation @ eye
    return world_to_cam


def _rotate(vector: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``vector`` turned by ``angle`` (radians) about the unit ``axis`` (Rodrigues)."""
    return vector * math.cos(angle) + np.cross(axis, vector) * math.sin(angle) + axis * float(axis @ vector) * (1.0 - math.cos(angle))


def _orthogonal_to(vector: np.ndarray, normal: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The unit part of ``vector`` orthogonal to the unit ``normal``; ``fallback``'s
    (then any axis's) where ``vector`` is parallel to ``normal``."""
    for candidate in (vector, fallback, np.eye(3)[int(np.argmin(np.abs(normal)))]):
        rest = candidate - normal * float(normal @ candidate)
        length = float(np.linalg.norm(rest))
        if length > 1e-6:
            return rest / length
    raise UMVSError("preview: no direction orthogonal to the view direction")  # unreachable for a unit normal


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64).reshape(-1)
    length = float(np.linalg.norm(vector)) if vector.shape == (3,) else 0.0
    if not math.isfinite(length) or length == 0.0:
        raise ShapeError(name, "a non-zero finite 3-vector", vector.shape)
    return vector / length


def _caption(text: str, image: np.ndarray) -> np.ndarray:
    strip = np.full((CAPTION_PX, image.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(strip, text, (4, CAPTION_PX - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def _join(images: Sequence[np.ndarray], axis: int) -> np.ndarray:
    """Images side by side (``axis=1``) or stacked (``axis=0``) with white gaps,
    padded with white to the largest size across."""
    across = 1 - axis
    extent = max(image.shape[across] for image in images)
    parts: list[np.ndarray] = []
    for image in images:
        if image.shape[across] < extent:
            pad = [(0, 0), (0, 0), (0, 0)]
            pad[across] = (0, extent - image.shape[across])
            image = np.pad(image, pad, constant_values=255)
        if parts:
            gap_shape = [0, 0, 3]
            gap_shape[axis], gap_shape[across] = GAP_PX, extent
            parts.append(np.full(gap_shape, 255, dtype=np.uint8))
        parts.append(image)
    return np.concatenate(parts, axis=axis)


def _check_colors(colors: Any, count: int, name: str) -> np.ndarray:
    array = np.asarray(colors)
    if array.shape != (count, 3):
        raise ShapeError(f"{name} colours", f"({count}, 3)", array.shape)
    if array.dtype != np.uint8:
        array = (np.clip(array.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return array
