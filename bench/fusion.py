"""Benchmark: depth filtering + fusion of a DTU-size scan, ``fuse_scene`` beside MVSNet_pytorch's ``eval.py``.

The case (seeded, written once under ``--data``): one synthetic scan of the
``dtu_like`` preset (49 views on 7 rings, 1600x1200 images, pair.txt with 10 sources)
and predictions made from its exact depth as a network's would look at MVSNet's 1/4
resolution (400x300): depth times ``1 + N(0, 0.2 %)``, 8x8-pixel blocks 5 % off (3 % of
the pixels), holes (5 %), the background given some depth in range with confidence
0.3; confidence 0.9, and 0.5 in blocks covering 10 % of the pixels.

Each run is a fresh process, ours then the reference, ``--repeats`` times, interleaved:
wall time, CPU time, peak RSS (the child's own ``VmHWM``) and points of each. Both
clouds are then scored against the scan's stl points with :func:`dtu_metrics`.

The reference (``--reference DIR``, a checkout of MVSNet_pytorch) is its ``eval.py``'s
``filter_depth``, run unchanged with MVSNet's settings (all 10 sources, confidence >
0.8, >= 3 consistent views), loaded the way its ``__main__`` would, with two things
around it: a stand-in ``torchvision`` module when none is installed (its ``utils.py``
imports it for training logs only), and each image given 16 more rows, because its
colour lookup ``img[1:-16:4, 1::4]`` is written for 1184-row crops and these maps cover
all 1200 rows. It needs ``plyfile`` (``pip install plyfile``, or a folder of it on
``PYTHONPATH``), Pillow and OpenCV.

Usage::

    python bench/fusion.py                                  # ours only
    PYTHONPATH=/path/to/plyfile python bench/fusion.py --reference ../MVSNet_pytorch
    python bench/fusion.py --small --reference ../MVSNet_pytorch   # 15 views at 640x480
    python bench/fusion.py --full-res                       # ours only, 1600x1200 maps
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from benchcase import loadavg  # noqa: E402
from childrun import measured_run  # noqa: E402

from umvs.config import replace  # noqa: E402

SCAN = "scan1"
#: Prediction noise (see the module docstring).
DEPTH_NOISE = 0.002
BLOCK = 8
WRONG_SHARE, WRONG_FACTOR = 0.03, 1.05
HOLE_SHARE = 0.05
LOW_CONFIDENCE_SHARE = 0.10
CONFIDENCE, LOW_CONFIDENCE, BACKGROUND_CONFIDENCE = 0.9, 0.5, 0.3
#: Rows MVSNet_pytorch's colour lookup drops from the bottom of each image.
REFERENCE_CROP_ROWS = 16


def main(argv=None) -> None:
    args = _parse(argv)
    if args.child:
        print(json.dumps(_child(args)))
        return
    data = Path(args.data) if args.data else Path(tempfile.gettempdir()) / ("umvs-bench-fusion" + ("-small" if args.small else ""))
    started = time.perf_counter()
    test_root, eval_root = build_scan(data, small=args.small)
    scale = 1 if args.full_res else 4
    predictions = write_predictions(data, test_root, scale)
    print(f"case: {data} ({time.perf_counter() - started:.1f} s), maps at 1/{scale}")
    if args.reference and not (Path(args.reference) / "eval.py").is_file():
        raise SystemExit(f"--reference {args.reference}: expected a MVSNet_pytorch checkout (its eval.py)")
    if args.reference and scale != 4:
        print("the reference fuses 1/4-resolution maps only: running ours alone")
    reference = Path(args.reference) if args.reference and scale == 4 else None
    runs: dict[str, list[dict]] = {"ours": [], "reference": []}
    clouds = {}
    with tempfile.TemporaryDirectory() as out:
        for repeat in range(args.repeats):
            for who in ("ours", "reference") if reference else ("ours",):
                ply = Path(out) / f"{who}.ply"
                runs[who].append(_run(who, test_root, predictions, ply, reference))
                clouds[who] = ply
                _show(who, repeat, runs[who][-1])
        report = {"bench": "fusion", "loadavg": loadavg(), "views": _views(test_root), "map_scale": scale, "repeats": args.repeats}
        report["ours"] = _summary(runs["ours"], _score(clouds["ours"], eval_root))
        if reference:
            report["reference"] = _summary(runs["reference"], _score(clouds["reference"], eval_root))
            report["speedup"] = round(report["reference"]["wall_s_median"] / report["ours"]["wall_s_median"], 2)
            report["cpu_ratio"] = round(statistics.median(report["reference"]["cpu_s"]) / statistics.median(report["ours"]["cpu_s"]), 2)
            report["points_ratio"] = round(report["ours"]["points"] / report["reference"]["points"], 4)
            print(
                f"MVSNet_pytorch / ours, median wall time: {report['speedup']}x, CPU time {report['cpu_ratio']}x; "
                f"points ours / reference {report['points_ratio']}"
            )
    print(json.dumps(report))


# --------------------------------------------------------------------------- the case


def build_scan(folder: Path, small: bool) -> tuple[Path, Path]:
    """The synthetic scan's test layout and evaluation folder under ``folder`` (generated
    once: only the test views are rendered at full size, one light)."""
    from umvs.data import synthetic

    root = folder / "data"
    if not (root / "synthetic.json").is_file():
        config = replace(synthetic.dtu_like, num_scenes=1, num_holdout_scenes=0, train_size=(320, 256), lights=("neutral",), test_light=0)
        if small:
            config = replace(config, num_views=15, elevations_deg=(30.0, 40.0, 50.0), test_size=(640, 480), eval_point_spacing_mm=1.0)
        synthetic.generate(config, root)
    return root / "test", root / "eval"


def write_predictions(folder: Path, test_root: Path, scale: int) -> Path:
    """Depth and confidence maps at ``1/scale`` made from the exact depth (once)."""
    from umvs.io.layouts import TestLayout
    from umvs.io.pfm import read_pfm
    from umvs.io.predictions import write_depth_predictions

    out = folder / f"predictions_1_{scale}"
    layout = TestLayout(test_root)
    views = _views(test_root)
    if (out / "done").is_file():
        return out
    cam = layout.cam(SCAN, 0).read_text().split()
    depth_min, depth_max = float(cam[-4]), float(cam[-1])
    for view in range(views):
        rng = np.random.default_rng([7, view])
        gt = read_pfm(layout.gt_depth(SCAN, view))[::scale, ::scale]
        depth, confidence = _predicted(gt, rng, depth_min, depth_max)
        write_depth_predictions(out, SCAN, view, depth, confidence)
    (out / "done").write_text("")
    return out


def _predicted(gt: np.ndarray, rng: np.random.Generator, depth_min: float, depth_max: float) -> tuple[np.ndarray, np.ndarray]:
    """A network-like ``(depth, confidence)`` from exact depth ``gt (h, w)`` (0 = background)."""
    shape = gt.shape
    depth = gt * (1.0 + rng.normal(0.0, DEPTH_NOISE, shape))
    background = gt <= 0
    depth[background] = rng.uniform(depth_min, depth_max, int(background.sum()))
    confidence = np.full(shape, CONFIDENCE)
    confidence[background] = BACKGROUND_CONFIDENCE
    depth[_blocks(rng, shape, WRONG_SHARE)] *= WRONG_FACTOR
    confidence[_blocks(rng, shape, LOW_CONFIDENCE_SHARE)] = LOW_CONFIDENCE
    holes = _blocks(rng, shape, HOLE_SHARE)
    depth[holes], confidence[holes] = 0.0, 0.0
    return depth.astype(np.float32), confidence.astype(np.float32)


def _blocks(rng: np.random.Generator, shape: tuple[int, int], share: float) -> np.ndarray:
    """Boolean ``shape``: about ``share`` of the pixels, in random BLOCK x BLOCK squares."""
    coarse = rng.random(((shape[0] + BLOCK - 1) // BLOCK, (shape[1] + BLOCK - 1) // BLOCK)) < share
    return np.kron(coarse, np.ones((BLOCK, BLOCK), dtype=bool))[: shape[0], : shape[1]].astype(bool)


def _views(test_root: Path) -> int:
    return int((test_root / SCAN / "pair.txt").read_text().split()[0])


# --------------------------------------------------------------------------- runs


def _run(who: str, test_root: Path, predictions: Path, ply: Path, reference: Path | None) -> dict:
    args = ["--child", who, "--test-root", str(test_root), "--predictions", str(predictions), "--ply", str(ply)]
    if reference is not None:
        args += ["--reference", str(reference)]
    run = measured_run(str(Path(__file__).resolve()), args, REPO)
    result = json.loads(run.pop("stdout").strip().splitlines()[-1])
    return {**run, **result}


def _child(args: argparse.Namespace) -> dict:
    """In the child process: fuse with ``args.child``'s code; the number of points."""
    if args.child == "ours":
        from umvs.eval.config import FusionConfig
        from umvs.eval.fusion import fuse_scene

        return {"points": fuse_scene(args.test_root, SCAN, args.predictions, FusionConfig(), args.ply)["num_points"]}
    module = _load_reference(Path(args.reference))
    with open(os.devnull, "w") as quiet:  # it prints a line per view
        stdout, sys.stdout = sys.stdout, quiet
        try:
            module.filter_depth(str(Path(args.test_root) / SCAN), str(Path(args.predictions) / SCAN), args.ply)
        finally:
            sys.stdout = stdout
    from umvs.io.ply import read_ply

    return {"points": len(read_ply(args.ply)[0])}


def _load_reference(checkout: Path) -> types.ModuleType:
    """MVSNet_pytorch's eval.py as a module, as its ``__main__`` would see it (module docstring)."""
    sys.path.insert(0, str(checkout))
    if importlib.util.find_spec("torchvision") is None:
        stand_in = types.ModuleType("torchvision")
        stand_in.utils = types.ModuleType("torchvision.utils")  # type: ignore[attr-defined]
        sys.modules.update({"torchvision": stand_in, "torchvision.utils": stand_in.utils})  # type: ignore[attr-defined]
    sys.argv = ["eval.py"]
    spec = importlib.util.spec_from_file_location("mvsnet_pytorch_eval", checkout / "eval.py")
    module = importlib.util.module_from_spec(spec)
    with open(os.devnull, "w") as quiet:
        stdout, sys.stdout = sys.stdout, quiet
        try:
            spec.loader.exec_module(module)
        finally:
            sys.stdout = stdout
    read_img = module.read_img
    module.read_img = lambda path: np.pad(read_img(path), ((0, REFERENCE_CROP_ROWS), (0, 0), (0, 0)))
    return module


def _score(ply: Path, eval_root: Path) -> dict:
    from umvs.eval.pointcloud import evaluate_ply

    metrics = evaluate_ply(ply, SCAN, eval_root)
    return {key: round(metrics[key], 4) for key in ("accuracy", "completeness", "overall")}


def _show(who: str, repeat: int, run: dict) -> None:
    print(
        f"{who:>9} run {repeat + 1}: {run['wall_s']:7.2f} s (CPU {run['cpu_s']:6.2f} s), "
        f"peak RSS {run['peak_rss_mb']:7.1f} MB, {run['points']} points",
        flush=True,
    )


def _summary(runs: list[dict], scores: dict) -> dict:
    return {
        "wall_s": [r["wall_s"] for r in runs],
        "wall_s_median": round(statistics.median(r["wall_s"] for r in runs), 2),
        "cpu_s": [r["cpu_s"] for r in runs],
        "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs),
        "points": runs[-1]["points"],
        **scores,
    }


def _parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", metavar="DIR", help="a MVSNet_pytorch checkout, timed in the same run (1/4 maps only)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each, interleaved")
    parser.add_argument("--small", action="store_true", help="15 views at 640x480, a quick check")
    parser.add_argument("--full-res", action="store_true", help="maps at the images' resolution (ours only)")
    parser.add_argument("--data", metavar="DIR", help="where the case is written (default: a folder in the temp dir, reused)")
    parser.add_argument("--child", choices=("ours", "reference"), help=argparse.SUPPRESS)
    parser.add_argument("--test-root", help=argparse.SUPPRESS)
    parser.add_argument("--predictions", help=argparse.SUPPRESS)
    parser.add_argument("--ply", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


if __name__ == "__main__":
    main()
