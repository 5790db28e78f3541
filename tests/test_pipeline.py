"""The main job end to end: ``umvs demo --preset micro`` submitted through the Jobs API
to the session's two-node cluster (the session's ``chain``: a head and a worker node,
separate ``ray start`` processes on this machine). Every step runs, Ray Train keeps
the two workers' weights in sync across the nodes, every step is an MLflow run under
the pipeline's parent run, the final table lists the three models, the outputs land
in the shared folder, and a second run, on a local Ray, skips the finished steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mlflow.tracking import MlflowClient

from jobs import demo
from jobs import flow as flow_job
from umvs.data.config import AugmentConfig
from umvs.io.ply import read_ply

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.cluster  # asks for the session's chain at run time, which the markers can't see
@pytest.mark.ray
@pytest.mark.beside_chain
def test_a_local_training_beside_the_cluster_chain_and_the_chain_both_finish(request, micro_data, tmp_path):
    """A Ray Train stage on a private local Ray runs while the session's chain runs on
    the two-node cluster (and the test process holds a third instance): none of them
    mistakes another for its own (issue #15: the State API used to find "the" cluster
    through Ray's machine-wide files, and Ray Train then removed a live run's workers)."""
    env = {name: value for name, value in os.environ.items() if not name.startswith("RAY_")}
    command = ["train", "--config", "micro", "--stage", "flow", "--epochs", "2", "--data", str(micro_data), "--out", str(tmp_path)]
    started_at = time.time()
    local = subprocess.Popen(
        [sys.executable, "-m", "jobs.cli", *command], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        chain = request.getfixturevalue("chain")  # submitted now, unless an earlier test built it
        printed, logged = local.communicate(timeout=900)
    finally:
        local.kill()
    assert local.returncode == 0, logged[-4000:]
    finished_at = time.time()
    result = json.loads(printed[printed.index("\n{") :])  # the JSON after the "training ..." line
    assert result["metrics"]["epoch"] == 1 and result["metrics"]["ddp/params_in_sync"] == 1.0
    assert Path(result["checkpoint"]).is_dir() and Path(result["checkpoint"]).is_relative_to(tmp_path)
    assert chain["job"]["status"] == "SUCCEEDED"
    if chain["started_at"] >= started_at:  # the two really ran side by side
        assert chain["finished_at"] > started_at and finished_at > chain["started_at"]


def test_the_tradeoff_bench_scores_the_chains_models_at_each_drop(chain):
    """bench/tradeoff.py on the finished chain: each model's clouds at each drop, scored
    against the micro scenes' ground truth; the drop 0 cloud (no confidence test)
    holds every point the others have, and post-training is matched against
    pre-training at each of its clouds."""
    done = subprocess.run(
        [sys.executable, "bench/tradeoff.py", "--out", str(chain["root"]), "--preset", "micro", "--drops", "0,0.5"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    report = json.loads(done.stdout.splitlines()[-1])
    assert set(report["curves"]) == {"pretrain", "posttrain", "supervised"} and set(report["matched"]) == {"posttrain", "supervised"}
    for model, curve in report["curves"].items():
        loose, strict = curve
        assert (loose["drop"], strict["drop"]) == (0.0, 0.5)
        assert loose["num_points"] > strict["num_points"] > 0, model  # the test drops half of each view's pixels
        assert all(np.isfinite(entry[key]) for entry in curve for key in ("accuracy", "completeness", "overall")), model
    rows = report["matched"]["posttrain"]
    assert [row["reference"]["drop"] for row in rows] == [0.0, 0.5]
    assert all(
        row["as_complete"] is (row["candidate"] is not None and row["candidate"]["completeness"] <= row["reference"]["completeness"])
        for row in rows
    )
    assert "posttrain at no worse accuracy than pretrain's cloud:" in done.stdout


def test_demo_micro_runs_the_whole_chain_on_two_nodes(chain, cluster, ray_session, capsys):
    steps = chain["steps"]
    assert set(steps) == {"flow", "pretrain", "label", "posttrain", "supervised", "evaluate"}
    for name in ("flow", "pretrain", "posttrain", "supervised"):
        assert steps[name]["metrics"]["ddp/params_in_sync"] == 1.0, name
    flow = steps["flow"]["metrics"]  # stage 0 scored against the GT flow of the synthetic scenes
    assert flow["flow/zero_epe_px"] > 0 and flow["flow/epe_ratio"] == pytest.approx(flow["flow/zero_epe_px"] / flow["flow/epe_px"])
    assert f"zero flow's {flow['flow/zero_epe_px']:.3g} px, ratio {flow['flow/epe_ratio']:.2f}" in chain["printed"]

    table = chain["table"].splitlines()
    assert table[0].split()[:3] == ["model", "depth", "MAE"]
    rows = {line.split("  ")[0].strip() for line in table[1:]}
    assert rows == {"after pre-training (L'_ssp)", "after post-training (U-MVS)", "supervised reference"}
    # the runs went to the cluster's tracking server, found through the cluster
    assert chain["tracking_uri"].startswith("http://127.0.0.1:") and chain["tracking_uri"] == cluster.tracking_uri
    assert chain["table"] in chain["printed"] and f"open {chain['tracking_uri']}" in chain["printed"]

    for name in ("pretrain", "posttrain", "supervised"):
        metrics = chain["evaluation"][name]
        assert np.isfinite(metrics["depth/mean_abs"]) and metrics["cloud/num_points"] > 0
        assert np.isfinite(metrics["cloud/accuracy"]) and np.isfinite(metrics["ause"])
    pipeline_out = chain["root"] / "pipeline"
    assert (pipeline_out / "runs" / "micro-pretrain").is_dir()
    clouds = sorted((pipeline_out / "predictions" / "posttrain").glob("*.ply"))
    assert clouds and len(read_ply(clouds[0])[0]) > 0
    label_files = sorted((pipeline_out / "labels").rglob("*.parquet"))
    assert label_files and pq.read_table(label_files[0]).num_rows > 0

    client = MlflowClient(chain["tracking_uri"])
    children = client.search_runs(
        [client.get_run(chain["parent_run_id"]).info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{chain['parent_run_id']}'",
    )
    stages = {run.data.tags.get("umvs.stage") for run in children}
    assert {"flow", "pretrain", "posttrain", "supervised", "evaluate"} <= stages
    posttrain = next(run for run in children if run.data.tags.get("umvs.stage") == "posttrain")
    assert posttrain.data.tags["umvs.pretrain_run"] == steps["pretrain"]["run_id"]

    # fusion's trade-off (micro.yaml: drops 0 and 0.5): each model's curve in its run,
    # scored as its main cloud (no confidence test there, as at drop 0), the plot of
    # all three in every evaluation run and the pipeline's, each later model matched
    for name in ("pretrain", "posttrain", "supervised"):
        metrics = chain["evaluation"][name]
        loose, strict = metrics["tradeoff"]
        assert (loose["drop"], strict["drop"]) == (0.0, 0.5) and loose["num_points"] == metrics["cloud/num_points"]
        assert loose["accuracy"] == pytest.approx(metrics["cloud/accuracy"]) and 0 < strict["num_points"] < loose["num_points"]
        history = client.get_metric_history(metrics["run_id"], "tradeoff/num_points")
        assert sorted((m.step, m.value) for m in history) == [(0, loose["num_points"]), (50, strict["num_points"])]
        assert "plots/tradeoff.png" in [a.path for a in client.list_artifacts(metrics["run_id"], "plots")]
    assert "plots/tradeoff.png" in [a.path for a in client.list_artifacts(chain["parent_run_id"], "plots")]
    found = chain["evaluation"]["posttrain"]["tradeoff_match"]
    assert found["reference"] == "pretrain" and found["of"] == 2 and 0 <= found["as_complete"] <= 2
    share = client.get_run(chain["evaluation"]["posttrain"]["run_id"]).data.metrics["tradeoff/as_complete_share"]
    assert share == found["as_complete"] / 2
    assert f"[evaluate] posttrain is as complete at no worse accuracy as {found['as_complete']} of pretrain's 2 clouds" in chain["printed"]
    assert posttrain.data.tags["umvs.label_run"] == steps["label"]["run_id"]

    again = demo.run(chain["root"], preset="micro")
    capsys.readouterr()
    assert all(again["steps"][name]["skipped"] for name in ("flow", "pretrain", "posttrain", "supervised"))
    assert json.loads((pipeline_out / "pipeline.json").read_text())["steps"]["flow"]["skipped"] is True


def test_the_flow_epe_is_measured_on_the_pairs_stage_1_reads(chain, capsys):
    """Stage 0 trained on fewer pairs (each reference with its nearest source only)
    is still scored on the (reference, source) pairs of stage 1's data, the flows the
    cache holds and L_fc reads: the chain's own figures, from the same checkpoint."""
    pipeline = demo.demo_pipeline(
        chain["root"], chain["root"] / "data", "micro", user_data=False, settings=["stages.flow.data.train.num_views=2"]
    )
    again = flow_job.measure_flow(pipeline, chain["steps"]["flow"]["checkpoint"], None)
    printed = capsys.readouterr().out
    assert "stage-1 training views" in printed and "[flow] its EPE by the GT flow's length" in printed
    recorded = chain["steps"]["flow"]["metrics"]
    for name in ("flow/epe_px", "flow/zero_epe_px", "flow/epe_ratio"):
        assert again[name] == pytest.approx(recorded[name], rel=1e-4), name
    # the EPE by the GT flow's length: the bins' shares weigh their EPEs into the whole
    shares = {name[len("flow/share_") :]: value for name, value in again.items() if name.startswith("flow/share_")}
    assert shares and sum(shares.values()) == pytest.approx(1.0)
    assert sum(share * again[f"flow/epe_{name}"] for name, share in shares.items()) == pytest.approx(again["flow/epe_px"], rel=1e-4)


def test_the_demo_on_a_users_images_keeps_their_size_in_every_split(tmp_path):
    """``umvs demo --data``: validation and evaluation read the photos at up to 640x512
    (evaluation used to keep the preset's 160x128); pre- and post-training at up to
    320x256, pre-training for three times the preset's epochs, post-training at the
    rate pre-training's schedule ends near."""
    pipeline = demo.demo_pipeline(tmp_path, tmp_path / "photos", "default", user_data=True, workers=0, settings=["label.T=3"])
    assert pipeline.data == str((tmp_path / "photos").resolve()) and pipeline.workers == 0 and pipeline.label.T == 3
    halved = {("pretrain", "train"), ("posttrain", "train")}
    for stage, config in pipeline.stage_configs().items():
        for split in ("train", "val", "test"):
            expected = demo.USER_DATA_TRAIN_SIZE if (stage, split) in halved else demo.USER_DATA_MAX_SIZE
            assert getattr(config.data, split).max_size == expected, (stage, split)
    preset = demo.demo_pipeline(tmp_path, tmp_path / "data", "default", user_data=False).stage_configs()
    configs = pipeline.stage_configs()
    assert configs["pretrain"].schedule.epochs == demo.USER_DATA_PRETRAIN_EPOCHS == 3 * preset["pretrain"].schedule.epochs
    assert configs["pretrain"].schedule.bn_recalibration_batches == preset["pretrain"].schedule.bn_recalibration_batches
    assert configs["posttrain"].optim.lr == demo.USER_DATA_POSTTRAIN_LR < preset["posttrain"].optim.lr
    assert pipeline.stage_configs()["flow"].model.flow.image_scale == demo.USER_DATA_FLOW_SCALE  # RGB2Flow at half size
    assert pipeline.stage_configs()["flow"].init_checkpoint is None  # from scratch, not the synthetic prior
    assert pipeline.stage_configs()["posttrain"].loss.augment == AugmentConfig()  # the paper's augmentation
    assert pipeline.stage_configs()["posttrain"].loss.self_training.uncertainty_unit == "interval"  # the preset's, kept
    synthetic = demo.demo_pipeline(tmp_path, tmp_path / "data", "default", user_data=False)
    augment = synthetic.stage_configs()["posttrain"].loss.augment
    assert augment.brightness == augment.noise_std == augment.mask_probability == 0.0 and augment.gamma_range == (1.0, 1.0)
    assert synthetic.stage_configs()["pretrain"].data.test.max_size != demo.USER_DATA_MAX_SIZE
    assert synthetic.stage_configs()["flow"].model.flow.image_scale == 1.0
    assert synthetic.stage_configs()["flow"].init_checkpoint == "shipped:rgb2flow_synthetic"
    # a user's --set wins over the demo's own changes
    settings = [
        "stages.flow.model.flow.image_scale=1.0",
        "stages.flow.init_checkpoint=shipped:rgb2flow_synthetic",
        "stages.posttrain.loss.augment.mask_probability=0.0",
    ]
    mine = demo.demo_pipeline(tmp_path, tmp_path / "photos", user_data=True, settings=settings)
    assert mine.stage_configs()["flow"].model.flow.image_scale == 1.0
    assert mine.stage_configs()["flow"].init_checkpoint == "shipped:rgb2flow_synthetic"
    assert mine.stage_configs()["posttrain"].loss.augment == AugmentConfig(mask_probability=0.0)


def test_the_demo_says_what_it_does_with_a_users_images(tmp_path):
    import numpy as np

    from umvs.io.cams import Camera, write_cam
    from umvs.io.images import write_image
    from umvs.io.layouts import TestLayout as Layout  # aliased: pytest would collect Test*
    from umvs.io.masks import write_object_mask
    from umvs.io.pairs import write_pairs

    layout = Layout(tmp_path / "photos")
    for scan, masked in (("scan37", True), ("temple", False)):
        for view in range(3):
            K = np.array([[1500.0, 0, 800], [0, 1500, 600], [0, 0, 1]])
            write_cam(layout.cam(scan, view), Camera(np.eye(4), K, 425.0 + view, 2.5, 192))
            write_image(layout.image(scan, view, ".png"), np.full((1200, 1600, 3), 0.5))
            if masked:
                write_object_mask(layout.object_mask(scan, view), np.ones((1200, 1600), bool))
        write_pairs(layout.pair_file(scan), {v: [((v + 1) % 3, 1.0)] for v in range(3)})
    pipeline = demo.demo_pipeline(tmp_path, layout.root, "default", user_data=True)
    lines = demo.describe_data(pipeline).splitlines()
    assert lines[0] == f"data: {layout.root} (2 scan(s))"
    assert lines[1] == (
        "  scan37: 3 views, 1600x1200 images read at 640x480 (320x224 in training), depth 425..904.5, object masks (scoring only)"
    )
    assert lines[2].endswith("no object masks") and lines[2].startswith("  temple: 3 views")
    assert lines[3] == (
        "post-training augments the images: brightness x0.6..1.4, contrast x0.6..1.4, saturation x0.6..1.4,"
        " gamma 0.8..1.25, noise std 0.02, a masked rectangle in 50% of the views"
    )
    synthetic = demo.demo_pipeline(tmp_path, layout.root, "default", user_data=False)
    assert demo.describe_data(synthetic).splitlines()[-1] == "post-training reads the images as they are (no augmentation)"
