"""Stage 1: self-supervised pre-training with L'_ssp (Eq. 9), flows from the cache.

python -m jobs.pretrain --config tiny_cpu
"""

from __future__ import annotations

import sys

from jobs.common import flow_cache_changes, run_main
from jobs.config import PipelineConfig
from jobs.stage import run_stage


def run(pipeline: PipelineConfig, *, parent_run_id: str | None = None, address: str | None = None, flow_run_id: str | None = None) -> dict:
    tags = {"umvs.flow_run": flow_run_id} if flow_run_id else {}
    return run_stage(
        pipeline,
        "pretrain",
        parent_run_id=parent_run_id,
        address=address,
        runtime={"tags": tags},
        **flow_cache_changes(pipeline, "pretrain"),
    )


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv)


if __name__ == "__main__":
    sys.exit(main())
