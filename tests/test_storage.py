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


@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_staged_folder_is_published_whole_on_success_and_read_back_as_local_files(where, tmp_path, request):
    root = tmp_path / "root" if where == "local" else request.getfixturevalue("s3").uri("staged")
    with storage.staged(root) as folder:
        (folder / "scan1" / "depth_est").mkdir(parents=True)
        (folder / "scan1" / "depth_est" / "00000000.pfm").write_bytes(b"Pf")
        (folder / "cloud.ply").write_bytes(b"ply")
        published = storage.rebase(folder / "cloud.ply", folder, root)
    assert published == storage.join(root, "cloud.ply") and storage.read_bytes(published) == b"ply"
    with pytest.raises(RuntimeError), storage.staged(root) as folder:
        (folder / "half.ply").write_bytes(b"p")
        raise RuntimeError("the task failed")
    assert storage.is_file(storage.join(root, "half.ply")) == (where == "local")  # a local writer writes in place
    with storage.local_folder(root, "scan1") as copy:
        assert (copy / "scan1" / "depth_est" / "00000000.pfm").read_bytes() == b"Pf"
        assert (copy / "cloud.ply").exists() == (where == "local")  # only the named subfolder is copied
    with storage.local_file(published) as local:
        assert local.name == "cloud.ply" and local.read_bytes() == b"ply"
    if where == "s3":
        assert not copy.exists() and not local.exists()  # the copies are gone after the block
        with pytest.raises(FileNotFoundError), storage.local_file(storage.join(root, "absent.ply")):
            pass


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


def test_a_pipeline_whose_out_is_a_uri_keeps_it_and_needs_a_tracking_store_named(tmp_path, monkeypatch):
    import dataclasses

    from jobs.cli import main as umvs
    from jobs.common import out_paths, tracking_uri
    from jobs.config import load_pipeline_config
    from umvs.errors import ConfigError

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    pipeline = dataclasses.replace(load_pipeline_config("micro"), out="s3://bucket/umvs/")
    outputs = out_paths(pipeline)
    assert (outputs.root, outputs.runs, outputs.labels) == ("s3://bucket/umvs", "s3://bucket/umvs/runs", "s3://bucket/umvs/labels")
    assert outputs.predictions("pretrain") == "s3://bucket/umvs/predictions/pretrain"
    with pytest.raises(ConfigError, match=r"mlflow_uri.*where out is a URI \(s3://bucket/umvs\).*SQLite store needs a local folder"):
        tracking_uri(pipeline)
    served = dataclasses.replace(pipeline, mlflow_uri="http://127.0.0.1:5000")
    assert tracking_uri(served) == "http://127.0.0.1:5000"
    assert umvs(["demo", "--preset", "micro", "--out", "s3://bucket/demo"]) == 2  # the demo writes its scenes under --out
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


@pytest.mark.slow  # three tiny epochs
def test_training_in_one_process_commits_its_checkpoints_to_s3_keeps_the_newest_and_resumes_from_them(s3, micro_data, tmp_path):
    from test_train import tiny_config

    from umvs.train.checkpoint import CHECKPOINT_FILE, DIGEST_SUFFIX, checkpoint_folders
    from umvs.train.trainer import train

    runs = s3.uri("runs")
    schedule = {"epochs": 3, "max_steps_per_epoch": 1}
    runtime = {"workers": 0, "storage": runs, "mlflow_uri": None, "num_to_keep": 2}
    config = tiny_config(micro_data, tmp_path, "pretrain", "local", schedule=schedule, runtime=runtime)
    result = train(config)
    folders = checkpoint_folders(storage.join(runs, "local"))
    assert folders == [f"{runs}/local/checkpoint_000001", f"{runs}/local/checkpoint_000002"]  # num_to_keep: 2
    assert result.checkpoint == folders[-1] and result.metrics["step"] == 3, result.metrics
    assert [name for name, _ in storage.list_dir(folders[-1])] == [CHECKPOINT_FILE, CHECKPOINT_FILE + DIGEST_SUFFIX]
    again = train(config)  # every epoch done: resumed from the newest, nothing trained
    assert again.checkpoint == folders[-1] and again.metrics["step"] == 3 and "train/total" not in again.metrics, again.metrics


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


#: What the micro chain writes for each evaluated model, relative to its ``out``.
MODEL_OUTPUTS = (
    "predictions/{model}/mvsnet001_l3.ply",
    "predictions/{model}/scan2/depth_est/00000004.pfm",
    "predictions/{model}/scan2/uncertainty/00000004.pfm",
    "figures/{model}/previews/scan1.png",
    "figures/{model}/sparsification_{model}.png",
    "figures/{model}/scan1_0000.png",
    "figures/{model}/error_clouds/vis_002_d2s.ply",
)


@pytest.mark.slow  # the whole micro chain in one process, twice
def test_the_whole_micro_chain_writes_every_output_to_s3_and_a_second_run_finds_every_step_done(s3, micro_data, tmp_path):
    import json
    import textwrap

    from faults import run_python

    from jobs.pipeline import EVALUATED
    from umvs.io.labelset import LabelSet
    from umvs.io.ply import read_ply
    from umvs.train.tracking import mlflow_client

    out, tracking = s3.uri("chain"), f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = ["--config", "micro", "--data", str(micro_data), "--out", out, "--workers", "0", "--set", f"mlflow_uri={tracking}"]

    def pipeline_code(argv: list[str]) -> str:
        return textwrap.dedent(
            f"""
            import torch
            torch.set_num_threads(1)
            from jobs.pipeline import main
            raise SystemExit(main({argv!r}))
            """
        )

    first = run_python(pipeline_code(args), cwd=tmp_path, timeout_s=600)
    assert first.returncode == 0, first.stderr[-4000:]
    outcome = json.loads(storage.read_bytes(storage.join(out, "pipeline.json")))
    steps = outcome["steps"]
    for name in ("flow", "pretrain", "posttrain", "supervised"):
        assert steps[name]["checkpoint"] == f"{out}/runs/micro-{name}/checkpoint_000000/checkpoint.pt", name
    assert steps["flow"]["flow_cache"] == f"{out}/flow_cache" and steps["label"]["label_set"] == f"{out}/labels"
    wanted = ["flow_cache/manifest.json", "labels/_manifest.json", "results.json", "report.html", "figures/loss_curves.png"]
    wanted += [path.format(model=model) for model in EVALUATED for path in MODEL_OUTPUTS]
    missing = [path for path in wanted if not storage.is_file(storage.join(out, path))]
    assert not missing, missing
    assert sorted(path.name for path in tmp_path.iterdir()) == ["mlartifacts", "mlflow.db"]  # no local folder named s3:

    labels = LabelSet(f"{out}/labels")
    assert labels.checksum() == labels.manifest["content_checksum"] and steps["label"]["summary"]["rows"] == 10
    client = mlflow_client(tracking)
    for model in EVALUATED:
        metrics = outcome["evaluation"][model]
        counts = []
        for scan in (1, 2):
            with storage.local_file(f"{out}/predictions/{model}/mvsnet{scan:03d}_l3.ply") as ply:
                counts.append(len(read_ply(ply)[0]))
        assert metrics["cloud/num_points"] == sum(counts) and min(counts) > 0, (model, counts)
        assert metrics["figures"]["previews"]["scan1"] == f"{out}/figures/{model}/previews/scan1.png"
        logged = [entry.path for entry in client.list_artifacts(metrics["run_id"], "point_clouds")]
        assert "point_clouds/mvsnet001_l3.ply" in logged, logged  # copied from the store to the run
    report = storage.read_bytes(storage.join(out, "report.html")).decode()
    assert "is missing" not in report and report.count("data:image/png;base64,") >= 1 + 3 * len(EVALUATED)
    assert 'href="figures/pretrain/error_clouds/vis_001_d2s.ply"' in report  # relative to the report on the store

    trained = "steps=[flow, pretrain, label, posttrain, supervised]"  # evaluation would only repeat itself
    again = run_python(pipeline_code([*args, "--set", trained]), cwd=tmp_path, timeout_s=600)
    assert again.returncode == 0, again.stderr[-4000:]
    assert "] training " not in again.stdout and "caching flows" not in again.stdout, again.stdout  # every stage found finished
    assert "'scenes_labelled': 0, 'scenes_skipped': 2" in again.stdout
    rerun = json.loads(storage.read_bytes(storage.join(out, "pipeline.json")))
    for name in ("flow", "pretrain", "posttrain", "supervised"):
        assert rerun["steps"][name]["skipped"] and rerun["steps"][name]["checkpoint"] == steps[name]["checkpoint"], name
    assert LabelSet(f"{out}/labels").checksum() == labels.checksum()


def test_ray_tasks_of_a_step_with_an_s3_output_get_the_drivers_s3_settings(ray_session, s3, monkeypatch, tmp_path):
    from jobs.config import Resources
    from jobs.remote import run_calls

    def written(target: str) -> str | None:  # a task: writes through the endpoint it was given
        import os

        from umvs.io import storage

        storage.write_bytes(target, b"from a task")
        return os.environ.get("AWS_REGION")

    monkeypatch.setenv("AWS_REGION", "eu-west-3")  # set after the session's Ray started its workers
    uri = s3.uri("tasks")
    calls = [{"target": f"{uri}/{index}.bin"} for index in range(2)]
    assert run_calls(written, calls, Resources(1, 0.0, 1.0), what="write", field="resources.t", targets=[uri]) == ["eu-west-3"] * 2
    assert [storage.read_bytes(call["target"]) for call in calls] == [b"from a task"] * 2
    here = [{"target": str(tmp_path / "0.bin")}]  # a local output: the tasks keep their nodes' own settings
    assert run_calls(written, here, Resources(1, 0.0, 1.0), what="write", field="resources.t", targets=[tmp_path]) != ["eu-west-3"]
    assert (tmp_path / "0.bin").read_bytes() == b"from a task"
