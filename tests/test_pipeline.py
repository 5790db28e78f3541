"""The main job end to end at the micro preset (the session's ``chain``): every step
runs on the session's local Ray, every step is an MLflow run under the pipeline's
parent run, the final table lists the three models, and a second run skips the
finished steps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from mlflow.tracking import MlflowClient

from jobs import demo
from umvs.io.ply import read_ply


def test_demo_micro_runs_the_whole_chain(chain, capsys):
    outcome, printed = chain, chain["printed"]
    steps = outcome["steps"]
    assert set(steps) == {"flow", "pretrain", "label", "posttrain", "supervised", "evaluate"}

    table = outcome["table"].splitlines()
    assert table[0].split()[:3] == ["model", "depth", "MAE"]
    rows = {line.split("  ")[0].strip() for line in table[1:]}
    assert rows == {"after pre-training (L'_ssp)", "after post-training (U-MVS)", "supervised reference"}
    assert outcome["table"] in printed and "mlflow ui --backend-store-uri sqlite:///" in printed

    for name in ("pretrain", "posttrain", "supervised"):
        metrics = outcome["evaluation"][name]
        assert np.isfinite(metrics["depth/mean_abs"]) and metrics["cloud/num_points"] > 0
        assert np.isfinite(metrics["cloud/accuracy"]) and np.isfinite(metrics["ause"])
    pipeline_out = chain["root"] / "pipeline"
    clouds = sorted((pipeline_out / "predictions" / "posttrain").glob("*.ply"))
    assert clouds and len(read_ply(clouds[0])[0]) > 0
    label_files = sorted((pipeline_out / "labels").rglob("*.parquet"))
    assert label_files and pq.read_table(label_files[0]).num_rows > 0

    client = MlflowClient(outcome["tracking_uri"])
    children = client.search_runs(
        [client.get_run(outcome["parent_run_id"]).info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{outcome['parent_run_id']}'",
    )
    stages = {run.data.tags.get("umvs.stage") for run in children}
    assert {"flow", "pretrain", "posttrain", "supervised", "evaluate"} <= stages
    posttrain = next(run for run in children if run.data.tags.get("umvs.stage") == "posttrain")
    assert posttrain.data.tags["umvs.pretrain_run"] == steps["pretrain"]["run_id"]
    assert posttrain.data.tags["umvs.label_run"] == steps["label"]["run_id"]

    again = demo.run(chain["root"], preset="micro")
    capsys.readouterr()
    assert all(again["steps"][name]["skipped"] for name in ("flow", "pretrain", "posttrain", "supervised"))
    assert json.loads((Path(pipeline_out) / "pipeline.json").read_text())["steps"]["flow"]["skipped"] is True
