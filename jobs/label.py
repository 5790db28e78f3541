"""Stage 2: MC-Dropout pseudo-labels (T passes per view) of the training set, on Ray
Data, into a Parquet label set.

    python -m jobs.label --config tiny_cpu
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from jobs.common import data_paths, fixed_light, out_paths, run_main, stage_config, tracking_uri
from jobs.config import PipelineConfig
from jobs.stage import record
from labeling.config import LabelTracking
from labeling.job import LabelJobResult, run_label_job
from umvs.errors import ConfigError
from umvs.io import storage
from umvs.train.tracking import (
    TAG_CHECKPOINT,
    TAG_CHECKPOINT_HASH,
    TAG_CHECKPOINT_RUN,
    TAG_LABEL_SET,
    TAG_LABEL_SET_CHECKSUM,
    TAG_LABEL_SET_ID,
    MLflowTracker,
    local_tracking_uri,
)


def run(
    pipeline: PipelineConfig,
    checkpoint: str,
    *,
    parent_run_id: str | None = None,
    address: str | None = None,
    model_run_id: str | None = None,
) -> dict:
    paths = data_paths(pipeline)
    label = pipeline.label_job_config()  # the label: section with the label step's resources
    started = time.perf_counter()
    where = (
        f"with {label.workers} actor(s) ({label.gpus_per_worker:g} GPU, {label.cpus_per_worker:g} CPU each)"
        if label.workers
        else f"in this process ({label.gpus_per_worker:g} GPU)"
    )
    print(f"[label] T={label.T} MC-Dropout passes per view {where} into {out_paths(pipeline).labels}", flush=True)
    train = stage_config(pipeline, "pretrain").data.train
    overrides = {**fixed_light(paths), "scans": train.scans, "scan_list": train.scan_list}  # the scans post-training reads
    tracking = LabelTracking(
        uri=tracking_uri(pipeline),
        experiment=pipeline.experiment,
        run_name=f"{pipeline.name}-label",
        model_run_id=model_run_id,
        parent_run_id=parent_run_id,
    )
    result = run_label_job(
        checkpoint, paths.train_root, out_paths(pipeline).labels, label, tracking=tracking, dataset_overrides=overrides, address=address
    )
    tag_label_run(tracking.uri, result)
    outcome = {
        "label_set": str(out_paths(pipeline).labels),
        "run_id": result.run_id,
        "seconds": round(time.perf_counter() - started, 1),
        "summary": result.summary(),
        "placement": result.placement,
    }
    record(pipeline, "label", outcome)
    print(f"[label] done in {outcome['seconds']:.0f}s: {outcome['summary']}", flush=True)
    return outcome


def label_tracking_uri(out: str | os.PathLike, given: str | None = None) -> str:
    """The tracking URI of ``umvs label``: ``given``, else ``MLFLOW_TRACKING_URI``, else
    the SQLite store ``mlflow.db`` beside the label set ``out`` (in its parent folder:
    the label set's own folder holds only the set); a URI ``out`` needs one given."""
    uri = given or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    if storage.is_uri(out):
        raise ConfigError("--mlflow-uri", "a tracking URI (or MLFLOW_TRACKING_URI, or --no-tracking) where --out is a URI", str(out))
    return local_tracking_uri(Path(out).resolve().parent)


def tag_label_run(tracking_uri: str | None, result: LabelJobResult) -> None:
    """Complete the label run's lineage: the checkpoint it labelled with (spec and
    training run, beside the weights hash the job tags) and the label set's id and
    checksum, under the names every stage's run uses (:mod:`umvs.train.tracking`)."""
    if not (tracking_uri and result.run_id):
        return
    checkpoint = result.manifest.get("checkpoint", {})
    tags = {
        TAG_CHECKPOINT: checkpoint.get("spec"),
        TAG_CHECKPOINT_RUN: checkpoint.get("run_id"),
        TAG_CHECKPOINT_HASH: checkpoint.get("hash"),
        TAG_LABEL_SET: str(result.root),
        TAG_LABEL_SET_ID: result.label_set_id,
        TAG_LABEL_SET_CHECKSUM: result.content_checksum,
    }
    MLflowTracker(tracking_uri, result.run_id).set_tags({k: v for k, v in tags.items() if v})


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv, checkpoint=("--checkpoint", "the stage-1 checkpoint (path or MLflow run id)"))


if __name__ == "__main__":
    sys.exit(main())
