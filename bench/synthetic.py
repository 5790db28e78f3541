"""Benchmark: time to generate a synthetic dataset and to load one training batch.

Prints one JSON line. ``--preset`` picks the synthetic preset (default: ``default``).

    .venv/bin/python bench/synthetic.py [--preset default] [--batch 4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from umvs.config import replace
from umvs.data import synthetic
from umvs.data.datasets import build_dataset
from umvs.train.config import preset as training_preset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    config = synthetic.preset(args.preset)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder) / "data"
        started = time.perf_counter()
        summary = synthetic.generate(config, root)
        generate_s = time.perf_counter() - started

        # the training set of the mvsnet_dtu recipe, on the generated scenes
        train = training_preset("mvsnet_dtu").data.train
        dataset = build_dataset(
            replace(train, root=str(root / "dtu_train"), num_views=min(7, config.num_views), num_depths=config.num_depths)
        )
        loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch, shuffle=True, generator=torch.Generator().manual_seed(0))
        started = time.perf_counter()
        batch = next(iter(loader))
        load_s = time.perf_counter() - started
    print(
        json.dumps(
            {
                "bench": "synthetic",
                "preset": args.preset,
                "machine": f"{platform.machine()} {os.cpu_count()} cores",
                "scenes": len(summary["scans"]["train"]) + len(summary["scans"]["holdout"]),
                "views": config.num_views,
                "lights": config.num_lights,
                "train_size": list(config.train_size),
                "generate_s": round(generate_s, 2),
                "batch": args.batch,
                "batch_images_shape": list(batch["images"].shape),
                "load_batch_s": round(load_s, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
