"""Import an IDR / NeuS case (``cameras_sphere.npz`` + ``image/``) into the test layout.

``cameras_sphere.npz`` holds per view ``i``:

* ``world_mat_i`` ``(4, 4)`` (or ``(3, 4)``): the projection ``K [R | t]`` from world
  coordinates, up to scale;
* ``scale_mat_i`` ``(4, 4)``: maps the unit sphere of the normalised frame, which
  encloses the object, to world coordinates (the same for every view).

Image ``i`` of ``image/`` in sorted order goes with camera ``i``, as NeuS loads them.

``frame="world"`` writes cameras in the frame of ``world_mat`` (mm for NeuS's DTU
cases); ``"normalized"`` in that of ``world_mat @ scale_mat`` (object in the unit
sphere). Depth ranges come from the bounding sphere, or from ``bbox`` in the exported
frame; source views from the poses.

Masks: mask ``i`` of ``mask/`` in sorted order (NeuS's pairing again; IDR's DTU cases
name images ``000000.png`` and masks ``000.png``) becomes the test layout's
``masks/{i:08d}.png``, made binary by :func:`umvs.io.masks.binarize_mask`. Each must
decode and have its image's size; the scene, masks included, is written atomically.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.linalg

from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_dir
from umvs.io.images import header_size
from umvs.io.importers.common import (
    BBOX_MARGIN,
    DEFAULT_NUM_DEPTHS,
    DEFAULT_NUM_SOURCES,
    SourceView,
    as_bbox,
    depth_range_from_bbox,
    depth_range_from_ellipsoid,
    pairs_from_poses,
    write_test_scene,
)
from umvs.io.layouts import TestLayout
from umvs.io.masks import MASK_THRESHOLD, encode_object_mask, read_source_mask

#: Camera files looked for in a case folder, in order (NeuS's, then IDR's name).
CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz")
#: Image suffixes of ``image/`` and ``mask/``.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: Frames the cameras can be written in.
FRAMES = ("world", "normalized")
#: How far scale_mat_i may differ between views (relative) and still count as one.
SCALE_MAT_TOLERANCE = 1e-6

_WORLD_MAT = re.compile(r"^world_mat_(0|[1-9][0-9]{0,8})$")


def import_neus(
    case_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    frame: str = "world",
    bbox=None,
    scene: str | None = None,
    cameras_file: str | None = None,
    num_sources: int = DEFAULT_NUM_SOURCES,
    num_depths: int = DEFAULT_NUM_DEPTHS,
    margin: float | None = None,
    world_scale: float = 1.0,
    image_format: str | None = None,
    masks: bool = True,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write one test-layout scene ``out_dir/scene`` from an IDR / NeuS case folder.

    Args:
        case_dir: folder with ``cameras_sphere.npz`` (or ``cameras.npz``) and ``image/``.
        bbox: ``(2, 3)`` or six numbers in the exported frame; replaces the sphere.
        scene: by default the case folder's name.
        margin: fraction of the span added per side of the depth range; by default
            0 for the sphere (it already encloses the object loosely) and
            ``BBOX_MARGIN`` for a box.
        masks: import ``mask/`` where the case has one (False: leave it out).
        image_format, overwrite, progress: see :func:`~umvs.io.importers.common.write_test_scene`.

    Returns:
        The summary dict of :func:`~umvs.io.importers.common.write_test_scene`, with
        ``num_masks`` (0 without masks) and the mask files among ``files``.

    Raises:
        DatasetFormatError: naming the file, e.g. a mask that does not decode or is
            not its image's size, or a ``mask/`` folder with another count of masks.
    """
    case_dir = Path(case_dir)
    if frame not in FRAMES:
        raise ConfigError("frame", "'world' or 'normalized'", repr(frame))
    npz_path = _camera_file(case_dir, cameras_file)
    world_mats, scale_mat = read_neus_cameras(npz_path)
    image_paths = _images(case_dir, len(world_mats))
    views = []
    for i, (world_mat, path) in enumerate(zip(world_mats, image_paths)):
        projection = world_mat @ scale_mat if frame == "normalized" else world_mat
        K, world_to_cam = decompose_projection(projection[:3, :4], where=f"{npz_path} (world_mat_{i})")
        views.append(SourceView(path.name, path, K, world_to_cam))
    axes, center = (np.eye(3), np.zeros(3)) if frame == "normalized" else (scale_mat[:3, :3], scale_mat[:3, 3])
    if bbox is not None:
        box = as_bbox(bbox)
        box_margin = BBOX_MARGIN if margin is None else margin
        ranges = [depth_range_from_bbox(v.world_to_cam, box, box_margin, where=f"bbox for {v.name}") for v in views]
        depth_info, look_at = {"method": "bbox", "bbox": box, "margin": box_margin}, box.mean(axis=0)
    else:
        sphere_margin = 0.0 if margin is None else margin
        ranges = [depth_range_from_ellipsoid(v.world_to_cam, axes, center, sphere_margin, where=f"{npz_path} ({v.name})") for v in views]
        depth_info, look_at = {"method": "sphere", "axes": axes, "center": center, "margin": sphere_margin}, center
    pairs = pairs_from_poses(views, num_sources, look_at=look_at)
    mask_paths = _masks(case_dir, len(views)) if masks else []
    encoded = [encode_object_mask(read_source_mask(path, header_size(view.image_path))) for path, view in zip(mask_paths, views)]
    if mask_paths:
        notes = [f"{len(mask_paths)} masks of mask/ imported into masks/ (object where above {MASK_THRESHOLD:g} of full scale)"]
    else:
        notes = ["masks in mask/ are not imported (masks=False)"] if (case_dir / "mask").is_dir() else []
    metadata = {
        "importer": "neus",
        "source": str(npz_path.resolve()),
        "frame": frame,
        "scale_mat": scale_mat,
        "depth_range": depth_info,
        "view_selection": {"method": "poses", "look_at": look_at, "num_sources": num_sources},
        "notes": notes,
        "masks": {"threshold": MASK_THRESHOLD, "files": [{"id": vid, "source": str(p.resolve())} for vid, p in enumerate(mask_paths)]},
    }
    name = scene or case_dir.resolve().name

    def write_scene(root: Path) -> dict:
        return write_test_scene(
            root,
            name,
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

    if not encoded:
        return {**write_scene(Path(out_dir)), "num_masks": 0}
    return _write_with_masks(Path(out_dir), name, encoded, overwrite, write_scene)


def read_neus_cameras(path: str | os.PathLike) -> tuple[list[np.ndarray], np.ndarray]:
    """``world_mat_0..N-1`` as ``(4, 4)`` arrays and the common ``scale_mat`` ``(4, 4)``.

    Only those keys are loaded, never with pickle; each must be a finite real
    ``(4, 4)`` or ``(3, 4)`` matrix."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "an IDR/NeuS cameras npz")
    try:
        with path.open("rb") as stream:  # ours to close: np.load leaks its own file when the zip is corrupt
            archive = np.load(stream, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise DatasetFormatError(path, "a numpy .npz archive", found="a single .npy array")
            indices = _world_mat_indices(path, archive.files)
            world_mats = [_matrix(path, archive, f"world_mat_{i}") for i in indices]
            scale_mats = [_matrix(path, archive, f"scale_mat_{i}") for i in indices]
    except DatasetFormatError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        # np.load and zipfile raise these for archives that are corrupt, truncated,
        # compressed with an unknown method, hold pickles, or are not archives at all
        raise DatasetFormatError(path, "a numpy .npz archive of matrices", found=f"{type(exc).__name__}: {exc}") from None
    reference = scale_mats[0]
    for i, other in enumerate(scale_mats):
        if np.abs(other - reference).max() > SCALE_MAT_TOLERANCE * max(1.0, np.abs(reference).max()):
            raise DatasetFormatError(path, "the same scale_mat_i for every view", found=f"scale_mat_{i} differs from scale_mat_0")
    if abs(np.linalg.det(reference[:3, :3])) == 0:
        raise DatasetFormatError(path, "an invertible scale_mat_0", found="a singular matrix")
    return world_mats, reference


def decompose_projection(projection: np.ndarray, where: str = "projection") -> tuple[np.ndarray, np.ndarray]:
    """Split ``P (3, 4) ~ K [R | t]`` (any non-zero scale, either sign) into ``K (3, 3)``
    with ``K[2, 2] = 1`` and positive focal lengths, and ``world_to_cam (4, 4)`` with
    ``det R = +1``, by an RQ decomposition.

    Example:
        >>> K = np.array([[100.0, 0, 32], [0, 110, 24], [0, 0, 1]])
        >>> P = -3.0 * K @ np.hstack([np.eye(3), [[1.0], [2.0], [5.0]]])
        >>> K_back, world_to_cam = decompose_projection(P)
        >>> bool(np.allclose(K_back, K)), world_to_cam[:3, 3].round(9).tolist()
        (True, [1.0, 2.0, 5.0])
    """
    P = np.asarray(projection, dtype=np.float64).reshape(3, 4)
    M = P[:, :3]
    determinant = np.linalg.det(M)
    if not np.isfinite(determinant) or abs(determinant) < 1e-12 * max(1.0, np.abs(M).max()) ** 3:
        raise DatasetFormatError(where, "a projection K[R|t] with an invertible left 3x3 block", found="a singular matrix")
    if determinant < 0:  # P is defined up to scale; pick the sign that makes det R = +1
        P, M = -P, -M
    K, rotation = scipy.linalg.rq(M)
    signs = np.diag(np.sign(np.diag(K)))
    K, rotation = K @ signs, signs @ rotation
    translation = np.linalg.solve(K, P[:, 3])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3], world_to_cam[:3, 3] = rotation, translation
    return K / K[2, 2], world_to_cam


def _world_mat_indices(path: Path, keys: list[str]) -> list[int]:
    """``0 .. N-1`` for keys ``world_mat_0 .. world_mat_{N-1}``, each with its ``scale_mat_i``."""
    indices = sorted(int(m.group(1)) for key in keys if (m := _WORLD_MAT.match(key)))
    if not indices:
        raise DatasetFormatError(path, "keys world_mat_0, world_mat_1, ...", found="keys " + ", ".join(sorted(keys)[:20]))
    for expected, index in enumerate(indices):
        if index != expected:
            found = f"world_mat_{index} twice" if index < expected else f"no world_mat_{expected}"
            raise DatasetFormatError(path, f"world_mat_0 .. world_mat_{len(indices) - 1} without gaps", found=found)
    for i in indices:
        if f"scale_mat_{i}" not in keys:
            raise DatasetFormatError(path, f"the key scale_mat_{i} (the bounding sphere)", found="no such key")
    return indices


def _matrix(path: Path, archive, key: str) -> np.ndarray:
    """``archive[key]`` as a finite ``(4, 4)`` float64 matrix (a ``(3, 4)`` one gets the row ``0 0 0 1``)."""
    shape, dtype = _npy_header(archive, key)
    if dtype.kind not in "iuf" or shape not in ((4, 4), (3, 4)):
        raise DatasetFormatError(path, f"{key} to be a real (4, 4) or (3, 4) matrix", found=f"dtype {dtype}, shape {shape}")
    matrix = np.asarray(archive[key]).astype(np.float64)
    if not np.all(np.isfinite(matrix)):
        raise DatasetFormatError(path, f"{key} to hold finite numbers", found="nan or inf")
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    return matrix


def _npy_header(archive, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of the .npy member behind ``archive[key]``, read before its data
    so that a header claiming a huge array allocates nothing."""
    name = key if key in archive.zip.namelist() else key + ".npy"  # the member NpzFile reads
    with archive.zip.open(name) as stream:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported .npy format version {version} of {key}")
    return shape, dtype


def _camera_file(case_dir: Path, name: str | None) -> Path:
    if not case_dir.is_dir():
        raise MissingFileError(case_dir, "an IDR/NeuS case folder")
    names = (name,) if name else CAMERA_FILES
    for candidate in names:
        if (case_dir / candidate).is_file():
            return case_dir / candidate
    raise MissingFileError(case_dir / names[0], "the case's cameras (" + " or ".join(names) + ")")


def _write_with_masks(out_dir: Path, scene: str, masks: list[bytes], overwrite: bool, write_scene) -> dict:
    """``write_scene(root)`` (a :func:`write_test_scene` into ``root``) plus ``masks/``
    (PNG bytes in view order), appearing whole or not at all: the scene is written into
    a staging folder beside ``out_dir/scene`` that then takes its place."""
    layout = TestLayout(out_dir)
    target = layout.scene_dir(scene)
    if target.exists() and not overwrite:
        raise DatasetFormatError(target, "no scene folder there yet (pass overwrite=True to replace it)", found="an existing folder")
    with atomic_dir(target) as staging:
        summary = write_scene(staging)
        inner = staging / scene
        (inner / "masks").mkdir()
        for vid, data in enumerate(masks):
            (inner / "masks" / f"{vid:08d}.png").write_bytes(data)
        for child in list(inner.iterdir()):
            os.replace(child, staging / child.name)
        inner.rmdir()
    files = [str(target / Path(path).relative_to(inner)) for path in summary["files"]]
    files += [str(layout.object_mask(scene, vid)) for vid in range(len(masks))]
    return {**summary, "scene_dir": str(target), "files": files, "num_masks": len(masks)}


def _masks(case_dir: Path, count: int) -> list[Path]:
    """The files of ``mask/`` in sorted order (none without the folder), one per view."""
    folder = case_dir / "mask"
    if not folder.is_dir():
        return []
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(paths) != count:
        raise DatasetFormatError(folder, f"{count} masks, one per image of image/ (or no mask/ folder)", found=f"{len(paths)}")
    return paths


def _images(case_dir: Path, count: int) -> list[Path]:
    folder = case_dir / "image"
    if not folder.is_dir():
        raise MissingFileError(folder, "the case's image/ folder")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(paths) != count:
        raise DatasetFormatError(folder, f"{count} images, one per world_mat_i", found=f"{len(paths)}")
    return paths
