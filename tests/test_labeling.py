"""Tests of the pseudo-labelling job (labeling/) on real Ray Data (2 actors, CPU) and
of the post-training dataset (umvs.data.labels) over its output.

Data: the synthetic ``micro`` preset cut to 3 scenes x 4 views at 96x64 (labels at
1/4: 24x16), a randomly initialised tiny MVSNet (16 planes), T = 4.
"""

from __future__ import annotations

import collections
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from faults import run_python
from test_labelset import flip_64_bytes, without_sha256
from torch.utils.data import DataLoader

from labeling import (
    CRASH_EXIT_CODE,
    LabelJobConfig,
    LabelTracking,
    MCLabeler,
    load_label_model,
    resolve_checkpoint,
    run_label_job,
    view_seed,
)
from labeling.model import parse_run_spec
from labeling.staging import STAGING_DIR
from umvs.config import to_dict
from umvs.data.datasets import DatasetConfig, MVSDataset
from umvs.data.labels import WithPseudoLabels
from umvs.data.synthetic import generate, preset
from umvs.errors import ConfigError, DatasetFormatError, MissingFileError, ShapeError
from umvs.io import labelset, storage
from umvs.losses.self_training import uncertainty_mask
from umvs.models import CasMVSNetConfig, MVSNetConfig, build_model, mc_sample
from umvs.train import ray_instance
from umvs.train.checkpoint import checkpoint_hash, save_checkpoint
from umvs.train.tracking import local_tracking_uri, open_run

REPO = Path(__file__).resolve().parents[1]
T = 4
NUM_DEPTHS = 16
VIEWS_PER_SCENE = 4
SCENES = ("scan1", "scan2", "scan3")
LABEL_SHAPE = (16, 24)  # 1/4 of 64x96
OVERRIDES = {"num_views": 3}
#: torch threads of the actors (run_label_job's default) -- the direct runs use the same.
THREADS = 1


def mvsnet_checkpoint(folder: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    model = build_model("mvsnet", MVSNetConfig(num_depths=NUM_DEPTHS))
    torch.nn.init.normal_(model.aleatoric.conv5.weight, std=0.05)  # a σ² map that varies
    return save_checkpoint(folder, model=model, epoch=0, step=0, config={"model": {"name": "mvsnet", "mvsnet": {"num_depths": NUM_DEPTHS}}})


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "micro"
    generate(preset("micro", num_scenes=len(SCENES), num_views=VIEWS_PER_SCENE, lights=("neutral",)), root)
    return root / "test"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return mvsnet_checkpoint(tmp_path_factory.mktemp("stage1"), seed=0)


@pytest.fixture(scope="module")
def tracking(tmp_path_factory, checkpoint):
    """An MLflow store holding a stage-1 run that logged the checkpoint."""
    from mlflow.tracking import MlflowClient

    uri = local_tracking_uri(tmp_path_factory.mktemp("mlflow"))
    run_id = open_run(uri, "umvs-test", "pretrain-tiny", "pretrain", params={"model": {"name": "mvsnet"}})
    MlflowClient(uri).log_artifact(run_id, str(checkpoint), "checkpoint")
    return uri, run_id


@pytest.fixture(scope="module")
def uninterrupted(ray_session, data, tracking, tmp_path_factory):
    """One whole label job, the checkpoint given as its MLflow run, tracked."""
    uri, model_run = tracking
    out = tmp_path_factory.mktemp("labels") / "uninterrupted"
    result = run_label_job(
        f"runs:/{model_run}",
        data,
        out,
        LabelJobConfig(T=T, workers=2, batch_size=2),
        tracking=LabelTracking(uri=uri, experiment="umvs-test"),
        dataset_overrides=OVERRIDES,
        progress=False,
    )
    return result


def dataset(data: Path, **changes) -> MVSDataset:
    fields = {"root": str(data), "layout": "test", "num_views": 3, "num_depths": NUM_DEPTHS, "load_gt": False, **changes}
    return MVSDataset(DatasetConfig(**fields))


def scene_table(root: Path, scene: str) -> pa.Table:
    return pq.read_table(root / f"scene={scene}" / "part-0.parquet")


# --------------------------------------------------------------------------- the job


def test_job_writes_one_parquet_file_per_scene_readable_by_plain_pyarrow(uninterrupted, checkpoint):
    root = uninterrupted.root
    assert sorted(uninterrupted.labelled) == list(SCENES) and uninterrupted.skipped == []
    assert uninterrupted.views == len(SCENES) * VIEWS_PER_SCENE and uninterrupted.views_per_s > 0
    assert uninterrupted.workers == 2  # both actors of the pool produced rows
    assert sorted(p.name for p in root.iterdir()) == sorted([labelset.MANIFEST_FILE, *(f"scene={s}" for s in SCENES)])
    for scene in SCENES:
        table = scene_table(root, scene)
        assert table["ref_view"].to_pylist() == list(range(VIEWS_PER_SCENE))
        for name in ("depth", "uncertainty", "aleatoric_var", "certain_mask"):
            column = table[name].combine_chunks()
            assert column.type.extension_name == "arrow.fixed_shape_tensor"
            assert column.to_numpy_ndarray().shape == (VIEWS_PER_SCENE, *LABEL_SHAPE)
        assert set(table["height"].to_pylist()) == {LABEL_SHAPE[0]} and set(table["width"].to_pylist()) == {LABEL_SHAPE[1]}
        assert set(table["T"].to_pylist()) == {T} and set(table["seed"].to_pylist()) == {0}
        assert set(table["checkpoint_hash"].to_pylist()) == {checkpoint_hash(checkpoint)}
        assert all(len(src) == 2 for src in table["src_views"].to_pylist())
        depth_min, depth_max = table["depth_min"].to_numpy(), table["depth_max"].to_numpy()
        assert np.all(depth_min < depth_max)
    manifest = uninterrupted.manifest
    assert manifest["complete"] and manifest["num_rows"] == len(SCENES) * VIEWS_PER_SCENE
    assert manifest["expected_scenes"] == {s: VIEWS_PER_SCENE for s in SCENES}
    assert {s: r["depth_scale"] for s, r in manifest["scenes"].items()} == {s: 0.25 for s in SCENES}
    assert labelset.LabelSet(root).verify() == {s: manifest["scenes"][s]["checksum"] for s in SCENES}


def test_scene_files_are_written_on_workers_not_by_the_driver(uninterrupted):
    driver = f"{os.uname().nodename}:{os.getpid()}"
    writers = {scene: record["written_by"] for scene, record in uninterrupted.manifest["scenes"].items()}
    assert set(writers) == set(SCENES) and driver not in writers.values()
    assert not (uninterrupted.root / STAGING_DIR).exists()  # the staged views are gone once committed
    actors = {record["pid"] for record in uninterrupted.placement}
    assert len(actors) == 2 and os.getpid() not in actors
    assert all(record["resources"] == {"CPU": 1.0} and record["node_id"] for record in uninterrupted.placement)


def test_workers_0_labels_in_this_process_the_same_bytes_as_the_pool(uninterrupted, data, checkpoint, tmp_path):
    """``workers: 0``: no Ray, one labeller in the driver, the same scene files."""
    result = run_label_job(
        checkpoint, data, tmp_path / "local", LabelJobConfig(T=T, workers=0, batch_size=3), dataset_overrides=OVERRIDES, progress=False
    )
    assert result.label_set_id == uninterrupted.label_set_id and sorted(result.labelled) == list(SCENES)
    assert [record["pid"] for record in result.placement] == [os.getpid()] and result.workers == 1
    for scene in SCENES:
        mine, pool = (root / f"scene={scene}" / "part-0.parquet" for root in (result.root, uninterrupted.root))
        assert mine.read_bytes() == pool.read_bytes(), scene
    assert result.content_checksum == uninterrupted.content_checksum
    assert not (result.root / STAGING_DIR).exists()


def test_the_certain_mask_measures_u_in_the_unit_post_training_does(uninterrupted, data, checkpoint, tmp_path):
    """With U in squared depth-plane intervals (the demo's post-training), the set's
    certain mask is ``exp(-U / interval²) > ξ`` of each view's planes: the pixels that
    post-training trains on. The labels are the same; the identity says the unit (a
    set in the paper's depth units keeps the identity it had before the unit existed)."""
    xi = 0.99
    config = LabelJobConfig(T=T, workers=0, xi=xi, uncertainty_unit="interval")
    result = run_label_job(checkpoint, data, tmp_path / "interval", config, dataset_overrides=OVERRIDES, progress=False)
    assert "uncertainty_unit" not in uninterrupted.manifest["identity"]["label"]
    assert result.manifest["identity"]["label"]["uncertainty_unit"] == "interval"
    assert result.label_set_id != uninterrupted.label_set_id
    mine, paper = labelset.LabelSet(result.root), labelset.LabelSet(uninterrupted.root)
    planes = dataset(data)
    kept = {"interval": 0, "depth": 0}
    for index, item in enumerate(planes.items):
        label, reference = mine.get(item.scene, item.ref_view), paper.get(item.scene, item.ref_view)
        np.testing.assert_array_equal(label["uncertainty"], reference["uncertainty"])
        U, interval = torch.from_numpy(label["uncertainty"])[None], planes[index]["depth_interval"].reshape(1)
        np.testing.assert_array_equal(label["certain_mask"], uncertainty_mask(U, xi, interval)[0].numpy())
        kept["interval"] += int(label["certain_mask"].sum())
        kept["depth"] += int(uncertainty_mask(U, xi)[0].sum())
    assert kept["interval"] > kept["depth"]  # planes wider than one depth unit: fewer pixels uncertain


def test_a_label_set_on_an_s3_server_is_written_by_the_actors_resumes_and_reads_there(s3, uninterrupted, data, checkpoint):
    """``out`` an ``s3://`` URI (a real S3 server on loopback): the actors stage and write
    there, the driver commits the manifest there, and the files are the bytes the same
    job writes to disk; a resumed job relabels a damaged scene to the same bytes; the
    post-training dataset reads the set from there."""
    uri = s3.uri("labels")
    result = run_label_job(checkpoint, data, uri, LabelJobConfig(T=T, workers=2, batch_size=2), dataset_overrides=OVERRIDES, progress=False)
    assert result.root == uri and sorted(result.labelled) == list(SCENES) and result.workers == 2
    driver = f"{os.uname().nodename}:{os.getpid()}"
    assert driver not in {record["written_by"] for record in result.manifest["scenes"].values()}
    local = {scene: labelset.scene_file(uninterrupted.root, scene).read_bytes() for scene in SCENES}
    assert {scene: storage.read_bytes(labelset.scene_file(uri, scene)) for scene in SCENES} == local
    assert result.content_checksum == uninterrupted.content_checksum and not storage.exists(storage.join(uri, STAGING_DIR))

    damaged = labelset.scene_file(uri, "scan3")
    storage.write_bytes(damaged, storage.read_bytes(damaged)[:-64] + bytes(64))
    storage.write_bytes(storage.join(uri, STAGING_DIR, "scene=scan1", "00000000.npz"), b"left by a killed run")
    in_process = LabelJobConfig(T=T, workers=0, batch_size=3)
    resumed = run_label_job(checkpoint, data, uri, in_process, dataset_overrides=OVERRIDES, progress=False)
    assert list(resumed.damaged) == ["scan3"] and resumed.labelled == ["scan3"] and sorted(resumed.skipped) == ["scan1", "scan2"]
    assert {scene: storage.read_bytes(labelset.scene_file(uri, scene)) for scene in SCENES} == local
    assert not storage.exists(storage.join(uri, STAGING_DIR))

    wrapped = WithPseudoLabels(dataset(data, num_views=2), uri)
    sample = wrapped[5]
    label = labelset.LabelSet(uninterrupted.root).get(sample["scene"], sample["ref_view"])
    np.testing.assert_array_equal(sample["pseudo_depth"].numpy(), label["depth"])


def test_labels_equal_the_mc_sampler_run_directly(uninterrupted, data, checkpoint):
    model = build_model("mvsnet", MVSNetConfig(num_depths=NUM_DEPTHS))
    model.load_state_dict(torch.load(checkpoint, weights_only=True)["model"])
    model.eval()
    reader = labelset.LabelSet(uninterrupted.root)
    views = dataset(data)
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        for index, item in enumerate(views.items):
            sample = views[index]
            result = mc_sample(
                model,
                sample["images"][None],
                sample["K"][None],
                sample["world_to_cam"][None],
                sample["depth_values"][None],
                T=T,
                seed=[view_seed(0, item.scene, item.ref_view)],
            )
            label = reader.get(item.scene, item.ref_view)
            np.testing.assert_array_equal(label["depth"], result.mean[0].numpy())
            np.testing.assert_array_equal(label["uncertainty"], result.uncertainty[0].numpy())
            np.testing.assert_array_equal(label["aleatoric_var"], result.aleatoric_var[0].numpy())
            np.testing.assert_array_equal(label["certain_mask"], uncertainty_mask(result.uncertainty, 0.3)[0].numpy())
            assert label["src_views"].tolist() == list(item.src_views)
            assert label["depth_min"] == pytest.approx(float(sample["depth_values"][0]))
    finally:
        torch.set_num_threads(threads)
    assert float(np.std(label["uncertainty"])) > 0  # MC-Dropout made the samples differ


def test_killed_job_resumes_with_every_view_once_and_identical_content(ray_session, uninterrupted, data, checkpoint, tmp_path):
    out = tmp_path / "resumed"
    address = ray_session.get_runtime_context().gcs_address
    script = (
        "import ray\n"
        f"ray.init(address={address!r}, log_to_driver=False)\n"
        "from labeling import LabelJobConfig, run_label_job\n"
        f"run_label_job({str(checkpoint)!r}, {str(data)!r}, {str(out)!r}, LabelJobConfig(T={T}, workers=2),\n"
        f"              dataset_overrides={OVERRIDES!r}, progress=False, crash_after_scenes=1)\n"
        "print('not reached')\n"
    )
    env = {**os.environ, **ray_instance.private_env()}  # the session's Ray is private: its token
    killed = run_python(script, cwd=REPO, env=env, timeout_s=180)
    assert killed.returncode == CRASH_EXIT_CODE, killed.stderr[-4000:]
    assert "not reached" not in killed.stdout
    first = labelset.read_manifest(out)
    assert len(first["scenes"]) == 1 and not first.get("complete")
    (done,) = first["scenes"]
    pending = [s for s in SCENES if s != done]
    # debris of a harder kill: a half-written temp file, and a whole file never recorded
    # (a worker may also have written a pending scene's file, or staged some of its views)
    temp = labelset.scene_dir(out, pending[0]) / ".part-0.deadbeef.tmp.parquet"
    temp.parent.mkdir(exist_ok=True)
    temp.write_bytes(b"half a file")
    shutil.rmtree(labelset.scene_dir(out, pending[1]), ignore_errors=True)
    shutil.copytree(labelset.scene_dir(out, done), labelset.scene_dir(out, pending[1]))
    done_bytes = labelset.scene_file(out, done).read_bytes()

    resumed = run_label_job(checkpoint, data, out, LabelJobConfig(T=T, workers=2), dataset_overrides=OVERRIDES, progress=False)

    assert resumed.skipped == [done] and sorted(resumed.labelled) == pending
    assert resumed.views == len(pending) * VIEWS_PER_SCENE
    assert labelset.scene_file(out, done).read_bytes() == done_bytes  # committed scene untouched
    assert not temp.exists() and not (out / STAGING_DIR).exists()
    table = pq.read_table(out)  # the whole set, plain pyarrow
    pairs = collections.Counter(zip(table["scene"].to_pylist(), table["ref_view"].to_pylist()))
    assert pairs == collections.Counter({(s, v): 1 for s in SCENES for v in range(VIEWS_PER_SCENE)})
    reference = uninterrupted.manifest
    assert {s: r["checksum"] for s, r in resumed.manifest["scenes"].items()} == {s: r["checksum"] for s, r in reference["scenes"].items()}
    assert resumed.manifest["content_checksum"] == reference["content_checksum"]
    assert resumed.manifest["label_set_id"] == reference["label_set_id"]
    for scene in SCENES:
        a, b = labelset.read_scene(out, scene), labelset.read_scene(uninterrupted.root, scene)
        for name in ("depth", "uncertainty", "aleatoric_var", "certain_mask"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert labelset.scene_file(out, scene).read_bytes() == labelset.scene_file(uninterrupted.root, scene).read_bytes()
    again = run_label_job(checkpoint, data, out, LabelJobConfig(T=T, workers=2), dataset_overrides=OVERRIDES, progress=False)
    assert again.labelled == [] and again.views == 0 and sorted(again.skipped) == list(SCENES)


def test_resume_relabels_a_committed_scene_with_64_flipped_bytes_to_identical_bytes(
    ray_session, uninterrupted, data, checkpoint, tmp_path, caplog
):
    out = tmp_path / "damaged"
    shutil.copytree(uninterrupted.root, out)
    flip_64_bytes(labelset.scene_file(out, "scan2"))
    assert pq.ParquetFile(labelset.scene_file(out, "scan2")).metadata.num_rows == VIEWS_PER_SCENE  # the footer still agrees

    with caplog.at_level(logging.WARNING, logger="labeling.job"):
        resumed = run_label_job(checkpoint, data, out, LabelJobConfig(T=T, workers=2), dataset_overrides=OVERRIDES, progress=False)

    assert list(resumed.damaged) == ["scan2"] and "SHA-256" in resumed.damaged["scan2"]
    assert any("scene scan2 is damaged" in record.getMessage() for record in caplog.records)
    assert resumed.labelled == ["scan2"] and sorted(resumed.skipped) == ["scan1", "scan3"]
    summary = resumed.summary()
    assert list(summary["scenes_damaged"]) == ["scan2"] and summary["complete"]
    assert summary["content_checksum"] == uninterrupted.summary()["content_checksum"] == uninterrupted.manifest["content_checksum"]
    for scene in SCENES:
        assert labelset.scene_file(out, scene).read_bytes() == labelset.scene_file(uninterrupted.root, scene).read_bytes()
        ours, theirs = resumed.manifest["scenes"][scene], uninterrupted.manifest["scenes"][scene]
        assert (ours["sha256"], ours["checksum"]) == (theirs["sha256"], theirs["checksum"])

    # a set written before files had a SHA-256 resumes as it is and gains them
    without_sha256(out)
    again = run_label_job(checkpoint, data, out, LabelJobConfig(T=T, workers=2), dataset_overrides=OVERRIDES, progress=False)
    assert again.labelled == [] and again.damaged == {} and again.content_checksum == summary["content_checksum"]
    assert {s: r["sha256"] for s, r in labelset.read_manifest(out)["scenes"].items()} == {
        s: r["sha256"] for s, r in uninterrupted.manifest["scenes"].items()
    }


def test_mlflow_run_has_params_metrics_images_and_manifest_linked_to_model_run(uninterrupted, tracking):
    from mlflow.tracking import MlflowClient

    uri, model_run = tracking
    client = MlflowClient(uri)
    run = client.get_run(uninterrupted.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["label.T"] == str(T) and run.data.params["execution.workers"] == "2"
    assert run.data.tags["umvs.stage"] == "label" and run.data.tags["umvs.model_run_id"] == model_run
    assert run.data.tags["mlflow.parentRunId"] == model_run
    assert run.data.tags["umvs.label_set.checksum"] == uninterrupted.manifest["content_checksum"]
    assert run.data.metrics["views_per_s"] > 0 and run.data.metrics["views"] == len(SCENES) * VIEWS_PER_SCENE
    assert len(client.get_metric_history(run.info.run_id, "scene_compute_s")) == len(SCENES)

    def files(path=None):
        out = []
        for info in client.list_artifacts(run.info.run_id, path):
            out += files(info.path) if info.is_dir else [info.path]
        return out

    artifacts = set(files())
    assert f"label_set/{labelset.MANIFEST_FILE}" in artifacts
    assert {"histograms/uncertainty.json", "histograms/uncertainty.png"} <= artifacts
    # 3 scenes x depth/U/mask as MLflow images: one key per map, one step per scene
    samples = [Path(a).name.split("+") for a in artifacts if a.startswith("images/") and a.endswith(".png")]
    assert sorted({key for key, *_ in samples}) == ["labels~depth", "labels~mask", "labels~uncertainty"]
    assert len(samples) == 3 * 3 and len({step for _, _, step, *_ in samples}) == 3
    manifest = uninterrupted.manifest
    assert manifest["mlflow"]["run_id"] == uninterrupted.run_id
    assert manifest["checkpoint"]["run_id"] == model_run and manifest["checkpoint"]["spec"] == f"runs:/{model_run}"
    total = sum(sum(r["u_hist"]) for r in manifest["scenes"].values())
    assert total == len(SCENES) * VIEWS_PER_SCENE * LABEL_SHAPE[0] * LABEL_SHAPE[1]


# --------------------------------------------------------------------------- the post-training dataset


def test_post_training_dataset_reads_the_label_set(uninterrupted, data):
    base = dataset(data, num_views=2)  # other source views than labelling used: labels go by (scene, ref_view)
    wrapped = WithPseudoLabels(base, uninterrupted.root)
    assert len(wrapped) == len(base) and wrapped.scans == base.scans and wrapped.items == base.items
    assert wrapped.provides_gt == base.provides_gt
    wrapped.set_epoch(3)
    assert base.epoch == 3
    reader = labelset.LabelSet(uninterrupted.root)
    sample = wrapped[5]
    label = reader.get(sample["scene"], sample["ref_view"])
    assert sample["pseudo_depth"].shape == LABEL_SHAPE and sample["pseudo_depth"].dtype == torch.float32
    assert sample["uncertainty"].dtype == torch.float32 and sample["certain_mask"].dtype == torch.bool
    assert sample["index"].dtype == torch.int64 and int(sample["index"]) == 5
    np.testing.assert_array_equal(sample["pseudo_depth"].numpy(), label["depth"])
    np.testing.assert_array_equal(sample["certain_mask"].numpy(), label["certain_mask"])
    batch = next(iter(DataLoader(wrapped, batch_size=4, shuffle=False)))
    assert batch["pseudo_depth"].shape == (4, *LABEL_SHAPE) and batch["index"].tolist() == [0, 1, 2, 3]


def test_post_training_dataset_names_missing_labels_and_wrong_resolution(uninterrupted, data, tmp_path):
    partial = tmp_path / "partial"
    shutil.copytree(uninterrupted.root, partial)
    labelset.write_manifest(partial, labelset.forget_scenes(labelset.read_manifest(partial), ["scan2"]))
    with pytest.raises(MissingFileError, match=r"4 without: scan2 view 0, scan2 view 1"):
        WithPseudoLabels(dataset(data), partial)
    smaller = WithPseudoLabels(dataset(data, resize_to=(64, 32)), uninterrupted.root)
    with pytest.raises(ShapeError, match=r"\(8, 16\) \(scale 0.25 of the 64x32 images\), got \(16, 24\)"):
        smaller[0]


def changed_depths(root: Path, scene: str, count: int) -> None:
    """Rewrite ``scene``'s file (a valid one) with ``count`` depth values changed and
    the manifest left as it was."""
    labels = labelset.read_scene(root, scene)
    labels.depth.reshape(-1)[:count] += 1.0
    labelset.write_scene(root, labels)


def test_post_training_dataset_refuses_a_damaged_set_naming_the_file_and_the_manifest(uninterrupted, data, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(uninterrupted.root, damaged)
    changed_depths(damaged, "scan2", 92)
    with pytest.raises(DatasetFormatError) as error:
        WithPseudoLabels(dataset(data), damaged)
    assert error.value.path == str(labelset.scene_file(damaged, "scan2"))
    assert str(damaged / labelset.MANIFEST_FILE) in str(error.value) and "SHA-256" in str(error.value)
    # a set without SHA-256s (written before them) opens, and the damaged scene fails when read
    without_sha256(damaged)
    wrapped = WithPseudoLabels(dataset(data), damaged)
    assert wrapped[0]["scene"] == "scan1"
    scan2 = next(i for i, item in enumerate(wrapped.items) if item.scene == "scan2")
    with pytest.raises(DatasetFormatError, match="content with the checksum .*_manifest.json records"):
        wrapped[scan2]


def test_posttrain_job_exits_2_on_a_damaged_label_set_before_training(uninterrupted, tmp_path, capsys):
    from jobs import posttrain

    out = tmp_path / "pipeline"
    shutil.copytree(uninterrupted.root, out / "labels")
    changed_depths(out / "labels", "scan1", 92)
    code = posttrain.main(["--config", "micro", "--out", str(out), "--data", str(tmp_path / "no-data"), "--init", "none.pt"])
    assert code == 2
    assert "scene=scan1/part-0.parquet: expected the SHA-256" in capsys.readouterr().err


# --------------------------------------------------------------------------- bad input


def test_checkpoint_of_another_backbone_is_refused_before_anything_is_written(data, checkpoint, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match="the backbone of the checkpoint .* \\('mvsnet'\\), got 'casmvsnet'"):
        run_label_job(checkpoint, data, out, LabelJobConfig(T=T), model="casmvsnet", progress=False)
    cascade = build_model("casmvsnet", CasMVSNetConfig(ndepths=(16, 8, 8)))
    wrong = save_checkpoint(
        tmp_path / "wrong", model=cascade, epoch=0, step=0, config={"model": {"name": "mvsnet", "mvsnet": {"num_depths": 16}}}
    )
    with pytest.raises(DatasetFormatError, match="expected the parameters of MVSNet, found missing: .*unexpected: "):
        run_label_job(wrong, data, out, LabelJobConfig(T=T), progress=False)
    bare = tmp_path / "bare.pt"
    torch.save({"model": cascade.backbone.state_dict()}, bare)  # a public cascade-stereo checkpoint
    with pytest.raises(DatasetFormatError, match=f"{bare}: expected the parameters of MVSNet"):
        run_label_job(bare, data, out, LabelJobConfig(T=T), model="mvsnet", progress=False)
    with pytest.raises(ConfigError, match="describes no network"):
        run_label_job(bare, data, out, LabelJobConfig(T=T), progress=False)
    assert not out.exists()


def test_dataset_with_a_missing_view_is_refused_before_anything_is_written(data, checkpoint, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(data, broken)
    (broken / "scan2" / "images" / "00000002.jpg").unlink()
    out = tmp_path / "out"
    with pytest.raises(MissingFileError, match=r"scan2/images/00000002.jpg: expected the image of view 2"):
        run_label_job(checkpoint, broken, out, LabelJobConfig(T=T), dataset_overrides=OVERRIDES, progress=False)
    assert not out.exists()


def test_output_holding_a_label_set_of_another_checkpoint_is_not_overwritten(uninterrupted, data, tmp_path):
    other = mvsnet_checkpoint(tmp_path / "other", seed=1)
    before = {p: p.read_bytes() for p in uninterrupted.root.rglob("*") if p.is_file()}
    with pytest.raises(labelset.LabelSetMismatchError, match="checkpoint_hash: "):
        run_label_job(other, data, uninterrupted.root, LabelJobConfig(T=T), dataset_overrides=OVERRIDES, progress=False)
    with pytest.raises(labelset.LabelSetMismatchError, match="label.T: 4 in the label set, 5 in this job"):
        run_label_job(
            f"runs:/{uninterrupted.manifest['checkpoint']['run_id']}",
            data,
            uninterrupted.root,
            LabelJobConfig(T=5),
            tracking=LabelTracking(uri=uninterrupted.manifest["mlflow"]["tracking_uri"]),
            dataset_overrides=OVERRIDES,
            progress=False,
        )
    assert {p: p.read_bytes() for p in uninterrupted.root.rglob("*") if p.is_file()} == before


def test_bad_options_raise_config_errors(data, checkpoint, tmp_path):
    with pytest.raises(ConfigError, match="workers"):
        run_label_job(checkpoint, data, tmp_path / "o", LabelJobConfig(workers=-1))
    with pytest.raises(ConfigError, match="field T"):
        run_label_job(checkpoint, data, tmp_path / "o", LabelJobConfig(T=0))
    with pytest.raises(ConfigError, match="dataset.light"):
        run_label_job(checkpoint, data, tmp_path / "o", dataset_overrides={"light": "random"})
    with pytest.raises(ConfigError, match="cascade.*'full' for a mvsnet checkpoint"):
        run_label_job(checkpoint, data, tmp_path / "o", LabelJobConfig(cascade="stage1"))
    with pytest.raises(ConfigError, match="cascade"):
        run_label_job(checkpoint, data, tmp_path / "o", LabelJobConfig(cascade="exact"))
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- checkpoints


def test_resolve_checkpoint_from_path_folder_and_mlflow_run(checkpoint, tracking):
    uri, run_id = tracking
    assert resolve_checkpoint(str(checkpoint)).path == checkpoint.resolve()
    assert resolve_checkpoint(str(checkpoint.parent)).path == checkpoint.resolve()
    for spec in (f"runs:/{run_id}", run_id, f"runs:/{run_id}/checkpoint/checkpoint.pt"):
        resolved = resolve_checkpoint(spec, uri)
        assert resolved.run_id == run_id and resolved.path.read_bytes() == checkpoint.read_bytes()
        resolved.cleanup()
        assert not resolved.path.exists()
    assert parse_run_spec(str(checkpoint)) is None
    with pytest.raises(ConfigError, match="tracking_uri"):
        resolve_checkpoint(f"runs:/{run_id}")
    with pytest.raises(MissingFileError, match="runs:/0{32}/checkpoint/checkpoint.pt"):
        resolve_checkpoint("0" * 32, uri)
    with pytest.raises(MissingFileError, match="a checkpoint file"):
        resolve_checkpoint(str(checkpoint.parent / "nothing.pt"))


def test_cascade_labels_are_at_full_resolution_without_ray(data, tmp_path):
    """The actor class runs in one process too; CasMVSNet labels its finest stage."""
    torch.manual_seed(0)
    cascade = build_model("casmvsnet", CasMVSNetConfig(ndepths=(16, 8, 8)))
    path = save_checkpoint(
        tmp_path, model=cascade, epoch=0, step=0, config={"model": {"name": "casmvsnet", "casmvsnet": to_dict(cascade.backbone.config)}}
    )
    label_model = load_label_model(path)
    assert label_model.name == "casmvsnet" and label_model.aleatoric_trained
    config = DatasetConfig(root=str(data), layout="test", num_views=3, num_depths=48, num_stages=3, load_gt=False, scans=("scan1",))
    worker = MCLabeler(label_model.name, label_model.backbone_config, label_model.state_dict, to_dict(config), {"T": 2})
    rows = worker(
        {
            "index": np.array([0, 1]),
            "scene": np.array(["scan1", "scan1"], dtype=object),
            "ref_view": np.array([0, 1]),
            "view_seed": np.array([5, 6]),
        }
    )
    assert rows["height"].tolist() == [64, 64] and rows["width"].tolist() == [96, 96]
    assert len(rows["depth"][0]) == 64 * 96 * 4
    cheap = MCLabeler(label_model.name, label_model.backbone_config, label_model.state_dict, to_dict(config), {"T": 2, "cascade": "stage1"})
    cheap_rows = cheap(
        {"index": np.array([0]), "scene": np.array(["scan1"], dtype=object), "ref_view": np.array([0]), "view_seed": np.array([5])}
    )
    assert len(cheap_rows["depth"][0]) == 64 * 96 * 4  # the stage-1 mode labels the same resolution
    with pytest.raises(DatasetFormatError, match="the data changed while labelling"):
        worker({"index": np.array([0]), "scene": np.array(["scan1"], dtype=object), "ref_view": np.array([3]), "view_seed": np.array([1])})


def test_dataset_config_follows_the_layout_and_the_checkpoints_training_data(data, tmp_path):
    from labeling import label_dataset_config

    torch.manual_seed(0)
    model = build_model("mvsnet", MVSNetConfig(num_depths=NUM_DEPTHS))
    trained = {
        "model": {"name": "mvsnet", "mvsnet": {"num_depths": NUM_DEPTHS}},
        "data": {"train": {"num_views": 3, "interval_scale": 1.06, "light": "random", "load_gt": True}},
    }
    label_model = load_label_model(save_checkpoint(tmp_path, model=model, epoch=0, step=0, config=trained))
    train_layout = label_dataset_config(data.parent / "dtu_train", label_model)
    assert (train_layout.layout, train_layout.num_views, train_layout.interval_scale, train_layout.num_depths) == (
        "dtu_train",
        3,
        1.06,
        NUM_DEPTHS,
    )
    assert train_layout.light == 0 and not train_layout.load_gt  # the only light on disk; labels never read ground truth
    assert len(MVSDataset(train_layout).items) == len(SCENES) * VIEWS_PER_SCENE  # one item per (scene, ref_view)
    test_layout = label_dataset_config(data, label_model, {"num_views": 2})
    assert (test_layout.layout, test_layout.num_views) == ("test", 2)
    with pytest.raises(DatasetFormatError, match="holds dtu_train/ and test/"):
        label_dataset_config(data.parent, label_model)
