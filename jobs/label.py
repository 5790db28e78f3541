"""Stage 2: MC-Dropout pseudo-labels (T passes per view) of the training set, on Ray
Data, into a Parquet label set.

    python -m jobs.label --config tiny_cpu
"""

from __future__ import annotations

import sys
import time

from jobs.common import data_paths, fixed_light, out_paths, run_main, stage_config, tracking_uri
from jobs.config import PipelineConfig
from jobs.stage import record
from labeling.config import LabelTracking
from labeling.job import run_label_job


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
    print(
        f"[label] T={label.T} MC-Dropout passes per view with {label.workers} actor(s) "
        f"({label.gpus_per_worker:g} GPU, {label.cpus_per_worker:g} CPU each) into {out_paths(pipeline).labels}",
        flush=True,
    )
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


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv, checkpoint=("--checkpoint", "the stage-1 checkpoint (path or MLflow run id)"))


if __name__ == "__main__":
    sys.exit(main())
