"""Benchmark: what MLflow's image logging, system metrics and model registration cost
a run (issue #16), on a local SQLite store like the demo's.

- ``image_ms``: one depth panel (:func:`umvs.eval.plots.depth_panel` of maps at the
  given sizes) through :meth:`MLflowTracker.log_image` (a PNG, a WebP thumbnail and a
  tag: what the UI's step slider reads) against the plain PNG artifact the tracker
  wrote before (:meth:`MLflowTracker.log_image_artifact`); the median of ``--images``.
- ``system_sample_ms``: the CPU time of one sample of a run's system metrics (MLflow's
  collection of CPU / memory / disk / network, its check that the run still runs, and
  the metrics' write), measured as the monitor thread's CPU time over ``--samples``
  samples at a short interval; at the default interval
  (:data:`umvs.train.tracking.SYSTEM_METRICS_INTERVAL_S`) one monitor then takes
  ``system_core_fraction`` of one core.
- ``register_s``: :func:`umvs.train.tracking.register_model` of an MVSNet checkpoint
  (the micro demo's size by default).

Prints one JSON line.

Usage::

    python bench/tracking_overhead.py
    python bench/tracking_overhead.py --sizes 16x24 128x160 --images 10 --samples 50
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from umvs.eval.plots import depth_panel  # noqa: E402
from umvs.models import build_model  # noqa: E402
from umvs.models.config import MVSNetConfig  # noqa: E402
from umvs.train import tracking  # noqa: E402
from umvs.train.checkpoint import save_checkpoint  # noqa: E402
from umvs.train.loading import network_spec  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["16x24", "128x160"], help="HxW of the maps in a panel (micro, DTU at 1/4)")
    parser.add_argument("--images", type=int, default=10, help="panels logged per size and way")
    parser.add_argument("--samples", type=int, default=40, help="system-metrics samples timed")
    parser.add_argument("--num-depths", type=int, default=16, help="MVSNet planes of the registered checkpoint (micro: 16)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="umvs-bench-") as folder:
        uri = tracking.local_tracking_uri(folder)
        run_id = tracking.open_run(uri, "bench", "overhead", "bench", {}, system_metrics=False)
        result = {"images": image_costs(uri, run_id, args.sizes, args.images)}
        result.update(system_metrics_cost(uri, run_id, args.samples))
        result["register_s"] = register_cost(uri, run_id, Path(folder), args.num_depths)
        tracking.close_run(uri, run_id)
    print(json.dumps(result))


def image_costs(uri: str, run_id: str, sizes: list[str], count: int) -> dict:
    tracker = tracking.MLflowTracker(uri, run_id)
    rng = np.random.default_rng(0)
    out = {}
    for size in sizes:
        height, width = (int(v) for v in size.split("x"))
        depth = rng.uniform(1.0, 2.0, (height, width)).astype(np.float32)
        panel = depth_panel(rng.uniform(0, 1, (height, width, 3)), depth, depth + 0.01, np.full_like(depth, 0.1), depth > 1.2)
        stepped = timed(count, lambda i, p=panel, k=f"bench/{size}": tracker.log_image(p, key=k, step=i))
        artifact = timed(count, lambda i, p=panel, k=f"bench/{size}": tracker.log_image_artifact(p, f"{k}_{i}.png"))
        out[size] = {"panel_shape": list(panel.shape), "log_image_ms": stepped, "png_artifact_ms": artifact}
    return out


def timed(count: int, call) -> float:
    seconds = []
    for index in range(count):
        started = time.perf_counter()
        call(index)
        seconds.append(time.perf_counter() - started)
    return round(1000 * statistics.median(seconds), 2)


def system_metrics_cost(uri: str, run_id: str, samples: int) -> dict:
    interval = 0.05
    monitor = tracking.SystemMetrics(uri, run_id, interval_s=interval)
    cpu: dict[str, float] = {}
    loop = monitor.monitor.monitor

    def measured() -> None:  # MLflow's own loop, with this thread's CPU time around it
        started = time.thread_time()
        loop()
        cpu["s"] = time.thread_time() - started

    monitor.monitor.monitor = measured
    monitor.start()
    started = time.perf_counter()
    time.sleep(samples * interval)
    monitor.stop()
    wall = time.perf_counter() - started
    logged = len(tracking.mlflow_client(uri).get_metric_history(run_id, "system/cpu_utilization_percentage"))
    per_sample = cpu["s"] / max(logged - 1, 1)  # the last sample is stop()'s, outside the thread
    return {
        "system_samples": logged,
        "system_wall_s": round(wall, 2),
        "system_sample_ms": round(1000 * per_sample, 2),
        "system_core_fraction": round(per_sample / tracking.SYSTEM_METRICS_INTERVAL_S, 6),
        "threads": threading.active_count(),
    }


def register_cost(uri: str, run_id: str, folder: Path, num_depths: int) -> float:
    torch.manual_seed(0)
    model = build_model("mvsnet", MVSNetConfig(num_depths=num_depths))
    checkpoint = save_checkpoint(
        folder / "ckpt", model=model, epoch=0, step=0, config={}, network=network_spec("mvsnet", model.backbone.config)
    )
    started = time.perf_counter()
    tracking.register_model(uri, run_id, "bench", checkpoint)
    return round(time.perf_counter() - started, 2)


if __name__ == "__main__":
    main()
