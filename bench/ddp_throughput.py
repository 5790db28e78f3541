"""Training throughput of Ray Train DDP: 1 worker × 2 threads against 2 workers × 1
thread (the same total threads), stage-1 pre-training at the tiny preset, plus 1 worker
× 1 thread as the base of the scaling efficiency. The 2×1 / 1×2 ratio is what
data-parallel training gains or costs over one process with the same threads (gloo
all-reduce, Ray); ``2×1 / (2 · 1×1)`` is the scaling efficiency of the second worker.

Each configuration trains ``--epochs`` epochs over the same training set (36 items
of the default synthetic set: 36 steps of one sample for 1 worker, 18 per worker for
2). Prints one JSON line: samples/s of each in the last epoch (all workers together,
warm) and end to end (wall clock of ``train`` including Ray Train's start).

    .venv/bin/python bench/ddp_throughput.py [--epochs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import ray

from umvs.data import synthetic
from umvs.train.config import preset
from umvs.train.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=3, help="epochs per configuration (the last one is measured)")
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    figures = {"bench": "ddp_throughput", "machine": f"{os.cpu_count()} cores CPU", "epochs": args.epochs}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        synthetic.generate(synthetic.preset("default"), root / "data")
        for workers, threads in ((1, 1), (1, 2), (2, 1)):
            config = preset(
                "tiny_cpu",
                "pretrain",
                data={"train": {"root": str(root / "data" / "dtu_train")}, "val": None},
                loss={"use_flow_depth": False},
                schedule={"epochs": args.epochs, "log_every": 1000},
                runtime={
                    "name": f"ddp{workers}x{threads}",
                    "storage": str(root / "runs"),
                    "workers": workers,
                    "cpus_per_worker": float(threads),
                    "threads_per_worker": threads,
                },
            )
            started = time.perf_counter()
            result = train(config)
            wall = time.perf_counter() - started
            key = f"{workers}x{threads}"
            figures[f"{key}_samples_per_s"] = round(result.metrics["train/samples_per_s"], 3)
            samples = args.epochs * result.metrics["train/steps"] * workers * config.schedule.batch_size
            figures[f"{key}_end_to_end_samples_per_s"] = round(samples / wall, 3)
            figures[f"{key}_wall_s"] = round(wall, 1)
    figures["ddp_ratio_2x1_over_1x2"] = round(figures["2x1_samples_per_s"] / figures["1x2_samples_per_s"], 3)
    figures["scaling_efficiency_2x1"] = round(figures["2x1_samples_per_s"] / (2 * figures["1x1_samples_per_s"]), 3)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
