"""Benchmark: the whole micro chain (``jobs/configs/micro.yaml``, in one process,
``workers: 0``) with its ``out`` on local disk against an S3-compatible server on
loopback (moto's server mode, a thread of this process). Runs alternate, disk then
S3, ``--repeats`` times each after an untimed warm-up run on disk, every run into a
new folder or prefix; prints one line per run and one JSON line with each run's wall
time and the S3 / disk ratio of the medians.

    python bench/object_store.py --repeats 3     # about 4 minutes on 2 cores

The S3 runs pay for every object the chain writes and reads: checkpoints (uploaded
and, to resume and load, downloaded), flow-cache files, the label set, prediction
maps, clouds, figures; moto keeps the objects in memory, so a remote store adds its
network on top.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchcase import loadavg  # noqa: E402

BUCKET = "umvs-bench"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work", default=None, help="folder for the data and the disk runs (default: a temp folder)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    work = Path(args.work or tempfile.mkdtemp(prefix="umvs-bench-store-")).resolve()
    endpoint = start_server()
    from umvs.data import synthetic

    data = work / "data"
    if not (data / "synthetic.json").is_file():
        synthetic.generate(synthetic.preset("micro"), data)
    run_chain(data, str(work / "warm-up"), f"sqlite:///{work / 'mlflow-warm-up.db'}")  # imports and caches, not timed
    runs = []
    for repeat in range(args.repeats):
        for where in ("disk", "s3"):
            out = str(work / f"disk-{repeat}") if where == "disk" else f"s3://{BUCKET}/run-{repeat}"
            seconds = run_chain(data, out, f"sqlite:///{work / f'mlflow-{where}-{repeat}.db'}")
            runs.append({"where": where, "repeat": repeat, "seconds": round(seconds, 1), "loadavg": loadavg()})
            print(f"{where} run {repeat}: {seconds:.1f} s", flush=True)
    medians = {where: statistics.median(r["seconds"] for r in runs if r["where"] == where) for where in ("disk", "s3")}
    print(json.dumps({"runs": runs, "median_s": medians, "s3_over_disk": round(medians["s3"] / medians["disk"], 2), "endpoint": endpoint}))


def start_server() -> str:
    """A moto S3 server on 127.0.0.1 with :data:`BUCKET`, named to this process's S3
    clients through ``AWS_ENDPOINT_URL`` (dummy credentials)."""
    import pyarrow.fs as pafs
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    settings = {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_REGION": "us-east-1"}
    os.environ.update(settings)
    pafs.S3FileSystem(endpoint_override=endpoint, region="us-east-1", allow_bucket_creation=True).create_dir(BUCKET)
    return endpoint


def run_chain(data: Path, out: str, tracking: str) -> float:
    """One whole micro chain into ``out``; its wall time in seconds (its output kept
    quiet: a line per run is printed instead)."""
    from jobs import pipeline

    argv = ["--config", "micro", "--data", str(data), "--out", out, "--workers", "0", "--set", f"mlflow_uri={tracking}", "-q"]
    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = pipeline.main(argv)
    if code != 0:
        raise SystemExit(f"the chain into {out} failed ({code})")
    return time.perf_counter() - started


if __name__ == "__main__":
    main()
