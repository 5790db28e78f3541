"""Import a COLMAP text sparse model (``cameras.txt``, ``images.txt``, ``points3D.txt``)
into the test layout.

Pinhole-like camera models are read (:data:`CAMERA_MODELS`); others are rejected,
naming the line. **Distortion is ignored**: the cam files are pinhole, so the images
must be undistorted (``colmap image_undistorter``) for the import to be exact; cameras
with non-zero distortion are listed in the summary's notes.

COLMAP puts the centre of the top-left pixel at (0.5, 0.5), the project at (0, 0), so
``cx, cy`` are shifted by -0.5 (``shift_principal_point=False`` keeps them).

View ids follow the image names in natural order. Depth ranges come from the sparse
points each image observes (percentiles with a margin), or from ``bbox``; source views
from MVSNet's score over shared points (from the poses when there are no points).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.importers.common import (
    BBOX_MARGIN,
    DEFAULT_NUM_DEPTHS,
    DEFAULT_NUM_SOURCES,
    MIN_POINTS_PER_VIEW,
    POINT_MARGIN,
    POINT_PERCENTILES,
    SourceView,
    as_bbox,
    depth_range_from_bbox,
    depth_range_from_points,
    image_size,
    pairs_from_points,
    pairs_from_poses,
    write_test_scene,
)
from umvs.io.layouts import check_name, natural_key, read_text_lines

#: Parameter count and names of the COLMAP camera models read here.
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
#: Largest ids read: COLMAP's camera and image ids are 32-bit, its point ids 64-bit.
MAX_ID = 2**32 - 1
MAX_POINT_ID = 2**63 - 1
#: Largest WIDTH or HEIGHT read (a sanity bound).
MAX_IMAGE_SIDE = 1 << 20
#: COLMAP's pixel-centre offset: the top-left pixel's centre is at (0.5, 0.5) there.
COLMAP_PIXEL_CENTER = 0.5


@dataclasses.dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray
    line: int

    def intrinsics(self) -> np.ndarray:
        """``K (3, 3)`` in COLMAP's pixel convention."""
        p = dict(zip(CAMERA_MODELS[self.model], self.params))
        fx, fy = (p["f"], p["f"]) if "f" in p else (p["fx"], p["fy"])
        return np.array([[fx, 0.0, p["cx"]], [0.0, fy, p["cy"]], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """The distortion parameters (ignored by the import)."""
        return self.params[3:] if "f" in CAMERA_MODELS[self.model] else self.params[4:]


@dataclasses.dataclass
class ColmapImage:
    id: int
    world_to_cam: np.ndarray
    camera_id: int
    name: str
    point3d_ids: np.ndarray
    line: int


@dataclasses.dataclass
class ColmapPoints:
    """``ids (N,)``, ``xyz (N, 3)``, ``tracks``: per point the ids of images seeing it."""

    ids: np.ndarray
    xyz: np.ndarray
    tracks: list[np.ndarray]


def import_colmap(
    sparse_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    bbox=None,
    scene: str | None = None,
    num_sources: int = DEFAULT_NUM_SOURCES,
    num_depths: int = DEFAULT_NUM_DEPTHS,
    percentiles: tuple[float, float] = POINT_PERCENTILES,
    margin: float | None = None,
    world_scale: float = 1.0,
    shift_principal_point: bool = True,
    image_format: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write one test-layout scene ``out_dir/scene`` from a COLMAP text model.

    Args:
        sparse_dir: folder with cameras.txt, images.txt and (optionally) points3D.txt.
        bbox: ``(2, 3)`` or six numbers in model units: depth ranges from it instead.
        scene: by default the name of ``images_dir``'s parent folder.
        margin: fraction of the range's span added per side (default
            ``POINT_MARGIN`` for points, ``BBOX_MARGIN`` for a box).
        image_format, overwrite, progress: see :func:`~umvs.io.importers.common.write_test_scene`.

    Returns:
        The summary dict of :func:`~umvs.io.importers.common.write_test_scene`.
    """
    sparse_dir, images_dir = Path(sparse_dir), Path(images_dir)
    cameras = read_colmap_cameras(_model_file(sparse_dir, "cameras.txt"))
    images = read_colmap_images(_model_file(sparse_dir, "images.txt"))
    points_file = sparse_dir / "points3D.txt"
    points = read_colmap_points(points_file) if points_file.is_file() else ColmapPoints(np.zeros(0, np.int64), np.zeros((0, 3)), [])
    ordered = sorted(images.values(), key=lambda image: natural_key(image.name))
    if not ordered:
        raise DatasetFormatError(sparse_dir / "images.txt", "at least one registered image", found="none")
    notes: list[str] = []
    views = [_view(image, cameras, images_dir, sparse_dir, shift_principal_point, notes) for image in ordered]
    visible = _visibility(ordered, points)
    if bbox is not None:
        box = as_bbox(bbox)
        box_margin = BBOX_MARGIN if margin is None else margin
        ranges = [depth_range_from_bbox(v.world_to_cam, box, box_margin, where=f"bbox for image {v.name}") for v in views]
        depth_info = {"method": "bbox", "bbox": box, "margin": box_margin}
    else:
        point_margin = POINT_MARGIN if margin is None else margin
        ranges = [_points_range(view, points, visible[i], points_file, percentiles, point_margin, notes) for i, view in enumerate(views)]
        depth_info = {
            "method": "points",
            "percentiles": list(percentiles),
            "margin": point_margin,
            "min_points_per_view": MIN_POINTS_PER_VIEW,
        }
    shared = visible.sum(axis=0) >= 2
    if shared.any():
        pairs = pairs_from_points(views, points.xyz[shared], visible[:, shared], num_sources)
        selection = {"method": "points", "num_points": int(shared.sum()), "num_sources": num_sources}
    else:
        pairs = pairs_from_poses(views, num_sources)
        selection = {"method": "poses", "num_sources": num_sources}
        notes.append("no sparse point is seen by two images: source views chosen from the poses")
    metadata = {
        "importer": "colmap",
        "source": str(sparse_dir.resolve()),
        "images_dir": str(images_dir.resolve()),
        "shift_principal_point": shift_principal_point,
        "colmap_image_ids": [image.id for image in ordered],
        "depth_range": depth_info,
        "view_selection": selection,
        "notes": notes,
    }
    return write_test_scene(
        out_dir,
        scene or images_dir.resolve().parent.name,
        views,
        ranges,
        pairs,
        num_depths=num_depths,
        world_scale=world_scale,
        image_format=image_format,
        metadata=metadata,
        overwrite=overwrite,
        progress=progress,
    )


def read_colmap_cameras(path: str | os.PathLike) -> dict[int, ColmapCamera]:
    """``cameras.txt`` as ``{camera_id: ColmapCamera}``; errors name the line."""
    path = Path(path)
    cameras: dict[int, ColmapCamera] = {}
    for line_no, tokens in _data_lines(path):
        if len(tokens) < 4:
            raise DatasetFormatError(path, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", line=line_no, found=f"{len(tokens)} fields")
        model = tokens[1]
        if model not in CAMERA_MODELS:
            raise DatasetFormatError(
                path, "a pinhole-like camera model (" + ", ".join(CAMERA_MODELS) + ")", line=line_no, found=repr(model)
            )
        names = CAMERA_MODELS[model]
        (camera_id,) = _ints(path, line_no, tokens[:1], "an integer CAMERA_ID", maximum=MAX_ID)
        width, height = _ints(path, line_no, tokens[2:4], f"integer WIDTH and HEIGHT in 1 .. {MAX_IMAGE_SIDE}", 1, MAX_IMAGE_SIDE)
        params = _floats(path, line_no, tokens[4:], f"the {model} parameters")
        if len(params) != len(names):
            raise DatasetFormatError(path, f"{len(names)} {model} parameters ({' '.join(names)})", line=line_no, found=f"{len(params)}")
        if not np.all(params[[i for i, name in enumerate(names) if name in ("f", "fx", "fy")]] > 0):
            raise DatasetFormatError(path, f"positive focal lengths in the {model} parameters", line=line_no, found=" ".join(tokens[4:]))
        if camera_id in cameras:
            raise DatasetFormatError(path, "each CAMERA_ID once", line=line_no, found=f"camera {camera_id} again")
        cameras[camera_id] = ColmapCamera(camera_id, model, width, height, params, line_no)
    return cameras


def read_colmap_images(path: str | os.PathLike) -> dict[int, ColmapImage]:
    """``images.txt`` as ``{image_id: ColmapImage}``; errors name the line. Image
    names must stay inside the images folder (:func:`~umvs.io.layouts.check_name`)."""
    path = Path(path)
    lines = read_text_lines(path, "a COLMAP text model file")
    images: dict[int, ColmapImage] = {}
    names: dict[str, int] = {}
    index = 0
    while index < len(lines):
        header = lines[index].strip()
        index += 1
        if not header or header.startswith("#"):
            continue
        image = _image(path, index, header.split(), lines[index] if index < len(lines) else "")
        index += 1
        if image.id in images:
            raise DatasetFormatError(path, "each IMAGE_ID once", line=image.line, found=f"image {image.id} again")
        if image.name in names:
            raise DatasetFormatError(
                path, "each image NAME once", line=image.line, found=f"{image.name!r}, also on line {names[image.name]}"
            )
        images[image.id] = image
        names[image.name] = image.line
    return images


def read_colmap_points(path: str | os.PathLike) -> ColmapPoints:
    """``points3D.txt``: ids, positions and tracks (image ids); errors name the line."""
    path = Path(path)
    ids: list[int] = []
    xyz, tracks = [], []
    lines_of: dict[int, int] = {}
    for line_no, tokens in _data_lines(path):
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise DatasetFormatError(
                path, "POINT3D_ID X Y Z R G B ERROR then (IMAGE_ID, POINT2D_IDX) pairs", line=line_no, found=f"{len(tokens)} fields"
            )
        (point_id,) = _ints(path, line_no, tokens[:1], "an integer POINT3D_ID", maximum=MAX_POINT_ID)
        if point_id in lines_of:
            raise DatasetFormatError(
                path, "each POINT3D_ID once", line=line_no, found=f"point {point_id}, also on line {lines_of[point_id]}"
            )
        lines_of[point_id] = line_no
        ids.append(point_id)
        xyz.append(_floats(path, line_no, tokens[1:4], "X Y Z"))
        _ints(path, line_no, tokens[4:7], "integer colours R G B in 0 .. 255", maximum=255)
        _floats(path, line_no, tokens[7:8], "ERROR")
        tracks.append(np.array(_ints(path, line_no, tokens[8::2], "integer IMAGE_IDs in the track", maximum=MAX_ID), dtype=np.int64))
        _ints(path, line_no, tokens[9::2], "integer POINT2D_IDXs in the track", maximum=MAX_POINT_ID)
    return ColmapPoints(np.array(ids, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3), tracks)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation ``(3, 3)`` of a unit quaternion ``(qw, qx, qy, qz)`` (Hamilton, as COLMAP).

    Example:
        >>> quaternion_to_rotation(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])).round(6).tolist()
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _image(path: Path, line_no: int, tokens: list[str], points_line: str) -> ColmapImage:
    """One image of images.txt: its header line ``line_no`` and the POINTS2D line after it."""
    if len(tokens) < 10:
        raise DatasetFormatError(path, "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", line=line_no, found=f"{len(tokens)} fields")
    image_id, camera_id = _ints(path, line_no, [tokens[0], tokens[8]], "integer IMAGE_ID and CAMERA_ID", maximum=MAX_ID)
    pose = _floats(path, line_no, tokens[1:8], "QW QX QY QZ TX TY TZ")
    with np.errstate(over="ignore"):  # a norm beyond float range is refused just below
        norm = np.linalg.norm(pose[:4])
    if not (0 < norm < np.inf):
        raise DatasetFormatError(path, "a non-zero quaternion QW QX QY QZ of finite norm", line=line_no, found=" ".join(tokens[1:5]))
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = quaternion_to_rotation(pose[:4] / norm)
    world_to_cam[:3, 3] = pose[4:]
    name = check_name(" ".join(tokens[9:]), "an image NAME inside the images folder", path, line=line_no, nested=True)
    point_tokens = points_line.split()
    if len(point_tokens) % 3:
        raise DatasetFormatError(path, "POINTS2D as X Y POINT3D_ID triples", line=line_no + 1, found=f"{len(point_tokens)} numbers")
    _floats(path, line_no + 1, point_tokens[0::3] + point_tokens[1::3], "POINTS2D coordinates X Y")
    ids = np.array(_ints(path, line_no + 1, point_tokens[2::3], "integer POINT3D_IDs (-1: none)", -1, MAX_POINT_ID), dtype=np.int64)
    return ColmapImage(image_id, world_to_cam, camera_id, name, ids[ids >= 0], line_no)


def _view(image: ColmapImage, cameras: dict[int, ColmapCamera], images_dir: Path, sparse_dir: Path, shift: bool, notes: list) -> SourceView:
    camera = cameras.get(image.camera_id)
    if camera is None:
        raise DatasetFormatError(
            sparse_dir / "images.txt", f"CAMERA_ID {image.camera_id} to be in cameras.txt", line=image.line, found="no such camera"
        )
    K = camera.intrinsics()
    if shift:
        K[:2, 2] -= COLMAP_PIXEL_CENTER
    if np.any(camera.distortion != 0):
        note = (
            f"camera {camera.id} ({camera.model}) has distortion {camera.distortion.tolist()}: ignored, undistort the images for exactness"
        )
        if note not in notes:
            notes.append(note)
    path = images_dir / image.name
    height, width = image_size(path)
    if (height, width) != (camera.height, camera.width):
        K[0] *= width / camera.width
        K[1] *= height / camera.height
        note = f"camera {camera.id} is {camera.width}x{camera.height}, its images {width}x{height} on disk: K scaled to them"
        if note not in notes:
            notes.append(note)
    return SourceView(image.name, path, K, image.world_to_cam, size=(height, width))


def _visibility(images: list[ColmapImage], points: ColmapPoints) -> np.ndarray:
    """``(V, N)`` bool: image i observes point n, from images.txt or from the tracks."""
    visible = np.zeros((len(images), len(points.ids)), dtype=bool)
    if len(points.ids) == 0:
        return visible
    column = {int(pid): n for n, pid in enumerate(points.ids)}
    row = {image.id: i for i, image in enumerate(images)}
    for i, image in enumerate(images):
        hits = [column[int(pid)] for pid in image.point3d_ids if int(pid) in column]
        visible[i, hits] = True
    for n, track in enumerate(points.tracks):
        rows = [row[int(image_id)] for image_id in track if int(image_id) in row]
        visible[rows, n] = True
    return visible


def _points_range(view, points, visible_row, points_file, percentiles, margin, notes) -> tuple[float, float]:
    observed = points.xyz[visible_row]
    depth_range = None
    if len(observed) >= MIN_POINTS_PER_VIEW:
        depth_range = depth_range_from_points(view.world_to_cam, observed, percentiles, margin, where=f"{points_file} ({view.name})")
    if depth_range is None:
        depth_range = depth_range_from_points(view.world_to_cam, points.xyz, percentiles, margin, where=f"{points_file} ({view.name})")
        if depth_range is None:
            raise DatasetFormatError(
                points_file, f"sparse points in front of image {view.name} for its depth range (or pass bbox=...)", found="none"
            )
        notes.append(f"{view.name} observes {len(observed)} points: depth range from all points in front of it")
    return depth_range


def _model_file(sparse_dir: Path, name: str) -> Path:
    path = sparse_dir / name
    if not path.is_file():
        binary = (sparse_dir / name.replace(".txt", ".bin")).is_file()
        hint = " (the model is binary: convert it with `colmap model_converter --output_type TXT`)" if binary else ""
        raise MissingFileError(path, f"a COLMAP text model file{hint}")
    return path


def _data_lines(path: Path):
    for i, line in enumerate(read_text_lines(path, "a COLMAP text model file")):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield i + 1, stripped.split()


def _ints(path: Path, line_no: int, tokens: list[str], expected: str, minimum: int = 0, maximum: int = MAX_POINT_ID) -> list[int]:
    try:
        values = [int(t) for t in tokens]
    except ValueError:
        raise DatasetFormatError(path, expected, line=line_no, found=repr(" ".join(tokens))) from None
    if any(not minimum <= v <= maximum for v in values):
        raise DatasetFormatError(path, f"{expected} (in {minimum} .. {maximum})", line=line_no, found=repr(" ".join(tokens)))
    return values


def _floats(path: Path, line_no: int, tokens: list[str], expected: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise DatasetFormatError(path, f"numbers: {expected}", line=line_no, found=repr(" ".join(tokens))) from None
    if not np.all(np.isfinite(values)):
        raise DatasetFormatError(path, f"finite numbers: {expected}", line=line_no, found="nan or inf")
    return values
