"""Hostile input to the dataset readers, property-based: for arbitrary bytes and for
mutations of a valid file (bytes flipped, inserted, deleted; a number replaced by nan,
inf, a huge or a negative one; the file truncated) every reader either returns a value
that passes its format's checks or raises the project's error naming the file, never
another exception; a valid file reads back as written.

The example counts per reader are :data:`EXAMPLES` (derandomized: CI runs the same
examples every time)."""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from umvs.errors import UMVSError
from umvs.io.cams import Camera, read_cam, write_cam
from umvs.io.importers import read_colmap_cameras, read_colmap_images, read_colmap_points, read_middlebury_par, read_neus_cameras
from umvs.io.importers.colmap import CAMERA_MODELS, quaternion_to_rotation
from umvs.io.layouts import check_name
from umvs.io.pairs import read_pairs, write_pairs
from umvs.io.pfm import read_pfm, write_pfm
from umvs.io.ply import read_ply, write_ply

#: Examples per reader and kind of input: arbitrary bytes, mutations of a valid file,
#: and valid files read back.
EXAMPLES = {
    "pfm": {"bytes": 30, "mutations": 60, "round_trip": 20},
    "cam": {"bytes": 30, "mutations": 70, "round_trip": 20},
    "pair": {"bytes": 30, "mutations": 60, "round_trip": 20},
    "ply": {"bytes": 30, "mutations": 60, "round_trip": 20},
    "neus": {"bytes": 30, "mutations": 50, "round_trip": 15},
    "colmap_cameras": {"bytes": 30, "mutations": 55, "round_trip": 20},
    "colmap_images": {"bytes": 30, "mutations": 50, "round_trip": 15},
    "colmap_points": {"bytes": 30, "mutations": 55, "round_trip": 20},
    "middlebury": {"bytes": 30, "mutations": 55, "round_trip": 20},
}

#: What a mutation may put in place of a number in the file.
HOSTILE_NUMBERS = [b"nan", b"-nan", b"inf", b"-inf", b"1e309", b"1e300", b"-1", b"0", b"-0", b"1.5", b"2", b"99999999999999999999"]
HOSTILE_NUMBERS += [b"9" * 5000, b"", b"x", b"\xff", b"\xc2\xb2", b"1_0", b"0x10"]
_NUMBER = re.compile(rb"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


def _settings(reader: str, kind: str):
    return settings(
        max_examples=EXAMPLES[reader][kind],
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example],
    )


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# ------------------------------------------------------------------ strategies


finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False)
names = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,11}\.png", fullmatch=True).filter(lambda n: ".." not in n)


@st.composite
def rotations(draw) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4)))
    q = q if np.linalg.norm(q) > 1e-3 else np.array([1.0, 0, 0, 0])
    return quaternion_to_rotation(q / np.linalg.norm(q))


@st.composite
def cameras(draw) -> Camera:
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = draw(rotations())
    world_to_cam[:3, 3] = draw(st.lists(finite, min_size=3, max_size=3))
    K = np.array([[draw(positive), 0.0, draw(finite)], [0.0, draw(positive), draw(finite)], [0.0, 0.0, 1.0]])
    depth_min, interval = draw(positive), draw(st.floats(1e-3, 100))
    fields = draw(st.sampled_from([2, 3, 4]))
    depth_num = draw(st.integers(2, 512)) if fields >= 3 else None
    depth_max = depth_min + interval * (depth_num - 1) + draw(st.floats(0, 10)) if depth_num is not None and fields == 4 else None
    return Camera(world_to_cam, K, depth_min, interval, depth_num, depth_max)


@st.composite
def view_pairs(draw) -> dict:
    count = draw(st.integers(0, 6))
    refs = draw(st.lists(st.integers(0, 20), min_size=count, max_size=count, unique=True))
    pairs = {}
    for ref in refs:
        sources = draw(st.lists(st.integers(0, 20).filter(lambda v, r=ref: v != r), max_size=5, unique=True))
        pairs[ref] = [(src, draw(st.floats(-1e6, 1e6, allow_nan=False))) for src in sources]
    return pairs


depth_maps = st.tuples(st.integers(1, 6), st.integers(1, 6), st.sampled_from([1, 3])).flatmap(
    lambda shape: st.lists(st.floats(width=32), min_size=shape[0] * shape[1] * shape[2], max_size=shape[0] * shape[1] * shape[2]).map(
        lambda values: np.array(values, dtype=np.float32).reshape(shape if shape[2] == 3 else shape[:2])
    )
)


@st.composite
def point_clouds(draw) -> tuple[np.ndarray, np.ndarray | None]:
    count = draw(st.integers(0, 8))
    xyz = np.array(draw(st.lists(st.floats(-1e6, 1e6, width=32), min_size=3 * count, max_size=3 * count)), dtype=np.float32)
    rgb = None
    if draw(st.booleans()):
        rgb = np.array(draw(st.lists(st.integers(0, 255), min_size=3 * count, max_size=3 * count)), dtype=np.uint8).reshape(-1, 3)
    return xyz.reshape(-1, 3), rgb


@st.composite
def neus_archives(draw) -> tuple[list[np.ndarray], np.ndarray]:
    count = draw(st.integers(1, 3))
    world_mats = [np.array(draw(st.lists(finite, min_size=16, max_size=16))).reshape(4, 4) for _ in range(count)]
    scale = np.diag([draw(positive)] * 3 + [1.0])
    scale[:3, 3] = draw(st.lists(finite, min_size=3, max_size=3))
    return world_mats, scale


@st.composite
def colmap_cameras(draw) -> list[tuple]:
    rows = []
    for camera_id in draw(st.lists(st.integers(1, 2**32 - 1), min_size=1, max_size=4, unique=True)):
        model = draw(st.sampled_from(sorted(CAMERA_MODELS)))
        params = [draw(positive) if name in ("f", "fx", "fy") else draw(finite) for name in CAMERA_MODELS[model]]
        rows.append((camera_id, model, draw(st.integers(1, 8192)), draw(st.integers(1, 8192)), params))
    return rows


@st.composite
def colmap_images(draw) -> list[tuple]:
    rows = []
    image_names = draw(st.lists(names, min_size=1, max_size=4, unique=True))
    for image_id, name in zip(
        draw(st.lists(st.integers(1, 2**32 - 1), min_size=len(image_names), max_size=len(image_names), unique=True)), image_names
    ):
        q = draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3))
        t = draw(st.lists(finite, min_size=3, max_size=3))
        points = draw(st.lists(st.tuples(finite, finite, st.integers(-1, 10**6)), max_size=5))
        rows.append((image_id, q, t, draw(st.integers(1, 9)), name, points))
    return rows


@st.composite
def colmap_points(draw) -> list[tuple]:
    rows = []
    for point_id in draw(st.lists(st.integers(0, 2**40), max_size=5, unique=True)):
        xyz = draw(st.lists(finite, min_size=3, max_size=3))
        rgb = draw(st.lists(st.integers(0, 255), min_size=3, max_size=3))
        track = draw(st.lists(st.tuples(st.integers(1, 2**32 - 1), st.integers(0, 10**6)), max_size=4))
        rows.append((point_id, xyz, rgb, draw(finite), track))
    return rows


@st.composite
def par_files(draw) -> list[tuple]:
    views = []
    for name in draw(st.lists(names, min_size=1, max_size=4, unique=True)):
        K = np.array([[draw(positive), 0.0, draw(finite)], [0.0, draw(positive), draw(finite)], [0.0, 0.0, 1.0]])
        views.append((name, K, draw(rotations()), np.array(draw(st.lists(finite, min_size=3, max_size=3)))))
    return views


# ------------------------------------------------------------ valid file bytes


def _f(value) -> str:
    return repr(float(value))


def _colmap_cameras_text(rows) -> str:
    lines = ["# Camera list with one line of data per camera:"]
    lines += [f"{cid} {model} {w} {h} " + " ".join(_f(p) for p in params) for cid, model, w, h, params in rows]
    return "\n".join(lines) + "\n"


def _colmap_images_text(rows) -> str:
    lines = ["# Image list with two lines of data per image:"]
    for image_id, q, t, camera_id, name, points in rows:
        lines.append(f"{image_id} " + " ".join(_f(x) for x in [*q, *t]) + f" {camera_id} {name}")
        lines.append(" ".join(f"{_f(x)} {_f(y)} {pid}" for x, y, pid in points))
    return "\n".join(lines) + "\n"


def _colmap_points_text(rows) -> str:
    lines = ["# 3D point list with one line of data per point:"]
    for point_id, xyz, rgb, error, track in rows:
        fields = [str(point_id), *(_f(x) for x in xyz), *(str(c) for c in rgb), _f(error), *(f"{i} {j}" for i, j in track)]
        lines.append(" ".join(fields))
    return "\n".join(lines) + "\n"


def _par_text(views) -> str:
    lines = [str(len(views))]
    for name, K, rotation, translation in views:
        lines.append(name + " " + " ".join(_f(x) for x in np.concatenate([K.ravel(), rotation.ravel(), translation])))
    return "\n".join(lines) + "\n"


def _npz_bytes(world_mats, scale) -> bytes:
    buffer = io.BytesIO()
    content = {f"world_mat_{i}": m for i, m in enumerate(world_mats)}
    content.update({f"scale_mat_{i}": scale for i in range(len(world_mats))})
    np.savez(buffer, **content)
    return buffer.getvalue()


# ------------------------------------------------------------------- mutations


mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 2**16), st.integers(0, 7)),
    st.tuples(st.just("insert"), st.integers(0, 2**16), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 2**16), st.integers(1, 16)),
    st.tuples(st.just("truncate"), st.integers(0, 2**16), st.just(0)),
    st.tuples(st.just("number"), st.integers(0, 2**16), st.sampled_from(HOSTILE_NUMBERS)),
    st.tuples(st.just("line"), st.integers(0, 2**16), st.sampled_from(["drop", "repeat", "swap"])),
)


def _mutate(data: bytes, ops) -> bytes:
    for op, where, arg in ops:
        if not data:
            data = b"" if op != "insert" else bytes(arg)
            continue
        i = where % len(data)
        if op == "flip":
            data = data[:i] + bytes([data[i] ^ (1 << arg)]) + data[i + 1 :]
        elif op == "insert":
            data = data[:i] + arg + data[i:]
        elif op == "delete":
            data = data[:i] + data[i + arg :]
        elif op == "truncate":
            data = data[:i]
        elif op == "number":
            numbers = list(_NUMBER.finditer(data))
            if numbers:
                m = numbers[where % len(numbers)]
                data = data[: m.start()] + arg + data[m.end() :]
        else:
            lines = data.split(b"\n")
            j = where % len(lines)
            if arg == "drop":
                del lines[j]
            elif arg == "repeat":
                lines.insert(j, lines[j])
            else:
                k = (j + 1) % len(lines)
                lines[j], lines[k] = lines[k], lines[j]
            data = b"\n".join(lines)
    return data


def token_soup(words: list[str]) -> st.SearchStrategy[bytes]:
    """Lines of the format's own words and hostile numbers: bytes that get past the
    first checks more often than uniform ones."""
    token = st.one_of(
        st.sampled_from(words), st.sampled_from(HOSTILE_NUMBERS).map(lambda b: b.decode("latin-1")), st.integers(-3, 300).map(str)
    )
    line = st.lists(token, max_size=12).map(" ".join)
    return st.lists(line, max_size=12).map(lambda lines: "\n".join(lines).encode("utf-8", "surrogateescape"))


def hostile_bytes(words: list[str]) -> st.SearchStrategy[bytes]:
    return st.one_of(st.binary(max_size=600), token_soup(words))


# ----------------------------------------------------------- the property


def _read(reader, path: Path, data: bytes, check) -> None:
    """``reader(path)`` on ``data`` gives a value passing ``check`` or the project's
    error naming the file and a line of it."""
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning here is a silently wrong value
        try:
            value = reader(path)
        except UMVSError as err:
            assert str(path) in str(err)
            line = getattr(err, "line", None)
            lines = max(data.count(b"\n"), len(data.decode("utf-8", "replace").splitlines()))
            assert line is None or 1 <= line <= lines + 2
            return
    check(value)


def _check_pfm(array) -> None:
    assert array.dtype == np.float32 and (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3))


def _check_cam(cam: Camera) -> None:
    assert np.all(np.isfinite(cam.world_to_cam)) and np.all(np.isfinite(cam.K))
    assert cam.K[0, 0] > 0 and cam.K[1, 1] > 0
    assert 0 < cam.depth_min < cam.depth_max < np.inf and cam.depth_interval > 0


def _check_pairs(pairs) -> None:
    for ref, sources in pairs.items():
        ids = [src for src, _ in sources]
        assert ref >= 0 and ref not in ids and len(set(ids)) == len(ids) and min(ids, default=0) >= 0
        assert all(np.isfinite(score) for _, score in sources)


def _check_ply(cloud) -> None:
    xyz, rgb = cloud
    assert xyz.dtype == np.float32 and xyz.shape[1:] == (3,) and np.all(np.isfinite(xyz))
    assert rgb is None or (rgb.dtype == np.uint8 and rgb.shape == xyz.shape)


def _check_neus(value) -> None:
    world_mats, scale = value
    assert world_mats and all(m.shape == (4, 4) and np.all(np.isfinite(m)) for m in world_mats)
    assert scale.shape == (4, 4) and np.all(np.isfinite(scale)) and np.linalg.det(scale[:3, :3]) != 0


def _check_colmap_cameras(value) -> None:
    for camera in value.values():
        assert camera.width > 0 and camera.height > 0 and np.all(np.isfinite(camera.params))
        K = camera.intrinsics()
        assert K[0, 0] > 0 and K[1, 1] > 0


def _check_colmap_images(value) -> None:
    for image in value.values():
        assert check_name(image.name, "a name", nested=True) == image.name
        rotation = image.world_to_cam[:3, :3]
        assert np.all(np.isfinite(image.world_to_cam)) and np.allclose(rotation @ rotation.T, np.eye(3))
        assert np.all(image.point3d_ids >= 0)


def _check_colmap_points(value) -> None:
    assert np.all(np.isfinite(value.xyz)) and len(set(value.ids.tolist())) == len(value.ids) == len(value.tracks)


def _check_par(views) -> None:
    for view in views:
        assert check_name(view.name, "a name", nested=True) == view.name
        assert np.all(np.isfinite(view.K)) and view.K[0, 0] > 0 and view.K[1, 1] > 0 and np.all(np.isfinite(view.world_to_cam))


CAM_WORDS = ["extrinsic", "intrinsic", "0", "1", "0.0", "1.0", "425.0", "2.5", "192", ""]
PAIR_WORDS = ["0", "1", "2", "3", "10", "0.5", "2346.41", ""]
PLY_WORDS = ["ply", "format", "ascii", "binary_little_endian", "1.0", "element", "vertex", "face", "property", "float", "uchar"]
PLY_WORDS += ["list", "int", "x", "y", "z", "red", "green", "blue", "end_header", "comment"]
COLMAP_WORDS = ["#", "1", "2", "PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "RADIAL", "64", "48", "60.0", "32", "-1", "img.png", "../x.png"]
PAR_WORDS = ["1", "2", "img.png", "../img.png", "/abs.png", "100", "0", "1", "32", "5"]


def _written(folder: Path, name: str, write) -> bytes:
    """The bytes the project's writer ``write(path)`` puts in ``folder/name``."""
    path = folder / ("valid_" + name)
    write(path)
    return path.read_bytes()


def _same_pfm(array, back) -> None:
    assert back.shape == array.shape and np.array_equal(back, array, equal_nan=True)


def _same_cam(camera, back) -> None:
    assert np.array_equal(back.world_to_cam, camera.world_to_cam) and np.array_equal(back.K, camera.K)
    fields = ("depth_min", "depth_interval", "depth_num", "depth_max_given")
    assert [getattr(back, f) for f in fields] == [getattr(camera, f) for f in fields]


def _same_ply(cloud, back) -> None:
    assert np.array_equal(back[0], cloud[0]) and (back[1] is None if cloud[1] is None else np.array_equal(back[1], cloud[1]))


def _same_neus(archive, back) -> None:
    world_mats, scale = archive
    assert len(back[0]) == len(world_mats) and all(np.array_equal(a, b) for a, b in zip(back[0], world_mats))
    assert np.array_equal(back[1], scale)


def _same_colmap_cameras(rows, back) -> None:
    assert sorted(back) == sorted(row[0] for row in rows)
    for cid, model, width, height, params in rows:
        camera = back[cid]
        assert (camera.model, camera.width, camera.height) == (model, width, height) and camera.params.tolist() == params


def _same_colmap_images(rows, back) -> None:
    assert sorted(back) == sorted(row[0] for row in rows)
    for image_id, q, t, camera_id, name, points in rows:
        image = back[image_id]
        assert (image.camera_id, image.name) == (camera_id, name) and image.world_to_cam[:3, 3].tolist() == t
        np.testing.assert_allclose(image.world_to_cam[:3, :3], quaternion_to_rotation(np.array(q) / np.linalg.norm(q)), atol=1e-12)
        assert image.point3d_ids.tolist() == [pid for _, _, pid in points if pid >= 0]


def _same_colmap_points(rows, back) -> None:
    assert back.ids.tolist() == [row[0] for row in rows] and back.xyz.tolist() == [row[1] for row in rows]
    assert [track.tolist() for track in back.tracks] == [[i for i, _ in row[4]] for row in rows]


def _same_par(views, back) -> None:
    assert [v.name for v in back] == [name for name, *_ in views]
    for view, (_, K, rotation, translation) in zip(back, views):
        assert np.array_equal(view.K, K) and np.array_equal(view.world_to_cam[:3, :3], rotation)
        assert np.array_equal(view.world_to_cam[:3, 3], translation)


class Spec(NamedTuple):
    """One reader under test: its file name, the check of what it returns, the words
    of its format, valid values, their bytes, and the round-trip comparison."""

    file: str
    read: Callable
    check: Callable
    words: list[str]
    valid: st.SearchStrategy
    to_bytes: Callable[[Path, Any], bytes]
    same: Callable[[Any, Any], None]


READERS = {
    "pfm": Spec(
        "d.pfm",
        read_pfm,
        _check_pfm,
        ["Pf", "PF", "4", "3", "-1", "1.0"],
        depth_maps,
        lambda folder, a: _written(folder, "d.pfm", lambda path: write_pfm(path, a)),
        _same_pfm,
    ),
    "cam": Spec(
        "00000000_cam.txt",
        read_cam,
        _check_cam,
        CAM_WORDS,
        cameras(),
        lambda folder, c: _written(folder, "c_cam.txt", lambda path: write_cam(path, c)),
        _same_cam,
    ),
    "pair": Spec(
        "pair.txt",
        read_pairs,
        _check_pairs,
        PAIR_WORDS,
        view_pairs(),
        lambda folder, p: _written(folder, "pair.txt", lambda path: write_pairs(path, p)),
        lambda p, back: _assert_equal(back, p),
    ),
    "ply": Spec(
        "c.ply",
        read_ply,
        _check_ply,
        PLY_WORDS,
        point_clouds(),
        lambda folder, c: _written(folder, "c.ply", lambda path: write_ply(path, *c)),
        _same_ply,
    ),
    "neus": Spec(
        "cameras_sphere.npz",
        read_neus_cameras,
        _check_neus,
        ["PK", "world_mat_0", "scale_mat_0"],
        neus_archives(),
        lambda folder, a: _npz_bytes(*a),
        _same_neus,
    ),
    "colmap_cameras": Spec(
        "cameras.txt",
        read_colmap_cameras,
        _check_colmap_cameras,
        COLMAP_WORDS,
        colmap_cameras(),
        lambda folder, rows: _colmap_cameras_text(rows).encode(),
        _same_colmap_cameras,
    ),
    "colmap_images": Spec(
        "images.txt",
        read_colmap_images,
        _check_colmap_images,
        COLMAP_WORDS,
        colmap_images(),
        lambda folder, rows: _colmap_images_text(rows).encode(),
        _same_colmap_images,
    ),
    "colmap_points": Spec(
        "points3D.txt",
        read_colmap_points,
        _check_colmap_points,
        COLMAP_WORDS,
        colmap_points(),
        lambda folder, rows: _colmap_points_text(rows).encode(),
        _same_colmap_points,
    ),
    "middlebury": Spec(
        "toy_par.txt",
        read_middlebury_par,
        _check_par,
        PAR_WORDS,
        par_files(),
        lambda folder, views: _par_text(views).encode(),
        _same_par,
    ),
}
assert sorted(READERS) == sorted(EXAMPLES)


def _assert_equal(actual, expected) -> None:
    assert actual == expected


# ----------------------------------------------------------------------- tests


@pytest.mark.parametrize("reader", sorted(READERS))
def test_arbitrary_bytes_give_a_value_or_the_projects_error(folder, reader):
    spec = READERS[reader]

    @_settings(reader, "bytes")
    @given(data=hostile_bytes(spec.words))
    def run(data):
        _read(spec.read, folder / spec.file, data, spec.check)

    run()


@pytest.mark.parametrize("reader", sorted(READERS))
def test_mutated_valid_files_give_a_value_or_the_projects_error(folder, reader):
    spec = READERS[reader]

    @_settings(reader, "mutations")
    @given(value=spec.valid, ops=st.lists(mutation, min_size=1, max_size=4))
    def run(value, ops):
        _read(spec.read, folder / spec.file, _mutate(spec.to_bytes(folder, value), ops), spec.check)

    run()


@pytest.mark.parametrize("reader", sorted(READERS))
def test_valid_files_read_back_as_written(folder, reader):
    spec = READERS[reader]

    @_settings(reader, "round_trip")
    @given(value=spec.valid)
    def run(value):
        path = folder / spec.file
        path.write_bytes(spec.to_bytes(folder, value))
        back = spec.read(path)
        spec.check(back)
        spec.same(value, back)

    run()
