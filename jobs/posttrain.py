"""Stage 3: post-training on the uncertainty-filtered pseudo labels (Eq. 11-12),
starting from the stage-1 model.

    python -m jobs.posttrain --config tiny_cpu --init outputs/.../checkpoint.pt

The label set's files are checked against its manifest (SHA-256) before anything
starts; a damaged set, like any error of the project's family, exits with status 2.
"""

from __future__ import annotations

import sys

from jobs.common import flow_cache_changes, out_paths, run_main
from jobs.config import PipelineConfig
from jobs.stage import run_stage
from umvs.io.labelset import LabelSet


def run(
    pipeline: PipelineConfig,
    init_checkpoint: str,
    *,
    parent_run_id: str | None = None,
    address: str | None = None,
    lineage: dict | None = None,
) -> dict:
    labels = out_paths(pipeline).labels
    LabelSet(labels).verify_files()  # raises naming a damaged file, in seconds
    changes = flow_cache_changes(pipeline, "posttrain")
    changes["data"] = {**changes.get("data", {}), "label_set": str(labels)}
    changes["init_checkpoint"] = init_checkpoint
    return run_stage(pipeline, "posttrain", parent_run_id=parent_run_id, address=address, runtime={"tags": lineage or {}}, **changes)


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv, checkpoint=("--init", "the stage-1 checkpoint to start from"))


if __name__ == "__main__":
    sys.exit(main())
