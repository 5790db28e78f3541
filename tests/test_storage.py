"""umvs.io.storage on a local folder and on a real S3-compatible server (moto, on
loopback), and a label set written, damaged, cleaned and read back there."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from test_labelset import H, W, make_labels

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io import labelset, storage


def test_join_keeps_the_kind_of_the_root(tmp_path):
    assert storage.join(tmp_path, "a", "b.bin") == tmp_path / "a" / "b.bin"
    assert storage.join("s3://bucket/run/", "labels", "x") == "s3://bucket/run/labels/x"
    assert storage.absolute("s3://bucket/run/") == "s3://bucket/run"
    assert storage.absolute(f"file://{tmp_path}/x") == tmp_path / "x"
    storage.write_bytes(f"file://{tmp_path}/f.bin", b"1")
    assert storage.read_bytes(tmp_path / "f.bin") == b"1" and storage.is_file(f"file://{tmp_path}/f.bin")
    assert storage.join(f"file://{tmp_path}", "f.bin") == tmp_path / "f.bin"
    assert storage.is_uri("gs://b/p") and not storage.is_uri(str(tmp_path)) and not storage.is_uri(tmp_path)


@pytest.mark.parametrize("where", ["local", "s3"])
def test_files_folders_and_removal(where, tmp_path, request):
    root = tmp_path / "root" if where == "local" else request.getfixturevalue("s3").uri("files")
    target = storage.join(root, "scene=a", "part-0.bin")
    assert not storage.exists(root) and storage.list_dir(root) == []
    with pytest.raises(FileNotFoundError):
        storage.read_bytes(target)
    storage.write_bytes(target, b"\x00labels")
    storage.write_bytes(storage.join(root, "top.json"), b"{}")
    assert storage.read_bytes(target) == b"\x00labels" and storage.size(target) == 7
    assert storage.is_file(target) and storage.is_dir(storage.join(root, "scene=a")) and not storage.is_file(root)
    assert storage.list_dir(root) == [("scene=a", True), ("top.json", False)]
    assert storage.sha256(target) == hashlib.sha256(b"\x00labels").hexdigest()
    storage.write_bytes(target, b"other")  # a rewrite replaces the whole file
    assert storage.read_bytes(target) == b"other"
    storage.remove(storage.join(root, "scene=a"))
    assert storage.list_dir(root) == [("top.json", False)] and not storage.exists(target)
    storage.remove(storage.join(root, "absent"))  # nothing to remove: no error


def test_a_label_set_on_s3_has_the_bytes_of_one_on_disk_and_resumes_there(s3, tmp_path):
    uri, local = s3.uri("labels"), tmp_path / "labels"
    for root in (uri, local):
        manifest = labelset.open_label_set(root, {"checkpoint_hash": "c0ffee"}, config={"T": 4})
        for index, scene in enumerate(("scan1", "scan2")):
            manifest = labelset.commit_scene(root, manifest, make_labels(scene, seed=index))
    for scene in ("scan1", "scan2"):
        assert storage.read_bytes(labelset.scene_file(uri, scene)) == labelset.scene_file(local, scene).read_bytes()
    remote, disk = labelset.LabelSet(uri), labelset.LabelSet(local)
    assert remote.checksum() == disk.checksum() == remote.manifest["content_checksum"]
    np.testing.assert_array_equal(remote.get("scan2", 1)["depth"], disk.get("scan2", 1)["depth"])
    assert remote.get("scan2", 1)["depth"].shape == (H, W)

    # what a killed job leaves, and a committed file changed afterwards
    storage.write_bytes(storage.join(uri, "scene=scan3", "part-0.parquet"), b"half")  # never committed
    damaged_file = labelset.scene_file(uri, "scan2")
    data = bytearray(storage.read_bytes(damaged_file))
    data[100:164] = bytes(64)
    storage.write_bytes(damaged_file, bytes(data))
    manifest = labelset.open_label_set(uri, {"checkpoint_hash": "c0ffee"})
    problems = labelset.check_committed(uri, manifest)
    assert list(problems) == ["scan2"] and "SHA-256" in problems["scan2"]
    removed = labelset.remove_partial(uri, manifest, set(manifest["scenes"]) - set(problems))
    assert removed == [f"{uri}/scene=scan2", f"{uri}/scene=scan3"]
    assert [name for name, _ in storage.list_dir(uri)] == [labelset.MANIFEST_FILE, "scene=scan1"]
    with pytest.raises(MissingFileError, match=r"scene=scan2/part-0.parquet"):
        labelset.LabelSet(uri).read_scene("scan2")


def test_an_s3_prefix_holding_other_files_is_refused_naming_it(s3):
    uri = s3.uri("taken")
    storage.write_bytes(storage.join(uri, "notes.txt"), b"mine")
    with pytest.raises(DatasetFormatError, match=rf"{uri}.*an empty folder or an existing label set"):
        labelset.open_label_set(uri, {"checkpoint_hash": "ab12"})
    with pytest.raises(MissingFileError, match=rf"{uri}/_manifest.json"):
        labelset.read_manifest(uri)
    assert storage.read_bytes(storage.join(uri, "notes.txt")) == b"mine"
    assert isinstance(labelset.scene_dir(Path("/x"), "s"), Path)


def test_a_pipeline_whose_out_is_a_uri_is_refused_not_written_to_a_folder_named_s3(tmp_path, monkeypatch):
    import dataclasses

    from jobs.common import out_paths
    from jobs.config import load_pipeline_config
    from umvs.errors import ConfigError

    monkeypatch.chdir(tmp_path)
    pipeline = dataclasses.replace(load_pipeline_config("micro"), out="s3://bucket/umvs")
    with pytest.raises(ConfigError, match=r"out.*label sets.*checkpoints.*only so far.*s3://bucket/umvs"):
        out_paths(pipeline)
    assert list(tmp_path.iterdir()) == []


def test_umvs_label_into_a_uri_needs_a_tracking_uri(monkeypatch, tmp_path):
    from jobs.label import label_tracking_uri
    from umvs.errors import ConfigError

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(ConfigError, match=r"--mlflow-uri.*where --out is a URI"):
        label_tracking_uri("s3://bucket/labels")
    assert label_tracking_uri("s3://bucket/labels", "http://127.0.0.1:5000") == "http://127.0.0.1:5000"
    assert label_tracking_uri(tmp_path / "labels").startswith("sqlite:///") and str(tmp_path) in label_tracking_uri(tmp_path / "labels")


def test_a_checkpoint_on_s3_loads_verified_from_its_folder_or_file_and_a_changed_one_is_refused(s3, tmp_path):
    import torch

    from umvs.train.checkpoint import CHECKPOINT_FILE, DIGEST_SUFFIX, load_checkpoint, save_checkpoint
    from umvs.train.loading import resolve_checkpoint

    model = torch.nn.Linear(3, 2)
    local = save_checkpoint(tmp_path / "ckpt", model=model, epoch=4, step=40, config={"stage": "pretrain"})
    folder = s3.uri("runs") + "/pre/checkpoint_000004"
    for name in (CHECKPOINT_FILE, CHECKPOINT_FILE + DIGEST_SUFFIX):
        storage.write_bytes(storage.join(folder, name), (Path(local).parent / name).read_bytes())
    for spec in (folder, storage.join(folder, CHECKPOINT_FILE)):
        state = load_checkpoint(spec)
        assert state["epoch"] == 4 and torch.equal(state["model"]["weight"], model.weight.detach())
    resolved = resolve_checkpoint(folder)
    assert resolved.path.is_file() and resolved.temporary and resolved.spec == folder
    resolved.cleanup()
    assert not resolved.path.parent.exists()

    data = bytearray(storage.read_bytes(storage.join(folder, CHECKPOINT_FILE)))
    data[len(data) // 2] ^= 0xFF
    storage.write_bytes(storage.join(folder, CHECKPOINT_FILE), bytes(data))
    with pytest.raises(DatasetFormatError, match=r"SHA-256 is in checkpoint.pt.sha256"):
        load_checkpoint(folder)
    with pytest.raises(MissingFileError, match=rf"{s3.BUCKET}/.*absent/checkpoint.pt"):
        load_checkpoint(folder.replace("checkpoint_000004", "absent"))


def test_training_in_one_process_refuses_a_uri_as_its_storage(s3, tmp_path):
    from test_train import tiny_config

    from umvs.errors import ConfigError
    from umvs.train.trainer import _train_local

    config = tiny_config(tmp_path, tmp_path, "pretrain", "local", runtime={"workers": 0, "storage": s3.uri("runs"), "mlflow_uri": None})
    with pytest.raises(ConfigError, match=r"runtime.storage.*a URI needs Ray Train's workers"):
        _train_local(config, None)


def test_a_flow_cache_on_s3_reads_back_what_was_written(s3):
    from umvs.io.flowcache import FlowCache

    cache = FlowCache(s3.uri("flow_cache"))
    fw = np.linspace(-3, 3, 2 * 4 * 5, dtype=np.float32).reshape(2, 4, 5)
    assert not cache.has("scan1", 0, 1)
    cache.write("scan1", 0, 1, fw, -fw)
    cache.write_manifest(scale=0.25, dtype="float16", model_hash="ab", pairs=1)
    back_fw, back_bw = cache.read("scan1", 0, 1)
    np.testing.assert_allclose(back_fw, fw, atol=2e-3)
    np.testing.assert_allclose(back_bw, -fw, atol=2e-3)
    assert cache.has("scan1", 0, 1) and cache.manifest()["pairs"] == 1
    assert storage.is_uri(cache.path("scan1", 0, 1)) and cache.path("scan1", 0, 1).endswith("scan1/00000000_00000001.npz")
    with pytest.raises(MissingFileError, match=r"s3://.*scan1/00000001_00000000.npz.*rebuild the flow cache"):
        cache.read("scan1", 1, 0)
