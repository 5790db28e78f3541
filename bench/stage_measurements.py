"""Measurements of the self-supervision signals on synthetic scenes (CPU, one process):

* ``rgb2flow`` -- train PWC-Lite without labels (800 steps by default, about 15 min on
  2 cores), then the end-point error against the ground-truth flow (Depth2Flow of GT
  depth, on pixels the GT geometry says are visible in the source) versus the
  zero-flow baseline, overall and by GT flow magnitude. Unsupervised flow learns
  large displacements late: on 2 cores, 500 steps gave 2.17×, 800 gave 6.06×;
* ``stage1`` -- 200 steps of L'_pc + λ·L_fc from scratch (flows from that RGB2Flow
  model), depth error against GT (used only to measure) before and after.

Prints one JSON line with the figures. ``--quick`` shrinks everything for a smoke run.

    .venv/bin/python bench/stage_measurements.py [--quick] [--out outputs/bench_stage]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from umvs.config import replace
from umvs.data import synthetic
from umvs.data.datasets import build_dataset
from umvs.eval import flow_metrics
from umvs.eval.depth_metrics import depth_errors
from umvs.models.outputs import at_scale, flow_scale
from umvs.train.config import preset
from umvs.train.loading import load_model
from umvs.train.stages import GT_SCALE, make_task, to_device
from umvs.train.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/bench_stage")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--flow-steps", type=int, default=800)
    parser.add_argument("--stage1-steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(2)
    out = Path(args.out).resolve()
    flow_steps = 20 if args.quick else args.flow_steps
    stage1_steps = 10 if args.quick else args.stage1_steps
    data = out / "data"
    if not (data / "synthetic.json").exists():
        synthetic.generate(synthetic.preset("micro" if args.quick else "default"), data, progress=False)

    figures = {"machine": "cpu", "threads": torch.get_num_threads()}
    started = time.perf_counter()
    flow_config = stage_config("flow", data, out, "bench_flow", flow_steps)
    flow_result = train(flow_config)
    figures["flow_train_s"] = round(time.perf_counter() - started, 1)
    figures.update(flow_epe(flow_result.checkpoint, flow_config))

    started = time.perf_counter()
    stage1 = stage_config(
        "pretrain",
        data,
        out,
        "bench_stage1",
        stage1_steps,
        flow_checkpoint=str(flow_result.checkpoint / "checkpoint.pt"),
        loss={"use_flow_depth": True},
    )
    before = depth_error_of(stage1, None)
    result = train(stage1)
    figures["stage1_train_s"] = round(time.perf_counter() - started, 1)
    after = depth_error_of(stage1, result.checkpoint)
    figures.update({f"stage1_before_{k}": v for k, v in before.items()})
    figures.update({f"stage1_after_{k}": v for k, v in after.items()})
    print(json.dumps(figures))


def stage_config(stage, data: Path, out: Path, name: str, steps: int, **changes):
    """The ``tiny_cpu`` preset for ``steps`` optimiser steps (as many epochs as that
    takes over the training set), no Ray, no validation."""
    config = preset(
        "tiny_cpu",
        stage,
        data={"train": {"root": str(data / "dtu_train")}, "val": {"root": str(data / "test")}},
        runtime={"name": name, "storage": str(out / "runs"), "workers": 0, "threads_per_worker": 2},
        **changes,
    )
    items = len(make_task(config).train_dataset())
    per_epoch = min(steps, items)
    return replace(
        config, schedule={"epochs": math.ceil(steps / per_epoch), "max_steps_per_epoch": per_epoch, "log_every": 25, "val_max_batches": 0}
    )


def flow_epe(checkpoint: Path, config) -> dict:
    """Mean end-point error (1/4-resolution pixels) of the trained flow and of zero
    flow against Depth2Flow of GT depth, on source-visible pixels, overall and by GT
    flow magnitude (:func:`umvs.eval.flow_metrics.flow_epe`)."""
    model = load_model(checkpoint, kind="flow").model
    data = replace(config.data.train, load_gt=True, light="random")
    found = flow_metrics.flow_epe(model, build_dataset(data), flow_scale(config.model.name), flow_metrics.gt_depth_reader(data))
    return {f"flow_{key}": value if key == "pixels" else round(value, 4) for key, value in found.items()}


@torch.no_grad()
def depth_error_of(config, checkpoint: Path | None) -> dict:
    """Mean depth error on the held-out test views, of a checkpoint or of the
    untrained (seeded) network."""
    torch.manual_seed(config.runtime.seed)
    task = make_task(config)
    model = task.build_model() if checkpoint is None else load_model(checkpoint, expect=config.model.name).model
    model.eval()
    dataset = task.val_dataset()
    maes = []
    for index in range(len(dataset)):
        batch = to_device(torch.utils.data.default_collate([dataset[index]]), torch.device("cpu"))
        depth = at_scale(task.predict(model, batch), task.depth_scale, GT_SCALE)["depth"][0]
        result = depth_errors(depth, batch["depth_gt"][0], batch["mask_gt"][0] > 0)
        if result["count"]:
            maes.append(result["mean_abs"])
    return {"mean_abs_mm": round(float(np.mean(maes)), 3), "views": len(maes)}


if __name__ == "__main__":
    main()
