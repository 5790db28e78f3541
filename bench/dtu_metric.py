"""Benchmark: DTU's point-cloud metric at DTU scale, ``umvs eval --ply`` beside DTUeval-python.

The case (seeded, written once under ``--data``): a wavy 300 x 300 mm surface sampled by
2.25 M structured-light (stl) points on a jittered 0.2 mm grid; an estimate of 1.6 M
points, a noisy (sigma 0.35 mm) random sampling of most of that surface with a hole,
plus 3 % uniform outliers; an observation mask (4 mm voxels within 12 mm of the surface,
one corner unobserved) and a ground plane that drops the surface's lowest parts. The
files are DTU's (``ObsMask/ObsMask1_10.mat``, ``ObsMask/Plane1.mat``,
``Points/stl/stl001_total.ply``, ``mvsnet001_l3.ply``).

Each run is a fresh process, ours then the reference, ``--repeats`` times, interleaved,
so that both see the same load on a shared machine; each run's wall time (start-up,
reading and every step included) and peak resident set (the child's own ``VmHWM``),
its CPU time, accuracy and completeness are printed, then the medians' ratios and one
JSON line.
The reference, DTUeval-python's ``eval.py --mode pcd`` (``--reference DIR``, a checkout
of it; it needs scikit-learn, open3d, scipy and tqdm, which this venv has), shuffles
its cloud unseeded, so its completeness varies from run to run: ``within_spread``
says whether ours lies inside the range of the reference's runs, widened by
``--tolerance`` (relative).

Usage::

    python bench/dtu_metric.py                                   # ours only
    python bench/dtu_metric.py --reference ../DTUeval-python     # side by side
    python bench/dtu_metric.py --small --reference ../DTUeval-python   # 10x fewer points
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from benchcase import loadavg  # noqa: E402
from childrun import measured_run  # noqa: E402

from umvs.io.dtu_eval import DTUEvalLayout, ObsMask, result_ply_name, write_obs_mask, write_plane, write_stl  # noqa: E402
from umvs.io.ply import write_ply  # noqa: E402

SCAN = 1
FULL = {"stl_points": 2_250_000, "estimated_points": 1_600_000}
SMALL = {"stl_points": 225_000, "estimated_points": 160_000}
#: The surface: |x|, |y| <= HALF_SIZE mm, heights around SURFACE_Z mm.
HALF_SIZE = 150.0
SURFACE_Z = 600.0
NOISE_MM = 0.35
OUTLIER_SHARE = 0.03
MASK_VOXEL_MM = 4.0
MASK_THICKNESS_MM = 12.0
PLANE_Z = 575.0


def main(argv=None) -> None:
    args = _parse(argv)
    sizes = SMALL if args.small else FULL
    data = Path(args.data) if args.data else Path(tempfile.gettempdir()) / ("umvs-bench-dtu-metric" + ("-small" if args.small else ""))
    started = time.perf_counter()
    eval_root, cloud = build_case(data, **sizes)
    seconds = time.perf_counter() - started
    print(f"case: {sizes['stl_points']} stl points, {sizes['estimated_points']} estimated, in {data} ({seconds:.1f} s)")
    if args.reference and not (Path(args.reference) / "eval.py").is_file():
        raise SystemExit(f"--reference {args.reference}: expected a DTUeval-python checkout (its eval.py)")
    runs: dict[str, list[dict]] = {"ours": [], "reference": []}
    for repeat in range(args.repeats):
        runs["ours"].append(_run_ours(cloud, eval_root))
        _show("ours", repeat, runs["ours"][-1])
        if args.reference:
            runs["reference"].append(_run_reference(Path(args.reference), cloud, eval_root))
            _show("reference", repeat, runs["reference"][-1])
    report = {"bench": "dtu_metric", "loadavg": loadavg(), "repeats": args.repeats, **sizes, "ours": _summary(runs["ours"])}
    if runs["reference"]:
        report["reference"] = _summary(runs["reference"])
        report["speedup"] = round(report["reference"]["wall_s_median"] / report["ours"]["wall_s_median"], 2)
        report["cpu_ratio"] = round(statistics.median(report["reference"]["cpu_s"]) / statistics.median(report["ours"]["cpu_s"]), 2)
        report["peak_rss_ratio"] = round(report["ours"]["peak_rss_mb_max"] / report["reference"]["peak_rss_mb_max"], 2)
        report["within_spread"] = {key: _within(runs, key, args.tolerance) for key in ("accuracy", "completeness")}
        print(f"DTUeval-python / ours, median wall time: {report['speedup']}x; peak RSS ours / reference {report['peak_rss_ratio']}")
    print(json.dumps(report))


# --------------------------------------------------------------------------- the case


def build_case(folder: Path, stl_points: int, estimated_points: int, seed: int = 0) -> tuple[Path, Path]:
    """Write the case's evaluation folder and estimated cloud under ``folder`` (once:
    a ``case.json`` records what was written); returns ``(eval_root, cloud.ply)``."""
    record = folder / "case.json"
    wanted = {"stl_points": stl_points, "estimated_points": estimated_points, "seed": seed}
    layout = DTUEvalLayout(folder / "eval")
    cloud = folder / result_ply_name(SCAN)
    if record.is_file() and json.loads(record.read_text()) == wanted and cloud.is_file():
        return layout.root, cloud
    rng = np.random.default_rng(seed)
    write_stl(layout.stl(SCAN), _stl(rng, stl_points).astype(np.float32))
    estimate = _estimate(rng, estimated_points)
    write_ply(cloud, estimate.astype(np.float32), np.full((len(estimate), 3), 128, np.uint8))
    write_obs_mask(layout.obs_mask(SCAN), _obs_mask())
    write_plane(layout.plane(SCAN), np.array([0.0, 0.0, 1.0, -PLANE_Z]))
    record.write_text(json.dumps(wanted))
    return layout.root, cloud


def _surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (mm) of the wavy surface at ``x, y`` (mm)."""
    return 30.0 * np.sin(x / 40.0) * np.cos(y / 55.0) + 8.0 * np.sin((x + 2 * y) / 13.0) + SURFACE_Z


def _stl(rng: np.random.Generator, count: int) -> np.ndarray:
    """``(side^2, 3)``: a grid over the surface, each point jittered by 30 % of the spacing."""
    side = int(round(np.sqrt(count)))
    spacing = 2 * HALF_SIZE / side
    centres = (np.arange(side) + 0.5) * spacing - HALF_SIZE
    x, y = (grid.ravel() + rng.uniform(-0.3, 0.3, side * side) * spacing for grid in np.meshgrid(centres, centres))
    return np.stack([x, y, _surface(x, y)], axis=1)


def _estimate(rng: np.random.Generator, count: int) -> np.ndarray:
    """``(count, 3)``: noisy points on the surface where x < 110 mm, outside a 30 mm
    hole, and uniform outliers in the volume around it, shuffled."""
    outliers = int(OUTLIER_SHARE * count)
    inliers = count - outliers
    x = rng.uniform(-HALF_SIZE, 110.0, 2 * inliers)
    y = rng.uniform(-HALF_SIZE, HALF_SIZE, 2 * inliers)
    outside_hole = (x - 20.0) ** 2 + (y + 40.0) ** 2 > 30.0**2
    x, y = x[outside_hole][:inliers], y[outside_hole][:inliers]
    surface = np.stack([x, y, _surface(x, y)], axis=1) + rng.normal(0.0, NOISE_MM, (inliers, 3))
    low, high = _volume()
    noise = rng.uniform(low - 40.0, high + 40.0, (outliers, 3))
    points = np.concatenate([surface, noise])
    return points[rng.permutation(len(points))]


def _volume() -> tuple[np.ndarray, np.ndarray]:
    return np.array([-HALF_SIZE, -HALF_SIZE, SURFACE_Z - 50.0]), np.array([HALF_SIZE, HALF_SIZE, SURFACE_Z + 50.0])


def _obs_mask() -> ObsMask:
    low, high = _volume()
    bounds = np.stack([low - 20.0, high + 20.0])
    shape = tuple(np.around((bounds[1] - bounds[0]) / MASK_VOXEL_MM).astype(int) + 1)
    x, y, z = np.meshgrid(*(bounds[0][axis] + MASK_VOXEL_MM * np.arange(shape[axis]) for axis in range(3)), indexing="ij")
    observed = (np.abs(z - _surface(x, y)) < MASK_THICKNESS_MM) & ~((x > 90.0) & (y > 90.0))
    return ObsMask(observed, bounds, MASK_VOXEL_MM)


# --------------------------------------------------------------------------- runs


def _run_ours(cloud: Path, eval_root: Path) -> dict:
    run = measured_run("jobs.cli", ["eval", "--ply", str(cloud), "--scan", str(SCAN), "--eval-root", str(eval_root)], REPO, module=True)
    metrics = json.loads(run.pop("stdout"))
    return {**run, "accuracy": metrics["accuracy"], "completeness": metrics["completeness"]}


def _run_reference(checkout: Path, cloud: Path, eval_root: Path) -> dict:
    with tempfile.TemporaryDirectory() as vis:
        args = ["--data", str(cloud), "--scan", str(SCAN), "--mode", "pcd", "--dataset_dir", str(eval_root), "--vis_out_dir", vis]
        run = measured_run(str(checkout / "eval.py"), args, checkout)
    accuracy, completeness, _ = (float(v) for v in run.pop("stdout").split()[-3:])
    return {**run, "accuracy": accuracy, "completeness": completeness}


def _show(who: str, repeat: int, run: dict) -> None:
    print(
        f"{who:>9} run {repeat + 1}: {run['wall_s']:7.2f} s (CPU {run['cpu_s']:6.2f} s), peak RSS {run['peak_rss_mb']:7.1f} MB, "
        f"accuracy {run['accuracy']:.6f}, completeness {run['completeness']:.6f}",
        flush=True,
    )


def _summary(runs: list[dict]) -> dict:
    return {
        "wall_s": [r["wall_s"] for r in runs],
        "wall_s_median": round(statistics.median(r["wall_s"] for r in runs), 2),
        "cpu_s": [r["cpu_s"] for r in runs],
        "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs),
        "accuracy": [r["accuracy"] for r in runs],
        "completeness": [r["completeness"] for r in runs],
    }


def _within(runs: dict[str, list[dict]], key: str, tolerance: float) -> bool:
    reference = [r[key] for r in runs["reference"]]
    low, high = min(reference) * (1 - tolerance), max(reference) * (1 + tolerance)
    return all(low <= r[key] <= high for r in runs["ours"])


def _parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", metavar="DIR", help="a DTUeval-python checkout, timed in the same run")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each, interleaved")
    parser.add_argument("--small", action="store_true", help="10x fewer points, a quick check")
    parser.add_argument("--data", metavar="DIR", help="where the case is written (default: a folder in the temp dir, reused)")
    parser.add_argument("--tolerance", type=float, default=1e-4, help="relative widening of the reference's range for within_spread")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main()
