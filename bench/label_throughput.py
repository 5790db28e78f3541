"""Benchmark of the pseudo-labelling job: views/s of a plain single-process loop and of
the Ray Data job at the same total CPU threads (Ray's overhead), and 1 vs 2 actors,
at 160x128 and at 640x512. Prints one JSON line.

    python bench/label_throughput.py --quick        # about 2-3 minutes on 2 CPU cores
    python bench/label_throughput.py                # the fuller figures (T = 20, 48 planes)
    python bench/label_throughput.py --quick --cluster   # on a local head + worker cluster

Per resolution, over the same synthetic views (test layout, MVSNet with random
weights -- throughput does not depend on them):

* ``plain_Nt`` -- one process, torch at ``N`` threads (1 and all ``--threads``): the
  model loaded once, then for each view the dataset sample and
  :func:`labeling.compute.label_sample` (exactly what an actor does per item).
  ``views_per_s`` counts the loop only.
* ``ray_AxB`` -- :func:`labeling.run_label_job` with ``A`` actors of ``B`` torch
  threads and ``B`` Ray CPUs each. ``views_per_s`` = views / wall (from submitting the
  pipeline to the last scene commit: actor start-up, Ray's scheduling and transfers,
  the Parquet commits); ``steady_views_per_s`` = views / (wall - start-up), start-up
  ending when the first actor has loaded model and data. ``call_s`` is the whole
  call (also the driver's checks: strict checkpoint load, dataset scan, hashing).

With ``--cluster`` the Ray configs run on a local two-node cluster (one CPU a node:
``ray_1x1`` and ``ray_2x1``, one actor a node), as a driver that only commits the
manifest: the actors stage the views and a worker writes each scene's file.

Ratios: ``ray_vs_plain`` -- Ray configs over the plain loop with the same total
threads (target >= 0.9 at steady state); ``actors_2_vs_1`` -- 2 actors of 1 thread
over 1 actor of 1 thread.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # runnable as a plain script from anywhere
    sys.path.insert(0, str(REPO))

#: (width, height, depth planes, T, views per scene, scenes, items per actor call) per
#: resolution: at 640x512 a view costs ~1 s, so one item a call keeps both actors busy
#: on these few views (4 a call could hand them all to the first actor up).
QUICK = {"160x128": (160, 128, 16, 20, 8, 2, 4), "640x512": (640, 512, 8, 4, 4, 2, 1)}
FULL = {"160x128": (160, 128, 48, 20, 12, 2, 4), "640x512": (640, 512, 48, 20, 4, 2, 1)}
#: Source views per reference (MVSNet's test setting is 4; the bench uses 2 to stay small).
NUM_VIEWS = 3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small T / planes / views (a few minutes on 2 cores)")
    parser.add_argument("--threads", type=int, default=None, help="total CPU threads (default: all cores)")
    parser.add_argument("--sizes", nargs="*", default=None, help="subset of 160x128 640x512")
    parser.add_argument("--work", default=None, help="folder for data and label sets (default: a temp folder)")
    parser.add_argument("--batch-size", type=int, default=None, help="items per actor call (default: per resolution, see QUICK)")
    parser.add_argument("--cluster", action="store_true", help="run the Ray configs on a local head + worker cluster (1 CPU a node)")
    parser.add_argument(
        "--omp-wait-policy",
        default="PASSIVE",
        choices=["PASSIVE", "ACTIVE", "inherit"],
        help="OMP_WAIT_POLICY for this process and the Ray workers it starts (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    if args.omp_wait_policy != "inherit":
        # Spinning OpenMP threads collapse on a machine shared with other jobs (measured
        # here: 2 threads 4x slower than 1); set before torch is imported, inherited by Ray.
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy

    import ray
    import torch

    threads = args.threads or os.cpu_count() or 1
    settings = QUICK if args.quick else FULL
    sizes = args.sizes or list(settings)
    work = Path(args.work or tempfile.mkdtemp(prefix="umvs-bench-label-"))
    cluster = None
    if args.cluster:
        from cluster.local import LocalCluster

        cluster = LocalCluster(work / "cluster", num_cpus_head=1, num_cpus_worker=1, include_dashboard=False).start()
        os.environ.update(cluster.driver_env())
        ray.init(address=cluster.address, log_to_driver=False)
        threads = 2
    else:
        ray.init(num_cpus=threads, include_dashboard=False, log_to_driver=False, object_store_memory=256 * 1024**2)
    figures = {
        "bench": "labeling",
        "quick": bool(args.quick),
        "threads": threads,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
        "torch": torch.__version__,
        "ray": ray.__version__,
        "sizes": {},
        "cluster": bool(args.cluster),
    }
    try:
        for size in sizes:
            *shape, batch_size = settings[size]
            figures["sizes"][size] = bench_size(
                work / size, *shape, threads=threads, batch_size=args.batch_size or batch_size, one_cpu_nodes=cluster is not None
            )
    finally:
        ray.shutdown()
        if cluster is not None:
            cluster.stop()
    print(json.dumps(figures, sort_keys=True))
    return 0


def bench_size(
    folder: Path,
    width: int,
    height: int,
    num_depths: int,
    T: int,
    views: int,
    scenes: int,
    threads: int,
    batch_size: int | None = None,
    one_cpu_nodes: bool = False,
) -> dict:
    data, checkpoint = make_inputs(folder, width, height, num_depths, views, scenes)
    out = {
        "image": [width, height],
        "num_depths": num_depths,
        "T": T,
        "views": views * scenes,
        "num_views": NUM_VIEWS,
        "batch_size": batch_size,
    }
    for count in dict.fromkeys((1, threads)):
        key = f"plain_{count}t"
        out[key] = plain_loop(data, checkpoint, num_depths, T, count)
        print(f"{width}x{height} {key}: {out[key]}", file=sys.stderr)
    configs = ((1, 1), (threads, 1)) if one_cpu_nodes else ((1, 1), (1, threads), (threads, 1))  # an actor fits one node
    for actors, actor_threads in dict.fromkeys(configs):
        key = f"ray_{actors}x{actor_threads}"
        out[key] = ray_job(data, checkpoint, num_depths, T, actors, actor_threads, folder / f"labels_{actors}x{actor_threads}", batch_size)
        print(f"{width}x{height} {key}: {out[key]}", file=sys.stderr)
    # Ray over the plain loop at the same total threads (1 and all), start-up excluded / included
    pairs = {
        "1x1_vs_plain_1t": ("ray_1x1", "plain_1t"),
        f"1x{threads}_vs_plain_{threads}t": (f"ray_1x{threads}", f"plain_{threads}t"),
        f"{threads}x1_vs_plain_{threads}t": (f"ray_{threads}x1", f"plain_{threads}t"),
    }
    out["ray_vs_plain"] = {
        name: {
            "steady": _ratio(out[a]["steady_views_per_s"], out[b]["views_per_s"]),
            "end_to_end": _ratio(out[a]["views_per_s"], out[b]["views_per_s"]),
        }
        for name, (a, b) in pairs.items()
        if a in out and b in out
    }
    if threads > 1:
        out["actors_2_vs_1"] = {
            "steady": _ratio(out[f"ray_{threads}x1"]["steady_views_per_s"], out["ray_1x1"]["steady_views_per_s"]),
            "end_to_end": _ratio(out[f"ray_{threads}x1"]["views_per_s"], out["ray_1x1"]["views_per_s"]),
        }
    return out


def _ratio(a: float, b: float) -> float:
    return round(a / b, 3) if b else float("nan")


def make_inputs(folder: Path, width: int, height: int, num_depths: int, views: int, scenes: int) -> tuple[Path, Path]:
    """Synthetic scenes in the test layout and a random MVSNet checkpoint."""
    import torch

    from umvs.data.synthetic import generate, preset
    from umvs.models import MVSNetConfig, build_model
    from umvs.train.checkpoint import save_checkpoint

    root = folder / "data"
    if not (root / "test").is_dir():
        generate(
            preset(
                "micro",
                num_scenes=scenes,
                num_views=views,
                lights=("neutral",),
                train_size=(width, height),
                test_size=(width, height),
                num_depths=num_depths,
            ),
            root,
        )
    torch.manual_seed(0)
    model = build_model("mvsnet", MVSNetConfig(num_depths=num_depths))
    checkpoint = save_checkpoint(
        folder / "checkpoint", model=model, epoch=0, step=0, config={"model": {"name": "mvsnet", "mvsnet": {"num_depths": num_depths}}}
    )
    return root / "test", checkpoint


def plain_loop(data: Path, checkpoint: Path, num_depths: int, T: int, threads: int) -> dict:
    import torch

    from labeling.compute import LabelConfig, label_sample, view_seed
    from labeling.job import label_dataset_config
    from labeling.model import load_label_model
    from umvs.data.datasets import MVSDataset

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        started = time.perf_counter()
        label_model = load_label_model(checkpoint)
        model = label_model.build()
        dataset = MVSDataset(label_dataset_config(data, label_model, {"num_views": NUM_VIEWS}))
        config = LabelConfig(T=T)
        setup = time.perf_counter() - started
        started = time.perf_counter()
        for index, item in enumerate(dataset.items):
            label_sample(model, dataset[index], config, view_seed(0, item.scene, item.ref_view))
        loop = time.perf_counter() - started
    finally:
        torch.set_num_threads(previous)
    views = len(dataset.items)
    return {
        "setup_s": round(setup, 3),
        "loop_s": round(loop, 3),
        "views_per_s": round(views / loop, 4),
        "views_per_s_incl_setup": round(views / (loop + setup), 4),
    }


def ray_job(data: Path, checkpoint: Path, num_depths: int, T: int, actors: int, threads: int, out: Path, batch_size: int | None) -> dict:
    from labeling.config import LabelJobConfig
    from labeling.job import run_label_job

    config = LabelJobConfig(
        T=T, workers=actors, threads_per_worker=threads, cpus_per_worker=float(threads), batch_size=batch_size or LabelJobConfig.batch_size
    )
    started = time.perf_counter()
    result = run_label_job(checkpoint, data, out, config, dataset_overrides={"num_views": NUM_VIEWS}, progress=False)
    call = time.perf_counter() - started
    return {
        "call_s": round(call, 3),
        "wall_s": round(result.wall_s, 3),
        "startup_s": round(result.startup_s, 3),
        "views_per_s": round(result.views_per_s, 4),
        "steady_views_per_s": round(result.steady_views_per_s, 4),
        "workers_seen": result.workers,
    }


if __name__ == "__main__":
    sys.exit(main())
