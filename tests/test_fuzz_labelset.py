"""Property-based fuzz tests of the label-set readers (umvs.io.labelset): whatever bytes
``_manifest.json`` or a scene's Parquet file holds, reading gives a value or an error
of the project's family (:class:`umvs.errors.UMVSError`), and a byte changed in a
committed scene file is always found by verification. No torch model, no Ray.

Examples are derandomized (the same every run); their counts are the constants below.
"""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from test_labelset import IDENTITY, make_labels

from umvs.errors import DatasetFormatError, UMVSError
from umvs.io import labelset
from umvs.io.labelset import LabelSet

MANIFEST_BYTES_EXAMPLES = 150
MANIFEST_MUTATION_EXAMPLES = 200
MANIFEST_VALUE_EXAMPLES = 100
SCENE_BYTES_EXAMPLES = 150
SCENE_MUTATION_EXAMPLES = 200
SCENE_TABLE_EXAMPLES = 100
FLIP_EXAMPLES = 100

SCENES = ("scan1", "scan2")


def fuzz_settings(examples: int) -> Callable:
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None)


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    """A whole label set of two scenes, never changed."""
    root = tmp_path_factory.mktemp("valid") / "labels"
    manifest = labelset.open_label_set(root, IDENTITY, config={"T": 4})
    for scene in SCENES:
        manifest = labelset.commit_scene(root, manifest, make_labels(scene), compute_s=1.5, u_hist=[1, 2, 3], depth_scale=0.25)
    return root


@pytest.fixture(scope="module")
def scratch(valid, tmp_path_factory) -> Path:
    """A copy of ``valid`` that each example rewrites (see :func:`put`)."""
    root = tmp_path_factory.mktemp("scratch") / "labels"
    shutil.copytree(valid, root)
    return root


def put(valid: Path, scratch: Path, **files: bytes) -> None:
    """Give ``scratch`` the files of ``valid``, except ``files`` (``manifest``, or a
    scene's name) with the bytes given."""
    for name in ("manifest", *SCENES):
        path = Path(labelset.MANIFEST_FILE) if name == "manifest" else labelset.scene_file("", name)
        (scratch / path).write_bytes(files[name] if name in files else (valid / path).read_bytes())


def value_or_project_error(call: Callable[[], Any]) -> Any:
    """``call()``'s value, or None where it raised a UMVSError; anything else fails."""
    try:
        value = call()
    except UMVSError as exc:
        event(f"{getattr(call, '__name__', 'call')}: {type(exc).__name__}")
        return None
    event(f"{getattr(call, '__name__', 'call')}: a value")
    return value


def read_everything(root: Path) -> None:
    """Every read a label set's users make, each allowed to raise only UMVSError."""
    manifest = value_or_project_error(functools.partial(labelset.read_manifest, root))
    if manifest is None:
        return
    value_or_project_error(lambda: labelset.open_label_set(root, IDENTITY))
    labelset.set_checksum(manifest)
    assert labelset.committed_scenes(root, manifest) <= set(manifest["scenes"])
    reader = LabelSet(root)
    for scene in reader.scenes:
        reader.ref_views(scene), reader.shape(scene), reader.has(scene, 0)
    value_or_project_error(reader.verify_files)
    value_or_project_error(reader.checksum)  # decodes every scene


# --------------------------------------------------------------------------- byte mutations


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with a few bytes flipped, a cut, a span replaced or deleted."""
    data = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["flip", "truncate", "replace", "delete", "insert"]))
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        if kind == "flip":
            data[at] ^= draw(st.integers(1, 255))
        elif kind == "truncate":
            del data[at:]
        elif kind == "replace":
            junk = draw(st.binary(min_size=1, max_size=16))
            data[at : at + len(junk)] = junk
        elif kind == "delete":
            del data[at : at + draw(st.integers(1, 16))]
        else:
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
    return bytes(data)


@fuzz_settings(MANIFEST_BYTES_EXAMPLES)
@given(data=st.one_of(st.binary(max_size=512), st.text(max_size=256).map(str.encode), st.sampled_from([b"[" * 100_000, b"1" * 5000])))
def test_any_bytes_as_manifest_read_or_raise_a_project_error(valid, scratch, data):
    put(valid, scratch, manifest=data)
    read_everything(scratch)


@fuzz_settings(MANIFEST_MUTATION_EXAMPLES)
@given(data=st.data())
def test_mutated_manifest_bytes_read_or_raise_a_project_error(valid, scratch, data):
    put(valid, scratch, manifest=data.draw(mutated((valid / labelset.MANIFEST_FILE).read_bytes())))
    read_everything(scratch)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)


def key_paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key / index path into a JSON value."""
    paths = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, inner in value.items():
            paths += key_paths(inner, (*prefix, key))
    elif isinstance(value, list):
        for index, inner in enumerate(value):
            paths += key_paths(inner, (*prefix, index))
    return paths


@fuzz_settings(MANIFEST_VALUE_EXAMPLES)
@given(data=st.data())
def test_manifest_with_keys_deleted_or_of_wrong_types_reads_or_raises_a_project_error(valid, scratch, data):
    manifest = json.loads((valid / labelset.MANIFEST_FILE).read_text())
    changes = st.lists(st.tuples(st.sampled_from(key_paths(manifest)), st.booleans(), JSON_VALUES), min_size=1, max_size=3)
    for path, delete, value in data.draw(changes):
        parent = manifest
        try:
            for key in path[:-1]:
                parent = parent[key]
            if delete:
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
        except (KeyError, IndexError, TypeError):  # an earlier change removed the path
            continue
    put(valid, scratch, manifest=json.dumps(manifest).encode())
    read_everything(scratch)


# --------------------------------------------------------------------------- scene files


def scene_path(root: Path) -> Path:
    return labelset.scene_file(root, "scan1")


def read_scene_file(root: Path) -> None:
    labels = value_or_project_error(functools.partial(labelset.read_scene, root, "scan1"))
    if labels is not None:
        labels.check()
        labelset.content_checksum(labels)
    labelset.check_committed(root, labelset.read_manifest(root))


#: Parquet's magic bytes, at both ends of a file.
MAGIC = b"PAR1"


@fuzz_settings(SCENE_BYTES_EXAMPLES)
@given(data=st.one_of(st.binary(max_size=512), st.binary(max_size=512).map(lambda b: MAGIC + b + MAGIC)))
def test_any_bytes_as_scene_file_read_or_raise_a_project_error(valid, scratch, data):
    put(valid, scratch, scan1=data)
    read_scene_file(scratch)


@fuzz_settings(SCENE_MUTATION_EXAMPLES)
@given(data=st.data())
def test_mutated_scene_file_bytes_read_or_raise_a_project_error(valid, scratch, data):
    put(valid, scratch, scan1=data.draw(mutated(scene_path(valid).read_bytes())))
    read_scene_file(scratch)


def other_column(column: pa.ChunkedArray, draw) -> pa.Array:
    """A column of the same length but another type, nulls, or another shape."""
    n = len(column)
    kind = draw(st.sampled_from(["string", "float64", "int8", "nulls", "some nulls", "list", "tensor", "dictionary"]))
    if kind == "string":
        return pa.array(["x"] * n)
    if kind == "float64":
        return pa.array(np.linspace(-1e30, 1e30, n))
    if kind == "int8":
        return pa.array(np.arange(n, dtype=np.int8))
    if kind == "nulls":
        return pa.nulls(n, column.type)
    if kind == "some nulls":
        values = column.combine_chunks()
        return pa.concat_arrays([values[:-1], pa.nulls(1, values.type)]) if n else values
    if kind == "list":
        return pa.array([[1, 2]] * n, pa.list_(pa.int32()))
    if kind == "tensor":
        dtype = draw(st.sampled_from([np.float32, np.float64, np.uint8, np.int32]))
        shape = draw(st.sampled_from([(2, 3), (1, 1), (6,), (2, 2, 2), (1, 6, 8)]))
        return pa.FixedShapeTensorArray.from_numpy_ndarray(np.zeros((max(n, 1), *shape), dtype))[:n]
    return pa.array([str(i) for i in range(n)]).dictionary_encode()


@fuzz_settings(SCENE_TABLE_EXAMPLES)
@given(data=st.data())
def test_scene_table_with_columns_dropped_retyped_or_rows_changed_reads_or_raises_a_project_error(valid, scratch, data):
    changed = pq.read_table(scene_path(valid))
    for _ in range(data.draw(st.integers(1, 3))):
        kind = data.draw(st.sampled_from(["drop", "retype", "rows", "duplicate", "scene"]))
        names = changed.column_names
        if kind == "drop" and names:
            changed = changed.drop_columns([data.draw(st.sampled_from(names))])
        elif kind == "retype" and names:
            name = data.draw(st.sampled_from(names))
            changed = changed.set_column(names.index(name), name, other_column(changed[name], data.draw))
        elif kind == "rows":
            start = data.draw(st.integers(0, changed.num_rows))
            changed = changed.slice(start, data.draw(st.integers(0, changed.num_rows)))
        elif kind == "duplicate":
            changed = pa.concat_tables([changed, changed])
        elif kind == "scene" and "scene" in names:
            value = data.draw(st.sampled_from(["scan2", "", "../x", ".hidden", "scan1"]))
            changed = changed.set_column(names.index("scene"), "scene", pa.array([value] * changed.num_rows))
    put(valid, scratch)
    pq.write_table(changed, scene_path(scratch), row_group_size=data.draw(st.sampled_from([None, 1])))
    read_scene_file(scratch)


@fuzz_settings(FLIP_EXAMPLES)
@given(offset=st.integers(0, 2**20), mask=st.integers(1, 255), scene=st.sampled_from(SCENES))
def test_any_changed_byte_of_a_committed_scene_file_is_found(valid, scratch, offset, mask, scene):
    data = bytearray(labelset.scene_file(valid, scene).read_bytes())
    data[offset % len(data)] ^= mask
    put(valid, scratch, **{scene: bytes(data)})
    manifest = labelset.read_manifest(scratch)
    assert list(labelset.check_committed(scratch, manifest)) == [scene]
    reader = LabelSet(scratch)
    for call in (reader.verify_files, functools.partial(reader.read_scene, scene), reader.verify):
        with pytest.raises(DatasetFormatError, match="SHA-256"):
            call()
