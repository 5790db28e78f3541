"""Training platform: every stage on a real local Ray (2 gloo workers) with a real
MLflow store (RGB2Flow and the supervised stage: the session's ``chain``), resume by
run name, recovery from a killed worker, strict configs."""

from __future__ import annotations

from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from umvs.config import to_dict
from umvs.errors import ConfigError, MissingFileError
from umvs.io import storage
from umvs.train.checkpoint import load_checkpoint
from umvs.train.config import TrainConfig, preset
from umvs.train.loop import CRASH_MARKER
from umvs.train.tracking import _template_store, local_tracking_uri, mlflow_client, open_run
from umvs.train.trainer import train

#: Depth planes of the tiny test model (a multiple of the U-Net's stride 8).
PLANES = 16
#: A PWC-Lite small enough for a CPU test.
TINY_PYRAMID = [8, 8, 16, 16, 24, 24]


def tiny_config(data_root, tmp_path, stage, name, **changes) -> TrainConfig:
    base = {
        "data": {
            "train": {"root": str(data_root / "dtu_train"), "num_depths": PLANES},
            "val": {"root": str(data_root / "test"), "num_depths": PLANES},
        },
        "model": {"mvsnet": {"num_depths": PLANES}, "flow": {"pyramid_channels": TINY_PYRAMID}},
        "schedule": {"epochs": 2, "max_steps_per_epoch": 3, "log_every": 1, "val_max_batches": 1},
        "runtime": {
            "name": name,
            "storage": str(tmp_path / "runs"),
            "workers": 2,
            "mlflow_uri": f"sqlite:///{tmp_path / 'mlflow.db'}",
            "experiment": "tests",
        },
        "loss": {"use_flow_depth": False},
    }
    for key, value in changes.items():
        base[key] = {**base.get(key, {}), **value} if isinstance(value, dict) else value
    return preset("tiny_cpu", stage, **base)


def test_flow_and_supervised_stages_on_two_workers(chain):
    """The session chain's RGB2Flow and supervised stages: 2 Ray Train workers each."""
    for name, weights in (("flow", "feature_pyramid_extractor."), ("supervised", "backbone.feature.")):
        step = chain["steps"][name]
        assert step["metrics"]["ddp/params_in_sync"] == 1.0 and step["metrics"]["step"] == 2, name
        assert np.isfinite(step["metrics"]["train/total"]), name
        state = load_checkpoint(Path(step["checkpoint"]).parent)
        assert state["config"]["stage"] == name and state["epoch"] == 0
        assert any(k.startswith(weights) for k in state["model"]), (name, sorted(state["model"])[:3])
    # the depth stages end by recomputing BatchNorm's statistics (micro.yaml: 2 batches per worker)
    state = load_checkpoint(Path(chain["steps"]["supervised"]["checkpoint"]).parent)
    assert state["extra"]["metrics"]["bn/recalibration_batches"] == 2.0
    tracked = {k: int(v) for k, v in state["model"].items() if k.endswith("num_batches_tracked")}
    assert tracked and set(tracked.values()) == {2}, tracked


def test_pretrain_with_on_the_fly_flows_and_mlflow(pretrained):
    config, result, _ = pretrained
    assert result.metrics["ddp/params_in_sync"] == 1.0
    assert np.isfinite(result.metrics["train/fc/total"])  # L_fc ran, with RGB2Flow's flows
    assert "val/mean_abs" in result.metrics
    # where each Ray Train worker ran, read inside it: two processes, 1 CPU each
    workers = result.metrics["placement"]
    assert len({w["pid"] for w in workers}) == 2 and all(w["resources"] == {"CPU": 1.0} and w["device"] == "cpu" for w in workers)

    client = MlflowClient(config.runtime.mlflow_uri)
    run = client.get_run(result.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["optim.lr"] == "0.001" and run.data.params["stage"] == "pretrain"
    assert "epoch/train/total" in run.data.metrics and "step/samples_per_s" in run.data.metrics
    assert len(client.get_metric_history(result.run_id, "step/total")) == 6
    artifacts = {a.path for a in client.list_artifacts(result.run_id)}
    assert {"checkpoint", "images"} <= artifacts
    # one validation panel per epoch, logged as MLflow images of one key (the UI's step slider)
    panels = sorted(Path(a.path).name.split("+")[:3] for a in client.list_artifacts(result.run_id, "images") if a.path.endswith(".png"))
    assert [step for _, _, step in panels] == ["0", "1"] and len({key for key, _, _ in panels}) == 1
    assert panels[0][0].startswith("val~")
    local = client.download_artifacts(result.run_id, "checkpoint/checkpoint.pt")
    state = torch.load(local, weights_only=True)
    assert set(state) >= {"model", "optimizer", "scheduler", "epoch", "step", "config"}


def test_semisupervised_stage_two_workers(ray_session, micro_data, tmp_path):
    result = train(tiny_config(micro_data, tmp_path, "semisupervised", "ref_semisupervised", schedule={"epochs": 1}))
    assert result.metrics["ddp/params_in_sync"] == 1.0
    assert np.isfinite(result.metrics["train/total"])
    assert 0.0 <= result.metrics["train/labeled_ratio"] <= 1.0


def test_resumed_run_with_a_killed_worker_ends_in_the_uninterrupted_state(pretrained, micro_data, s3):
    """Epoch 0, then a second call by the same run name resumes at epoch 1 in the same
    MLflow run; a worker killed at step 4 restarts the group from the last
    checkpoint. The end state equals the uninterrupted run's, bit for bit. The
    checkpoints of this run live on an S3 server (``runtime.storage`` a URI), those of
    the uninterrupted one on disk."""
    config, whole, tmp = pretrained
    runs = s3.uri("runs")
    changes = {"loss": {"use_flow_depth": True}, "flow_checkpoint": config.flow_checkpoint}
    first = train(tiny_config(micro_data, tmp, "pretrain", "split", schedule={"epochs": 1}, runtime={"storage": runs}, **changes))
    assert first.metrics["epoch"] == 0 and first.checkpoint == f"{runs}/split/checkpoint_000000"
    crash = {"storage": runs, "crash_at_step": 4, "max_failures": 1}
    resumed = train(tiny_config(micro_data, tmp, "pretrain", "split", runtime=crash, **changes))
    assert storage.exists(storage.join(runs, "split", CRASH_MARKER))
    assert resumed.metrics["epoch"] == 1 and resumed.metrics["step"] == 6
    assert resumed.run_id == first.run_id  # the same MLflow run continues
    assert resumed.checkpoint == f"{runs}/split/checkpoint_000001"
    assert {"checkpoint_000000", "checkpoint_000001"} <= {name for name, _ in storage.list_dir(storage.join(runs, "split"))}
    a, b = load_checkpoint(whole.checkpoint), load_checkpoint(resumed.checkpoint)
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert a["optimizer"]["state"][0]["step"] == b["optimizer"]["state"][0]["step"]
    assert a["scheduler"] == b["scheduler"]


def test_unknown_key_and_wrong_type_rejected_before_workers(micro_data, tmp_path):
    good = to_dict(tiny_config(micro_data, tmp_path, "pretrain", "bad"))
    with pytest.raises(ConfigError, match="optim.lrr"):
        train({**good, "optim": {**good["optim"], "lrr": 1.0}})
    with pytest.raises(ConfigError, match="schedule.epochs"):
        train({**good, "schedule": {**good["schedule"], "epochs": "two"}})


def test_missing_dataset_reported_by_driver(micro_data, tmp_path):
    config = tiny_config(
        micro_data, tmp_path, "pretrain", "missing", data={"train": {"root": str(tmp_path / "nope"), "num_depths": PLANES}}
    )
    with pytest.raises(MissingFileError, match="nope"):
        train(config)


def test_single_process_without_ray(micro_data, tmp_path):
    result = train(tiny_config(micro_data, tmp_path, "pretrain", "local", runtime={"workers": 0}, schedule={"epochs": 1}))
    assert result.checkpoint.name == "checkpoint_000000"
    assert load_checkpoint(result.checkpoint)["epoch"] == 0


def test_a_new_sqlite_store_starts_from_the_cached_empty_store(tmp_path):
    first = local_tracking_uri(tmp_path / "a")
    run_id = open_run(first, "tests", "one", "pretrain", {"optim": {"lr": 0.5}})
    template = _template_store()
    assert template.is_file() and template.name.startswith(f"mlflow-{mlflow.__version__}")
    client = mlflow_client(first)
    assert client.get_run(run_id).data.params["optim.lr"] == "0.5"
    default = client.get_experiment("0")
    assert default.artifact_location == (tmp_path / "a" / "mlartifacts" / "0").resolve().as_uri()
    mlflow_client(first)  # an existing store is left as it is
    assert client.get_run(run_id).info.run_id == run_id
    assert [e.name for e in mlflow_client(local_tracking_uri(tmp_path / "b")).search_experiments()] == ["Default"]
