"""The paper's ablation (Tables 3-4) on our synthetic data: the same backbone and the
same training budget, scored on held-out scenes (never trained on):

  (a) L_pc only                       -- stage 1 without the flow-depth term
  (b) L_pc + L_fc                     -- stage 1 as in the paper (Eq. 7/9)
  (c) full U-MVS                      -- (b) + MC-Dropout pseudo-labels + post-training
  (d) supervised                      -- smooth-L1 to ground truth
  (e) semi-supervised                 -- GT on a fraction of the scenes, (b) elsewhere

Depth error against GT and DTU-style point-cloud metrics per row; one JSON line at the
end, plus a readable table. ``--quick`` runs a tiny version for a smoke check.

``--backbone casmvsnet`` runs the rows with CasMVSNet (48-32-8 hypotheses over the
192-plane range, as on DTU) and adds row (c'): post-training on labels of the
approximate ``stage1`` sampler, with how far those labels are from the exact ones
(mean |Δ label| in depth intervals, IoU of the certainty masks exp(-U) > ξ).

    .venv/bin/python bench/ablation.py [--quick] [--backbone casmvsnet] [--out outputs/ablation]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from jobs import evaluate
from jobs.common import out_paths, tracking_uri
from jobs.config import load_pipeline_config
from jobs.flow import ensure_flow_cache
from jobs.label import run as run_label
from jobs.stage import run_stage
from umvs.config import replace
from umvs.data import synthetic
from umvs.io.labelset import LabelSet
from umvs.train.config import DEPTH_STAGES

#: CasMVSNet's hypotheses span the range of this many planes (DTU's 192); its stages
#: sweep 48, 32 and 8 of them at ratios 4, 2, 1 of that interval.
CASCADE_RANGE_PLANES = 192

ROWS = {
    "a_pc": "(a) L_pc only",
    "b_pc_fc": "(b) L_pc + L_fc",
    "c_umvs": "(c) full U-MVS",
    "c_umvs_stage1": "(c') U-MVS, stage1 labels",
    "d_supervised": "(d) supervised",
    "e_semi": "(e) semi-supervised",
}
COLUMNS = ("depth/mean_abs", "depth/pct_within_2_intervals", "cloud/accuracy", "cloud/completeness", "cloud/overall")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/ablation")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--epochs", type=int, default=3, help="epochs of every depth stage (the same budget for each row)")
    parser.add_argument("--labeled-fraction", type=float, default=0.34, help="(e): share of training scenes with GT")
    parser.add_argument("--backbone", choices=("mvsnet", "casmvsnet"), default="mvsnet")
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    out = Path(args.out).resolve()
    data = out / "data"
    preset = "micro" if args.quick else "default"
    if not (data / "synthetic.json").exists():
        synthetic.generate(synthetic.preset(preset), data)
    holdout = json.loads((data / "synthetic.json").read_text())["scans"]["holdout"] or None
    epochs = 1 if args.quick else args.epochs
    steps = {"max_steps_per_epoch": 2} if args.quick else {}
    pipeline = replace(
        load_pipeline_config("micro" if args.quick else "tiny_cpu"), data=str(data), out=str(out / "runs"), workers=0, name="ablation"
    )
    pipeline = replace(pipeline, evaluate={"scans": holdout, "mc_samples": 0}, stages=backbone_overrides(args.backbone))
    schedule = {"schedule": {"epochs": epochs, **steps}}
    started = time.perf_counter()

    flow = run_stage(pipeline, "flow", **schedule)
    ensure_flow_cache(pipeline, flow["checkpoint"])
    cache = str(out_paths(pipeline).flow_cache)
    trained = {
        "a_pc": stage(pipeline, "pretrain", "a", schedule, loss={"use_flow_depth": False}),
        "b_pc_fc": stage(pipeline, "pretrain", "b", schedule, data={"flow_cache": cache}),
    }
    labels = run_label(pipeline, trained["b_pc_fc"])

    def post_train(tag: str, label_set: str) -> str:  # (c) and (c'): (b)'s model on a label set
        data = {"flow_cache": cache, "label_set": label_set}
        return stage(pipeline, "posttrain", tag, schedule, init_checkpoint=trained["b_pc_fc"], data=data)

    trained["c_umvs"] = post_train("c", labels["label_set"])
    label_figures = {}
    if args.backbone == "casmvsnet":
        approximate = run_label(
            dataclasses.replace(
                pipeline,
                name="ablation-stage1",
                out=str(out / "runs_stage1_labels"),
                mlflow_uri=tracking_uri(pipeline),
                label=dataclasses.replace(pipeline.label, cascade="stage1"),
            ),
            trained["b_pc_fc"],
        )
        label_figures = compare_label_sets(labels["label_set"], approximate["label_set"])
        label_figures.update(exact_s=labels["seconds"], stage1_s=approximate["seconds"])
        trained["c_umvs_stage1"] = post_train("c1", approximate["label_set"])
    trained["d_supervised"] = stage(pipeline, "supervised", "d", schedule)
    trained["e_semi"] = stage(
        pipeline, "semisupervised", "e", schedule, data={"flow_cache": cache}, loss={"semi": {"labeled_fraction": args.labeled_fraction}}
    )
    results = evaluate.run(pipeline, trained)

    print_table(results)
    figures = {
        "bench": "ablation",
        "backbone": args.backbone,
        "machine": f"{os.cpu_count()} cores CPU",
        "preset": preset,
        "epochs": epochs,
        "holdout_scans": holdout,
        "seconds": round(time.perf_counter() - started, 1),
    }
    figures["rows"] = {row: {k: results[row].get(k) for k in COLUMNS} for row in ROWS if row in results}
    if label_figures:
        figures["stage1_labels_vs_exact"] = label_figures
    print(json.dumps(figures))


def backbone_overrides(backbone: str) -> dict:
    """``stages`` overrides that train every depth stage (:data:`~umvs.train.config.DEPTH_STAGES`)
    with ``backbone``."""
    if backbone == "mvsnet":
        return {}
    hypotheses = {split: {"num_depths": CASCADE_RANGE_PLANES} for split in ("train", "val", "test")}
    return {name: {"model": {"name": backbone}, "data": hypotheses} for name in DEPTH_STAGES}


def compare_label_sets(exact_root: str, approximate_root: str) -> dict:
    """How far the ``stage1`` sampler's labels are from the exact ones: mean |Δ label|
    in depth intervals (range / 192) and the IoU of their certain masks (Eq. 11, as
    each set's label config has it)."""
    exact, approximate = LabelSet(exact_root), LabelSet(approximate_root)
    deltas, intersection, union = [], 0, 0
    for scene in exact.scenes:
        for view in exact.ref_views(scene):
            a, b = exact.get(scene, view), approximate.get(scene, view)
            interval = (float(a["depth_max"]) - float(a["depth_min"])) / CASCADE_RANGE_PLANES
            valid = (a["depth"] > 0) & (b["depth"] > 0)
            deltas.append(abs(a["depth"] - b["depth"])[valid] / interval)
            mask_a, mask_b = a["certain_mask"].astype(bool), b["certain_mask"].astype(bool)
            intersection += int((mask_a & mask_b).sum())
            union += int((mask_a | mask_b).sum())
    delta = np.concatenate(deltas)
    return {
        "mean_abs_delta_intervals": float(delta.mean()),
        "median_abs_delta_intervals": float(np.median(delta)),
        "certain_mask_iou": intersection / max(union, 1),
    }


def stage(pipeline, stage_name: str, tag: str, schedule: dict, **changes) -> str:
    """Train one row's model under its own run name; returns its checkpoint."""
    named = dataclasses.replace(pipeline, name=f"ablation-{tag}")
    return run_stage(named, stage_name, **schedule, **changes)["checkpoint"]


def print_table(results: dict) -> None:
    header = f"{'':24s}" + "".join(f"{c.split('/')[1][:14]:>16s}" for c in COLUMNS)
    print(header)
    for row, title in ROWS.items():
        if row not in results:
            continue
        cells = "".join(f"{results[row].get(c, float('nan')):16.3f}" for c in COLUMNS)
        print(f"{title:24s}{cells}")


if __name__ == "__main__":
    main()
