"""Train the RGB2Flow prior that ships with umvs (``shipped:rgb2flow_synthetic``).

Stage 0 of the demo preset (``tiny_cpu``'s PWC-Lite, its unsupervised loss) from
scratch, in one process, on synthetic scenes of another seed than the demo's, so the
demo's scenes are not among them. Then its end-point error on the demo's own scenes
(stage 1's training pairs, as the demo's flow step measures it), and the weights, in
half precision with no optimizer state, written to ``--out`` (a temp name, then
renamed). The demo fine-tunes them in its 36 flow steps: from scratch those 36 steps
leave RGB2Flow about as good as zero flow (bench/RESULTS.md, #14).

    .venv/bin/python bench/flow_prior.py                   # ~7 minutes on 2 cores
    .venv/bin/python bench/flow_prior.py --epochs 1 --out /tmp/prior.pt

Prints a log line per training step batch and one JSON line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from jobs.common import setup_logging, stage_config
from jobs.config import load_pipeline_config
from jobs.flow import measure_flow
from umvs.config import replace
from umvs.data import synthetic
from umvs.io.atomic import atomic_write_bytes
from umvs.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
from umvs.train.loading import SHIPPED_WEIGHTS
from umvs.train.trainer import train

#: The shipped prior's file.
PRIOR = SHIPPED_WEIGHTS / "rgb2flow_synthetic.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PRIOR, help=f"the weights file (default: {PRIOR})")
    parser.add_argument("--epochs", type=int, default=12, help="epochs of stage 0 (72 steps each at the defaults)")
    parser.add_argument("--seed", type=int, default=1, help="the synthetic scenes' seed (the demo's is 0)")
    parser.add_argument("--scenes", type=int, default=6, help="synthetic training scenes")
    parser.add_argument("--work", type=Path, help="keep the scenes and the run here (default: a temp folder)")
    args = parser.parse_args()
    setup_logging(0)  # the training loop's progress lines
    if args.seed == synthetic.preset("default").seed:
        parser.error(f"--seed {args.seed} is the demo's own: the prior would be trained on the scenes it is judged on")
    with tempfile.TemporaryDirectory() as temp:
        work = args.work or Path(temp)
        print(json.dumps(build_prior(work, args.out, epochs=args.epochs, seed=args.seed, scenes=args.scenes)), flush=True)


def build_prior(work: Path, out: Path, *, epochs: int, seed: int, scenes: int) -> dict:
    """Train, measure and write the prior; returns the bench's JSON record."""
    train_data, demo_data = work / "scenes", work / "demo_scenes"
    synthetic.generate(synthetic.preset("default", seed=seed, num_scenes=scenes), train_data)
    synthetic.generate(synthetic.preset("default"), demo_data)
    pipeline = replace(load_pipeline_config("tiny_cpu"), data=str(train_data), out=str(work / "pipeline"), workers=0, train_list="all")
    config = stage_config(pipeline, "flow", init_checkpoint=None, schedule={"epochs": epochs}, runtime={"name": "flow-prior"})
    started = time.perf_counter()
    result = train(config)
    train_s = time.perf_counter() - started
    trained = str(Path(result.checkpoint) / CHECKPOINT_FILE)
    checkpoint = load_checkpoint(trained)

    # The demo's flow step measures on its own scenes (stage 1's training pairs); so here.
    demo = replace(pipeline, data=str(demo_data), train_list=None)
    measured = measure_flow(demo, trained, None)
    halves = {name: tensor.half() if tensor.is_floating_point() else tensor for name, tensor in checkpoint["model"].items()}
    extra = {
        "trained_by": "bench/flow_prior.py",
        "synthetic_seed": seed,
        "synthetic_scenes": scenes,
        "demo_epe_ratio": measured["flow/epe_ratio"],
    }
    content = {**checkpoint, "model": halves, "optimizer": None, "scheduler": None, "scaler": None, "extra": extra}
    buffer = io.BytesIO()
    torch.save(content, buffer)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, buffer.getvalue())
    shipped = measure_flow(demo, str(out), None)  # in half precision, as it ships
    return {
        "bench": "flow_prior",
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "torch_threads": torch.get_num_threads(),
        "epochs": epochs,
        "steps": int(checkpoint["step"]),
        "train_s": round(train_s, 1),
        "synthetic": {"seed": seed, "scenes": scenes},
        "demo_epe_px": round(measured["flow/epe_px"], 4),
        "demo_zero_epe_px": round(measured["flow/zero_epe_px"], 4),
        "demo_epe_ratio": round(measured["flow/epe_ratio"], 3),
        "shipped_epe_ratio": round(shipped["flow/epe_ratio"], 3),
        "out": str(out),
        "bytes": out.stat().st_size,
    }


if __name__ == "__main__":
    main()
