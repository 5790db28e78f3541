"""Benchmark: inference forward time and peak memory of MVSNet and CasMVSNet.

Default case: the DTU test size, 1152x864 with 5 views; MVSNet with 192 planes,
CasMVSNet with 48/32/8 (fed the cam files' 192 hypotheses). Runs on the CPU, and on
CUDA when available -- there in float32 and under AMP (float16 autocast). Prints one
JSON line.

Peak memory: on the CPU each case runs in a fresh subprocess (a cold run for the
memory, ``VmHWM - VmRSS`` from ``/proc/self/status``, then warm runs for the time);
on CUDA ``torch.cuda.max_memory_allocated`` after a warm-up.

Usage::

    python bench/forward.py                 # 1152x864, 5 views
    python bench/forward.py --quick         # 320x256, 3 views, MVSNet 48 planes
    python bench/forward.py --size 640x512 --views 3 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from benchcase import build_case, loadavg, proc_status_kb  # noqa: E402

QUICK = {"size": "320x256", "views": 3, "depths": 48}


def main(argv=None) -> None:
    args = _parse(argv)
    if args.worker:
        print(json.dumps(_cpu_worker(json.loads(args.worker))))
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    report = {
        "bench": "forward",
        "size": [width, height],
        "views": args.views,
        "mvsnet_planes": args.depths,
        "threads": torch.get_num_threads(),
        "loadavg": loadavg(),
        "cpu": {},
    }
    devices = ["cpu"] if args.device == "auto" else [args.device]
    if args.device == "auto" and torch.cuda.is_available():
        devices.append("cuda")
    for device in devices:
        for backbone in args.backbones.split(","):
            case = {
                "backbone": backbone,
                "width": width,
                "height": height,
                "views": args.views,
                "depths": args.depths,
                "repeats": args.repeats,
                "threads": torch.get_num_threads(),
            }
            if device == "cpu":
                report["cpu"][backbone] = _cpu_case(case)
            else:
                report.setdefault("cuda", {"device": torch.cuda.get_device_name()})
                report["cuda"][backbone] = {"fp32": _cuda_case(case, amp=False), "amp_fp16": _cuda_case(case, amp=True)}
    print(json.dumps(report))


# --------------------------------------------------------------------------- cases


def _forward(model, inputs, amp=False):
    with torch.no_grad(), torch.autocast(inputs[0].device.type, dtype=torch.float16, enabled=amp):
        return model(*inputs)


def _cpu_case(case):
    completed = subprocess.run([sys.executable, __file__, "--worker", json.dumps(case)], capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        tail = completed.stderr.strip().splitlines()[-1] if completed.stderr.strip() else f"exit {completed.returncode}"
        return {"error": tail}
    return json.loads(completed.stdout.strip().splitlines()[-1])


def _cpu_worker(case):
    """In a fresh process: one cold run for the peak memory, then timed warm runs."""
    torch.set_num_threads(case["threads"])
    model, inputs = build_case(case, "cpu")
    before = proc_status_kb("VmRSS")
    start = time.perf_counter()
    out = _forward(model, inputs)
    cold = time.perf_counter() - start
    peak_mb = (proc_status_kb("VmHWM") - before) / 1024
    times = []
    for _ in range(case["repeats"]):
        start = time.perf_counter()
        _forward(model, inputs)
        times.append(time.perf_counter() - start)
    return {
        "forward_s": round(min(times), 3) if times else round(cold, 3),
        "cold_s": round(cold, 3),
        "peak_mb": round(peak_mb, 1),
        "depth_shape": list(out["depth"].shape),
    }


def _cuda_case(case, amp):
    model, inputs = build_case(case, "cuda")
    _forward(model, inputs, amp)  # warm-up
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    times = []
    for _ in range(max(1, case["repeats"])):
        torch.cuda.synchronize()
        start = time.perf_counter()
        _forward(model, inputs, amp)
        torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    peak = torch.cuda.max_memory_allocated() - base
    del model, inputs
    torch.cuda.empty_cache()
    return {"forward_s": round(min(times), 4), "peak_mb": round(peak / 2**20, 1)}


# --------------------------------------------------------------------------- helpers


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="1152x864", help="WxH of the input images")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--depths", type=int, default=192, help="MVSNet's depth planes")
    parser.add_argument("--backbones", default="mvsnet,casmvsnet")
    parser.add_argument("--repeats", type=int, default=1, help="warm timed runs per case (CPU: after the cold run)")
    parser.add_argument("--device", default="auto", help="auto (CPU, plus CUDA if available), cpu or cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--quick", action="store_true", help=f"small case {QUICK}")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.views, args.depths = QUICK["size"], QUICK["views"], QUICK["depths"]
    return args


if __name__ == "__main__":
    main()
