"""MLflow as its users use it (issue #16): maps as stepped images (the UI's slider),
system metrics on every run, lineage tags, the pipeline's final model registered and
loadable from ``models:/``, ``models:/`` and ``runs:/`` wherever a checkpoint is, and
``umvs label`` tracked by default.

The unit tests use a SQLite store in ``tmp_path`` and start no Ray; the chain tests
read the MLflow content of the session's ``chain`` (the micro demo on the two-node
cluster, logged to its tracking server)."""

from __future__ import annotations

import dataclasses
import inspect
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from umvs.errors import ConfigError, MissingFileError
from umvs.models import build_model
from umvs.models.config import MVSNetConfig
from umvs.train import tracking
from umvs.train.checkpoint import checkpoint_hash, save_checkpoint
from umvs.train.loading import checkpoint_lineage, load_model, network_spec, resolve_checkpoint
from umvs.train.tracking import (
    TAG_CHECKPOINT,
    TAG_CHECKPOINT_HASH,
    TAG_CHECKPOINT_RUN,
    TAG_FLOW_CACHE_MODEL_HASH,
    TAG_LABEL_SET_CHECKSUM,
    TAG_LABEL_SET_ID,
    TAG_PARENT,
    MLflowTracker,
    NullTracker,
    close_run,
    open_run,
    register_model,
)

#: The smallest MVSNet the backbone takes (D a multiple of the 3D U-Net's stride 8).
TINY = MVSNetConfig(num_depths=8, feature_channels=4, unet_base_channels=1)
#: The chain's training steps.
TRAINED = ("flow", "pretrain", "posttrain", "supervised")
#: System metrics MLflow's CPU monitor always logs (no GPU on the test machines).
CPU_METRICS = ("cpu_utilization_percentage", "system_memory_usage_megabytes")


@pytest.fixture
def store(tmp_path) -> str:
    return tracking.local_tracking_uri(tmp_path / "store")


def tiny_checkpoint(folder: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    model = build_model("mvsnet", TINY)
    return save_checkpoint(folder, model=model, epoch=0, step=0, config={}, network=network_spec("mvsnet", model.backbone.config))


def files(client: MlflowClient, run_id: str, path: str | None = None) -> list[str]:
    out: list[str] = []
    for info in client.list_artifacts(run_id, path):
        out += files(client, run_id, info.path) if info.is_dir else [info.path]
    return out


def stepped_images(client: MlflowClient, run_id: str) -> dict[str, set[int]]:
    """``{key: steps}`` of a run's images logged with a key (MLflow writes
    ``images/<key with / as ~>+step+<step>+timestamp+…`` as PNG and a WebP thumbnail)."""
    found: dict[str, set[int]] = {}
    for path in files(client, run_id, "images"):
        if path.endswith(".png"):
            key, _, step, *_ = Path(path).name.split("+")
            found.setdefault(key.replace("~", "/"), set()).add(int(step))
    return found


# --------------------------------------------------------------------------- images


def test_maps_are_images_with_a_key_and_a_step_and_figures_stay_artifacts(store):
    run_id = open_run(store, "tests", "images", "pretrain", {}, system_metrics=False)
    tracker = MLflowTracker(store, run_id)
    panel = np.linspace(0.0, 1.0, 6 * 8 * 3, dtype=np.float32).reshape(6, 8, 3)
    for epoch in range(3):
        tracker.log_image(panel, key="val/scan1:0", step=epoch)
    tracker.log_image((panel[..., 0] * 255).astype(np.uint8), key="labels/depth", step=7)
    tracker.log_image_artifact(panel, "histograms/uncertainty.png")
    close_run(store, run_id)

    client = MlflowClient(store)
    assert stepped_images(client, run_id) == {"val/scan1_0": {0, 1, 2}, "labels/depth": {7}}
    assert client.get_run(run_id).data.tags["mlflow.loggedImages"] == "True"  # the UI's image tab
    assert "histograms/uncertainty.png" in files(client, run_id)
    with pytest.raises(ValueError, match=r"\(H, W\) grey or \(H, W, 3\) RGB"):
        tracking.image_uint8(np.zeros((2, 3, 4)))


def test_null_tracker_takes_every_call_the_mlflow_tracker_takes():
    for name, method in inspect.getmembers(MLflowTracker, inspect.isfunction):
        if not name.startswith("_"):
            assert inspect.signature(getattr(NullTracker, name)) == inspect.signature(method), name
    NullTracker().log_image(np.zeros((2, 2)), key="k", step=0)


# --------------------------------------------------------------------------- system metrics


def test_a_run_records_system_metrics_even_when_shorter_than_the_interval(store, monkeypatch):
    run_id = open_run(store, "tests", "short", "label", {})
    time.sleep(0.2)
    close_run(store, run_id)
    client = MlflowClient(store)
    metrics = client.get_run(run_id).data.metrics
    assert all(metrics.get(f"system/{name}", -1) >= 0 for name in CPU_METRICS), sorted(metrics)

    # the same run resumed: its samples continue the steps, and it ends with a sample again
    assert open_run(store, "tests", "short", "label", {}) == run_id
    close_run(store, run_id)
    steps = [m.step for m in client.get_metric_history(run_id, "system/cpu_utilization_percentage")]
    assert steps == sorted(set(steps)) and len(steps) >= 2

    monkeypatch.setenv(tracking.SYSTEM_METRICS_SWITCH, "false")
    quiet = open_run(store, "tests", "off", "label", {})
    close_run(store, quiet)
    assert not [k for k in client.get_run(quiet).data.metrics if k.startswith("system/")]


# --------------------------------------------------------------------------- models and specs


def test_a_registered_model_loads_from_models_uri_and_resolves_as_a_checkpoint(store, tmp_path, monkeypatch, capfd):
    checkpoint = tiny_checkpoint(tmp_path / "ckpt")
    run_id = open_run(store, "tests", "posttrain", "posttrain", {}, system_metrics=False)
    close_run(store, run_id)
    first = register_model(store, run_id, "tiny", checkpoint, tags={"umvs.pipeline_run": "p1"})
    assert first == {
        "name": "tiny",
        "version": "1",
        "model_uri": "models:/tiny/1",
        "checkpoint_hash": checkpoint_hash(checkpoint),
        "new": True,
    }
    assert "Downloading artifacts" not in capfd.readouterr().err  # no tqdm bar redrawn into a log
    assert register_model(store, run_id, "tiny", checkpoint)["new"] is False  # the same weights: no second version
    second = register_model(store, run_id, "tiny", tiny_checkpoint(tmp_path / "other", seed=1))
    assert second["version"] == "2"

    import mlflow.pytorch
    from mlflow.models import get_model_info

    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)  # how a user points mlflow's functions at a store
    network = mlflow.pytorch.load_model("models:/tiny/1")
    expected = load_model(checkpoint).model.state_dict()
    assert network.state_dict().keys() == expected.keys()
    assert all(torch.equal(network.state_dict()[k], v) for k, v in expected.items())
    signature = get_model_info("models:/tiny/1").signature
    assert signature.inputs.input_names() == ["images", "K", "world_to_cam", "depth_values"]
    assert "log_var" in signature.outputs.input_names()

    client = MlflowClient(store)
    version = client.get_model_version("tiny", "1")
    assert version.run_id == run_id and version.tags["umvs.pipeline_run"] == "p1"
    client.set_registered_model_alias("tiny", "champion", "2")
    for spec, weights in (("models:/tiny/1", first), ("models:/tiny/latest", second), ("models:/tiny@champion", second)):
        resolved = resolve_checkpoint(spec, store)
        try:
            assert checkpoint_hash(resolved.path) == weights["checkpoint_hash"] and resolved.run_id == run_id, spec
        finally:
            resolved.cleanup()
        assert not resolved.path.exists()
    assert load_model("models:/tiny/1", tracking_uri=store).checkpoint_hash == first["checkpoint_hash"]
    lineage = checkpoint_lineage("models:/tiny/1", store)
    assert lineage == {TAG_CHECKPOINT: "models:/tiny/1", TAG_CHECKPOINT_RUN: run_id, TAG_CHECKPOINT_HASH: first["checkpoint_hash"]}


def test_bad_model_specs_name_what_is_wrong(store):
    with pytest.raises(ConfigError, match="tracking URI"):
        resolve_checkpoint("models:/tiny/1")
    with pytest.raises(ConfigError, match="models:/<name>/<version>"):
        resolve_checkpoint("models:/tiny", store)
    with pytest.raises(MissingFileError, match="models:/nothing/3"):
        resolve_checkpoint("models:/nothing/3", store)
    with pytest.raises(MissingFileError, match="a version of the registered model 'nothing'"):
        resolve_checkpoint("models:/nothing/latest", store)


def test_mlflow_specs_stay_specs_in_a_training_config(tmp_path, store):
    from umvs.train.config import preset
    from umvs.train.flows import write_flow_manifest
    from umvs.train.trainer import absolute_paths, lineage_tags

    run_id = "0123456789abcdef0123456789abcdef"
    base = preset("tiny_cpu", "posttrain")
    for spec in (f"runs:/{run_id}", run_id, "models:/tiny/2"):
        assert absolute_paths(dataclasses.replace(base, init_checkpoint=spec)).init_checkpoint == spec

    checkpoint = tiny_checkpoint(tmp_path / "ckpt")
    cache = tmp_path / "flow_cache"
    write_flow_manifest(str(cache), 0.25, "f" * 64, pairs=0)
    config = dataclasses.replace(
        base,
        init_checkpoint=str(checkpoint),
        data=dataclasses.replace(base.data, flow_cache=str(cache), label_set=None),
        runtime=dataclasses.replace(base.runtime, mlflow_uri=store),
    )
    tags = lineage_tags(config)
    assert tags[TAG_CHECKPOINT] == str(checkpoint) and tags[TAG_CHECKPOINT_HASH] == checkpoint_hash(checkpoint)
    assert TAG_CHECKPOINT_RUN not in tags  # a plain path names no run: the pipeline adds it
    assert tags[TAG_FLOW_CACHE_MODEL_HASH] == "f" * 64


def test_umvs_label_tracks_by_default(tmp_path, monkeypatch):
    from jobs.cli import build_parser
    from jobs.label import label_tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    out = tmp_path / "outputs" / "labels"
    args = build_parser().parse_args(["label", "--checkpoint", "c.pt", "--data", "d", "--out", str(out)])
    assert not args.no_tracking and args.mlflow_uri is None
    assert label_tracking_uri(args.out, args.mlflow_uri) == f"sqlite:///{tmp_path / 'outputs' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert label_tracking_uri(args.out, None) == "http://127.0.0.1:5000"
    assert label_tracking_uri(args.out, "sqlite:////x/mlflow.db") == "sqlite:////x/mlflow.db"
    assert build_parser().parse_args(["label", "--checkpoint", "c", "--data", "d", "--out", "o", "--no-tracking"]).no_tracking


# --------------------------------------------------------------------------- the session's chain


def chain_runs(chain) -> tuple[MlflowClient, dict]:
    """The chain's client and its runs by stage (evaluate: by evaluated model)."""
    client = MlflowClient(chain["tracking_uri"])
    parent = client.get_run(chain["parent_run_id"])
    children = client.search_runs([parent.info.experiment_id], filter_string=f"tags.`{TAG_PARENT}` = '{chain['parent_run_id']}'")
    runs = {"pipeline": parent}
    for run in children:
        stage = run.data.tags["umvs.stage"]
        runs[f"evaluate/{run.data.tags['umvs.evaluated_model']}" if stage == "evaluate" else stage] = run
    return client, runs


def test_chain_runs_record_system_metrics_lineage_and_stepped_maps(chain):
    client, runs = chain_runs(chain)
    steps = chain["steps"]
    for name, run in runs.items():
        metrics = run.data.metrics
        # a training's workers record one monitor per machine they ran on (the cluster's two
        # nodes share this one); the other steps, their driver
        hosts = {w["host"] for w in steps[name]["placement"]} if name in TRAINED else {None}
        prefixes = [f"system/node{rank}/" for rank in range(len(hosts))] if len(hosts) > 1 else ["system/"]
        for prefix in prefixes:
            assert all(f"{prefix}{m}" in metrics for m in CPU_METRICS), (name, sorted(metrics))

    pretrain_hash = checkpoint_hash(steps["pretrain"]["checkpoint"])
    pretrain = runs["pretrain"].data.tags
    assert pretrain["umvs.flow_run"] == steps["flow"]["run_id"]
    assert pretrain[TAG_FLOW_CACHE_MODEL_HASH] == checkpoint_hash(steps["flow"]["checkpoint"])
    assert runs["flow"].data.tags[TAG_FLOW_CACHE_MODEL_HASH] == pretrain[TAG_FLOW_CACHE_MODEL_HASH]
    label = runs["label"].data.tags
    assert label[TAG_CHECKPOINT_RUN] == steps["pretrain"]["run_id"] and label[TAG_CHECKPOINT_HASH] == pretrain_hash
    post = runs["posttrain"].data.tags
    assert post[TAG_CHECKPOINT] == steps["pretrain"]["checkpoint"] and post[TAG_CHECKPOINT_HASH] == pretrain_hash
    assert post[TAG_CHECKPOINT_RUN] == steps["pretrain"]["run_id"]
    assert post[TAG_LABEL_SET_ID] == label[TAG_LABEL_SET_ID] and post[TAG_LABEL_SET_CHECKSUM] == label[TAG_LABEL_SET_CHECKSUM]
    for model in ("pretrain", "posttrain", "supervised"):
        evaluation = runs[f"evaluate/{model}"].data.tags
        assert evaluation[TAG_CHECKPOINT_RUN] == steps[model]["run_id"], model
        assert evaluation[TAG_CHECKPOINT_HASH] == checkpoint_hash(steps[model]["checkpoint"]), model

    # validation panels per epoch, label maps per scene, each a key with steps
    assert any(key.startswith("val/") and steps_ == {0} for key, steps_ in stepped_images(client, runs["pretrain"].info.run_id).items())
    labels = stepped_images(client, runs["label"].info.run_id)
    assert {"labels/depth", "labels/uncertainty"} <= set(labels) and len(labels["labels/depth"]) >= 1
    assert any(key.startswith("depth_panel/") for key in stepped_images(client, runs["evaluate/posttrain"].info.run_id))


def test_chain_final_model_is_registered_under_the_pipeline_name_and_loads(chain, monkeypatch):
    import mlflow.pytorch

    model = chain["model"]
    assert model is not None, [line for line in chain["printed"].splitlines() if "model" in line and "regist" in line]
    posttrain = chain["steps"]["posttrain"]
    assert model["model_uri"] == f"models:/micro/{model['version']}"
    assert model["checkpoint_hash"] == checkpoint_hash(posttrain["checkpoint"])
    version = MlflowClient(chain["tracking_uri"]).get_model_version("micro", model["version"])
    assert version.run_id == posttrain["run_id"] and version.tags["umvs.pipeline_run"] == chain["parent_run_id"]

    monkeypatch.setenv("MLFLOW_TRACKING_URI", chain["tracking_uri"])
    network = mlflow.pytorch.load_model(model["model_uri"])
    expected = load_model(posttrain["checkpoint"]).model.state_dict()
    assert all(torch.equal(network.state_dict()[k], v) for k, v in expected.items())
    resolved = resolve_checkpoint(model["model_uri"], chain["tracking_uri"])  # a checkpoint spec like any other
    try:
        assert checkpoint_hash(resolved.path) == model["checkpoint_hash"]
    finally:
        resolved.cleanup()
