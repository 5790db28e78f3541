"""The file formats of umvs/io: write -> read identity for each, files crafted by hand
for the variants the writers don't produce (big-endian PFM/PLY, ASCII PLY, faces),
the layouts' paths and discovery, and bad input raising the project's errors naming
the file, the line where one applies, and what was expected."""

from __future__ import annotations

import os
import re
import stat
import struct
import zlib

import numpy as np
import pytest

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_dir, atomic_write_text
from umvs.io.cams import Camera, read_cam, write_cam
from umvs.io.dtu_eval import (
    DTUEvalLayout,
    ObsMask,
    above_plane,
    read_obs_mask,
    read_plane,
    read_stl,
    result_ply_name,
    write_obs_mask,
    write_plane,
    write_stl,
)
from umvs.io.images import read_image, read_mask, write_image, write_mask
from umvs.io.layouts import DTUTrainLayout, check_name, natural_key, scan_number
from umvs.io.layouts import TestLayout as Layout  # aliased: pytest would try to collect Test*
from umvs.io.pairs import read_pairs, write_pairs
from umvs.io.pfm import read_pfm, write_pfm
from umvs.io.ply import read_ply, write_ply

RNG = np.random.default_rng(0)


def _camera(depth_fields: int) -> Camera:
    rotation, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3], world_to_cam[:3, 3] = rotation, RNG.normal(size=3) * 100
    K = np.array([[361.54125, 0.0, 82.900625], [0.0, 360.3975, 66.383875], [0.0, 0.0, 1.0]])
    depth_num = 192 if depth_fields >= 3 else None
    depth_max = 935.1 if depth_fields == 4 else None
    return Camera(world_to_cam, K, 425.0 + 1e-9, 2.5 + 1 / 3, depth_num, depth_max)


# ---------------------------------------------------------------------- cam files


@pytest.mark.parametrize("depth_fields", [2, 3, 4])
def test_cam_write_read_identity(tmp_path, depth_fields):
    camera = _camera(depth_fields)
    path = write_cam(tmp_path / "00000000_cam.txt", camera)
    depth_line = [line for line in path.read_text().splitlines() if line.strip()][-1]
    assert len(depth_line.split()) == depth_fields
    back = read_cam(path)
    np.testing.assert_array_equal(back.world_to_cam, camera.world_to_cam)
    np.testing.assert_array_equal(back.K, camera.K)
    assert (back.depth_min, back.depth_interval, back.depth_num, back.depth_max_given) == (
        camera.depth_min,
        camera.depth_interval,
        camera.depth_num,
        camera.depth_max_given,
    )
    assert back.depth_max == camera.depth_max


def test_cam_reads_mvsnet_file_and_scales(tmp_path):
    text = (
        "extrinsic\n0.970263 0.00747983 0.241939 -191.02\n-0.0147429 0.999493 0.0282234 3.28832\n"
        "-0.241605 -0.030951 0.969881 22.5401\n0.0 0.0 0.0 1.0\n\nintrinsic\n361.54125 0.0 82.900625\n"
        "0.0 360.3975 66.383875\n0.0 0.0 1.0\n\n425.0 2.5\n"
    )
    camera = read_cam(atomic_write_text(tmp_path / "00000000_cam.txt", text))
    assert camera.depth_max == 425.0 + 2.5 * 191  # 192 planes when the file gives no count
    assert camera.scaled(4.0).K[0, 0] == 4 * 361.54125 and camera.scaled(4.0).K[2, 2] == 1.0
    np.testing.assert_allclose(camera.center, np.linalg.inv(camera.world_to_cam)[:3, 3])


def test_cam_truncated_names_file_and_line(tmp_path):
    lines = write_cam(tmp_path / "00000003_cam.txt", _camera(4)).read_text().splitlines()
    (tmp_path / "00000003_cam.txt").write_text("\n".join(lines[:6]) + "\n")  # ends after the extrinsic
    with pytest.raises(DatasetFormatError) as info:
        read_cam(tmp_path / "00000003_cam.txt")
    assert "00000003_cam.txt" in str(info.value) and "line 7" in str(info.value) and "intrinsic" in str(info.value)
    (tmp_path / "00000003_cam.txt").write_text("\n".join(lines[:3] + ["0.5 0.5 0.5"]) + "\n")  # a short row
    with pytest.raises(DatasetFormatError, match=r"00000003_cam.txt, line 4: expected 4 numbers: row 3"):
        read_cam(tmp_path / "00000003_cam.txt")


def test_cam_non_numeric_and_bad_depth_num(tmp_path):
    lines = write_cam(tmp_path / "c_cam.txt", _camera(4)).read_text().splitlines()
    bad = list(lines)
    bad[2] = "0 1 x 0"
    (tmp_path / "c_cam.txt").write_text("\n".join(bad))
    with pytest.raises(DatasetFormatError, match=r"c_cam.txt, line 3: expected row 2 of the 4x4 extrinsic \(numbers\), found '0 1 x 0'"):
        read_cam(tmp_path / "c_cam.txt")
    bad = list(lines)
    depth_index = max(i for i, line in enumerate(lines) if line.strip())
    bad[depth_index] = "425 2.5 192.5"
    (tmp_path / "c_cam.txt").write_text("\n".join(bad))
    with pytest.raises(DatasetFormatError, match=rf"line {depth_index + 1}: expected depth_num to be a positive integer"):
        read_cam(tmp_path / "c_cam.txt")
    with pytest.raises(MissingFileError, match="nothing_cam.txt"):
        read_cam(tmp_path / "nothing_cam.txt")


def _cam_lines(tmp_path) -> list[str]:
    return write_cam(tmp_path / "c_cam.txt", _camera(4)).read_text().splitlines()


def test_cam_non_utf8_names_file_and_line(tmp_path):
    """Fails while cams.py reads with read_text() (a bare UnicodeDecodeError)."""
    lines = [line.encode() for line in _cam_lines(tmp_path)]
    lines[2] = b"0.5 \xff\xfe 0.5 1"
    (tmp_path / "c_cam.txt").write_bytes(b"\n".join(lines))
    with pytest.raises(DatasetFormatError, match=r"c_cam.txt, line 3: expected UTF-8 text"):
        read_cam(tmp_path / "c_cam.txt")


@pytest.mark.parametrize(
    "depth_line, expected",
    [
        ("nan 2.5 192 902.5", "finite numbers"),
        ("425 inf", "finite numbers"),
        ("425 2.5 192 nan", "finite numbers"),
        ("425 2.5 nan", "finite numbers"),
        ("0 2.5 192", "depth_min > 0"),
        ("-425 2.5", "depth_min > 0"),
        ("425 0", "depth_interval > 0"),
        ("425 -2.5 192", "depth_interval > 0"),
        ("425 2.5 192 400", "depth_max > depth_min"),
        ("425 2.5 1", "depth_num to be a positive integer"),
        ("1e307 1e307 192", "finite depth_max"),
    ],
)
def test_cam_rejects_bad_depth_range_naming_line(tmp_path, depth_line, expected):
    """A NaN depth_min used to be read and crash much later inside a Ray worker."""
    lines = _cam_lines(tmp_path)
    depth_index = max(i for i, line in enumerate(lines) if line.strip())
    lines[depth_index] = depth_line
    (tmp_path / "c_cam.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=rf"c_cam.txt, line {depth_index + 1}: expected .*{expected}"):
        read_cam(tmp_path / "c_cam.txt")


@pytest.mark.parametrize(
    "line_index, row, expected",
    [
        (1, "nan 0 0 1", "finite numbers"),
        (4, "0 0 0 2", "last row 0 0 0 1"),
        (1, "2 0 0 1", "a rotation"),
        (7, "0 0 82.9", "positive focal length fx"),
        (8, "0.0 -360.3975 66.383875", "positive focal length fy"),
        (9, "0 0 2", "last row 0 0 1"),
        (9, "0 0 inf", "finite numbers"),
    ],
)
def test_cam_rejects_bad_matrices_naming_line(tmp_path, line_index, row, expected):
    lines = _cam_lines(tmp_path)
    assert lines[0] == "extrinsic" and lines[6] == "intrinsic"
    lines[line_index] = row
    (tmp_path / "c_cam.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=rf"c_cam.txt, line {line_index + 1}: expected .*{expected}"):
        read_cam(tmp_path / "c_cam.txt")


# ---------------------------------------------------------------------- pair.txt


def test_pairs_write_read_identity_mvsnet_scores(tmp_path):
    pairs = {0: [(10, 2346.41), (1, 2036.53), (9, 1243.89)], 1: [(0, 2036.53)], 2: [], 10: [(0, 0.0)]}
    assert read_pairs(write_pairs(tmp_path / "pair.txt", pairs)) == pairs


def test_pairs_write_read_identity_any_score(tmp_path):
    """Scores as view_selection computes them (any float) must come back exactly.
    Fails while umvs/io/pairs.py writes them with ``{score:.6g}``."""
    scores = RNG.uniform(0, 5000, size=6)
    pairs = {
        0: [(1, float(scores[0])), (2, float(scores[1]))],
        1: [(0, float(scores[2])), (2, float(scores[3]))],
        2: [(0, float(scores[4])), (1, float(scores[5]))],
    }
    assert read_pairs(write_pairs(tmp_path / "pair.txt", pairs)) == pairs


def test_pairs_count_mismatch_names_line(tmp_path):
    path = tmp_path / "pair.txt"
    path.write_text("3\n0\n2 1 0.5 2 0.4\n1\n1 0 0.5\n")
    with pytest.raises(DatasetFormatError) as info:
        read_pairs(path)
    assert "pair.txt, line 1" in str(info.value) and "6 lines" in str(info.value) and "found 4 lines" in str(info.value)
    path.write_text("2\n0\n2 1 0.5\n1\n1 0 0.5\n")
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 3: expected 2 \(id, score\) pairs"):
        read_pairs(path)
    path.write_text("2\n0\n1 1 high\n1\n1 0 0.5\n")
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 3: expected integer ids and numeric scores"):
        read_pairs(path)
    path.write_text("2\n0\n1 1 0.5\n0\n1 1 0.5\n")
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 4: expected each reference view once"):
        read_pairs(path)
    with pytest.raises(MissingFileError):
        read_pairs(tmp_path / "none.txt")


@pytest.mark.parametrize(
    "sources, expected",
    [
        ("2 0 0.5 2 0.4", "source views of view 0 other than itself, found 0 as its own source"),
        ("2 1 0.5 1 0.4", "each source view of view 0 once, found source 1 again"),
        ("1 -1 0.5", "non-negative view ids, found -1"),
        ("1 1 nan", "finite scores"),
        ("1 1 -inf", "finite scores"),
    ],
)
def test_pairs_reject_self_duplicate_and_bad_sources(tmp_path, sources, expected):
    """A view listed as its own source made fusion 'confirm' every pixel with itself."""
    path = tmp_path / "pair.txt"
    path.write_text(f"3\n0\n{sources}\n1\n1 0 0.5\n2\n1 0 0.5\n")
    with pytest.raises(DatasetFormatError, match=rf"pair.txt, line 3: expected {re.escape(expected)}"):
        read_pairs(path)


def test_pairs_ids_out_of_range_when_the_count_is_known(tmp_path):
    path = write_pairs(tmp_path / "pair.txt", {0: [(1, 0.9), (7, 0.5)], 1: [(0, 0.9)]})
    assert read_pairs(path)[0][1] == (7, 0.5)  # without a count of views, any id >= 0
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 3: expected view ids in 0 .. 2 \(3 views\), found 7"):
        read_pairs(path, num_views=3)
    path = write_pairs(tmp_path / "pair.txt", {0: [(1, 0.9)], 5: [(0, 0.9)]})
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 4: expected view ids in 0 .. 2"):
        read_pairs(path, num_views=3)


def test_pairs_non_utf8_names_line(tmp_path):
    """Fails while pairs.py reads with read_text() (a bare UnicodeDecodeError)."""
    (tmp_path / "pair.txt").write_bytes(b"2\n0\n1 1 0.5\n1\n1 0 \xe9\n")
    with pytest.raises(DatasetFormatError, match=r"pair.txt, line 5: expected UTF-8 text"):
        read_pairs(tmp_path / "pair.txt")


# --------------------------------------------------------------------------- PFM


@pytest.mark.parametrize("shape", [(5, 7), (5, 7, 3)])
def test_pfm_write_read_identity(tmp_path, shape):
    array = RNG.normal(size=shape).astype(np.float32) * 300
    array.flat[3] = np.inf  # MVSNet depth maps may hold inf where there is no depth
    back = read_pfm(write_pfm(tmp_path / "d.pfm", array))
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, array)


@pytest.mark.parametrize("order, scale", [(">f4", b"1.0"), ("<f4", b"-1.0"), (">f4", b"2.5")])
@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_read_crafted_byte_orders(tmp_path, order, scale, channels):
    """Files written here by hand (rows bottom to top), both byte orders."""
    height, width = 3, 4
    top_first = np.arange(height * width * channels, dtype=np.float32).reshape((height, width, channels)[: 2 if channels == 1 else 3])
    header = (b"Pf" if channels == 1 else b"PF") + b"\n" + f"{width} {height}".encode() + b"\n" + scale + b"\n"
    (tmp_path / "d.pfm").write_bytes(header + top_first[::-1].astype(order).tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "d.pfm"), top_first)


def test_pfm_wrong_header_and_size(tmp_path):
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"P5\n4 3\n-1\n" + bytes(48))
    with pytest.raises(DatasetFormatError, match=r"bad.pfm, line 1: expected 'Pf' or 'PF'"):
        read_pfm(path)
    path.write_bytes(b"Pf\nfour 3\n-1\n" + bytes(48))
    with pytest.raises(DatasetFormatError, match=r"bad.pfm, line 2: expected 'W H'"):
        read_pfm(path)
    path.write_bytes(b"Pf\n4 3\n-1\n" + bytes(44))
    with pytest.raises(DatasetFormatError, match=r"bad.pfm: expected 48 bytes of float data for 4x3x1, found 44 bytes"):
        read_pfm(path)
    path.write_bytes(b"PF\n4 3\n-1\n" + bytes(48))  # 3 channels need 144 bytes
    with pytest.raises(DatasetFormatError, match="144 bytes"):
        read_pfm(path)
    path.write_bytes(b"Pf\n4 3")
    with pytest.raises(DatasetFormatError, match=r"line 2: expected a 3-line PFM header"):
        read_pfm(path)
    with pytest.raises(MissingFileError, match="none.pfm"):
        read_pfm(tmp_path / "none.pfm")


@pytest.mark.parametrize("scale", [b"nan", b"inf", b"-inf", b"0", b"-0.0", b"minus one"])
def test_pfm_bad_scale_names_line_3(tmp_path, scale):
    """A NaN scale used to be read as big-endian data."""
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"Pf\n4 3\n" + scale + b"\n" + bytes(48))
    with pytest.raises(DatasetFormatError, match=r"bad.pfm, line 3: expected a"):
        read_pfm(path)


@pytest.mark.parametrize(
    "size", [b"0 3", b"4 -3", b"1048577 1", b"1000000000 1000000000", b"9" * 3000 + b" " + b"9" * 3000, b"4 3 1", b"4"]
)
def test_pfm_absurd_sizes_name_line_2(tmp_path, size):
    """Huge sizes are refused from the header (a 3000-digit W H used to raise a bare
    ValueError while the message was formatted)."""
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"Pf\n" + size + b"\n-1\n" + bytes(48))
    with pytest.raises(DatasetFormatError, match=r"bad.pfm, line 2: expected"):
        read_pfm(path)


def test_pfm_truncated_and_headerless_data(tmp_path):
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"Pf\n1000 1000\n-1\n" + bytes(100))
    with pytest.raises(DatasetFormatError, match=r"expected 4000000 bytes of float data for 1000x1000x1, found 100 bytes"):
        read_pfm(path)
    path.write_bytes(b"Pf" + b" " * 10_000)
    with pytest.raises(DatasetFormatError, match=r"bad.pfm, line 1: expected a 3-line PFM header .*no line end in the first 256 bytes"):
        read_pfm(path)
    with pytest.raises(MissingFileError):
        read_pfm(tmp_path)  # a folder


# ------------------------------------------------------------------ images, masks


def test_png_write_read_exact(tmp_path):
    image = RNG.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    back = read_image(write_image(tmp_path / "i.png", image))
    assert back.dtype == np.float32 and back.shape == (48, 64, 3)
    np.testing.assert_array_equal(np.rint(back * 255).astype(np.uint8), image)
    as_float = image.astype(np.float32) / 255.0
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "f.png", as_float)), as_float)


def test_jpeg_write_read_approximate(tmp_path):
    v, u = np.mgrid[0:48, 0:64]
    image = np.stack([u / 63.0, v / 47.0, 0.5 + 0.4 * np.sin(u / 9.0)], axis=-1).astype(np.float32)
    back = read_image(write_image(tmp_path / "i.jpg", image))
    assert back.shape == image.shape
    assert np.abs(back - image).mean() < 0.02
    assert np.abs(back[..., 0] - image[..., 0]).mean() < np.abs(back[..., 0] - image[..., 1]).mean()  # channel order kept


def test_mask_write_read_identity(tmp_path):
    mask = RNG.random((48, 64)) > 0.5
    back = read_mask(write_mask(tmp_path / "depth_visual_0000.png", mask))
    assert back.dtype == bool
    np.testing.assert_array_equal(back, mask)


def test_missing_and_undecodable_image(tmp_path):
    with pytest.raises(MissingFileError) as info:
        read_image(tmp_path / "scan1" / "images" / "00000004.jpg")
    assert "00000004.jpg" in str(info.value) and isinstance(info.value, FileNotFoundError)
    (tmp_path / "broken.png").write_bytes(b"not an image")
    with pytest.raises(DatasetFormatError, match="broken.png"):
        read_image(tmp_path / "broken.png")


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` pixels, with almost no data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(bytes(64))) + chunk(b"IEND", b"")


def test_empty_and_oversized_images_name_the_file(tmp_path):
    """An image claiming 200000x200000 pixels used to raise a bare cv2.error."""
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(DatasetFormatError, match=r"empty.png: expected an image that OpenCV can decode .*, found an empty file"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "huge.png").write_bytes(_png_claiming(200_000, 200_000))
    with pytest.raises(DatasetFormatError, match=r"huge.png: expected an image that OpenCV can decode"):
        read_image(tmp_path / "huge.png")
    (tmp_path / "short.png").write_bytes(_png_claiming(64, 48))  # too little pixel data
    with pytest.raises(DatasetFormatError, match=r"short.png: expected an image"):
        read_mask(tmp_path / "short.png")
    (tmp_path / "folder.png").mkdir()
    with pytest.raises(MissingFileError, match="folder.png"):
        read_image(tmp_path / "folder.png")


# --------------------------------------------------------------------------- PLY


def test_ply_binary_with_and_without_colours(tmp_path):
    xyz = RNG.normal(size=(50, 3)).astype(np.float32) * 100
    rgb = RNG.integers(0, 256, size=(50, 3), dtype=np.uint8)
    back_xyz, back_rgb = read_ply(write_ply(tmp_path / "mvsnet001_l3.ply", xyz, rgb))
    np.testing.assert_array_equal(back_xyz, xyz)
    np.testing.assert_array_equal(back_rgb, rgb)
    header = (tmp_path / "mvsnet001_l3.ply").read_bytes().split(b"end_header")[0].decode()
    assert "binary_little_endian" in header and "property uchar red" in header and "property float x" in header
    back_xyz, back_rgb = read_ply(write_ply(tmp_path / "plain.ply", xyz))
    np.testing.assert_array_equal(back_xyz, xyz)
    assert back_rgb is None


def test_ply_ascii_with_faces(tmp_path):
    text = (
        "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty float nx\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 1 2 0.5 255 0 0\n3.5 4 5 0.5 0 255 0\n-6 7 8.25 0.5 0 0 255\n3 0 1 2\n"
    )
    (tmp_path / "a.ply").write_text(text)
    xyz, rgb = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(xyz, [[0, 1, 2], [3.5, 4, 5], [-6, 7, 8.25]])
    np.testing.assert_array_equal(rgb, [[255, 0, 0], [0, 255, 0], [0, 0, 255]])


def test_ply_big_endian_and_face_element_after_vertices(tmp_path):
    xyz = RNG.normal(size=(4, 3))
    vertices = np.empty(4, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("quality", ">f4")])
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    vertices["quality"] = 1.0
    faces = np.array([3, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 2], dtype=np.uint8).tobytes()
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
        "property double z\nproperty float quality\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "be.ply").write_bytes(header.encode() + vertices.tobytes() + faces)
    back, rgb = read_ply(tmp_path / "be.ply")
    np.testing.assert_array_equal(back, xyz.astype(np.float32))
    assert rgb is None


def test_ply_bad_header(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"PLY?\nformat ascii 1.0\nend_header\n")
    with pytest.raises(DatasetFormatError, match=r"bad.ply, line 1: expected a PLY header"):
        read_ply(path)
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float64x x\nend_header\n0\n")
    with pytest.raises(DatasetFormatError, match=r"bad.ply, line 4: expected a known PLY property type"):
        read_ply(path)
    path.write_bytes(b"ply\nformat binary_middle_endian 1.0\nend_header\n")
    with pytest.raises(DatasetFormatError, match=r"bad.ply, line 2"):
        read_ply(path)
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n" + bytes(12)
    )
    with pytest.raises(DatasetFormatError, match="120 bytes of vertex data"):
        read_ply(path)
    with pytest.raises(MissingFileError):
        read_ply(tmp_path / "none.ply")


def test_ply_non_numeric_element_count(tmp_path):
    """Fails while umvs/io/ply.py calls int() on the count unguarded (a bare ValueError)."""
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex many\nproperty float x\nend_header\n")
    with pytest.raises(DatasetFormatError, match=r"bad.ply, line 3"):
        read_ply(path)


_PLY_XYZ = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize(
    "header, body, expected",
    [
        (b"ply\nformat ascii 1.0\nelement vertex \xc2\xb2\nproperty float x\n", b"", r"line 3: expected 'element NAME COUNT'"),
        (b"ply\nformat ascii 1.0\nelement vertex 99999999999999999999\n", b"", r"line 3: expected 'element NAME COUNT'"),
        (_PLY_XYZ + b"property float x\n", b"0 0 0 0\n1 1 1 1\n", r"line 7: expected each property of element 'vertex' once"),
        (_PLY_XYZ, b"0 0 0\n1 nan 1\n", r"expected finite vertex coordinates"),
        (_PLY_XYZ, b"0 0 0\n1 1e39 1\n", r"expected finite vertex coordinates"),
        (_PLY_XYZ + b"property uchar red\nproperty uchar green\nproperty uchar blue\n", b"0 0 0 0 0 0\n1 1 1 300 0 0\n", r"0 .. 255"),
    ],
    ids=["unicode-digit-count", "huge-count", "repeated-property", "nan-point", "float32-overflow", "colour-300"],
)
def test_ply_hostile_headers_and_values(tmp_path, header, body, expected):
    """A repeated property used to be read (the last one winning; a bare ValueError
    in binary files), a NaN point or a colour of 300 silently (300 as 44)."""
    path = tmp_path / "bad.ply"
    path.write_bytes(header + b"end_header\n" + body)
    with pytest.raises(DatasetFormatError, match=r"bad.ply.*" + expected):
        read_ply(path)


# ------------------------------------------------------------ DTU evaluation inputs


def test_obs_mask_and_plane_write_read_identity(tmp_path):
    layout = DTUEvalLayout(tmp_path)
    mask = RNG.random((6, 5, 4)) > 0.5
    obs = ObsMask(mask, np.array([[-10.0, -20.0, 400.0], [20.0, 5.0, 430.0]]), 5.0)
    back = read_obs_mask(write_obs_mask(layout.obs_mask(24), obs))
    assert layout.obs_mask(24).name == "ObsMask24_10.mat"
    np.testing.assert_array_equal(back.mask, mask)
    np.testing.assert_array_equal(back.bounds, obs.bounds)
    assert back.resolution == 5.0
    voxel = np.argwhere(mask)[0]
    assert back.contains(np.array([obs.bounds[0] + 5.0 * voxel, [1e6, 0, 0]])).tolist() == [True, False]
    plane = np.array([0.1, -0.2, 0.97, -300.0])
    np.testing.assert_array_equal(read_plane(write_plane(layout.plane(24), plane)), plane)
    assert above_plane(np.array([[0, 0, 400.0], [0, 0, 200.0]]), plane).tolist() == [True, False]


def test_stl_write_read_identity(tmp_path):
    layout = DTUEvalLayout(tmp_path)
    points = RNG.normal(size=(30, 3)).astype(np.float32) * 50
    np.testing.assert_array_equal(read_stl(write_stl(layout.stl(1), points)), points)
    assert layout.stl(1).as_posix().endswith("Points/stl/stl001_total.ply")
    assert result_ply_name(1) == "mvsnet001_l3.ply"


def test_mat_missing_key_and_bad_file(tmp_path):
    write_plane(tmp_path / "Plane1.mat", np.ones(4))
    with pytest.raises(DatasetFormatError) as info:
        read_obs_mask(tmp_path / "Plane1.mat")
    assert "Plane1.mat" in str(info.value) and "'ObsMask'" in str(info.value) and "keys P" in str(info.value)
    (tmp_path / "junk.mat").write_bytes(b"definitely not matlab")
    with pytest.raises(DatasetFormatError, match="junk.mat: expected a MATLAB .mat file"):
        read_plane(tmp_path / "junk.mat")
    with pytest.raises(MissingFileError, match="Plane9.mat"):
        read_plane(tmp_path / "Plane9.mat")


# ------------------------------------------------------------------------ layouts


def test_dtu_train_layout_paths_and_scans(tmp_path):
    layout = DTUTrainLayout(tmp_path)
    assert layout.pair_file() == tmp_path / "Cameras" / "pair.txt"
    assert layout.cam(3) == tmp_path / "Cameras" / "train" / "00000003_cam.txt"
    assert layout.image("scan2", 0, 6).name == "rect_001_6_r5000.png"
    assert layout.depth("scan2", 48) == tmp_path / "Depths" / "scan2_train" / "depth_map_0048.pfm"
    assert layout.mask("scan2", 48).name == "depth_visual_0048.png"
    assert layout.depth_raw("scan2", 1) == tmp_path / "Depths_raw" / "scan2" / "depth_map_0001.pfm"
    assert layout.mask_raw("scan2", 1) == tmp_path / "Depths_raw" / "scan2" / "depth_visual_0001.png"
    with pytest.raises(MissingFileError, match="Rectified"):
        layout.scans()
    for scan in ("scan10", "scan2", "scan1"):
        (tmp_path / "Rectified" / f"{scan}_train").mkdir(parents=True)
    (tmp_path / "Rectified" / "notes").mkdir()
    assert layout.scans() == ["scan1", "scan2", "scan10"]
    write_image(layout.image("scan2", 0, 3), np.zeros((4, 4, 3)))
    write_image(layout.image("scan2", 0, 0), np.zeros((4, 4, 3)))
    assert layout.lights("scan2", 0) == [0, 3]


def test_test_layout_paths_and_discovery(tmp_path):
    layout = Layout(tmp_path)
    for scene in ("scan10", "scan9", "scan1"):
        for vid in (10, 2, 0):
            write_cam(layout.cam(scene, vid), _camera(4))
    (tmp_path / ".scan3.tmp").mkdir()  # a half-written folder of atomic_dir: skipped
    (tmp_path / "README.txt").write_text("not a scene")
    (layout.cam("scan1", 0).parent / "notes_cam.txt").write_text("")
    assert layout.scenes() == ["scan1", "scan9", "scan10"]
    assert layout.views("scan1") == [0, 2, 10]
    assert layout.pair_file("scan1") == tmp_path / "scan1" / "pair.txt"
    assert layout.image("scan1", 2) == tmp_path / "scan1" / "images" / "00000002.jpg"  # default when none on disk
    write_image(layout.image("scan1", 2, ".png"), np.zeros((4, 4, 3)))
    assert layout.image("scan1", 2).name == "00000002.png"
    assert layout.gt_depth("scan1", 2).name == "00000002.pfm" and layout.gt_mask("scan1", 2).name == "00000002_mask.png"
    assert sorted(["scan10", "scan2", "scan1"], key=natural_key) == ["scan1", "scan2", "scan10"]
    assert scan_number("scan24") == 24
    with pytest.raises(DatasetFormatError):
        scan_number("temple")


def test_scene_folder_without_cams(tmp_path):
    layout = Layout(tmp_path)
    write_cam(layout.cam("scan1", 0), _camera(2))
    write_image(tmp_path / "scan4" / "images" / "00000000.jpg", np.zeros((4, 4, 3)))
    with pytest.raises(DatasetFormatError) as info:
        layout.scenes()
    assert "scan4" in str(info.value) and "cams/" in str(info.value)
    with pytest.raises(DatasetFormatError, match=r"scan4: expected a cams/ folder"):
        layout.views("scan4")
    with pytest.raises(MissingFileError):
        Layout(tmp_path / "nowhere").scenes()
    with pytest.raises(DatasetFormatError, match="at least one scene"):
        Layout(tmp_path / "scan4" / "images").scenes()


@pytest.mark.parametrize(
    "name, nested, problem",
    [
        ("", False, "non-empty"),
        ("..", False, "without '..'"),
        ("../scan1", False, "without '..'"),
        ("scan1/../../etc", True, "without '..'"),
        ("/etc/passwd", True, "not an absolute path"),
        ("C:secret", True, "not an absolute path"),
        ("scan1/images", False, "without '/'"),
        ("a\\b.png", True, "without backslashes"),
        ("img\x00.png", True, "without NUL bytes"),
        ("cam0//x.png", True, "empty or '.' path components"),
        ("./x.png", True, "empty or '.' path components"),
        (".", False, "empty or '.' path components"),
    ],
)
def test_check_name_refuses_names_that_leave_their_folder(name, nested, problem):
    with pytest.raises(DatasetFormatError, match=r"images.txt, line 7: expected an image name .*" + re.escape(problem)):
        check_name(name, "an image name", "images.txt", line=7, nested=nested)


def test_check_name_passes_plain_and_nested_names():
    assert check_name("scan1", "a scan name") == "scan1"
    assert check_name("cam0/rect_001.png", "an image name", nested=True) == "cam0/rect_001.png"
    assert check_name("..hidden.png", "an image name") == "..hidden.png"


def test_layouts_refuse_scan_names_that_leave_the_root(tmp_path):
    """A scan name such as '../x' (from a CLI flag or a dataset file) used to be joined
    to the root as it was."""
    for path_of in (
        lambda scan: Layout(tmp_path).cam(scan, 0),
        lambda scan: Layout(tmp_path).pair_file(scan),
        lambda scan: Layout(tmp_path).image(scan, 0),
        lambda scan: DTUTrainLayout(tmp_path).depth(scan, 0),
        lambda scan: DTUTrainLayout(tmp_path).mask_raw(scan, 0),
    ):
        for scan in ("../outside", "/abs", "a/b", ""):
            with pytest.raises(DatasetFormatError, match="a scan name"):
                path_of(scan)


# ------------------------------------------------------------------------- atomic


def test_atomic_dir_leaves_nothing_on_error(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "scene") as tmp:
            (tmp / "half.txt").write_text("x")
            raise RuntimeError("import failed")
    assert list(tmp_path.iterdir()) == []
    with atomic_dir(tmp_path / "scene") as tmp:
        (tmp / "whole.txt").write_text("y")
    assert (tmp_path / "scene" / "whole.txt").read_text() == "y"


def test_written_files_are_readable_by_others(tmp_path):
    """Files and folders written through atomic.py get the usual umask-derived modes
    (0644 / 0755 under umask 022), as plain open()/mkdir would give them, so that a
    data set written by one user (or Ray worker) can be read by another. Fails while
    atomic.py leaves mkstemp's 0600 and mkdtemp's 0700 in place."""
    umask = os.umask(0)
    os.umask(umask)
    path = atomic_write_text(tmp_path / "pair.txt", "0\n")
    with atomic_dir(tmp_path / "scene") as tmp:
        (tmp / "x.txt").write_text("x")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "scene").stat().st_mode) == 0o777 & ~umask


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_a_truncated_image_is_refused_not_decoded_with_a_grey_bottom(tmp_path, suffix):
    from umvs.io.images import header_size, read_image, write_image

    path = write_image(tmp_path / f"view{suffix}", np.random.default_rng(0).uniform(0, 1, (32, 48, 3)))
    path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    for reader in (read_image, header_size):
        with pytest.raises(DatasetFormatError, match="a whole"):
            reader(path)
