"""Benchmark: the U-MVS chain on the real photographs of ``data/real/``, scored without
ground truth (issue #14).

For each of ``dtu_scan37`` (20 DTU views, 1600x1200, object masks, IDR/NeuS cameras),
``temple`` and ``dino`` (Middlebury's 16-view sparse rings, 640x480, no masks):

1. import the first ``--views`` views into the test layout under ``--work`` (``umvs
   import neus`` / ``umvs import middlebury`` with metres to millimetres, as the CLI);
2. run the chain of ``umvs demo --data`` (:func:`jobs.pipeline.run` on the ``tiny_cpu``
   pipeline config: RGB2Flow, pre-training, T=20 MC-Dropout labels, post-training,
   evaluation; the supervised reference needs ground truth and is skipped) with images
   fit into ``--size`` for RGB2Flow, validation and evaluation, and into
   ``--train-size`` for pre- and post-training;
3. score each model's fused cloud with :mod:`umvs.eval.real_scores`: the point count;
   the share of points inside the object's bounding sphere (DTU: NeuS's ``scale_mat``)
   or box (Middlebury: its README's); and on DTU, with its masks (used for scoring
   only), the evaluation's own visual-hull consistency (masks dilated by 3 px, at
   1600x1200) and mask coverage (at the depth maps' resolution: a cloud fused from
   160x120 depth maps can hit at most 1/100 of a 1600x1200 mask's pixels);
4. the trade-off (``--no-sweep`` skips it): each model's predictions fused again with
   a confidence test that drops the share ``d`` of each view's pixels with depth, for
   each ``d`` of :data:`SWEEP_DROPS` (:func:`umvs.eval.fusion.fuse_confidence_sweep`),
   scored the same way; then post-training against pre-training at matched accuracy
   (:func:`umvs.eval.tradeoff.match`: for each of pre-training's clouds, post-training's
   most complete one that is no less accurate). Accuracy / completeness: hull
   consistency / mask coverage with masks, the share in the box / the point count
   without.

The budget, stated: the demo's (``jobs/configs/tiny_cpu.yaml`` as ``umvs demo --data``
runs it): RGB2Flow 2 epochs at half the images' size, pre-training 9 and
post-training 2 (at lr 1e-4) on images fit into 320x256, an epoch every reference
view once (batch 1 per worker, 3 views, 32 depth planes), labels with T=20 (at the
training size) and evaluation with T=20 on images fit into 640x512, 2 Ray Train
workers. ``--steps`` caps the steps per epoch of every stage, ``--size`` and
``--train-size`` the images,
``--views`` the views imported, ``--workers 0`` runs without Ray, ``--set KEY=VALUE``
changes the pipeline config as ``umvs demo --set`` does (e.g. ``--set label.T=4``).
The full budget takes about 30 minutes for the three sets on a 2-core machine
(bench/RESULTS.md).

Printed: a table per set and model, the trade-off's, then one JSON line.

Usage::

    python bench/real.py                                   # every set, the demo's budget
    python bench/real.py --sets dtu_scan37 --views 5 --steps 1 --size 128x96 --train-size 128x96 --workers 0 \\
        --set label.T=2 --set evaluate.mc_samples=2 \\
        --set evaluate.fusion.confidence_threshold=0 --set evaluate.fusion.min_consistent_views=1   # the smoke run

For 4:3 photographs take a ``--size`` that is a multiple of 128x96: the images are
fit into it, then each side is cut to a multiple of 32, which changes other shapes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from benchcase import loadavg, matched_lines  # noqa: E402

from jobs import pipeline as pipeline_job  # noqa: E402
from jobs.common import data_paths, out_paths  # noqa: E402
from jobs.config import parse_settings  # noqa: E402
from jobs.demo import DEMO_PRESETS, USER_DATA_MAX_SIZE, USER_DATA_TRAIN_SIZE, demo_pipeline  # noqa: E402
from jobs.evaluate import REAL_SCORES, mask_scores  # noqa: E402
from umvs.config import deep_merge, replace  # noqa: E402
from umvs.eval.fusion import fuse_confidence_sweep  # noqa: E402
from umvs.eval.real_scores import read_scan_views, real_scores  # noqa: E402
from umvs.eval.tradeoff import Measure, match  # noqa: E402
from umvs.io.importers import import_middlebury, import_neus, read_middlebury_bbox, read_neus_cameras  # noqa: E402
from umvs.io.ply import read_ply  # noqa: E402
from umvs.io.predictions import PredictionLayout  # noqa: E402
from umvs.train.config import STAGES  # noqa: E402

REAL = REPO / "data" / "real"
#: set name -> (importer, source folder)
SETS = {
    "dtu_scan37": ("neus", REAL / "dtu_scan37"),
    "temple": ("middlebury", REAL / "middlebury_sparse_ring" / "templeSparseRing"),
    "dino": ("middlebury", REAL / "middlebury_sparse_ring" / "dinoSparseRing"),
}
#: Middlebury's cameras are in metres; the project works in millimetres (the CLI's default).
MIDDLEBURY_WORLD_SCALE = 1000.0
#: The demo preset run (``umvs demo``'s default) and its pipeline config.
PIPELINE_PRESET = "default"
PIPELINE_CONFIG = DEMO_PRESETS[PIPELINE_PRESET][1]
#: Columns of the printed table: (score key, title, format).
COLUMNS = (
    ("num_points", "points", "{:.0f}"),
    ("inside_sphere", "in sphere", "{:.3f}"),
    ("inside_box", "in box", "{:.3f}"),
    ("hull_consistency", "hull cons.", "{:.3f}"),
    ("mask_coverage", "mask cov.", "{:.3f}"),
)
#: The trade-off's drops: shares of each view's pixels with depth that the confidence
#: test drops (0: no test; the demo's test drops up to 0.6 on real photographs).
SWEEP_DROPS = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8)
#: The models of the trade-off: the reference first, then the one matched against it.
SWEEP_MODELS = ("pretrain", "posttrain")
#: (accuracy, completeness) of the trade-off, with object masks and without.
WITH_MASKS = (Measure("hull_consistency"), Measure("mask_coverage"))
WITHOUT_MASKS = (Measure("inside_box"), Measure("num_points"))


def main(argv=None) -> None:
    args = _parse(argv)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="umvs-bench-real-"))
    report: dict = {"bench": "real", "loadavg": loadavg(), "work": str(work), "budget": _budget(args), "sets": {}}
    for name in args.sets.split(","):
        report["sets"][name] = run_set(name, work / name, args)
        print(_table(name, report["sets"][name]), flush=True)
        if "tradeoff" in report["sets"][name]:
            print(_tradeoff_table(name, report["sets"][name]["tradeoff"]), flush=True)
    print()
    for name, result in report["sets"].items():
        print(_table(name, result))
        if "tradeoff" in result:
            print(_tradeoff_table(name, result["tradeoff"]))
    print(json.dumps(report))


def run_set(name: str, folder: Path, args) -> dict:
    """Import one set, run the chain on it and score every model's cloud."""
    started = time.perf_counter()
    data = folder / "data"
    imported = import_set(name, data, args.views, folder / "source")
    pipeline = chain_config(data, folder, args, name)
    outcome = pipeline_job.run(pipeline)
    scene = imported["scene"]
    models = {}
    for model, metrics in outcome["evaluation"].items():
        points, _ = read_ply(PredictionLayout(out_paths(pipeline).predictions(model)).point_cloud(scene))
        # the bounds' shares here; the masks' scores are the evaluation's own (jobs.evaluate)
        scores = real_scores(points, box=imported.get("box"), ellipsoid=imported.get("ellipsoid"))
        scores.update({key: metrics[f"cloud/{key}"] for key in REAL_SCORES if f"cloud/{key}" in metrics})
        models[model] = {**scores, "evaluate_task_seconds": metrics["task_seconds"]}
    result = {
        "scene": scene,
        "num_views": imported["num_views"],
        "image_size": imported["image_size"],
        "masks": any("mask_coverage" in scores for scores in models.values()),
        "models": models,
        "pipeline_seconds": outcome["seconds"],
    }
    if args.sweep and all(model in models for model in SWEEP_MODELS):
        result["tradeoff"] = tradeoff(pipeline, scene, imported, models)
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def tradeoff(pipeline, scene: str, imported: dict, models: dict) -> dict:
    """:data:`SWEEP_MODELS`' clouds at each of :data:`SWEEP_DROPS`, scored as the
    chain's (``curves``: model -> one score dict per drop), and ``matched``:
    :func:`umvs.eval.tradeoff.match` of post-training's curve against pre-training's
    clouds, the chain's own (``drop`` ``"demo"``) first."""
    started = time.perf_counter()
    test_root = data_paths(pipeline).test_root
    views = read_scan_views(test_root, scene)
    accuracy, completeness = WITHOUT_MASKS if views["masks"] is None else WITH_MASKS
    curves = {}
    for model in SWEEP_MODELS:
        maps = Path(out_paths(pipeline).predictions(model))
        clouds = fuse_confidence_sweep(test_root, scene, maps, pipeline.evaluate.fusion, SWEEP_DROPS)
        curves[model] = [
            {
                "drop": drop,
                **real_scores(cloud["points"], box=imported.get("box"), ellipsoid=imported.get("ellipsoid")),
                **mask_scores(views, scene, maps, cloud["points"]),
            }
            for drop, cloud in clouds.items()
        ]
    reference, candidate = SWEEP_MODELS
    chain_own = {"drop": "demo", **{key: value for key, value in models[reference].items() if key != "evaluate_task_seconds"}}
    matched = match([chain_own, *curves[reference]], curves[candidate], accuracy, completeness)
    return {
        "accuracy": accuracy.key,
        "completeness": completeness.key,
        "curves": curves,
        "matched": matched,
        "seconds": round(time.perf_counter() - started, 1),
    }


def import_set(name: str, data: Path, num_views: int | None, staging: Path) -> dict:
    """Import the first ``num_views`` views of set ``name`` into ``data``; returns the
    importer's summary plus ``box`` or ``ellipsoid`` (the object's bounds, world units)."""
    kind, source = SETS[name]
    if kind == "neus":
        case = _neus_subset(source, num_views, staging)
        summary = import_neus(case, data, scene=name, overwrite=True)
        _, scale_mat = read_neus_cameras(case / "cameras_sphere.npz")
        return {**summary, "ellipsoid": (scale_mat[:3, 3], scale_mat[:3, :3])}
    folder = _middlebury_subset(source, num_views, staging)
    summary = import_middlebury(folder, data, scene=name, world_scale=MIDDLEBURY_WORLD_SCALE, overwrite=True)
    return {**summary, "box": read_middlebury_bbox(source / "README.txt") * MIDDLEBURY_WORLD_SCALE}


def chain_config(data: Path, folder: Path, args, name: str):
    """``umvs demo --data``'s pipeline config (:func:`jobs.demo.demo_pipeline`, its
    outputs under ``folder/pipeline``) with the bench's budget: images fit into
    ``--size`` in every stage's validation and test data and RGB2Flow's and the
    supervised reference's training data, into ``--train-size`` in pre- and
    post-training's, ``--steps`` per epoch, ``--workers``, then ``--set``."""
    size, train_size = {"max_size": list(_size(args.size, "--size"))}, {"max_size": list(_size(args.train_size, "--train-size"))}

    def stage(name: str) -> dict:
        train = train_size if name in ("pretrain", "posttrain") else size
        changes: dict = {"data": {"train": dict(train), "val": dict(size), "test": dict(size)}}
        if args.steps is not None:
            changes["schedule"] = {"max_steps_per_epoch": args.steps}
        return changes

    pipeline = demo_pipeline(folder, data, PIPELINE_PRESET, user_data=True, workers=args.workers)
    changes: dict = {"name": f"real-{name}", "experiment": "umvs-bench-real", "stages": {s: stage(s) for s in STAGES}}
    pipeline = replace(pipeline, **deep_merge(changes, parse_settings(args.set)))
    pipeline.stage_configs()  # every override checked now, naming its key
    return pipeline


def _neus_subset(source: Path, num_views: int | None, staging: Path) -> Path:
    """A NeuS case of the first ``num_views`` views of ``source`` (files linked)."""
    images, masks = sorted((source / "image").iterdir()), sorted((source / "mask").iterdir())
    count = len(images) if num_views is None else min(num_views, len(images))
    case = staging / source.name
    content = {}
    with np.load(source / "cameras_sphere.npz") as archive:
        for i in range(count):
            content[f"world_mat_{i}"], content[f"scale_mat_{i}"] = archive[f"world_mat_{i}"], archive[f"scale_mat_{i}"]
    for folder, files in (("image", images), ("mask", masks)):
        (case / folder).mkdir(parents=True, exist_ok=True)
        for i in range(count):
            _link(files[i], case / folder / files[i].name)
    np.savez(case / "cameras_sphere.npz", **content)
    return case


def _middlebury_subset(source: Path, num_views: int | None, staging: Path) -> Path:
    """A Middlebury folder of the first ``num_views`` lines of ``source``'s par file."""
    par = next(source.glob("*_par.txt"))
    lines = par.read_text().splitlines()
    count = int(lines[0]) if num_views is None else min(num_views, int(lines[0]))
    folder = staging / source.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / par.name).write_text("\n".join([str(count), *lines[1 : 1 + count]]) + "\n")
    _link(source / "README.txt", folder / "README.txt")
    for line in lines[1 : 1 + count]:
        image = line.split()[0]
        _link(source / image, folder / image)
    return folder


def _link(target: Path, link: Path) -> None:
    if link.is_symlink() or link.exists():
        link.unlink()
    os.symlink(target.resolve(), link)


def _size(text: str, option: str) -> tuple[int, int]:
    match = re.fullmatch(r"(\d+)x(\d+)", text)
    if not match:
        raise SystemExit(f"{option}: expected WIDTHxHEIGHT such as 640x512, got {text!r}")
    return int(match.group(1)), int(match.group(2))


def _budget(args) -> dict:
    return {
        "pipeline_config": PIPELINE_CONFIG,
        "views": args.views,
        "steps_per_epoch": args.steps,
        "size": args.size,
        "train_size": args.train_size,
        "workers": args.workers,
        "set": list(args.set),
    }


def _table(name: str, result: dict) -> str:
    size = "x".join(str(s) for s in reversed(result["image_size"] or []))
    head = f"{name}: {result['num_views']} views {size}, masks {'yes' if result['masks'] else 'no'}, {result['seconds']:.0f} s"
    lines = [head, f"  {'model':12s}" + "".join(f"{title:>12s}" for _, title, _ in COLUMNS)]
    for model, scores in result["models"].items():
        cells = "".join(f"{fmt.format(scores[key]) if key in scores else '-':>12s}" for key, _, fmt in COLUMNS)
        lines.append(f"  {model:12s}{cells}")
    return "\n".join(lines)


def _tradeoff_table(name: str, tradeoff: dict) -> str:
    """The curves, then the matched rows: pre-training's cloud, post-training's most
    complete one at no worse accuracy, and whether it is as complete."""
    keys = list(dict.fromkeys(["num_points", tradeoff["accuracy"], tradeoff["completeness"]]))

    def cell(entry: dict | None) -> str:
        if entry is None:
            return "none as accurate"
        return " / ".join(f"{entry[key]:.0f}" if key == "num_points" else f"{entry[key]:.3f}" for key in keys)

    reference, candidate = SWEEP_MODELS
    lines = [f"{name}: the trade-off ({' / '.join(keys)}; drop: share of each view's pixels the confidence test drops)"]
    lines.append(f"  {'drop':6s}{reference:>28s}{candidate:>28s}")
    for ref_entry, cand_entry in zip(*(tradeoff["curves"][model] for model in SWEEP_MODELS)):
        lines.append(f"  {ref_entry['drop']:<6g}{cell(ref_entry):>28s}{cell(cand_entry):>28s}")
    lines.append(f"  {candidate} at no worse {tradeoff['accuracy']} than {reference}'s cloud:")
    lines += matched_lines(tradeoff["matched"], reference, cell)
    return "\n".join(lines)


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default=",".join(SETS), help="comma-separated among " + ", ".join(SETS))
    parser.add_argument("--work", default=None, help="folder for the imports and runs (default: a new temp folder)")
    parser.add_argument("--views", type=int, default=None, help="import only the first N views (default: all)")
    parser.add_argument("--steps", type=int, default=None, help="steps per epoch of every stage (default: the demo's, one per view)")
    parser.add_argument("--size", default="{}x{}".format(*USER_DATA_MAX_SIZE), help="images fit into WIDTHxHEIGHT (default: %(default)s)")
    parser.add_argument(
        "--train-size",
        default="{}x{}".format(*USER_DATA_TRAIN_SIZE),
        help="images fit into WIDTHxHEIGHT in pre- and post-training (default: %(default)s)",
    )
    parser.add_argument("--workers", type=int, default=None, help="Ray Train workers (default: the demo's 2; 0: no Ray)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a pipeline config change (repeatable)")
    parser.add_argument("--no-sweep", dest="sweep", action="store_false", help="skip the fusion trade-off (step 4)")
    args = parser.parse_args(argv)
    unknown = [s for s in args.sets.split(",") if s not in SETS]
    if unknown:
        parser.error(f"--sets: unknown {unknown}; choose among {', '.join(SETS)}")
    return args


if __name__ == "__main__":
    main()
