"""Stage 0: RGB2Flow (PWC-Lite) trained without labels, then the flow cache.

python -m jobs.flow --config tiny_cpu
ray job submit --working-dir . -- python -m jobs.flow --config mvsnet_dtu
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from jobs.common import data_paths, fixed_light, has_ground_truth, out_paths, run_main, stage_config, tracking_uri
from jobs.config import PipelineConfig
from jobs.remote import run_calls
from jobs.stage import record, run_stage
from umvs.config import from_dict, replace, to_dict
from umvs.data.datasets import DatasetConfig, build_dataset
from umvs.devices import worker_device
from umvs.errors import MissingFileError
from umvs.eval.flow_metrics import flow_epe, gt_depth_reader, length_bins
from umvs.io.flowcache import FlowCache
from umvs.models.outputs import flow_scale
from umvs.train.checkpoint import checkpoint_hash
from umvs.train.flows import build_flow_cache, write_flow_manifest
from umvs.train.loading import load_model
from umvs.train.ray_instance import placement
from umvs.train.tracking import TAG_FLOW_CACHE, TAG_FLOW_CACHE_MODEL_HASH, MLflowTracker

#: Stage-1 training items whose flows the EPE after stage 0 is measured on (the first ones).
EPE_ITEMS = 32


def run(pipeline: PipelineConfig, *, parent_run_id: str | None = None, address: str | None = None) -> dict:
    outcome = run_stage(pipeline, "flow", parent_run_id=parent_run_id, address=address)
    if not outcome.get("skipped") and has_ground_truth(pipeline):
        outcome["metrics"].update(measure_flow(pipeline, outcome["checkpoint"], outcome.get("run_id")))
    cache, where = ensure_flow_cache(pipeline, outcome["checkpoint"], address=address)
    outcome["flow_cache"] = str(cache)
    if outcome.get("run_id"):  # the cache's lineage on the run whose model wrote it
        tags = {TAG_FLOW_CACHE: str(cache), TAG_FLOW_CACHE_MODEL_HASH: FlowCache(cache).manifest().get("model_hash")}
        MLflowTracker(tracking_uri(pipeline), outcome["run_id"]).set_tags({k: v for k, v in tags.items() if v})
    if where:
        outcome["flow_cache_placement"] = where
    record(pipeline, "flow", outcome)
    return outcome


def measure_flow(pipeline: PipelineConfig, checkpoint: str, run_id: str | None) -> dict:
    """RGB2Flow's EPE against the GT flow and zero flow's on the first
    :data:`EPE_ITEMS` items of stage 1's training data: the (reference, source) pairs
    the flow cache holds and L_fc reads, which may be more or farther apart than the
    pairs stage 0 trains on (:func:`umvs.eval.flow_metrics.flow_epe`). Printed and
    logged to the flow run as ``flow/epe_px``, ``flow/zero_epe_px`` and
    ``flow/epe_ratio``, and by the GT flow's length (``flow/epe_gt_0_2px``,
    ``flow/share_gt_0_2px``, ...: long flows are learnt last); returns those metrics."""
    config = stage_config(pipeline, "pretrain")
    data = replace(config.data.train, **fixed_light(data_paths(pipeline)), load_gt=True)
    model = load_model(checkpoint, kind="flow", tracking_uri=tracking_uri(pipeline)).model
    dataset = build_dataset(data)
    found = flow_epe(model, dataset, flow_scale(config.model.name), gt_depth_reader(data), max_items=EPE_ITEMS)
    metrics = {"flow/epe_px": found["epe_px"], "flow/zero_epe_px": found["zero_epe_px"], "flow/epe_ratio": found["ratio"]}
    by_length = []  # of each length bin some visible pixel fell in
    for name, caption in length_bins():
        epe, share = found[f"epe_{name}"], found[f"share_{name}"]
        if math.isfinite(epe):
            metrics.update({f"flow/epe_{name}": epe, f"flow/share_{name}": share})
            by_length.append(f"{caption} {epe:.3g} px ({share:.0%} of them)")
    print(
        f"[flow] RGB2Flow's end-point error against the GT flow: {found['epe_px']:.3g} px against zero flow's"
        f" {found['zero_epe_px']:.3g} px, ratio {found['ratio']:.2f} (1: no better than zero flow;"
        f" {found['pixels']} visible pixels, {min(EPE_ITEMS, len(dataset))} stage-1 training views)",
        flush=True,
    )
    print(f"[flow] its EPE by the GT flow's length (pixels of the flows' resolution): {', '.join(by_length)}", flush=True)
    if run_id:
        MLflowTracker(tracking_uri(pipeline), run_id).log_metrics(metrics, step=0)
    return metrics


def ensure_flow_cache(pipeline: PipelineConfig, checkpoint: str, *, address: str | None = None) -> tuple[Path | str, list[dict]]:
    """Flows of every (reference, source) training pair, computed once per model: one
    task per scene with the ``flow_cache`` step's resources (in this process with
    ``workers: 0``). Returns the cache folder and where each task ran (none when the
    cache was already complete)."""
    root = out_paths(pipeline).flow_cache
    model_hash = checkpoint_hash(checkpoint)
    cache = FlowCache(root)
    try:  # one read of the manifest (a request, on an object store)
        complete = cache.manifest().get("model_hash") == model_hash
    except MissingFileError:
        complete = False
    if complete:
        return root, []
    config = stage_config(pipeline, "pretrain")
    train = replace(config.data.train, **fixed_light(data_paths(pipeline)), load_gt=False)
    scenes = build_dataset(train).scans  # opens every scene here: a bad file fails before any task starts
    resources = pipeline.resources_for("flow_cache")
    scale = flow_scale(config.model.name)
    print(f"[flow] caching flows of {len(scenes)} scene(s) into {root} ({resources.gpus:g} GPU, {resources.cpus:g} CPU a task)", flush=True)
    calls = [
        {
            "checkpoint": checkpoint,
            "tracking_uri": tracking_uri(pipeline),
            "dataset": to_dict(replace(train, scans=[scene], scan_list=None)),
            "root": str(root),
            "scale": scale,
            "model_hash": model_hash,
            "gpus": resources.gpus,
        }
        for scene in scenes
    ]
    shards = run_calls(cache_scene, calls, resources, what="flow cache", field="resources.flow_cache", address=address, targets=[root])
    write_flow_manifest(str(root), scale, model_hash, sum(s["pairs_written"] + s["pairs_skipped"] for s in shards))
    return root, [shard["placement"] for shard in shards]


def cache_scene(checkpoint: str, tracking_uri: str, dataset: dict, root: str, scale: float, model_hash: str, gpus: float) -> dict:
    """One task: the flows of one scene's pairs into the cache (pairs already there
    are kept); returns its summary and ``placement``."""
    device = worker_device(gpus, "a flow-cache task")
    flow_model = load_model(checkpoint, kind="flow", tracking_uri=tracking_uri).model.to(device)
    summary = build_flow_cache(
        flow_model, build_dataset(from_dict(DatasetConfig, dataset)), root, scale, model_hash=model_hash, progress=False, manifest=False
    )
    return {**summary, "placement": placement(device)}


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv)


if __name__ == "__main__":
    sys.exit(main())
