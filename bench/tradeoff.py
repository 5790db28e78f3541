"""Benchmark: the accuracy / completeness trade-off of a finished ``umvs demo``'s models,
scored against the ground truth of its synthetic scenes (issue #14).

The demo scores each model's cloud at one fusion setting, so a model whose confidence
ranks its pixels differently sits elsewhere on its trade-off. Here each model's saved
predictions are fused again with a confidence test that drops the share ``d`` of
each view's pixels with depth, for each ``d`` of ``--drops``
(:func:`umvs.eval.fusion.fuse_confidence_sweep`, the demo's other fusion settings
kept), and scored with DTU's accuracy and completeness (mm, the mean over the scans,
as the demo's table). Then each model after the first is matched against the first at
equal accuracy (:func:`umvs.eval.tradeoff.match`): for each of its clouds, the other
model's most complete one that is no less accurate. Nothing is trained; a few seconds
a model on the demo's scenes.

Printed: a table per model, the matched rows, then one JSON line.

Usage::

    python bench/tradeoff.py --out outputs/demo              # after `umvs demo`
    python bench/tradeoff.py --out outputs/demo --models pretrain,supervised
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchcase import loadavg, matched_lines  # noqa: E402

from jobs.common import data_paths, out_paths  # noqa: E402
from jobs.demo import DEMO_PRESETS, demo_pipeline  # noqa: E402
from jobs.evaluate import pool_tradeoff, sweep_scores  # noqa: E402
from umvs.eval.real_scores import read_scan_views  # noqa: E402
from umvs.eval.tradeoff import Measure, match  # noqa: E402
from umvs.io.layouts import TestLayout  # noqa: E402

#: Shares of each view's pixels with depth that the confidence test drops (0: no test).
DROPS = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8)
#: DTU's scores are distances (mm): lower is better.
ACCURACY, COMPLETENESS = Measure("accuracy", higher_is_better=False), Measure("completeness", higher_is_better=False)


def main(argv=None) -> None:
    args = _parse(argv)
    out = Path(args.out)
    pipeline = demo_pipeline(out, out / "data", args.preset, user_data=False)
    paths = data_paths(pipeline)
    if paths.eval_root is None:
        raise SystemExit(f"--out {out}: its data has no ground truth (eval/) to score against; bench/real.py scores real photographs")
    drops = tuple(float(d) for d in args.drops.split(","))
    report: dict = {"bench": "tradeoff", "loadavg": loadavg(), "out": str(out), "drops": drops, "curves": {}, "matched": {}}
    started = time.perf_counter()
    models = args.models.split(",")
    for model in models:
        report["curves"][model] = curve(pipeline, paths, model, drops)
        print(_curve_table(model, report["curves"][model]), flush=True)
    reference = models[0]
    for model in models[1:]:
        report["matched"][model] = match(report["curves"][reference], report["curves"][model], ACCURACY, COMPLETENESS)
        print(_matched_table(reference, model, report["matched"][model]), flush=True)
    report["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps(report))


def curve(pipeline, paths, model: str, drops) -> list[dict]:
    """One model's clouds at each of ``drops``, scored as the evaluation job scores its
    trade-off (:func:`jobs.evaluate.sweep_scores` per scan, then
    :func:`jobs.evaluate.pool_tradeoff`): points (summed), DTU accuracy, completeness
    and overall (the mean over the test scans, mm)."""
    predictions = Path(out_paths(pipeline).predictions(model))
    if not predictions.is_dir():
        raise SystemExit(f"no predictions of {model!r} in {predictions}: run `umvs demo` first, or pick --models among its stages")
    settings, root = pipeline.evaluate, paths.test_root
    per_scan = [
        sweep_scores(root, scan, predictions, settings.fusion, drops, paths.eval_root, settings.dtu, read_scan_views(root, scan))
        for scan in TestLayout(root).scenes()
    ]
    return pool_tradeoff(per_scan)


def _cell(entry: dict | None) -> str:
    if entry is None:
        return "none as accurate"
    return f"{entry['num_points']} pts, acc. {entry['accuracy']:.3f}, comp. {entry['completeness']:.3f}"


def _curve_table(model: str, entries: list[dict]) -> str:
    lines = [f"{model}: drop, points, accuracy / completeness / overall (mm)"]
    for entry in entries:
        scores = " / ".join(f"{entry.get(key, float('nan')):.3f}" for key in ("accuracy", "completeness", "overall"))
        lines.append(f"  {entry['drop']:<5g}{entry['num_points']:>8d}  {scores}")
    return "\n".join(lines)


def _matched_table(reference: str, model: str, rows: list[dict]) -> str:
    return "\n".join([f"{model} at no worse accuracy than {reference}'s cloud:", *matched_lines(rows, reference, _cell)])


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/demo", help="the folder `umvs demo --out` wrote (default: %(default)s)")
    parser.add_argument("--preset", default="default", choices=sorted(DEMO_PRESETS), help="the demo's --preset")
    parser.add_argument("--models", default="pretrain,posttrain,supervised", help="the first is the one the others are matched against")
    parser.add_argument("--drops", default=",".join(f"{d:g}" for d in DROPS), help="comma-separated shares in [0, 1)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main()
