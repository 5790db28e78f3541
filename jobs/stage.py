"""Run one training stage of the pipeline: skipped when its run already finished,
resumed from its newest intact checkpoint when the run stopped part-way."""

from __future__ import annotations

import logging
import time

from jobs.common import out_paths, read_json, stage_config, write_json
from jobs.config import PipelineConfig
from umvs.config import replace
from umvs.io import storage
from umvs.train.checkpoint import CHECKPOINT_FILE, checkpoint_folders, newest_intact
from umvs.train.trainer import train

log = logging.getLogger(__name__)


def run_stage(pipeline: PipelineConfig, stage: str, *, parent_run_id: str | None = None, address: str | None = None, **changes) -> dict:
    """Train ``stage`` (or find it finished) and return ``{checkpoint, run_id,
    tracking_uri, metrics, seconds, skipped}``; the result is also kept in
    ``<out>/results.json``. ``tracking_uri`` is the store ``run_id`` is in: a finished
    stage found again keeps the store it was trained with, which a re-run elsewhere
    (a cluster's run re-run locally) may not share."""
    config = stage_config(pipeline, stage, parent_run_id=parent_run_id, **changes)
    found = newest_intact(checkpoint_folders(storage.join(config.runtime.storage, config.runtime.name)))
    if found is not None and found[1]["epoch"] >= config.schedule.epochs - 1:
        previous = read_json(out_paths(pipeline).results).get(stage, {})
        log.info("%s: finished run found at %s, skipping", stage, found[0])
        return {**previous, "checkpoint": str(storage.join(found[0], CHECKPOINT_FILE)), "skipped": True}
    if found is not None:
        print(f"[{stage}] resuming from {found[0]} ({found[1]['epoch'] + 1} of {config.schedule.epochs} epochs done)", flush=True)
        # the loop's fallback where Ray Train's own list of the run's checkpoints is lost
        config = replace(config, runtime={"resume_from": str(found[0])})
    started = time.perf_counter()
    origin = f" from {config.init_checkpoint}" if config.init_checkpoint else ""
    print(
        f"[{stage}] training {config.model.name if stage != 'flow' else 'PWC-Lite'}{origin} on {config.data.train.root} "
        f"with {config.runtime.workers} worker(s)",
        flush=True,
    )
    result = train(config, address=address)
    outcome = {
        "checkpoint": str(storage.join(result.checkpoint, CHECKPOINT_FILE)) if result.checkpoint else None,
        "run_id": result.run_id,
        "tracking_uri": config.runtime.mlflow_uri,
        "metrics": {k: v for k, v in result.metrics.items() if isinstance(v, (int, float))},
        "seconds": round(time.perf_counter() - started, 1),
        "skipped": False,
        "placement": result.metrics.get("placement"),
    }
    record(pipeline, stage, outcome)
    print(f"[{stage}] done in {outcome['seconds']:.0f}s: {summary_line(outcome['metrics'])}", flush=True)
    return outcome


def record(pipeline: PipelineConfig, step: str, outcome: dict) -> None:
    """Keep a step's outcome in ``<out>/results.json`` (read by later steps and reruns)."""
    path = out_paths(pipeline).results
    content = read_json(path)
    content[step] = outcome
    write_json(path, content)


def summary_line(metrics: dict) -> str:
    keys = ("train/total", "val/mean_abs", "val/pct_within_2_intervals", "ddp/params_in_sync")
    return ", ".join(f"{k} {metrics[k]:.4g}" for k in keys if k in metrics)
