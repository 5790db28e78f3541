"""Tests of umvs.io.labelset: the Parquet label-set format, its manifest, the commit
protocol and the reader -- with plain pyarrow / pandas, no torch model, no Ray."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from faults import flip_byte

from umvs.errors import DatasetFormatError, MissingFileError, ShapeError
from umvs.io import labelset
from umvs.io.labelset import LabelSet, LabelSetMismatchError, SceneLabels

H, W = 6, 8
IDENTITY = {"checkpoint_hash": "c0ffee", "label": {"T": 4, "seed": 0, "xi": 0.3}}


def make_labels(scene="scan1", views=(2, 0, 1), seed=0, shape=(H, W)) -> SceneLabels:
    rng = np.random.default_rng([seed, len(scene)])
    n = len(views)
    uncertainty = rng.uniform(0.0, 3.0, (n, *shape)).astype(np.float32)
    uncertainty[0, 0, 0] = np.nan  # non-finite U is uncertain
    return SceneLabels.from_maps(
        scene,
        ref_view=list(views),
        src_views=[[v + 1, v + 2] for v in views],
        depth=rng.uniform(400, 900, (n, *shape)),
        uncertainty=uncertainty,
        aleatoric_var=rng.uniform(0.5, 1.5, (n, *shape)),
        xi=0.3,
        depth_min=[425.0] * n,
        depth_max=[935.0] * n,
        T=4,
        seed=0,
        view_seed=[100 + v for v in views],
        checkpoint_hash="c0ffee",
    )


@pytest.fixture
def label_set(tmp_path):
    root = tmp_path / "labels"
    manifest = labelset.open_label_set(root, IDENTITY, config={"T": 4})
    for scene in ("scan1", "scan2"):
        manifest = labelset.commit_scene(root, manifest, make_labels(scene), compute_s=1.5)
    return root


# --------------------------------------------------------------------------- files


def test_scene_file_reads_back_with_plain_pyarrow_with_shapes_and_sorted_rows(label_set):
    table = pq.read_table(label_set / "scene=scan1" / "part-0.parquet")
    assert table.num_rows == 3
    depth_type = table.schema.field("depth").type
    assert isinstance(depth_type, pa.FixedShapeTensorType) and depth_type.extension_name == "arrow.fixed_shape_tensor"
    assert tuple(depth_type.shape) == (H, W) and depth_type.value_type == pa.float32()
    depth = table["depth"].combine_chunks().to_numpy_ndarray()
    mask = table["certain_mask"].combine_chunks().to_numpy_ndarray()
    assert depth.shape == (3, H, W) and depth.dtype == np.float32 and mask.dtype == np.uint8
    assert table["ref_view"].to_pylist() == [0, 1, 2]
    expected = make_labels("scan1")
    order = np.argsort(expected.ref_view)
    np.testing.assert_array_equal(depth, expected.depth[order])
    np.testing.assert_array_equal(mask.astype(bool), expected.certain_mask[order])
    assert table["src_views"].to_pylist() == [[1, 2], [2, 3], [3, 4]]
    assert set(table["height"].to_pylist()) == {H} and set(table["width"].to_pylist()) == {W}
    assert set(table["T"].to_pylist()) == {4} and set(table["checkpoint_hash"].to_pylist()) == {"c0ffee"}
    assert table["view_seed"].to_pylist() == [100, 101, 102]
    assert table.schema.metadata[labelset.FILE_METADATA_KEY] == str(labelset.SCHEMA_VERSION).encode()


def test_whole_set_reads_with_hive_partitioning_in_pyarrow_and_pandas(label_set):
    table = pq.read_table(label_set)
    assert table.num_rows == 6
    assert sorted(set(table["scene"].to_pylist())) == ["scan1", "scan2"]
    frame = pd.read_parquet(label_set)
    assert len(frame) == 6
    first = frame.iloc[0]
    assert np.asarray(first["depth"]).reshape(first["height"], first["width"]).shape == (H, W)


def test_certain_mask_is_eq11_and_statistics_match(label_set):
    labels = labelset.read_scene(label_set, "scan1")
    expected = np.isfinite(labels.uncertainty) & (np.exp(-np.nan_to_num(labels.uncertainty)) > 0.3)
    np.testing.assert_array_equal(labels.certain_mask, expected)
    assert not labels.certain_mask[0, 0, 0] or labels.ref_view[0] != 2
    table = pq.read_table(labelset.scene_file(label_set, "scan1"))
    np.testing.assert_allclose(table["certain_fraction"].to_numpy(), labels.certain_mask.reshape(3, -1).mean(1), rtol=1e-6)
    np.testing.assert_allclose(table["mean_aleatoric_var"].to_numpy(), labels.aleatoric_var.reshape(3, -1).mean(1), rtol=1e-6)


def test_torch_mask_agrees_with_numpy_mask():
    import torch

    from umvs.losses.self_training import uncertainty_mask

    values = np.array([0.0, 0.5, 1.2039, 1.204, 1.3, 50.0, np.inf, np.nan], dtype=np.float32)
    assert labelset.certain_from_uncertainty(values, 0.3).tolist() == uncertainty_mask(torch.from_numpy(values), 0.3).tolist()


def test_checksum_ignores_row_order_and_sees_one_changed_value():
    a = make_labels(views=(2, 0, 1))
    b = make_labels(views=(2, 0, 1)).sorted()
    assert labelset.content_checksum(a) == labelset.content_checksum(b)
    c = make_labels(views=(2, 0, 1))
    c.depth[1, 2, 3] = np.nextafter(c.depth[1, 2, 3], np.float32(1e9))
    assert labelset.content_checksum(a) != labelset.content_checksum(c)


def test_same_labels_write_identical_bytes(tmp_path):
    first = labelset.write_scene(tmp_path / "a", make_labels(views=(0, 1, 2)))
    second = labelset.write_scene(tmp_path / "b", make_labels(views=(0, 1, 2)).sorted())
    assert first["checksum"] == second["checksum"]
    assert (tmp_path / "a" / first["file"]).read_bytes() == (tmp_path / "b" / second["file"]).read_bytes()


def test_scene_names_are_uri_encoded_folders(tmp_path):
    labels = make_labels("my scene%1", views=(0,))
    record = labelset.write_scene(tmp_path, labels)
    assert record["file"] == "scene=my%20scene%251/part-0.parquet"
    assert labelset.read_scene(tmp_path, "my scene%1").scene == "my scene%1"
    assert pq.read_table(tmp_path)["scene"].to_pylist() == ["my scene%1"]
    with pytest.raises(DatasetFormatError, match="plain folder name"):
        labelset.scene_dir(tmp_path, "../evil")


def test_inconsistent_rows_raise():
    labels = make_labels()
    with pytest.raises(ShapeError, match="uncertainty"):
        SceneLabels.from_maps(
            "s",
            ref_view=[0],
            src_views=[[1]],
            depth=np.zeros((1, 2, 2)),
            uncertainty=np.zeros((1, 2, 3)),
            aleatoric_var=np.zeros((1, 2, 2)),
            xi=0.3,
            depth_min=[1],
            depth_max=[2],
            T=1,
            seed=0,
            view_seed=[0],
            checkpoint_hash="x",
        )
    with pytest.raises(DatasetFormatError, match="one row per reference view"):
        SceneLabels.from_maps(
            "s",
            ref_view=[0, 0],
            src_views=[[1], [1]],
            depth=labels.depth[:2],
            uncertainty=labels.uncertainty[:2],
            aleatoric_var=labels.aleatoric_var[:2],
            xi=0.3,
            depth_min=[1, 1],
            depth_max=[2, 2],
            T=1,
            seed=0,
            view_seed=[0, 1],
            checkpoint_hash="x",
        )


def test_foreign_parquet_file_is_a_format_error(tmp_path):
    path = labelset.scene_file(tmp_path, "scan1")
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"scene": ["scan1"], "depth": [1.0]}), path)
    with pytest.raises(DatasetFormatError, match="no ref_view"):
        labelset.read_scene(tmp_path, "scan1")
    path.write_bytes(b"not parquet")
    with pytest.raises(DatasetFormatError, match="Parquet"):
        labelset.read_scene(tmp_path, "scan1")


# --------------------------------------------------------------------------- manifest and commits


def test_manifest_records_counts_checksums_and_schema(label_set):
    manifest = labelset.read_manifest(label_set)
    assert manifest["format"] == labelset.FORMAT_NAME and manifest["schema_version"] == labelset.SCHEMA_VERSION
    assert manifest["identity"] == IDENTITY and manifest["config"] == {"T": 4}
    assert manifest["num_rows"] == 6
    record = manifest["scenes"]["scan1"]
    assert record["rows"] == 3 and record["ref_views"] == [0, 1, 2] and record["compute_s"] == 1.5
    assert record["checksum"] == labelset.content_checksum(make_labels("scan1"))
    assert record["sha256"] == hashlib.sha256(labelset.scene_file(label_set, "scan1").read_bytes()).hexdigest()
    assert manifest["content_checksum"] == labelset.set_checksum(manifest)
    assert LabelSet(label_set).verify() == {s: manifest["scenes"][s]["checksum"] for s in ("scan1", "scan2")}


def test_reopening_with_the_same_identity_keeps_the_set(label_set):
    manifest = labelset.open_label_set(label_set, dict(IDENTITY), run="again")
    assert sorted(manifest["scenes"]) == ["scan1", "scan2"] and manifest["run"] == "again"


def test_other_identity_raises_and_touches_nothing(label_set):
    before = {p: p.read_bytes() for p in label_set.rglob("*") if p.is_file()}
    other = {**IDENTITY, "checkpoint_hash": "d00d"}
    with pytest.raises(LabelSetMismatchError, match='checkpoint_hash: "c0ffee" in the label set, "d00d" in this job'):
        labelset.open_label_set(label_set, other)
    with pytest.raises(LabelSetMismatchError, match="label.T: 4 in the label set, 20 in this job"):
        labelset.open_label_set(label_set, {**IDENTITY, "label": {"T": 20, "seed": 0, "xi": 0.3}})
    assert {p: p.read_bytes() for p in label_set.rglob("*") if p.is_file()} == before


def test_folder_with_other_content_or_a_file_is_refused(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetFormatError, match="an empty folder or an existing label set"):
        labelset.open_label_set(tmp_path / "busy", IDENTITY)
    assert sorted(p.name for p in (tmp_path / "busy").iterdir()) == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetFormatError, match="a folder"):
        labelset.open_label_set(tmp_path / "file", IDENTITY)


def test_bad_manifest_is_a_format_error(tmp_path):
    (tmp_path / labelset.MANIFEST_FILE).write_text("{not json")
    with pytest.raises(DatasetFormatError, match="JSON"):
        labelset.read_manifest(tmp_path)
    (tmp_path / labelset.MANIFEST_FILE).write_text(json.dumps({"format": labelset.FORMAT_NAME, "schema_version": 99}))
    with pytest.raises(DatasetFormatError, match="schema_version 1"):
        labelset.read_manifest(tmp_path)


def test_partial_scenes_are_detected_and_removed(label_set):
    manifest = labelset.read_manifest(label_set)
    # a kill while writing scan3: a temp file in its folder, no manifest record
    temp = labelset.scene_dir(label_set, "scan3") / ".part-0.abc.tmp.parquet"
    temp.parent.mkdir()
    temp.write_bytes(b"half")
    # a kill between rename and manifest update: a whole file, not recorded
    labelset.write_scene(label_set, make_labels("scan4"))
    # a leftover temp file inside a committed scene and a manifest temp file
    (labelset.scene_dir(label_set, "scan1") / ".part-0.xyz.tmp.parquet").write_bytes(b"junk")
    (label_set / ".manifest.123.tmp.json").write_text("{")
    # a committed file that lost rows (recorded 3, holds 2)
    labelset.write_scene(label_set, make_labels("scan2", views=(0, 1)))
    (label_set / "keep.txt").write_text("not ours")
    (label_set / ".keep").write_text("not ours either")
    assert labelset.committed_scenes(label_set, manifest) == {"scan1"}
    removed = {p.name for p in labelset.remove_partial(label_set, manifest)}
    assert removed == {"scene=scan2", "scene=scan3", "scene=scan4", ".part-0.xyz.tmp.parquet", ".manifest.123.tmp.json"}
    assert sorted(p.name for p in label_set.iterdir()) == sorted([".keep", "keep.txt", labelset.MANIFEST_FILE, "scene=scan1"])
    assert [p.name for p in labelset.scene_dir(label_set, "scan1").iterdir()] == [labelset.PART_FILE]
    assert sorted(labelset.forget_scenes(manifest, ["scan2"])["scenes"]) == ["scan1"]


def test_checksum_verification_catches_changed_content(label_set):
    manifest = labelset.read_manifest(label_set)
    labelset.write_scene(label_set, make_labels("scan1", seed=5))  # same rows, other values
    with pytest.raises(DatasetFormatError, match="checksum"):
        labelset.read_scene(label_set, "scan1", verify_checksum=manifest["scenes"]["scan1"]["checksum"])


# --------------------------------------------------------------------------- reader


def test_reader_gives_rows_and_caches_a_bounded_number_of_scenes(label_set):
    reader = LabelSet(label_set, max_cached_scenes=1)
    assert reader.scenes == ["scan1", "scan2"] and reader.ref_views("scan2") == [0, 1, 2] and reader.shape("scan1") == (H, W)
    row = reader.get("scan2", 1)
    expected = make_labels("scan2")
    i = int(np.flatnonzero(expected.ref_view == 1)[0])
    np.testing.assert_array_equal(row["depth"], expected.depth[i])
    np.testing.assert_array_equal(row["uncertainty"], expected.uncertainty[i])
    assert row["certain_mask"].dtype == bool and row["src_views"].tolist() == [2, 3] and row["view_seed"] == 101
    reader.get("scan1", 0)
    assert list(reader._cache) == ["scan1"]
    clone = pickle.loads(pickle.dumps(reader))
    assert not clone._cache and clone.get("scan1", 2)["ref_view"] == 2
    with pytest.raises(MissingFileError, match="scene scan1, reference view 7"):
        reader.get("scan1", 7)
    with pytest.raises(MissingFileError, match="scene scan9 in the label set"):
        reader.ref_views("scan9")


def test_reader_refuses_files_that_disagree_with_the_manifest(label_set):
    labelset.write_scene(label_set, make_labels("scan1", views=(0, 1, 5)))
    with pytest.raises(DatasetFormatError, match="SHA-256"):
        LabelSet(label_set).read_scene("scan1")
    without_sha256(label_set)
    with pytest.raises(DatasetFormatError, match="_manifest.json lists, \\[0, 1, 2\\]"):
        LabelSet(label_set).read_scene("scan1")


# --------------------------------------------------------------------------- integrity


def without_sha256(root):
    """Make ``root`` a label set as written before files had a SHA-256."""
    manifest = labelset.read_manifest(root)
    scenes = {scene: {k: v for k, v in record.items() if k != "sha256"} for scene, record in manifest["scenes"].items()}
    labelset.write_manifest(root, {**manifest, "scenes": scenes})


def flip_64_bytes(path, column="depth") -> None:
    """Flip the last 64 bytes of ``column``'s data in a scene file (its footer stays valid)."""
    group = pq.ParquetFile(path).metadata.row_group(0)
    (chunk,) = [group.column(i) for i in range(group.num_columns) if group.column(i).path_in_schema.split(".")[0] == column]
    end = chunk.data_page_offset + chunk.total_compressed_size
    for offset in range(end - 64, end):
        flip_byte(path, offset)


def test_resume_checks_find_64_flipped_bytes_that_keep_the_footer(label_set):
    path = labelset.scene_file(label_set, "scan1")
    flip_64_bytes(path)
    assert pq.ParquetFile(path).metadata.num_rows == 3  # the footer still says the scene is whole
    manifest = labelset.read_manifest(label_set)
    problems = labelset.check_committed(label_set, manifest)
    assert list(problems) == ["scan1"] and "SHA-256" in problems["scan1"]
    assert labelset.committed_scenes(label_set, manifest) == {"scan2"}
    assert [p.name for p in labelset.remove_partial(label_set, manifest)] == ["scene=scan1"]


def test_reader_refuses_a_changed_file_naming_it_and_the_manifest(label_set):
    labelset.write_scene(label_set, make_labels("scan2", seed=7))  # a valid file: same views, other depths
    reader = LabelSet(label_set)
    reader.get("scan1", 0)
    file, manifest = labelset.scene_file(label_set, "scan2"), label_set / labelset.MANIFEST_FILE
    for check in (lambda: reader.get("scan2", 0), reader.verify_files, reader.verify, reader.checksum):
        with pytest.raises(DatasetFormatError) as error:
            check()
        assert error.value.path == str(file) and str(manifest) in str(error.value)


def test_set_checksum_is_computed_from_the_files(label_set):
    by_hand = hashlib.sha256()
    for scene in ("scan1", "scan2"):
        by_hand.update(f"{scene}\0{labelset.content_checksum(labelset.read_scene(label_set, scene))}\n".encode())
    assert LabelSet(label_set).checksum() == by_hand.hexdigest() == labelset.read_manifest(label_set)["content_checksum"]
    # a manifest that records other checksums than the files hold is refused, not echoed
    manifest = labelset.read_manifest(label_set)
    lying = {**manifest["scenes"], "scan1": {**manifest["scenes"]["scan1"], "checksum": "0" * 64}}
    labelset.write_manifest(label_set, {**manifest, "scenes": lying})
    with pytest.raises(DatasetFormatError, match="content with the checksum .* records, 0000"):
        LabelSet(label_set).checksum()


def test_old_label_set_without_sha256_loads_and_is_checked_by_content(label_set):
    without_sha256(label_set)
    reader = LabelSet(label_set)
    assert reader.verify_files() == ["scan1", "scan2"]
    assert reader.get("scan1", 1)["ref_view"] == 1 and set(reader.verify()) == {"scan1", "scan2"}
    manifest = labelset.read_manifest(label_set)
    assert labelset.check_committed(label_set, manifest) == {}
    upgraded = labelset.add_missing_sha256(label_set, manifest, ["scan1"])
    assert upgraded["scenes"]["scan1"]["sha256"] == labelset.file_sha256(labelset.scene_file(label_set, "scan1"))
    assert "sha256" not in upgraded["scenes"]["scan2"]
    labelset.write_scene(label_set, make_labels("scan2", seed=7))
    with pytest.raises(DatasetFormatError, match="content with the checksum"):
        LabelSet(label_set).get("scan2", 0)
    assert list(labelset.check_committed(label_set, manifest)) == ["scan2"]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: m.update(scenes=[]), "scenes: an object of scene records"),
        (lambda m: m["scenes"]["scan1"].update(rows="3"), "scenes.scan1.rows: a row count"),
        (lambda m: m["scenes"]["scan1"].pop("checksum"), "scenes.scan1.checksum: a SHA-256 hex digest, found nothing"),
        (lambda m: m["scenes"]["scan1"].update(sha256="ab"), "scenes.scan1.sha256: a SHA-256"),
        (lambda m: m["scenes"]["scan1"].update(ref_views=[0, 1, None]), "scenes.scan1.ref_views: a list of view ids"),
        (lambda m: m["scenes"]["scan1"].update(ref_views=[0, 1]), "scenes.scan1: rows distinct ref_views, found 3 rows"),
        (lambda m: m["scenes"].update({"../x": m["scenes"]["scan1"]}), "plain folder names"),
        (lambda m: m.update(schema_version=True), "schema_version 1"),
        (lambda m: m.update(expected_scenes={"scan1": -1}), "expected_scenes.scan1: a view count"),
    ],
)
def test_manifest_of_the_wrong_shape_is_a_format_error(label_set, change, message):
    path = label_set / labelset.MANIFEST_FILE
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))
    with pytest.raises(DatasetFormatError, match=message.replace("[", "\\[")):
        LabelSet(label_set)


def test_file_of_another_scene_or_of_wrong_column_types_is_a_format_error(label_set):
    shutil.copy(labelset.scene_file(label_set, "scan2"), labelset.scene_file(label_set, "scan1"))
    with pytest.raises(DatasetFormatError, match="rows of scene scan1, found rows of scene scan2"):
        labelset.read_scene(label_set, "scan1")
    table = pq.read_table(labelset.scene_file(label_set, "scan2"))
    wrong = table.set_column(table.column_names.index("T"), "T", table["T"].cast(pa.string()))
    pq.write_table(wrong, labelset.scene_file(label_set, "scan2"))
    with pytest.raises(DatasetFormatError, match="column T of type int32, found string"):
        labelset.read_scene(label_set, "scan2")


def test_format_module_imports_neither_torch_nor_ray():
    code = "import sys, umvs.io.labelset; print(sorted(m for m in ('torch', 'ray', 'mlflow') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
