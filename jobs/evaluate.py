"""Evaluate trained depth models on the test layout: depth error against GT, MC-Dropout
uncertainty scored by AUSE, fusion into point clouds (PLY) and DTU's accuracy /
completeness / overall — each model one MLflow run with its PLYs and plots.

    python -m jobs.evaluate --config tiny_cpu --model posttrain=outputs/.../checkpoint.pt
"""

from __future__ import annotations

import logging
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from jobs.common import data_paths, job_parser, out_paths, pipeline_from_args, run_name, setup_logging, stage_config, tracking_uri
from jobs.config import PipelineConfig
from jobs.stage import record
from umvs.config import from_dict, replace, to_dict
from umvs.data.datasets import build_dataset
from umvs.errors import UMVSError
from umvs.eval.depth_metrics import depth_errors
from umvs.eval.fusion import fuse_scene
from umvs.eval.plots import depth_panel, plot_sparsification
from umvs.eval.pointcloud import dtu_metrics
from umvs.eval.uncertainty import sparsification
from umvs.io.layouts import scan_number
from umvs.io.predictions import write_depth_predictions
from umvs.models.mc_dropout import mc_sample
from umvs.models.outputs import at_scale
from umvs.train.config import TrainConfig
from umvs.train.loading import load_model
from umvs.train.stages import GT_SCALE, make_task
from umvs.train.tracking import MLflowTracker, closing_run, open_run

log = logging.getLogger(__name__)


def run(pipeline: PipelineConfig, models: dict[str, str], *, parent_run_id: str | None = None) -> dict:
    """Evaluate every ``name -> checkpoint`` and return ``name -> metrics``."""
    results = {}
    for name, checkpoint in models.items():
        results[name] = evaluate_model(pipeline, name, checkpoint, parent_run_id=parent_run_id)
    record(pipeline, "evaluate", results)
    return results


def evaluate_model(pipeline: PipelineConfig, name: str, checkpoint: str, *, parent_run_id: str | None = None) -> dict:
    """Predict, score, fuse and evaluate one model; returns its metrics."""
    started = time.perf_counter()
    paths = data_paths(pipeline)
    settings = pipeline.evaluate
    loaded = load_model(checkpoint, tracking_uri=tracking_uri(pipeline))
    model = loaded.model
    train_config = replace(from_dict(TrainConfig, loaded.train_config), model={"name": loaded.name})  # the scales of the network loaded
    # the model's data settings (hypotheses, sizes), the pipeline's evaluation scans
    scans = stage_config(pipeline, "pretrain").data.test
    data = train_config.data
    dataset_config = replace(
        data.test or data.val or data.train,
        root=str(paths.test_root),
        layout="test",
        scans=scans.scans,
        scan_list=scans.scan_list,
        load_gt=True,
        num_views=settings.num_views,
    )
    if settings.scans is not None:
        dataset_config = replace(dataset_config, scans=settings.scans)
    dataset = build_dataset(dataset_config)
    task = make_task(train_config)
    predictions = out_paths(pipeline).predictions(name)
    uri = tracking_uri(pipeline)
    run_id = open_run(
        uri,
        pipeline.experiment,
        run_name(pipeline, f"evaluate-{name}"),
        "evaluate",
        {"model": name, "checkpoint": checkpoint, "evaluate": to_dict(settings)},
        tags={"umvs.evaluated_model": name},
        parent_run_id=parent_run_id,
    )
    tracker = MLflowTracker(uri, run_id)
    with closing_run(uri, run_id):
        scored = predict_all(model, task, dataset, predictions, settings.mc_samples, tracker, name)
        metrics = summarise_depth(scored)
        metrics.update(fuse_and_score(pipeline, dataset.scans, predictions, paths, tracker))
        if scored["errors"] and settings.mc_samples:
            curve = sparsification(np.concatenate(scored["errors"]), np.concatenate(scored["uncertainty"]))
            metrics["ause"] = float(curve["ause"])
            with tempfile.TemporaryDirectory() as folder:
                plot = plot_sparsification(
                    {f"{name}: U (Eq. 10)": curve}, Path(folder) / f"sparsification_{name}.png", title=f"Sparsification, {name}"
                )
                tracker.log_artifact(plot, "plots")
        metrics["seconds"] = round(time.perf_counter() - started, 1)
        tracker.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))}, step=0)
        tracker.log_dict(metrics, "metrics.json")
    metrics["run_id"] = run_id
    print(f"[evaluate] {name}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, float)), flush=True)
    return metrics


@torch.no_grad()
def predict_all(model, task, dataset, predictions: Path, mc_samples: int, tracker, name: str) -> dict:
    """Depth, confidence and U of every test view, written in the prediction layout;
    returns the per-view depth errors and the pooled (error, U) pairs."""
    scored: dict[str, list] = defaultdict(list)
    for index in tqdm(range(len(dataset)), desc=f"predict {name}", unit="view"):
        sample = dataset[index]
        batch = torch.utils.data.default_collate([sample])
        out = task.predict(model, batch)
        depth, confidence = out["depth"][0], out["confidence"][0]  # at the model's depth_scale
        uncertainty = None
        if mc_samples:
            result = mc_sample(model, batch["images"], batch["K"], batch["world_to_cam"], batch["depth_values"], T=mc_samples, seed=index)
            uncertainty = result.uncertainty[0]
        scene, view = sample["scene"], int(sample["ref_view"])
        write_depth_predictions(predictions, scene, view, depth, confidence, uncertainty)
        if bool(sample.get("has_gt", False)):
            # scored at the ground truth's resolution (``depth_gt`` is at ¼)
            at_gt = at_scale({"depth": depth, "uncertainty": uncertainty}, task.depth_scale, GT_SCALE)
            depth, uncertainty = at_gt["depth"], at_gt["uncertainty"]
            gt, mask = sample["depth_gt"], sample["mask_gt"] > 0
            interval = float(batch["depth_values"][0, 1] - batch["depth_values"][0, 0])
            errors = depth_errors(depth, gt, mask, interval=interval)
            if errors["count"]:
                scored["views"].append(errors)
                valid = mask & (gt > 0)
                scored["errors"].append((depth - gt)[valid].abs().numpy())
                if uncertainty is not None:
                    scored["uncertainty"].append(uncertainty[valid].numpy())
            if index == 0:
                reference = sample["images"][0].permute(1, 2, 0).numpy()
                sigma = uncertainty.sqrt().numpy() if uncertainty is not None else None
                tracker.log_image(depth_panel(reference, depth.numpy(), gt.numpy(), sigma, mask.numpy()), f"images/{scene}_{view:04d}.png")
    return scored


def summarise_depth(scored: dict) -> dict:
    """Pixel-weighted means of the per-view depth metrics."""
    views = scored.get("views", [])
    if not views:
        return {}
    counts = np.array([v["count"] for v in views], dtype=np.float64)
    keys = [k for k in views[0] if k != "count" and k != "median_abs"]
    metrics = {f"depth/{k}": float(np.average([v[k] for v in views], weights=counts)) for k in keys}
    metrics["depth/median_abs"] = float(np.median(np.concatenate(scored["errors"])))
    return metrics


def fuse_and_score(pipeline: PipelineConfig, scans, predictions: Path, paths, tracker) -> dict:
    """Fuse every scan into a PLY; DTU metrics where the evaluation files exist."""
    per_scan = defaultdict(list)
    for scan in scans:
        fused = fuse_scene(paths.test_root, scan, predictions, pipeline.evaluate.fusion)
        per_scan["points"].append(fused["num_points"])
        if fused["ply_path"] is not None:
            tracker.log_artifact(fused["ply_path"], "point_clouds")
        if paths.eval_root is not None and fused["num_points"]:
            try:
                scores = dtu_metrics(
                    fused["points"], scan_number(scan), paths.eval_root, pipeline.evaluate.dtu, name=str(fused["ply_path"])
                )
            except UMVSError as exc:  # e.g. a poor model's few points all outside the observed volume
                log.warning("no DTU metrics for %s: %s", scan, exc)
                per_scan["unscored_scans"].append(scan)
                continue
            for key in ("accuracy", "completeness", "overall"):
                per_scan[key].append(scores[key])
    metrics = {"cloud/num_points": float(np.sum(per_scan["points"])), "cloud/unscored_scans": float(len(per_scan["unscored_scans"]))}
    for key in ("accuracy", "completeness", "overall"):
        if per_scan[key]:
            metrics[f"cloud/{key}"] = float(np.nanmean(per_scan[key]))
    return metrics


def main(argv=None) -> int:
    parser = job_parser(__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT", help="a model to evaluate (repeatable)")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    models = dict(item.split("=", 1) for item in args.model)
    run(pipeline_from_args(args), models)
    return 0


if __name__ == "__main__":
    sys.exit(main())
