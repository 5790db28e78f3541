"""Importers into the test layout: Middlebury (on the real temple and dino sets),
COLMAP text models and IDR/NeuS npz cameras (on synthetic fixtures with known
cameras; the object masks also on a few views of the real DTU scan37), and their
errors for bad input."""

from __future__ import annotations

import io
import json
import logging
import pickle
import re
import shutil
import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from umvs.config import replace
from umvs.data.datasets import DatasetConfig, MVSDataset
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError
from umvs.io.cams import read_cam
from umvs.io.importers import (
    decompose_projection,
    depth_range_from_bbox,
    depth_range_from_ellipsoid,
    depth_range_from_points,
    import_colmap,
    import_middlebury,
    import_neus,
    read_colmap_cameras,
    read_colmap_images,
    read_colmap_points,
    read_middlebury_bbox,
    read_middlebury_par,
    read_neus_cameras,
)
from umvs.io.importers.colmap import quaternion_to_rotation
from umvs.io.importers.common import POINT_PERCENTILES
from umvs.io.layouts import TestLayout as Layout  # aliased: pytest would try to collect Test*
from umvs.io.masks import read_object_mask, write_object_mask
from umvs.io.pairs import read_pairs

#: The real Middlebury sets the repository ships (data/real/).
MIDDLEBURY = Path(__file__).resolve().parents[1] / "data" / "real" / "middlebury_sparse_ring"
#: The bounding boxes printed in each set's README.txt (and SOURCE.md), typed in here
#: so that the README parser is checked against them too.
README_BBOX = {
    "templeSparseRing": [[-0.073568, 0.021728, -0.012445], [0.028855, 0.181892, 0.062736]],
    "dinoSparseRing": [[-0.061897, -0.018874, -0.057845], [0.010897, 0.068227, 0.015495]],
}
SETS = sorted(README_BBOX)
#: Two views closer than this in ring angle are the same ring position (the temple
#: set holds one viewpoint twice, templeSR0001 and templeSR0011).
SAME_POSITION_DEG = 1.0


# ------------------------------------------------------------------ helpers


def _parse_par(path: Path):
    """Independent reading of a par file: names, K, R, t per line."""
    lines = path.read_text().split("\n")
    count = int(lines[0])
    rows = [line.split() for line in lines[1 : 1 + count]]
    names = [r[0] for r in rows]
    values = np.array([[float(x) for x in r[1:]] for r in rows])
    return names, values[:, :9].reshape(-1, 3, 3), values[:, 9:18].reshape(-1, 3, 3), values[:, 18:]


def _corners(box):
    box = np.asarray(box)
    return np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _ring_azimuths(centers: np.ndarray) -> np.ndarray:
    """Angle of each camera centre around the ring: in the best-fit plane of the
    centres, about their centroid, in degrees."""
    offsets = centers - centers.mean(axis=0)
    _, _, axes = np.linalg.svd(offsets)
    return np.degrees(np.arctan2(offsets @ axes[1], offsets @ axes[0]))


def _angle_between(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def _write_png(path: Path, height: int, width: int, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), image)


def _look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_to_cam (4, 4) of a camera at ``center`` looking at ``target`` (OpenCV axes)."""
    forward = target - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3], world_to_cam[:3, 3] = rotation, -rotation @ center
    return world_to_cam


def _arc_cameras(count: int, step_deg: float, radius: float, target: np.ndarray) -> list[np.ndarray]:
    cams = []
    for i in range(count):
        angle = np.radians(i * step_deg)
        center = target + radius * np.array([np.cos(angle), np.sin(angle), 0.3])
        cams.append(_look_at(center, target))
    return cams


def _nothing_left(out_dir: Path) -> bool:
    return not out_dir.exists() or not any(out_dir.iterdir())


# -------------------------------------------------------------- Middlebury


@pytest.mark.parametrize("name", SETS)
def test_middlebury_readme_bbox(name):
    box = read_middlebury_bbox(MIDDLEBURY / name / "README.txt")
    np.testing.assert_array_equal(box, README_BBOX[name])


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """Both real Middlebury sets imported once, with the README bounding boxes."""
    assert MIDDLEBURY.is_dir(), f"the real Middlebury sets are missing: {MIDDLEBURY}"
    out = tmp_path_factory.mktemp("middlebury")
    return out, {name: import_middlebury(MIDDLEBURY / name, out, num_sources=4) for name in SETS}


@pytest.mark.parametrize("name", SETS)
def test_middlebury_depth_range_contains_readme_bbox(imported, name):
    out, summaries = imported
    names, _, rotations, translations = _parse_par(next((MIDDLEBURY / name).glob("*_par.txt")))
    corners = _corners(README_BBOX[name])
    layout = Layout(out)
    assert summaries[name]["depth_range_method"] == "bbox"
    assert layout.views(name) == list(range(len(names)))
    for vid, (rotation, translation) in enumerate(zip(rotations, translations)):
        depths = corners @ rotation.T[:, 2] + translation[2]
        cam = read_cam(layout.cam(name, vid))
        assert cam.depth_min <= depths.min() and depths.max() <= cam.depth_max, vid
        assert 0 < cam.depth_min
        assert cam.depth_max - cam.depth_min < 1.1 * (depths.max() - depths.min())  # tight: 2 % margin per side
        assert cam.depth_num == 192
        assert np.isclose(cam.depth_min + cam.depth_interval * (cam.depth_num - 1), cam.depth_max)


@pytest.mark.parametrize("name", SETS)
def test_middlebury_cams_reproduce_par_projection(imported, name):
    out, _ = imported
    _, Ks, rotations, translations = _parse_par(next((MIDDLEBURY / name).glob("*_par.txt")))
    for vid, (K, rotation, translation) in enumerate(zip(Ks, rotations, translations)):
        cam = read_cam(Layout(out).cam(name, vid))
        expected = K @ np.hstack([rotation, translation[:, None]])
        np.testing.assert_allclose(cam.K @ cam.world_to_cam[:3], expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", SETS)
def test_middlebury_sources_are_ring_neighbours(imported, name):
    """The two best sources of each view are the two nearest ring positions in angle
    around the ring (computed here from the camera centres, not from file order)."""
    out, _ = imported
    _, _, rotations, translations = _parse_par(next((MIDDLEBURY / name).glob("*_par.txt")))
    centers = np.stack([-r.T @ t for r, t in zip(rotations, translations)])
    azimuth = _ring_azimuths(centers)
    pairs = read_pairs(Layout(out).pair_file(name))
    assert sorted(pairs) == list(range(len(centers)))
    one_per_side = 0
    for ref, sources in pairs.items():
        gaps = _angle_between(azimuth, azimuth[ref])
        others = [j for j in range(len(centers)) if j != ref and gaps[j] > SAME_POSITION_DEG]
        positions = sorted({round(float(gaps[j]), 6) for j in others})
        nearest_two = positions[:2]
        top2 = [src for src, _ in sources[:2]]
        assert sorted(round(float(gaps[j]), 6) for j in top2) == nearest_two, (ref, top2)
        sides = {np.sign(((azimuth[j] - azimuth[ref] + 180.0) % 360.0) - 180.0) for j in top2}
        one_per_side += len(sides) == 2
    # every dino view takes one neighbour per side; the temple ring has one gap (43 deg
    # beside templeSR0014) where the second-nearest view on the other side is nearer
    assert one_per_side >= len(centers) - 1


def test_middlebury_images_copied_and_mapped(imported):
    out, summaries = imported
    summary = summaries["templeSparseRing"]
    assert summary["num_views"] == 16 and summary["image_size"] == [480, 640]
    assert summary["view_selection"] == "poses"
    assert Layout(out).scenes() == SETS
    record = json.loads((out / "templeSparseRing" / "import.json").read_text())
    assert record["importer"] == "middlebury"
    np.testing.assert_array_equal(record["depth_range"]["bbox"], README_BBOX["templeSparseRing"])
    for view in record["views"]:
        image = Layout(out).image("templeSparseRing", view["id"])
        assert image.suffix == ".png"
        assert image.read_bytes() == (MIDDLEBURY / "templeSparseRing" / view["name"]).read_bytes()
    assert [v["name"] for v in record["views"]][:2] == ["templeSR0001.png", "templeSR0002.png"]
    assert all(Path(f).is_file() for f in summary["files"])
    assert len(summary["files"]) == 2 * 16 + 2


def test_middlebury_world_scale_and_user_bbox(tmp_path, imported):
    out, _ = imported
    box = np.array(README_BBOX["templeSparseRing"])
    summary = import_middlebury(
        MIDDLEBURY / "templeSparseRing" / "templeSR_par.txt",
        tmp_path,
        bbox=box.reshape(-1),
        world_scale=1000.0,
        scene="temple_mm",
        num_sources=4,
    )
    for vid in range(16):
        metres = read_cam(Layout(out).cam("templeSparseRing", vid))
        mm = read_cam(Layout(tmp_path).cam("temple_mm", vid))
        np.testing.assert_allclose(mm.world_to_cam[:3, 3], 1000.0 * metres.world_to_cam[:3, 3], rtol=1e-12)
        np.testing.assert_allclose([mm.depth_min, mm.depth_max], [1000.0 * metres.depth_min, 1000.0 * metres.depth_max], rtol=1e-12)
        np.testing.assert_array_equal(mm.K, metres.K)
    assert 400 < summary["depth_min"] < summary["depth_max"] < 700  # millimetres now


def _toy_middlebury(folder: Path, count: int = 4, readme: bool = True) -> Path:
    """A tiny par-file data set: ``count`` 64x48 views on a ring around the origin."""
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    lines = [str(count)]
    for i, world_to_cam in enumerate(_arc_cameras(count, 360.0 / count, 5.0, np.zeros(3))):
        name = f"toy{i + 1:04d}.png"
        _write_png(folder / name, 48, 64, seed=i)
        numbers = np.concatenate([K.reshape(-1), world_to_cam[:3, :3].reshape(-1), world_to_cam[:3, 3]])
        lines.append(name + " " + " ".join(repr(float(x)) for x in numbers))
    (folder / "toy_par.txt").write_text("\n".join(lines) + "\n")
    if readme:
        (folder / "README.txt").write_text("toy set\n\nThe (tight) bounding box for the toy model is\n(-1 -1 -1)\n(1 1 1)\n")
    return folder / "toy_par.txt"


def test_middlebury_progress_and_log_lines(tmp_path, caplog):
    par = _toy_middlebury(tmp_path / "src")
    with caplog.at_level(logging.INFO, logger="umvs.io.importers"):
        summary = import_middlebury(par.parent, tmp_path / "out", progress=True, num_sources=2, num_depths=8)
    view_lines = [r for r in caplog.records if r.name.startswith("umvs.io.importers") and "view " in r.getMessage()]
    assert len(view_lines) == 4 and summary["num_views"] == 4
    assert read_cam(Layout(tmp_path / "out").cam("src", 0)).depth_num == 8
    assert all(len(s) == 2 for s in read_pairs(Layout(tmp_path / "out").pair_file("src")).values())


def test_middlebury_count_mismatch_names_line(tmp_path):
    par = _toy_middlebury(tmp_path)
    lines = par.read_text().splitlines()
    par.write_text("\n".join(["5"] + lines[1:]) + "\n")
    with pytest.raises(DatasetFormatError) as info:
        read_middlebury_par(par)
    assert "toy_par.txt" in str(info.value) and "line 6" in str(info.value) and "5 camera lines" in str(info.value)


def test_middlebury_short_line_and_bad_rotation_name_line(tmp_path):
    par = _toy_middlebury(tmp_path)
    lines = par.read_text().splitlines()
    par.write_text("\n".join(lines[:2] + [lines[2].rsplit(" ", 1)[0]] + lines[3:]) + "\n")
    with pytest.raises(DatasetFormatError, match=r"toy_par.txt, line 3: expected 22 fields"):
        read_middlebury_par(par)
    tokens = lines[3].split()
    tokens[10] = "2.0"  # r11 doubled: not a rotation
    par.write_text("\n".join(lines[:3] + [" ".join(tokens)] + lines[4:]) + "\n")
    with pytest.raises(DatasetFormatError, match=r"toy_par.txt, line 4: expected R orthonormal"):
        read_middlebury_par(par)


def test_middlebury_without_bbox_is_an_error(tmp_path):
    par = _toy_middlebury(tmp_path / "src", readme=False)
    with pytest.raises(DatasetFormatError) as info:
        import_middlebury(par, tmp_path / "out")
    assert "src" in str(info.value) and "bbox" in str(info.value)
    (par.parent / "README.txt").write_text("no box here\n")
    with pytest.raises(DatasetFormatError, match="bounding box"):
        import_middlebury(par, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")


def test_middlebury_missing_image_leaves_nothing(tmp_path):
    par = _toy_middlebury(tmp_path / "src")
    (par.parent / "toy0004.png").unlink()
    with pytest.raises(MissingFileError) as info:
        import_middlebury(par, tmp_path / "out")
    assert "toy0004.png" in str(info.value)
    assert _nothing_left(tmp_path / "out")  # no half-written scene, no temp folder


def test_existing_scene_needs_overwrite(tmp_path):
    par = _toy_middlebury(tmp_path / "src")
    import_middlebury(par, tmp_path / "out", num_sources=2)
    (tmp_path / "out" / "src" / "stale.txt").write_text("old")
    with pytest.raises(DatasetFormatError, match="overwrite=True"):
        import_middlebury(par, tmp_path / "out")
    import_middlebury(par, tmp_path / "out", overwrite=True, num_sources=2)
    assert not (tmp_path / "out" / "src" / "stale.txt").exists()


def test_folder_with_two_par_files_is_an_error(tmp_path):
    par = _toy_middlebury(tmp_path)
    shutil.copy(par, tmp_path / "other_par.txt")
    with pytest.raises(DatasetFormatError, match="exactly one"):
        import_middlebury(tmp_path, tmp_path / "out")


@pytest.mark.parametrize(
    "name, problem",
    [("../outside.png", "without '..'"), ("/etc/hostname", "not an absolute path"), ("sub\\x.png", "without backslashes")],
)
def test_middlebury_image_names_stay_in_the_folder(tmp_path, name, problem):
    """An image name with '..' or an absolute path used to be followed out of the
    data set's folder (and the file copied into the scene)."""
    par = _toy_middlebury(tmp_path / "src")
    _write_png(tmp_path / "outside.png", 48, 64)
    lines = par.read_text().splitlines()
    lines[2] = name + " " + lines[2].split(" ", 1)[1]
    par.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=rf"toy_par.txt, line 3: expected an image name .*{re.escape(problem)}"):
        import_middlebury(par, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")


def test_middlebury_hostile_text(tmp_path):
    """Non-UTF-8 bytes and a unicode digit used to raise UnicodeDecodeError and
    ValueError, a malformed README corner a bare ValueError."""
    par = _toy_middlebury(tmp_path)
    lines = par.read_text().splitlines()
    par.write_bytes("\n".join(lines[:3]).encode() + b"\n\xff\xfe\n")
    with pytest.raises(DatasetFormatError, match=r"toy_par.txt, line 4: expected UTF-8 text"):
        read_middlebury_par(par)
    par.write_text("\n".join(["\u00b2"] + lines[1:]) + "\n")
    with pytest.raises(DatasetFormatError, match=r"toy_par.txt, line 1: expected the number of images"):
        read_middlebury_par(par)
    par.write_text("\n".join(lines[:2] + lines[1:2] + lines[3:]) + "\n")
    with pytest.raises(DatasetFormatError, match=r"toy_par.txt, line 3: expected each image name once"):
        read_middlebury_par(par)
    readme = tmp_path / "README.txt"
    readme.write_text("The bounding box is\n(-1 e 1)\n(1 1 1)\n")
    with pytest.raises(DatasetFormatError, match=r"README.txt, line 1: expected two corners"):
        read_middlebury_bbox(readme)
    readme.write_text("The bounding box is\n(-1 -1 -1)\n(1 1 1e999)\n")
    with pytest.raises(DatasetFormatError, match=r"README.txt, line 1: expected two corners '\(x y z\)' of finite numbers"):
        read_middlebury_bbox(readme)


def test_scene_names_stay_in_the_output_folder(tmp_path):
    """scene='../x' used to write the scene beside the output folder."""
    par = _toy_middlebury(tmp_path / "src")
    for scene in ("../evil", "/tmp/evil", "a/b"):
        with pytest.raises(DatasetFormatError, match="a scan name"):
            import_middlebury(par, tmp_path / "out", scene=scene, num_sources=2)
    assert not (tmp_path / "evil").exists() and _nothing_left(tmp_path / "out")


# ------------------------------------------------------------------- COLMAP

COLMAP_CAMERAS = [  # (model, params in COLMAP's pixel convention) for a 64x48 image
    ("PINHOLE", [60.0, 62.0, 32.3, 24.1]),
    ("SIMPLE_PINHOLE", [61.0, 31.9, 23.7]),
    ("SIMPLE_RADIAL", [59.0, 32.0, 24.0, 0.01]),
    ("RADIAL", [58.0, 32.5, 23.5, 0.0, 0.0]),
    ("OPENCV", [60.5, 61.5, 31.5, 24.5, 0.0, 0.0, 0.0, 0.0]),
]
WIDTH, HEIGHT = 64, 48


def _f(value) -> str:
    return repr(float(value))


def _colmap_K(model, params):
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = params[:3]
        return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    fx, fy, cx, cy = params[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


@pytest.fixture()
def colmap_model(tmp_path):
    """A synthetic COLMAP text model: 8 images on a 10-degree arc looking at a box of
    random points, five camera models, image ids not in name order."""
    rng = np.random.default_rng(3)
    target = np.array([5.0, -3.0, 2.0])
    points = target + rng.uniform(-40, 40, size=(150, 3))
    world_to_cams = _arc_cameras(8, 10.0, 400.0, target)
    sparse, images_dir = tmp_path / "project" / "sparse", tmp_path / "project" / "images"
    sparse.mkdir(parents=True)
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cid, (model, params) in enumerate(COLMAP_CAMERAS, start=1):
        cam_lines.append(f"{cid} {model} {WIDTH} {HEIGHT} " + " ".join(repr(p) for p in params))
    (sparse / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    image_lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    tracks = {pid: [] for pid in range(len(points))}
    truth = {}
    for i, world_to_cam in enumerate(world_to_cams):
        image_id, camera_id, name = 100 - i, 1 + i % len(COLMAP_CAMERAS), f"img{i + 1}.png"
        _write_png(images_dir / name, HEIGHT, WIDTH, seed=i)
        K = _colmap_K(*COLMAP_CAMERAS[camera_id - 1])
        cam_points = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        pixels = cam_points @ K.T
        pixels = pixels[:, :2] / pixels[:, 2:]
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < WIDTH) & (pixels[:, 1] >= 0) & (pixels[:, 1] < HEIGHT)
        qx, qy, qz, qw = Rotation.from_matrix(world_to_cam[:3, :3]).as_quat()
        t = world_to_cam[:3, 3]
        image_lines.append(f"{image_id} {_f(qw)} {_f(qx)} {_f(qy)} {_f(qz)} {_f(t[0])} {_f(t[1])} {_f(t[2])} {camera_id} {name}")
        entries = []
        for pid in np.flatnonzero(inside):
            entries.append(f"{_f(pixels[pid, 0])} {_f(pixels[pid, 1])} {pid + 1}")
            tracks[pid].append((image_id, len(entries) - 1))
        entries.append("1.5 2.5 -1")  # a keypoint without a 3-D point
        image_lines.append(" ".join(entries))
        truth[name] = {"world_to_cam": world_to_cam, "pixels": pixels, "inside": inside, "depth": cam_points[:, 2]}
    (sparse / "images.txt").write_text("\n".join(image_lines) + "\n")
    point_lines = ["# 3D point list with one line of data per point:"]
    for pid, xyz in enumerate(points):
        track = " ".join(f"{image_id} {idx}" for image_id, idx in tracks[pid])
        point_lines.append(f"{pid + 1} {_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])} 128 128 128 0.5 {track}".rstrip())
    (sparse / "points3D.txt").write_text("\n".join(point_lines) + "\n")
    return sparse, images_dir, points, truth


def test_colmap_cams_reproduce_projection(colmap_model, tmp_path):
    sparse, images_dir, points, truth = colmap_model
    summary = import_colmap(sparse, images_dir, tmp_path / "out", num_sources=3)
    layout = Layout(tmp_path / "out")
    assert summary["scene"] == "project" and summary["num_views"] == 8
    record = json.loads((layout.scene_dir("project") / "import.json").read_text())
    names = [v["name"] for v in record["views"]]
    assert names == [f"img{i + 1}.png" for i in range(8)]  # natural name order, not IMAGE_ID order
    for vid, name in enumerate(names):
        cam = read_cam(layout.cam("project", vid))
        projected = (points @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]) @ cam.K.T
        projected = projected[:, :2] / projected[:, 2:]
        # the project's pixel centres are at integers, COLMAP's at +0.5
        np.testing.assert_allclose(projected, truth[name]["pixels"] - 0.5, atol=1e-8)
        observed = truth[name]["depth"][truth[name]["inside"]]
        low, high = np.percentile(observed, POINT_PERCENTILES)
        assert cam.depth_min < low and high < cam.depth_max  # robust: outer 1 % may fall outside
        assert np.mean((observed >= cam.depth_min) & (observed <= cam.depth_max)) >= 0.95
        assert cam.depth_max - cam.depth_min < 2.0 * (observed.max() - observed.min())
        assert layout.image("project", vid).read_bytes() == (images_dir / name).read_bytes()
    assert summary["depth_range_method"] == "points" and summary["view_selection"] == "points"
    assert any("distortion" in note and "SIMPLE_RADIAL" in note for note in summary["notes"])
    assert not any("OPENCV" in note for note in summary["notes"])  # zero distortion: no note


def test_colmap_sources_are_arc_neighbours(colmap_model, tmp_path):
    sparse, images_dir, _, _ = colmap_model
    import_colmap(sparse, images_dir, tmp_path / "out", num_sources=3)
    pairs = read_pairs(Layout(tmp_path / "out").pair_file("project"))
    for ref in range(1, 7):  # inner views of the arc: one neighbour on each side
        assert sorted(src for src, _ in pairs[ref][:2]) == [ref - 1, ref + 1]
    assert [src for src, _ in pairs[0][:2]] == [1, 2]


def test_colmap_without_points_uses_poses_and_bbox(colmap_model, tmp_path):
    sparse, images_dir, points, truth = colmap_model
    (sparse / "points3D.txt").unlink()
    (sparse / "images.txt").write_text(
        "\n".join(
            line if i % 2 == 0 else ""
            for i, line in enumerate([row for row in (sparse / "images.txt").read_text().splitlines() if not row.startswith("#")])
        )
        + "\n"
    )
    with pytest.raises(DatasetFormatError, match="points3D.txt"):
        import_colmap(sparse, images_dir, tmp_path / "out")
    box = np.stack([points.min(axis=0), points.max(axis=0)])
    summary = import_colmap(sparse, images_dir, tmp_path / "out", bbox=box, scene="boxed", num_sources=2)
    assert summary["view_selection"] == "poses" and summary["depth_range_method"] == "bbox"
    for vid in range(8):
        cam = read_cam(Layout(tmp_path / "out").cam("boxed", vid))
        depth = truth[f"img{vid + 1}.png"]["depth"]
        assert cam.depth_min <= depth.min() and depth.max() <= cam.depth_max


def test_colmap_images_at_other_resolution_scale_K(colmap_model, tmp_path):
    sparse, images_dir, points, truth = colmap_model
    for i in range(8):
        _write_png(images_dir / f"img{i + 1}.png", 2 * HEIGHT, 2 * WIDTH, seed=i)
    summary = import_colmap(sparse, images_dir, tmp_path / "out")
    assert summary["image_size"] == [2 * HEIGHT, 2 * WIDTH]
    cam = read_cam(Layout(tmp_path / "out").cam("project", 0))
    projected = (points @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]) @ cam.K.T
    np.testing.assert_allclose(projected[:, :2] / projected[:, 2:], 2 * (truth["img1.png"]["pixels"] - 0.5), atol=1e-8)
    assert any("K scaled" in note for note in summary["notes"])


def test_colmap_reencodes_other_image_types(colmap_model, tmp_path):
    sparse, images_dir, _, _ = colmap_model
    text = (sparse / "images.txt").read_text().replace("img1.png", "img1.bmp")
    (sparse / "images.txt").write_text(text)
    source = cv2.imread(str(images_dir / "img1.png"))
    cv2.imwrite(str(images_dir / "img1.bmp"), source)
    import_colmap(sparse, images_dir, tmp_path / "out", shift_principal_point=False)
    layout = Layout(tmp_path / "out")
    assert layout.image("project", 0).name == "00000000.png"  # lossless re-encode
    np.testing.assert_array_equal(cv2.imread(str(layout.image("project", 0))), source)
    np.testing.assert_allclose(read_cam(layout.cam("project", 0)).K[:2, 2], COLMAP_CAMERAS[0][1][2:4])  # unshifted
    import_colmap(sparse, images_dir, tmp_path / "jpg", image_format=".jpg")
    assert Layout(tmp_path / "jpg").image("project", 1).suffix == ".jpg"
    with pytest.raises(ConfigError, match="image_format"):
        import_colmap(sparse, images_dir, tmp_path / "tif", image_format=".tif")
    assert _nothing_left(tmp_path / "tif")


def test_colmap_unknown_model_names_line(colmap_model):
    sparse, _, _, _ = colmap_model
    lines = (sparse / "cameras.txt").read_text().splitlines()
    lines[3] = "2 OPENCV_FISHEYE 64 48 60 60 32 24 0 0 0 0"
    (sparse / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError) as info:
        read_colmap_cameras(sparse / "cameras.txt")
    assert "cameras.txt, line 4" in str(info.value) and "OPENCV_FISHEYE" in str(info.value)


def test_colmap_wrong_param_count_names_line(colmap_model):
    sparse, _, _, _ = colmap_model
    lines = (sparse / "cameras.txt").read_text().splitlines()
    lines[2] = "1 PINHOLE 64 48 60 62 32"
    (sparse / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=r"cameras.txt, line 3: expected 4 PINHOLE parameters"):
        read_colmap_cameras(sparse / "cameras.txt")


def test_colmap_bad_points2d_line_names_line(colmap_model):
    sparse, _, _, _ = colmap_model
    lines = (sparse / "images.txt").read_text().splitlines()
    lines[3] += " 7.0"
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=r"images.txt, line 4: expected POINTS2D"):
        read_colmap_images(sparse / "images.txt")


def test_colmap_missing_image_and_binary_model(colmap_model, tmp_path):
    sparse, images_dir, _, _ = colmap_model
    (images_dir / "img5.png").unlink()
    with pytest.raises(MissingFileError, match="img5.png"):
        import_colmap(sparse, images_dir, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")
    (sparse / "cameras.txt").rename(sparse / "cameras.bin")
    with pytest.raises(MissingFileError, match="model_converter"):
        import_colmap(sparse, images_dir, tmp_path / "out")


def _replace_line(path: Path, index: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[index] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "camera_line, expected",
    [
        ("1 PINHOLE 0 48 60 62 32 24", "WIDTH and HEIGHT in 1 .. "),
        ("1 PINHOLE 64 -48 60 62 32 24", "WIDTH and HEIGHT in 1 .. "),
        ("1 PINHOLE 64 48.5 60 62 32 24", "WIDTH and HEIGHT"),
        ("1 PINHOLE 64 48 0 62 32 24", "positive focal lengths"),
        ("1 SIMPLE_RADIAL 64 48 -59 32 24 0.01", "positive focal lengths"),
        ("1 PINHOLE 64 48 60 nan 32 24", "finite numbers"),
        ("-1 PINHOLE 64 48 60 62 32 24", "CAMERA_ID"),
        ("99999999999999999999 PINHOLE 64 48 60 62 32 24", "CAMERA_ID"),
    ],
)
def test_colmap_bad_camera_fields_name_line(colmap_model, tmp_path, camera_line, expected):
    """WIDTH 0 used to pass the reader and end in a ZeroDivisionError in the import."""
    sparse, images_dir, _, _ = colmap_model
    _replace_line(sparse / "cameras.txt", 2, camera_line)
    with pytest.raises(DatasetFormatError, match=rf"cameras.txt, line 3: expected .*{re.escape(expected)}"):
        read_colmap_cameras(sparse / "cameras.txt")
    with pytest.raises(DatasetFormatError, match=r"cameras.txt, line 3"):
        import_colmap(sparse, images_dir, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")


@pytest.mark.parametrize(
    "name, problem",
    [("../secret.png", "without '..'"), ("images/../../secret.png", "without '..'"), ("/abs/secret.png", "not an absolute path")],
)
def test_colmap_image_names_stay_in_the_images_folder(colmap_model, tmp_path, name, problem):
    """A NAME with '..' or an absolute path used to be followed, and the file outside
    the images folder copied into the scene."""
    sparse, images_dir, _, _ = colmap_model
    _write_png(images_dir.parent / "secret.png", HEIGHT, WIDTH)
    lines = (sparse / "images.txt").read_text().splitlines()
    tokens = lines[2].split()
    _replace_line(sparse / "images.txt", 2, " ".join(tokens[:9] + [name]))
    with pytest.raises(DatasetFormatError, match=rf"images.txt, line 3: expected an image NAME .*{re.escape(problem)}"):
        import_colmap(sparse, images_dir, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")


def test_colmap_nested_image_names_are_read(colmap_model, tmp_path):
    sparse, images_dir, _, _ = colmap_model
    (images_dir / "cam0").mkdir()
    (images_dir / "img1.png").rename(images_dir / "cam0" / "img1.png")
    text = (sparse / "images.txt").read_text().replace(" img1.png", " cam0/img1.png")
    (sparse / "images.txt").write_text(text)
    summary = import_colmap(sparse, images_dir, tmp_path / "out", num_sources=2)
    assert summary["num_views"] == 8


@pytest.mark.parametrize(
    "line_index, text, expected",
    [
        (2, "100 1e300 1e300 1e300 1e300 0 0 400 1 img1.png", "finite norm"),
        (2, "100 0 0 0 0 0 0 400 1 img1.png", "a non-zero quaternion"),
        (4, "99 1 0 0 0 0 0 400 2 img1.png", "each image NAME once"),
        (3, "1.5 2.5 -2", "POINT3D_IDs"),
        (3, "1.5 nan 3", "POINTS2D coordinates"),
    ],
)
def test_colmap_bad_image_fields_name_line(colmap_model, line_index, text, expected):
    """A quaternion of 1e300 entries used to overflow to an identity rotation."""
    sparse, _, _, _ = colmap_model
    _replace_line(sparse / "images.txt", line_index, text)
    with pytest.raises(DatasetFormatError, match=rf"images.txt, line {line_index + 1}: expected .*{re.escape(expected)}"):
        read_colmap_images(sparse / "images.txt")


@pytest.mark.parametrize(
    "text, line, expected",
    [
        ("99999999999999999999999 0 0 0 1 2 3 0.5", 2, "POINT3D_ID"),
        ("1 0 0 0 300 2 3 0.5", 2, "R G B in 0 .. 255"),
        ("1 0 0 0 1 2 3 inf", 2, "ERROR"),
        ("1 0 0 0 1 2 3 0.5 100 -1", 2, "POINT2D_IDX"),
        ("2 0 0 0 1 2 3 0.5", 3, "each POINT3D_ID once, found point 2, also on line 2"),
    ],
)
def test_colmap_bad_point_fields_name_line(colmap_model, text, line, expected):
    """A 23-digit POINT3D_ID used to raise a bare OverflowError."""
    sparse, _, _, _ = colmap_model
    _replace_line(sparse / "points3D.txt", 1, text)
    with pytest.raises(DatasetFormatError, match=rf"points3D.txt, line {line}: expected .*{re.escape(expected)}"):
        read_colmap_points(sparse / "points3D.txt")


def test_colmap_non_utf8_names_line(colmap_model):
    """Fails while colmap.py reads with read_text() (a bare UnicodeDecodeError)."""
    sparse, _, _, _ = colmap_model
    for name, reader in (("cameras.txt", read_colmap_cameras), ("images.txt", read_colmap_images), ("points3D.txt", read_colmap_points)):
        data = (sparse / name).read_bytes().split(b"\n")
        data[2] += b" \xc3\x28"
        (sparse / name).write_bytes(b"\n".join(data))
        with pytest.raises(DatasetFormatError, match=rf"{name}, line 3: expected UTF-8 text"):
            reader(sparse / name)


def test_quaternion_matches_scipy():
    rotations = Rotation.random(5, random_state=1)
    for quat, matrix in zip(rotations.as_quat(), rotations.as_matrix()):
        qx, qy, qz, qw = quat
        np.testing.assert_allclose(quaternion_to_rotation(np.array([qw, qx, qy, qz])), matrix, atol=1e-12)


# --------------------------------------------------------------------- NeuS

NEUS_K = np.array([[70.0, 0.0, 31.5], [0.0, 72.0, 23.5], [0.0, 0.0, 1.0]])
NEUS_SCALE = np.array([[80.0, 0, 0, 10.0], [0, 80.0, 0, -5.0], [0, 0, 80.0, 300.0], [0, 0, 0, 1]])


@pytest.fixture()
def neus_case(tmp_path):
    """A NeuS case: 6 views around a bounding sphere of radius 80 at (10, -5, 300);
    world_mat_i = s_i · K [R | t] with scales of both signs."""
    case = tmp_path / "dtu_scan7"
    target = NEUS_SCALE[:3, 3]
    world_to_cams = _arc_cameras(6, 15.0, 500.0, target)
    content = {}
    for i, world_to_cam in enumerate(world_to_cams):
        world_mat = np.eye(4)
        world_mat[:3, :4] = (-1.7 if i % 2 else 2.0) * NEUS_K @ world_to_cam[:3]
        content[f"world_mat_{i}"] = world_mat
        content[f"scale_mat_{i}"] = NEUS_SCALE
        content[f"world_mat_inv_{i}"] = np.linalg.inv(world_mat)
        _write_png(case / "image" / f"{i:03d}.png", 48, 64, seed=i)
        _write_png(case / "mask" / f"{i:03d}.png", 48, 64, seed=i)
    np.savez(case / "cameras_sphere.npz", **content)
    return case, world_to_cams


def _sphere_points(count=400, seed=0):
    directions = np.random.default_rng(seed).normal(size=(count, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def test_neus_world_frame(neus_case, tmp_path):
    case, world_to_cams = neus_case
    summary = import_neus(case, tmp_path / "out", num_sources=2)
    assert summary["scene"] == "dtu_scan7" and summary["depth_range_method"] == "sphere"
    sphere = _sphere_points() @ NEUS_SCALE[:3, :3].T + NEUS_SCALE[:3, 3]
    for vid, world_to_cam in enumerate(world_to_cams):
        cam = read_cam(Layout(tmp_path / "out").cam("dtu_scan7", vid))
        np.testing.assert_allclose(cam.K, NEUS_K, atol=1e-9)
        np.testing.assert_allclose(cam.world_to_cam, world_to_cam, atol=1e-9)
        depth = sphere @ cam.world_to_cam[2, :3] + cam.world_to_cam[2, 3]
        assert cam.depth_min <= depth.min() and depth.max() <= cam.depth_max
        center_depth = world_to_cam[2, :3] @ NEUS_SCALE[:3, 3] + world_to_cam[2, 3]
        np.testing.assert_allclose([cam.depth_min, cam.depth_max], [center_depth - 80.0, center_depth + 80.0], rtol=1e-9)
    assert summary["num_masks"] == 6 and any("masks" in note for note in summary["notes"])
    pairs = read_pairs(Layout(tmp_path / "out").pair_file("dtu_scan7"))
    assert sorted(src for src, _ in pairs[2]) == [1, 3]


def test_neus_normalized_frame(neus_case, tmp_path):
    case, _ = neus_case
    import_neus(case, tmp_path / "out", frame="normalized", scene="unit")
    npz = np.load(case / "cameras_sphere.npz")
    unit = _sphere_points(seed=1)
    homogeneous = np.hstack([unit, np.ones((len(unit), 1))])
    for vid in range(6):
        cam = read_cam(Layout(tmp_path / "out").cam("unit", vid))
        expected = homogeneous @ (npz[f"world_mat_{vid}"] @ npz[f"scale_mat_{vid}"])[:3].T
        got = homogeneous @ (cam.K @ cam.world_to_cam[:3]).T
        np.testing.assert_allclose(got[:, :2] / got[:, 2:], expected[:, :2] / expected[:, 2:], atol=1e-9)
        depth = got[:, 2]
        assert cam.depth_min <= depth.min() and depth.max() <= cam.depth_max
        assert np.isclose(np.linalg.det(cam.world_to_cam[:3, :3]), 1.0)


def test_neus_user_bbox(neus_case, tmp_path):
    case, world_to_cams = neus_case
    box = NEUS_SCALE[:3, 3] + np.array([[-30.0] * 3, [30.0] * 3])
    summary = import_neus(case, tmp_path / "out", bbox=box)
    assert summary["depth_range_method"] == "bbox"
    cam = read_cam(Layout(tmp_path / "out").cam("dtu_scan7", 0))
    depth = _corners(box) @ world_to_cams[0][2, :3] + world_to_cams[0][2, 3]
    assert cam.depth_min <= depth.min() and depth.max() <= cam.depth_max


def test_neus_bad_inputs(neus_case, tmp_path):
    case, _ = neus_case
    content = dict(np.load(case / "cameras_sphere.npz"))
    (case / "image" / "005.png").unlink()
    with pytest.raises(DatasetFormatError, match=r"image: expected 6 images"):
        import_neus(case, tmp_path / "out")
    del content["scale_mat_3"]
    np.savez(case / "cameras_sphere.npz", **content)
    with pytest.raises(DatasetFormatError, match=r"cameras_sphere.npz: expected the key scale_mat_3"):
        import_neus(case, tmp_path / "out")
    (case / "cameras_sphere.npz").unlink()
    with pytest.raises(MissingFileError, match="cameras_sphere.npz"):
        import_neus(case, tmp_path / "out")
    with pytest.raises(ConfigError, match="frame"):
        import_neus(case, tmp_path / "out", frame="camera")
    assert _nothing_left(tmp_path / "out")


def test_neus_masks_are_imported_binary_and_recorded(neus_case, tmp_path):
    case, _ = neus_case
    grey = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))  # 0 .. 252 left to right
    assert cv2.imwrite(str(case / "mask" / "001.png"), grey)
    summary = import_neus(case, tmp_path / "out")
    layout = Layout(tmp_path / "out")
    for vid in range(6):
        imported = cv2.imread(str(layout.object_mask("dtu_scan7", vid)), cv2.IMREAD_UNCHANGED)
        assert imported.shape == (48, 64) and imported.dtype == np.uint8 and set(np.unique(imported)) <= {0, 255}
        assert str(layout.object_mask("dtu_scan7", vid)) in summary["files"]
    mask = read_object_mask(layout.object_mask("dtu_scan7", 1))
    np.testing.assert_array_equal(mask, grey > 127.5)  # IDR's threshold
    record = json.loads((layout.scene_dir("dtu_scan7") / "import.json").read_text())
    assert [Path(f["source"]).name for f in record["masks"]["files"]] == [f"{i:03d}.png" for i in range(6)]
    assert summary["scene_dir"] == str(layout.scene_dir("dtu_scan7")) and all(Path(f).is_file() for f in summary["files"])
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no staging folder left
    again = import_neus(case, tmp_path / "out", masks=False, overwrite=True)
    assert again["num_masks"] == 0 and not (layout.scene_dir("dtu_scan7") / "masks").exists()
    assert any("not imported" in note for note in again["notes"])


@pytest.mark.parametrize(
    "damage, expected",
    [
        ("small", r"mask/002.png: expected a 64x48 \(W x H\) mask, the size of its image, found 32x48"),
        ("garbage", r"mask/002.png: expected an image that OpenCV can decode"),
        ("empty", r"mask/002.png: expected an image that OpenCV can decode \(png, jpg, ...\), found an empty file"),
        ("missing", r"mask: expected 6 masks, one per image of image/ \(or no mask/ folder\), found 5"),
    ],
)
def test_neus_bad_masks_name_the_file_and_leave_nothing(neus_case, tmp_path, damage, expected):
    case, _ = neus_case
    path = case / "mask" / "002.png"
    if damage == "small":
        _write_png(path, 48, 32)
    elif damage == "garbage":
        path.write_bytes(b"\x89PNG not really" + bytes(64) + b"IEND")
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.unlink()
    with pytest.raises(DatasetFormatError, match=expected):
        import_neus(case, tmp_path / "out")
    assert _nothing_left(tmp_path / "out")
    import_neus(case, tmp_path / "out", masks=False)  # the cameras and images alone still import


#: The real DTU scan of data/real/ (IDR/NeuS case: image/, mask/, cameras_sphere.npz).
DTU_SCAN37 = Path(__file__).resolve().parents[1] / "data" / "real" / "dtu_scan37"


def _real_case_subset(tmp_path: Path, views: list[int]) -> Path:
    """A NeuS case of a few views of dtu_scan37: its files linked, cameras re-indexed."""
    case = tmp_path / "scan37"
    images, masks = sorted((DTU_SCAN37 / "image").iterdir()), sorted((DTU_SCAN37 / "mask").iterdir())
    content = {}
    with np.load(DTU_SCAN37 / "cameras_sphere.npz") as archive:
        for new, old in enumerate(views):
            content[f"world_mat_{new}"], content[f"scale_mat_{new}"] = archive[f"world_mat_{old}"], archive[f"scale_mat_{old}"]
            for folder, files in (("image", images), ("mask", masks)):
                (case / folder).mkdir(parents=True, exist_ok=True)
                (case / folder / f"{new:03d}{files[old].suffix}").symlink_to(files[old])
    np.savez(case / "cameras_sphere.npz", **content)
    return case


def test_real_dtu_scan37_keeps_its_masks_and_datasets_expose_them(tmp_path):
    views = [0, 1, 2]
    summary = import_neus(_real_case_subset(tmp_path, views), tmp_path / "out", num_sources=2)
    assert summary["num_masks"] == 3 and summary["image_size"] == [1200, 1600]
    layout = Layout(tmp_path / "out")
    source_masks = sorted((DTU_SCAN37 / "mask").iterdir())
    for new, old in enumerate(views):
        source = cv2.imread(str(source_masks[old]), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(read_object_mask(layout.object_mask("scan37", new)), source > 127.5)
    config = DatasetConfig(root=str(tmp_path / "out"), layout="test", num_views=3, max_size=(160, 128), load_masks=True)
    dataset = MVSDataset(config)
    sample = dataset[0]
    assert sample["images"].shape == (3, 3, 96, 160) and sample["masks"].shape == (3, 96, 160)
    assert sample["masks"].dtype == torch.bool and sample["has_mask"].tolist() == [True, True, True]
    share = sample["masks"].float().mean().item()
    assert 0.3 < share < 0.7  # scan37's object fills about half of each view
    assert "masks" not in MVSDataset(replace(config, load_masks=False))[0]
    layout.object_mask("scan37", 1).unlink()  # a view without a mask: all true, has_mask false
    sample = MVSDataset(config)[0]
    assert sample["has_mask"].tolist() == [True, False, True] and bool(sample["masks"][1].all())
    write_object_mask(layout.object_mask("scan37", 1), np.ones((600, 800), bool))
    with pytest.raises(DatasetFormatError, match=r"masks/00000001.png: expected a 1600x1200 \(W x H\) mask"):
        MVSDataset(config)[0]


def _neus_content(case: Path) -> dict:
    with np.load(case / "cameras_sphere.npz") as archive:
        return dict(archive)


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"world_mat_00": np.eye(4)}, None),  # not a world_mat_i key: ignored
        ({"names": np.array(["a", "b"])}, None),  # other keys are not loaded
        ({"world_mat_2": np.eye(4)[:, :3]}, "world_mat_2 to be a real (4, 4) or (3, 4) matrix"),
        ({"world_mat_2": np.eye(4) * 1j}, "world_mat_2 to be a real"),
        ({"scale_mat_1": np.full((4, 4), np.inf)}, "scale_mat_1 to hold finite numbers"),
        ({"world_mat_2": np.array([None, 1], dtype=object)}, "world_mat_2 to be a real"),
        ({"world_mat_9": np.eye(4), "scale_mat_9": np.eye(4)}, "world_mat_0 .. world_mat_6 without gaps, found no world_mat_6"),
    ],
)
def test_neus_npz_keys_shapes_and_values(neus_case, change, expected):
    """Fails while neus.py converts every key to float64 (a string array in an
    unrelated key rejected a good file)."""
    case, _ = neus_case
    content = {**_neus_content(case), **change}
    np.savez(case / "cameras_sphere.npz", **content)
    if expected is None:
        assert len(read_neus_cameras(case / "cameras_sphere.npz")[0]) == 6
        return
    with pytest.raises(DatasetFormatError, match=r"cameras_sphere.npz: expected " + re.escape(expected)):
        read_neus_cameras(case / "cameras_sphere.npz")


def test_neus_npz_that_is_not_an_archive_of_matrices(neus_case, tmp_path):
    """Pickles are never loaded; a .npy, bytes that are no archive, a truncated
    archive and a header claiming a huge array raise the project's error."""
    case, _ = neus_case
    path = case / "cameras_sphere.npz"
    good, content = path.read_bytes(), _neus_content(case)
    marker = tmp_path / "unpickled"
    path.write_bytes(pickle.dumps({"world_mat_0": _Unpickled(str(marker))}))
    with pytest.raises(DatasetFormatError, match=r"expected a numpy .npz archive"):
        read_neus_cameras(path)
    assert not marker.exists()
    np.save(tmp_path / "one.npy", np.eye(4))
    for data in ((tmp_path / "one.npy").read_bytes(), b"", b"PK\x03\x04garbage", good[: len(good) // 2]):
        path.write_bytes(data)
        with pytest.raises(DatasetFormatError, match=r"cameras_sphere.npz: expected a numpy .npz archive"):
            read_neus_cameras(path)
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (100000, 100000, 100), }"
    huge = b"\x93NUMPY\x01\x00" + struct.pack("<H", 118) + header.ljust(117) + b"\n"
    with zipfile.ZipFile(path, "w") as archive:
        for key, value in content.items():
            if key == "world_mat_0":
                archive.writestr("world_mat_0.npy", huge + bytes(128))
            else:
                buffer = io.BytesIO()
                np.save(buffer, value)
                archive.writestr(key + ".npy", buffer.getvalue())
    with pytest.raises(
        DatasetFormatError, match=r"world_mat_0 to be a real \(4, 4\) or \(3, 4\) matrix, found dtype float64, shape \(100000"
    ):
        read_neus_cameras(path)


class _Unpickled:
    """Touches ``marker`` when unpickled: a pickle that must never be loaded."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path(self.marker).touch, ())


@pytest.mark.parametrize("scale", [1.0, -0.01, 250.0])
def test_decompose_projection_recovers_K_R_t(scale):
    rng = np.random.default_rng(7)
    for rotation in Rotation.random(4, random_state=2).as_matrix():
        K = np.array(
            [[rng.uniform(50, 2000), rng.uniform(-1, 1), rng.uniform(0, 640)], [0, rng.uniform(50, 2000), rng.uniform(0, 480)], [0, 0, 1]]
        )
        translation = rng.normal(size=3)
        K_back, world_to_cam = decompose_projection(scale * K @ np.hstack([rotation, translation[:, None]]))
        np.testing.assert_allclose(K_back, K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(world_to_cam[:3, :3], rotation, atol=1e-9)
        np.testing.assert_allclose(world_to_cam[:3, 3], translation, atol=1e-9)


def test_decompose_singular_projection_is_an_error():
    with pytest.raises(DatasetFormatError, match="invertible"):
        decompose_projection(np.zeros((3, 4)), where="world_mat_0")


# --------------------------------------------------------------- depth ranges


def test_depth_range_helpers():
    world_to_cam = np.eye(4)
    world_to_cam[2, 3] = 10.0
    assert depth_range_from_bbox(world_to_cam, [-1, -1, -1, 1, 1, 1], margin=0.5) == (8.0, 12.0)
    low, high = depth_range_from_bbox(world_to_cam, [-1, -1, -20, 1, 1, 1], margin=0.0)  # box around the camera
    assert 0 < low < 1e-1 and high == 11.0
    with pytest.raises(DatasetFormatError, match="in front of the camera"):
        depth_range_from_bbox(world_to_cam, [-1, -1, -30, 1, 1, -20], where="view 3")
    with pytest.raises(ConfigError, match="min < max"):
        depth_range_from_bbox(world_to_cam, [1, 1, 1, -1, -1, -1])
    points = np.array([[0, 0, z] for z in np.linspace(-5, 5, 101)] + [[0, 0, -50.0]])
    low, high = depth_range_from_points(world_to_cam, points, percentiles=(0, 100), margin=0.0)
    assert (low, high) == (5.0, 15.0)
    assert depth_range_from_points(world_to_cam, np.array([[0, 0, -20.0]])) is None
    assert depth_range_from_ellipsoid(world_to_cam, np.diag([1.0, 1.0, 3.0]), np.zeros(3)) == (7.0, 13.0)
