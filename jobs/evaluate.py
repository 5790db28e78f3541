"""Evaluate trained depth models on the test layout: depth error against GT, MC-Dropout
uncertainty scored by AUSE, fusion into point clouds (PLY) and DTU's accuracy /
completeness / overall, and where a scan has object masks the scores that need no
ground truth (visual-hull consistency, mask coverage) — each model one MLflow run with
its PLYs and plots. With ``evaluate.tradeoff_drops``, each model's clouds are fused again
at confidence tests that drop those shares of each view's pixels and scored the same
way: its accuracy / completeness trade-off, drawn for every model in one plot, and
each model after the first matched against the first at equal accuracy.

Besides the predictions, each model's figures go to ``<out>/figures/<model>/``: the
first scan's depth / uncertainty panel, the sparsification plot, a preview PNG of every
fused cloud (with DTU's error clouds where the evaluation files exist) and those error
clouds as PLY; the report (:mod:`jobs.report`) shows them.

    python -m jobs.evaluate --config tiny_cpu --model posttrain=outputs/.../checkpoint.pt
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from jobs.common import data_paths, job_parser, out_paths, pipeline_from_args, run_name, setup_logging, stage_config, tracking_uri
from jobs.config import PipelineConfig, Resources
from jobs.remote import run_calls
from jobs.stage import record
from umvs.config import from_dict, replace, to_dict
from umvs.data.datasets import DatasetConfig, build_dataset
from umvs.devices import worker_device
from umvs.errors import UMVSError
from umvs.eval.config import DTUMetricConfig, FusionConfig
from umvs.eval.depth_metrics import depth_errors
from umvs.eval.fusion import fuse_confidence_sweep, fuse_scene, fuse_scene_and_sweep
from umvs.eval.plots import depth_panel, plot_sparsification, plot_tradeoff, save_png
from umvs.eval.pointcloud import dtu_metrics, error_cloud_paths
from umvs.eval.preview import hints_from_cameras, write_preview
from umvs.eval.real_scores import read_scan_views, real_scores
from umvs.eval.tradeoff import Measure, match
from umvs.eval.uncertainty import sparsification
from umvs.io import storage
from umvs.io.layouts import scan_number
from umvs.io.pfm import read_pfm
from umvs.io.ply import read_ply
from umvs.io.predictions import PredictionLayout, write_depth_predictions
from umvs.models.mc_dropout import mc_sample
from umvs.models.outputs import at_scale
from umvs.train.config import TrainConfig
from umvs.train.loading import load_model
from umvs.train.ray_instance import placement
from umvs.train.stages import GT_SCALE, make_task, to_device
from umvs.train.tracking import MLflowTracker, closing_run, open_run

log = logging.getLogger(__name__)


def run(pipeline: PipelineConfig, models: dict[str, str], *, parent_run_id: str | None = None, address: str | None = None) -> dict:
    """Evaluate every ``name -> checkpoint`` and return ``name -> metrics`` (with
    ``placement``: where each task ran, and ``figures``). Each model is one MLflow run.

    Every model is loaded here first (a bad checkpoint fails before any task starts);
    then the prediction tasks of all models run (one per model and scan, with the
    ``evaluate`` step's CPUs and GPUs), then their fusion tasks (one per model and scan,
    CPUs only); the driver schedules, collects and logs. Two rounds of tasks, not two
    per model: Ray gives a CPU task no worker that ran a GPU task, so each round starts
    its workers afresh."""
    uri = tracking_uri(pipeline)
    resources = pipeline.resources_for("evaluate")
    evaluations: list[tuple[_Evaluation, contextlib.ExitStack]] = []
    with contextlib.ExitStack() as unfinished:  # a failure ends each run not yet logged FAILED (KILLED)
        for name, checkpoint in models.items():
            evaluation = _prepare(pipeline, name, checkpoint, parent_run_id)
            ending = contextlib.ExitStack()
            ending.enter_context(closing_run(uri, evaluation.run_id))
            unfinished.push(ending)
            evaluations.append((evaluation, ending))
        calls = [call for evaluation, _ in evaluations for call in evaluation.predict_calls]
        targets = [out_paths(pipeline).root]  # predictions and figures: a URI's tasks need the S3 settings
        predicted = iter(
            run_calls(predict_scan, calls, resources, what="predict", field="resources.evaluate", address=address, targets=targets)
        )
        calls = [call for evaluation, _ in evaluations for call in _fuse_calls(pipeline, evaluation)]
        cpu_only = Resources(workers=resources.workers, gpus=0.0, cpus=resources.cpus)
        fused = iter(run_calls(fuse_scan, calls, cpu_only, what="fuse", field="resources.evaluate", address=address, targets=targets))
        results = {}
        for evaluation, ending in evaluations:
            count = len(evaluation.scans)
            with ending:  # the run ends once its results are logged
                mine = [next(predicted) for _ in range(count)], [next(fused) for _ in range(count)]
                results[evaluation.name] = _finish(pipeline, evaluation, *mine)
    if any("tradeoff" in metrics for metrics in results.values()):
        _compare_tradeoffs(pipeline, results, parent_run_id)
    record(pipeline, "evaluate", results)
    return results


def _compare_tradeoffs(pipeline: PipelineConfig, results: dict, parent_run_id: str | None) -> None:
    """Draw every model's trade-off in one plot (``<out>/figures/tradeoff.png``, logged
    to each model's run and the pipeline's), and match each model after the first
    against the first at equal accuracy (:func:`umvs.eval.tradeoff.match`): each gains
    ``tradeoff_match`` (its verdict per reference cloud, and ``as_complete``: how many
    of them it is as complete as) and the metric ``tradeoff/as_complete_share``."""
    uri = tracking_uri(pipeline)
    curves = {name: metrics["tradeoff"] for name, metrics in results.items() if "tradeoff" in metrics}
    measures = tradeoff_measures(curves)
    folder = out_paths(pipeline).figures()
    with storage.staged(folder) as local:
        plot = plot_tradeoff(curves, local / TRADEOFF_PLOT, *(measures or (None, None)), title=f"Fusion's trade-off, {pipeline.name}")
        published = str(storage.rebase(plot, local, folder))
        for name in curves:
            MLflowTracker(uri, results[name]["run_id"]).log_artifact(plot, "plots")
            results[name]["figures"]["tradeoff"] = published
        if parent_run_id:
            MLflowTracker(uri, parent_run_id).log_artifact(plot, "plots")
    if measures is None:
        return
    scored = {name: [row for row in curve if all(measure.key in row for measure in measures)] for name, curve in curves.items()}
    reference, *others = scored
    for name in others:
        rows = match(scored[reference], scored[name], *measures)
        if not rows:
            continue
        count = sum(row["as_complete"] for row in rows)
        results[name]["tradeoff_match"] = {"reference": reference, "as_complete": count, "of": len(rows), "rows": rows}
        MLflowTracker(uri, results[name]["run_id"]).log_metrics({"tradeoff/as_complete_share": count / len(rows)}, step=0)
        drops = ", ".join(f"{row['reference']['drop']:g}" for row in rows)
        print(
            f"[evaluate] {name} is as complete at no worse {measures[0].key} as {count} of {reference}'s {len(rows)} clouds"
            f" (confidence drops {drops})",
            flush=True,
        )


@dataclass
class _Evaluation:
    """One model's evaluation under way: its open MLflow run, its scans and where its
    predictions and figures go, and its prediction tasks' arguments."""

    name: str
    run_id: str
    scans: list[str]
    predictions: Path | str  # a URI where the pipeline's out is one
    figures: Path | str
    predict_calls: list[dict]


def _prepare(pipeline: PipelineConfig, name: str, checkpoint: str, parent_run_id: str | None) -> _Evaluation:
    """Load model ``name`` (a bad checkpoint fails here), choose its test views and
    open its run. View ``i`` of the whole test set is MC-seeded ``i``."""
    paths = data_paths(pipeline)
    settings = pipeline.evaluate
    uri = tracking_uri(pipeline)
    loaded = load_model(checkpoint, tracking_uri=uri)
    train_config = network_train_config(loaded)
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
    predictions = out_paths(pipeline).predictions(name)
    first_items: dict[str, int] = {}
    for index, item in enumerate(dataset.items):
        first_items.setdefault(item.scene, index)
    run_id = open_run(
        uri,
        pipeline.experiment,
        run_name(pipeline, f"evaluate-{name}"),
        "evaluate",
        {"model": name, "checkpoint": checkpoint, "evaluate": to_dict(settings)},
        tags={"umvs.evaluated_model": name},
        parent_run_id=parent_run_id,
    )
    gpus = pipeline.resources_for("evaluate").gpus
    calls = [
        {
            "checkpoint": checkpoint,
            "tracking_uri": uri,
            "dataset": to_dict(replace(dataset_config, scans=[scan], scan_list=None)),
            "predictions": str(predictions),
            "mc_samples": settings.mc_samples,
            "gpus": gpus,
            "panel": index == 0,
            "first_seed": first_items[scan],
        }
        for index, scan in enumerate(dataset.scans)
    ]
    return _Evaluation(name, run_id, list(dataset.scans), predictions, figures_dir(pipeline, name), calls)


def _finish(pipeline: PipelineConfig, evaluation: _Evaluation, per_scan: list[dict], fused: list[dict]) -> dict:
    """Score one model from its tasks' results, log them to its run and return its
    metrics with ``placement`` and ``figures``."""
    name, figures = evaluation.name, evaluation.figures
    tracker = MLflowTracker(tracking_uri(pipeline), evaluation.run_id)
    scored = pool_scores(per_scan)
    saved: dict = {"panels": [], "sparsification": None}
    metrics = summarise_depth(scored)
    clouds = _log_fused(evaluation.scans, fused, tracker)
    metrics.update(clouds["metrics"])
    if clouds["tradeoff"]:
        metrics["tradeoff"] = clouds["tradeoff"]
    with storage.staged(figures) as local:  # published under a URI figures when the block ends
        for scan_result in per_scan:
            if scan_result["panel"] is not None:
                panel = save_png(local / Path(scan_result["panel_name"]).name, scan_result["panel"])
                saved["panels"].append(str(storage.rebase(panel, local, figures)))
                tracker.log_image(scan_result["panel"], key=f"depth_panel/{Path(scan_result['panel_name']).stem}", step=0)
        if scored["errors"] and pipeline.evaluate.mc_samples:
            curve = sparsification(np.concatenate(scored["errors"]), np.concatenate(scored["uncertainty"]))
            metrics["ause"] = float(curve["ause"])
            title = f"Sparsification, {name}"
            plot = plot_sparsification({f"{name}: U (Eq. 10)": curve}, local / f"sparsification_{name}.png", title=title)
            tracker.log_artifact(plot, "plots")
            saved["sparsification"] = str(storage.rebase(plot, local, figures))
    metrics["task_seconds"] = round(sum(result["seconds"] for result in per_scan + fused), 1)  # its tasks' own time
    where = {"predict": [r["placement"] for r in per_scan], "fuse": [r["placement"] for r in fused]}
    tracker.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))}, step=0)
    tracker.log_dict(metrics, "metrics.json")
    tracker.log_dict(where, "placement.json")
    metrics["run_id"] = evaluation.run_id
    print(f"[evaluate] {name}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, float)), flush=True)
    return {**metrics, "placement": where, "figures": {**saved, "previews": clouds["previews"], "error_clouds": clouds["error_clouds"]}}


def figures_dir(pipeline: PipelineConfig, name: str) -> Path | str:
    """Where the figures of model ``name`` go: ``<out>/figures/<name>/``."""
    return out_paths(pipeline).figures(name)


@torch.no_grad()
def predict_scan(
    checkpoint: str, tracking_uri: str, dataset: dict, predictions: str, mc_samples: int, gpus: float, panel: bool, first_seed: int
) -> dict:
    """One task: depth, confidence and U of every view of one scan, written in the
    prediction layout under ``predictions`` (a folder, or a URI: uploaded when the scan
    is done); returns the per-view depth errors, the pooled (error, U) pairs, the first
    view's depth panel (``panel``), and ``placement``. View ``i``'s MC-Dropout passes
    are seeded ``first_seed + i``."""
    started = time.perf_counter()
    device = worker_device(gpus, "an evaluation task")
    loaded = load_model(checkpoint, tracking_uri=tracking_uri)
    model = loaded.model.to(device).eval()
    task = make_task(network_train_config(loaded))
    scan_set = build_dataset(from_dict(DatasetConfig, dataset))
    scored: dict = defaultdict(list)
    scored.update(panel=None, panel_name=None, placement=placement(device))
    with storage.staged(predictions) as written:  # a URI's files are uploaded when the scan is done
        for index in range(len(scan_set)):
            sample = scan_set[index]
            batch = to_device(torch.utils.data.default_collate([sample]), device)
            out = task.predict(model, batch)
            depth, confidence = out["depth"][0].float().cpu(), out["confidence"][0].float().cpu()  # at the model's depth_scale
            uncertainty = None
            if mc_samples:
                result = mc_sample(
                    model, batch["images"], batch["K"], batch["world_to_cam"], batch["depth_values"], T=mc_samples, seed=first_seed + index
                )
                uncertainty = result.uncertainty[0].float().cpu()
            scene, view = sample["scene"], int(sample["ref_view"])
            write_depth_predictions(written, scene, view, depth, confidence, uncertainty)
            if bool(sample.get("has_gt", False)):
                # scored at the ground truth's resolution (``depth_gt`` is at ¼)
                at_gt = at_scale({"depth": depth, "uncertainty": uncertainty}, task.depth_scale, GT_SCALE)
                depth, uncertainty = at_gt["depth"], at_gt["uncertainty"]
                gt, mask = sample["depth_gt"], sample["mask_gt"] > 0
                interval = float(sample["depth_values"][1] - sample["depth_values"][0])
                errors = depth_errors(depth, gt, mask, interval=interval)
                if errors["count"]:
                    scored["views"].append(errors)
                    valid = mask & (gt > 0)
                    scored["errors"].append((depth - gt)[valid].abs().numpy())
                    if uncertainty is not None:
                        scored["uncertainty"].append(uncertainty[valid].numpy())
                if panel and index == 0:
                    reference = sample["images"][0].permute(1, 2, 0).numpy()
                    sigma = uncertainty.sqrt().numpy() if uncertainty is not None else None
                    scored["panel"] = depth_panel(reference, depth.numpy(), gt.numpy(), sigma, mask.numpy())
                    scored["panel_name"] = f"images/{scene}_{view:04d}.png"
    scored["seconds"] = time.perf_counter() - started
    return dict(scored)


def network_train_config(loaded) -> TrainConfig:
    """A loaded checkpoint's training config, with the network it holds (its scales)."""
    return replace(from_dict(TrainConfig, loaded.train_config), model={"name": loaded.name})


def pool_scores(per_scan: list[dict]) -> dict:
    """The scans' per-view errors and (error, U) pairs, pooled in scan order."""
    pooled: dict[str, list] = defaultdict(list)
    for result in per_scan:
        for key in ("views", "errors", "uncertainty"):
            pooled[key].extend(result.get(key, []))
    return pooled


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


def _fuse_calls(pipeline: PipelineConfig, evaluation: _Evaluation) -> list[dict]:
    """The arguments of :func:`fuse_scan` for each of one model's scans."""
    paths = data_paths(pipeline)
    return [
        {
            "test_root": str(paths.test_root),
            "scan": scan,
            "predictions": str(evaluation.predictions),
            "fusion": to_dict(pipeline.evaluate.fusion),
            "eval_root": None if paths.eval_root is None else str(paths.eval_root),
            "dtu": to_dict(pipeline.evaluate.dtu),
            "figures": str(evaluation.figures),
            "drops": list(pipeline.evaluate.tradeoff_drops),
        }
        for scan in evaluation.scans
    ]


def _log_fused(scans: list[str], fused: list[dict], tracker) -> dict:
    """Log one model's fused clouds, error clouds and previews (:func:`fuse_scan`'s
    results, in ``scans``' order) and its trade-off (``tradeoff/<score>`` at step
    ``round(100 × drop)``, and ``tradeoff.json``); returns ``metrics`` (pooled over the
    scans), ``previews`` (scan -> PNG), ``error_clouds`` (scan -> its two PLYs) and
    ``tradeoff`` (:func:`pool_tradeoff`)."""
    per_scan = defaultdict(list)
    previews, error_clouds = {}, {}
    for scan, result in zip(scans, fused):
        per_scan["points"].append(result["num_points"])
        if result["ply_path"] is not None:
            tracker.log_artifact(result["ply_path"], "point_clouds")
        if result["preview"] is not None:
            tracker.log_artifact(result["preview"], "previews")
            previews[scan] = result["preview"]
        for cloud in result["error_clouds"]:
            tracker.log_artifact(cloud, "point_clouds/errors")
        if result["error_clouds"]:
            error_clouds[scan] = result["error_clouds"]
        if result["unscored"]:
            log.warning("no DTU metrics for %s: %s", scan, result["unscored"])
            per_scan["unscored_scans"].append(scan)
        for key, value in {**result["scores"], **result["real"]}.items():
            per_scan[key].append(value)
    metrics = {"cloud/num_points": float(np.sum(per_scan["points"])), "cloud/unscored_scans": float(len(per_scan["unscored_scans"]))}
    for key in (*DTU_SCORES, *REAL_SCORES):
        if per_scan[key]:
            metrics[f"cloud/{key}"] = float(np.nanmean(per_scan[key]))
    tradeoff = pool_tradeoff([result["tradeoff"] for result in fused if result["tradeoff"]])
    for entry in tradeoff:
        scores = {f"tradeoff/{key}": float(value) for key, value in entry.items() if key != "drop"}
        tracker.log_metrics(scores, step=round(100 * entry["drop"]))
    if tradeoff:
        tracker.log_dict({"curve": tradeoff}, "tradeoff.json")
    return {"metrics": metrics, "previews": previews, "error_clouds": error_clouds, "tradeoff": tradeoff}


def fuse_scan(
    test_root: str, scan: str, predictions: str, fusion: dict, eval_root: str | None, dtu: dict, figures: str, drops: Sequence[float] = ()
) -> dict:
    """One task: fuse one scan's predictions into its PLY, then DTU's accuracy /
    completeness / overall and error clouds where ``eval_root`` has the scan's files,
    then the preview PNG of the cloud (and its error clouds) in ``figures``; and the
    clouds at each of ``drops``, scored (``tradeoff``: :func:`score_sweep`), from the
    same fusion as the main cloud. Where ``predictions`` and ``figures`` are URIs, the
    scan's maps are read from a local copy and what it writes is uploaded when it is
    done; the paths it returns are the published ones."""
    started = time.perf_counter()
    with storage.local_folder(predictions, scan) as maps, storage.staged(predictions) as clouds, storage.staged(figures) as pictures:
        result = _fuse_and_score(test_root, scan, maps, clouds, from_dict(FusionConfig, fusion), eval_root, dtu, pictures, drops)
    ply, preview = result["ply_path"], result["preview"]
    result["ply_path"] = None if ply is None else str(storage.rebase(ply, clouds, predictions))
    result["preview"] = None if preview is None else str(storage.rebase(preview, pictures, figures))
    result["error_clouds"] = [str(storage.rebase(path, pictures, figures)) for path in result["error_clouds"]]
    result["seconds"] = time.perf_counter() - started
    return result


def _fuse_and_score(
    test_root: str,
    scan: str,
    maps: Path,
    clouds: Path,
    fusion: FusionConfig,
    eval_root: str | None,
    dtu: dict,
    figures: Path,
    drops: Sequence[float],
) -> dict:
    """:func:`fuse_scan` on local folders: the predictions read from ``maps``, the PLY
    written to ``clouds``, the error clouds and the preview to ``figures``."""
    ply_path = PredictionLayout(clouds).point_cloud(scan)
    swept: dict = {}
    if drops:  # the main cloud and the trade-off's from one fusion
        fused, swept = fuse_scene_and_sweep(Path(test_root), scan, maps, fusion, drops, ply_path=ply_path)
    else:
        fused = fuse_scene(Path(test_root), scan, maps, fusion, ply_path=ply_path)
    dtu_config = from_dict(DTUMetricConfig, dtu)
    views = read_scan_views(test_root, scan)  # cameras (and masks) of every view
    result = {
        "num_points": fused["num_points"],
        "ply_path": None if fused["ply_path"] is None else str(fused["ply_path"]),
        "scores": {},
        "unscored": None,
        "preview": None,
        "error_clouds": [],
        "real": {},
        "tradeoff": score_sweep(swept, scan, maps, eval_root, dtu_config, views),
        "placement": placement("cpu"),  # fusion, scoring and previews: numpy and open3d on the CPU
    }
    if not fused["num_points"]:
        return result
    if eval_root is not None:
        errors_dir = figures / "error_clouds"
        try:
            scores = dtu_metrics(
                fused["points"], scan_number(scan), Path(eval_root), dtu_config, name=str(fused["ply_path"]), error_clouds=errors_dir
            )
            result["scores"] = {key: scores[key] for key in DTU_SCORES}
            result["error_clouds"] = [str(path) for path in error_cloud_paths(errors_dir, scan_number(scan))]
        except UMVSError as exc:  # e.g. a poor model's few points all outside the observed volume
            result["unscored"] = str(exc)
    result["real"] = mask_scores(views, scan, maps, fused["points"])
    shown = {f"{scan}: fused cloud, {fused['num_points']} points": (fused["points"], fused["colors"])}
    for caption, cloud in zip(ERROR_CLOUD_CAPTIONS, result["error_clouds"]):
        shown[caption.format(max_dist=dtu_config.max_dist)] = read_ply(cloud)
    hints = hints_from_cameras(views["world_to_cam"], fused["points"])
    result["preview"] = str(write_preview(figures / "previews" / f"{scan}.png", shown, **hints))
    return result


def sweep_scores(
    test_root: str | Path,
    scan: str,
    maps: Path,
    fusion: FusionConfig,
    drops: Sequence[float],
    eval_root: str | Path | None,
    dtu: DTUMetricConfig,
    views: dict,
) -> list[dict]:
    """One scan's clouds at each of ``drops`` (:func:`umvs.eval.fusion.fuse_confidence_sweep`:
    ``fusion`` with a confidence test that drops that share of each view's pixels with
    depth), scored by :func:`score_sweep`. Nothing is written."""
    return score_sweep(fuse_confidence_sweep(test_root, scan, maps, fusion, drops), scan, maps, eval_root, dtu, views)


def score_sweep(
    swept: Mapping[float, dict], scan: str, maps: Path, eval_root: str | Path | None, dtu: DTUMetricConfig, views: dict
) -> list[dict]:
    """Each cloud of a sweep (drop -> cloud, as :func:`umvs.eval.fusion.fuse_confidence_sweep`
    gives them) scored as the main cloud: ``drop``, ``num_points``, DTU's ``accuracy``,
    ``completeness`` and ``overall`` (mm) where ``eval_root`` has the scan's files and
    the cloud can be scored, and :func:`mask_scores` where the scan has object masks."""
    rows = []
    for drop, cloud in swept.items():
        row: dict = {"drop": drop, "num_points": cloud["num_points"]}
        if cloud["num_points"]:
            if eval_root is not None:
                name = f"{scan} fused at confidence drop {drop:g}"
                with contextlib.suppress(UMVSError):  # too few points in the observed volume: a drop without DTU scores
                    scores = dtu_metrics(cloud["points"], scan_number(scan), Path(eval_root), dtu, name=name)
                    row.update({key: scores[key] for key in DTU_SCORES})
            row.update(mask_scores(views, scan, maps, cloud["points"]))
        rows.append(row)
    return rows


def pool_tradeoff(per_scan: Sequence[Sequence[dict]]) -> list[dict]:
    """The trade-off over the scans (:func:`sweep_scores` of each, at the same drops):
    per drop, ``num_points`` summed and every other score the mean over the scans that
    have it, as the main cloud's metrics are pooled; ``[]`` without scans."""
    if not per_scan:
        return []
    pooled = []
    for rows in zip(*per_scan):
        entry: dict = {"drop": rows[0]["drop"], "num_points": int(sum(row["num_points"] for row in rows))}
        for key in (*DTU_SCORES, *REAL_SCORES):
            values = [row[key] for row in rows if key in row]
            if values:
                entry[key] = float(np.mean(values))
        pooled.append(entry)
    return pooled


def tradeoff_measures(curves: Mapping[str, Sequence[dict]]) -> tuple[Measure, Measure] | None:
    """The accuracy and completeness the curves are compared by: DTU's (mm, lower is
    better) where every model has them at some drop, else visual-hull consistency and
    mask coverage where the scans have masks; ``None`` (point counts only) otherwise."""
    for accuracy, completeness in TRADEOFF_MEASURES:
        if all(any(accuracy.key in row and completeness.key in row for row in curve) for curve in curves.values()):
            return accuracy, completeness
    return None


def mask_scores(views: dict, scan: str, maps: Path, points: np.ndarray) -> dict:
    """The scores of a cloud that need no ground truth, where the scan has an object
    mask for every view (:func:`umvs.eval.real_scores.real_scores`, masks used for
    scoring only): ``hull_consistency``, ``hull_seen`` and ``mask_coverage`` (at the
    depth maps' resolution: a cloud fused from small depth maps cannot hit every pixel
    of a full-size mask); ``{}`` without masks. ``views``: the scan's
    :func:`umvs.eval.real_scores.read_scan_views`."""
    if views["masks"] is None:
        return {}
    layout = PredictionLayout(maps)
    depth_width = read_pfm(layout.depth(scan, layout.views(scan)[0])).shape[1]
    scale = depth_width / views["image_sizes"][0][1]
    scores = real_scores(points, views["K"], views["world_to_cam"], views["masks"], coverage_scale=scale)
    return {key: scores[key] for key in REAL_SCORES}


#: The scores of :func:`_real_scores`, logged as ``cloud/<name>`` (the mean over scans).
REAL_SCORES = ("hull_consistency", "hull_seen", "mask_coverage")
#: The trade-off plot's file name in ``<out>/figures/``.
TRADEOFF_PLOT = "tradeoff.png"
#: DTU's point-cloud scores (mm), logged as ``cloud/<name>`` (the mean over scans).
DTU_SCORES = ("accuracy", "completeness", "overall")
#: The (accuracy, completeness) pairs a trade-off is compared by, in order of preference
#: (:func:`tradeoff_measures`): DTU's distances against ground truth, then the masks' shares.
TRADEOFF_MEASURES = (
    (Measure("accuracy", higher_is_better=False), Measure("completeness", higher_is_better=False)),
    (Measure("hull_consistency"), Measure("mask_coverage")),
)

#: Captions of the error clouds' rows in a preview, in :func:`error_cloud_paths`' order.
ERROR_CLOUD_CAPTIONS = (
    "data -> stl distance: white 0 .. red {max_dist:g}, green beyond, blue outside the mask",
    "stl -> data distance: white 0 .. red {max_dist:g}, green beyond, blue not evaluated",
)


def main(argv=None) -> int:
    parser = job_parser(__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT", help="a model to evaluate (repeatable)")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    models = dict(item.split("=", 1) for item in args.model)
    run(pipeline_from_args(args), models, address=args.address)
    return 0


if __name__ == "__main__":
    sys.exit(main())
