"""Benchmark: a whole evaluation at DTU's test size, predict -> fuse -> score, per step.

The scan is bench/fusion.py's (``dtu_like``: 49 views, 1600x1200 images, written once
under ``--data``). For each backbone, in a fresh process:

1. **predict**: the ``mvsnet_dtu`` / ``casmvsnet_dtu`` preset's test data (the
   reference and 5 source views, images fit to 1600x1200 and a multiple of 32: 1600x1184)
   through the network (MVSNet 192 planes; CasMVSNet 48/32/8 over the cam files' 192),
   depth and confidence written as evaluation writes them. Weights are the preset's
   initialisation unless ``--checkpoint`` is given: the time does not depend on them.
   On a CPU only the first ``--predict-views`` views are run.
2. **fuse**: :func:`fuse_scene` of all 49 views, on network-like maps at the backbone's
   output resolution (MVSNet 1/4, CasMVSNet 1/1) made from the exact depth as
   bench/fusion.py makes them: what a trained network gives, which random weights do not.
3. **score**: :func:`dtu_metrics` of that cloud against the scan's stl points.

Fuse and score then run again, as a second scan would: the resident set after each
shows whether anything of a scan outlives it. Printed: seconds per view of each step,
the step's peak RSS (``VmHWM``, reset before each step), points, the scores; one JSON line.

Usage::

    python bench/eval_scale.py                       # both backbones, 2 predicted views on a CPU
    python bench/eval_scale.py --predict-views 49    # every view (a GPU, or a long wait)
    python bench/eval_scale.py --small --backbones mvsnet
"""

from __future__ import annotations

import argparse
import gc
import json
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchcase import loadavg  # noqa: E402
from childrun import measured_run  # noqa: E402
from fusion import SCAN, build_scan, write_predictions  # noqa: E402

#: Source views per reference in prediction (the issue's "5 source views").
NUM_SOURCES = 5
#: Output resolution of each backbone's final depth, as a divisor of the image.
MAP_SCALE = {"mvsnet": 4, "casmvsnet": 1}


def main(argv=None) -> None:
    args = _parse(argv)
    if args.child:
        print(json.dumps(_child(args)))
        return
    data = Path(args.data) if args.data else Path(tempfile.gettempdir()) / ("umvs-bench-fusion" + ("-small" if args.small else ""))
    test_root, eval_root = build_scan(data, small=args.small)
    report = {"bench": "eval_scale", "loadavg": loadavg(), "data": str(data), "results": {}}
    for backbone in args.backbones.split(","):
        predictions = write_predictions(data, test_root, MAP_SCALE[backbone])
        child = ["--child", backbone, "--test-root", str(test_root), "--eval-root", str(eval_root), "--maps", str(predictions)]
        child += ["--predict-views", str(args.predict_views)] + (["--checkpoint", args.checkpoint] if args.checkpoint else [])
        run = measured_run(str(Path(__file__).resolve()), child, REPO)
        result = json.loads(run.pop("stdout").strip().splitlines()[-1])
        result.update(wall_s=run["wall_s"], cpu_s=run["cpu_s"], peak_rss_mb=run["peak_rss_mb"])
        report["results"][backbone] = result
        _show(backbone, result)
    print(json.dumps(report))


# --------------------------------------------------------------------------- the child


def _child(args: argparse.Namespace) -> dict:
    import torch

    from umvs.eval.config import DTUMetricConfig, FusionConfig
    from umvs.eval.fusion import fuse_scene
    from umvs.eval.pointcloud import dtu_metrics

    result: dict = {"device": "cuda" if torch.cuda.is_available() else "cpu", "threads": torch.get_num_threads()}
    result["predict"] = _predict(args)
    views = int((Path(args.test_root) / SCAN / "pair.txt").read_text().split()[0])
    result["views"] = views
    result["rss_after_scan_mb"] = []
    for scan in range(2):
        _reset_peak()
        started = time.perf_counter()
        fused = fuse_scene(args.test_root, SCAN, args.maps, FusionConfig(), write=False)
        fuse = {"s_per_view": round((time.perf_counter() - started) / views, 3), "peak_rss_mb": _peak_mb(), "points": fused["num_points"]}
        _reset_peak()
        started = time.perf_counter()
        scores = dtu_metrics(fused["points"], SCAN, args.eval_root, DTUMetricConfig())
        seconds = time.perf_counter() - started
        score = {"s_per_view": round(seconds / views, 3), "s": round(seconds, 1), "peak_rss_mb": _peak_mb()}
        score.update({key: round(scores[key], 4) for key in ("accuracy", "completeness", "overall")})
        del fused, scores
        gc.collect()
        result["rss_after_scan_mb"].append(_status_mb("VmRSS"))
        if scan == 0:
            result["fuse"], result["score"] = fuse, score
    return result


def _predict(args: argparse.Namespace) -> dict:
    """Seconds per view and peak RSS of the network on the first ``--predict-views`` views."""
    import torch

    from umvs.config import replace
    from umvs.data.datasets import build_dataset
    from umvs.io.predictions import write_depth_predictions
    from umvs.train.config import preset
    from umvs.train.loading import load_model
    from umvs.train.stages import make_task

    config = preset(f"{args.child}_dtu", "pretrain")
    data = config.data.test or config.data.val or config.data.train
    dataset = build_dataset(
        replace(data, root=args.test_root, layout="test", scans=(SCAN,), scan_list=None, load_gt=False, num_views=NUM_SOURCES + 1)
    )
    task = make_task(config)
    torch.manual_seed(0)
    model = load_model(args.checkpoint).model if args.checkpoint else task.build_model()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model = model.to(device).eval()
    _reset_peak()
    count = min(args.predict_views, len(dataset))
    started = time.perf_counter()
    with torch.no_grad(), tempfile.TemporaryDirectory() as out:
        for index in range(count):
            sample = dataset[index]
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in torch.utils.data.default_collate([sample]).items()}
            output = task.predict(model, batch)
            write_depth_predictions(out, SCAN, int(sample["ref_view"]), output["depth"][0].cpu(), output["confidence"][0].cpu())
        size = list(batch["images"].shape[-2:])
    return {
        "views_run": count,
        "s_per_view": round((time.perf_counter() - started) / count, 2),
        "peak_rss_mb": _peak_mb(),
        "image_size": size,
    }


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # restarts VmHWM from the current RSS


def _peak_mb() -> float:
    return _status_mb("VmHWM")


def _status_mb(field: str) -> float:
    return round(int(re.search(rf"^{field}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.M).group(1)) / 1024, 1)


def _show(backbone: str, result: dict) -> None:
    predict, fuse, score = result["predict"], result["fuse"], result["score"]
    print(
        f"{backbone}: predict {predict['s_per_view']} s/view ({predict['views_run']} views, {predict['image_size']}, "
        f"peak {predict['peak_rss_mb']} MB); fuse {fuse['s_per_view']} s/view ({fuse['points']} points, peak {fuse['peak_rss_mb']} MB); "
        f"score {score['s_per_view']} s/view (peak {score['peak_rss_mb']} MB, overall {score['overall']}); "
        f"RSS after each scan {result['rss_after_scan_mb']} MB",
        flush=True,
    )


def _parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbones", default="mvsnet,casmvsnet", help="comma-separated: mvsnet, casmvsnet")
    parser.add_argument("--predict-views", type=int, default=2, help="views run through the network (49: all)")
    parser.add_argument("--checkpoint", help="weights to predict with (default: the preset's initialisation)")
    parser.add_argument("--small", action="store_true", help="bench/fusion.py's small scan (15 views, 640x480)")
    parser.add_argument("--data", metavar="DIR", help="where the scan is written (default: bench/fusion.py's folder)")
    parser.add_argument("--child", choices=tuple(MAP_SCALE), help=argparse.SUPPRESS)
    parser.add_argument("--test-root", help=argparse.SUPPRESS)
    parser.add_argument("--eval-root", help=argparse.SUPPRESS)
    parser.add_argument("--maps", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


if __name__ == "__main__":
    main()
