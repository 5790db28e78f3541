"""Stage 0: RGB2Flow (PWC-Lite) trained without labels, then the flow cache.

python -m jobs.flow --config tiny_cpu
ray job submit --working-dir . -- python -m jobs.flow --config mvsnet_dtu
"""

from __future__ import annotations

import sys

import torch

from jobs.common import data_paths, fixed_light, out_paths, run_main, stage_config, tracking_uri
from jobs.config import PipelineConfig
from jobs.stage import record, run_stage
from umvs.config import replace
from umvs.data.datasets import build_dataset
from umvs.io.flowcache import FlowCache
from umvs.models.outputs import flow_scale
from umvs.train.checkpoint import checkpoint_hash
from umvs.train.flows import build_flow_cache
from umvs.train.loading import load_model


def run(pipeline: PipelineConfig, *, parent_run_id: str | None = None, address: str | None = None) -> dict:
    outcome = run_stage(pipeline, "flow", parent_run_id=parent_run_id, address=address)
    outcome["flow_cache"] = str(ensure_flow_cache(pipeline, outcome["checkpoint"]))
    record(pipeline, "flow", outcome)
    return outcome


def ensure_flow_cache(pipeline: PipelineConfig, checkpoint: str):
    """Flows of every (reference, source) training pair, computed once per model."""
    root = out_paths(pipeline).flow_cache
    model_hash = checkpoint_hash(checkpoint)
    cache = FlowCache(root)
    if (root / "manifest.json").is_file() and cache.manifest().get("model_hash") == model_hash:
        return root
    config = stage_config(pipeline, "pretrain")
    train = replace(config.data.train, **fixed_light(data_paths(pipeline)))
    flow_model = load_model(checkpoint, kind="flow", tracking_uri=tracking_uri(pipeline)).model
    flow_model.to("cuda" if torch.cuda.is_available() else "cpu")
    print(f"[flow] caching flows of every training pair into {root}", flush=True)
    build_flow_cache(
        flow_model, build_dataset(replace(train, load_gt=False)), str(root), flow_scale(config.model.name), model_hash=model_hash
    )
    return root


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], run, argv)


if __name__ == "__main__":
    sys.exit(main())
