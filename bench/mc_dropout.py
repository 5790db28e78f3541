"""Benchmark: fast MC-Dropout sampling against one forward pass and T naive passes.

On the same input, in one process: one deterministic forward (dropout off; the
fastest of ``--forward-repeats`` runs, as the shared machine's load varies), ``T``
naive MC passes (``mc_sample_naive``: full forwards) and the fast path
(``mc_sample``: shared trunk, stacked head), and for CasMVSNet also the approximate
``cascade="stage1"`` path (stage-1 samples, stages 2-3 once around their mean).
Prints one JSON line with seconds, ratios to the deterministic forward, the
naive/fast agreement and peak memory.

Peak memory: on CUDA ``torch.cuda.max_memory_allocated`` per case; on the CPU each
case runs once more in a fresh subprocess that reports ``VmHWM - VmRSS`` (peak
resident set above what the model and the input already hold) from
``/proc/self/status``. The naive case's memory run uses ``T=2``: its passes run one
after another, so its peak does not grow with ``T``.

Usage::

    python bench/mc_dropout.py                      # 640x512, 7 views, MVSNet 192 planes, both backbones
    python bench/mc_dropout.py --quick              # 160x128, 3 views, 48 planes
    python bench/mc_dropout.py --size 320x256 --views 5 --backbones mvsnet
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from benchcase import build_case, loadavg, proc_status_kb  # noqa: E402

from umvs.models import mc_sample, mc_sample_naive  # noqa: E402

QUICK = {"size": "160x128", "views": 3, "depths": 48}


def main(argv=None) -> None:
    args = _parse(argv)
    if args.worker:
        print(json.dumps(_memory_worker(json.loads(args.worker))))
        return
    device = _device(args.device)
    torch.set_num_threads(args.threads) if args.threads else None
    width, height = _size(args.size)
    report = {
        "bench": "mc_dropout",
        "device": _device_name(device),
        "threads": torch.get_num_threads(),
        "loadavg": loadavg(),
        "size": [width, height],
        "views": args.views,
        "mvsnet_planes": args.depths,
        "T": args.T,
        "results": {},
    }
    for backbone in args.backbones.split(","):
        case = {
            "backbone": backbone,
            "width": width,
            "height": height,
            "views": args.views,
            "depths": args.depths,
            "T": args.T,
            "device": str(device),
            "threads": torch.get_num_threads(),
            "budget": args.budget,
            "forward_repeats": args.forward_repeats,
        }
        result = _time_cases(case)
        result["peak_mb"] = _peak_memory(case) if device.type == "cpu" else result.pop("cuda_peak_mb")
        report["results"][backbone] = result
    print(json.dumps(report))


# --------------------------------------------------------------------------- cases


def _run(kind, model, inputs, case, T):
    if kind == "forward":
        with torch.no_grad():
            return model(*inputs)
    if kind == "naive":
        return mc_sample_naive(model, *inputs, T=T, return_samples=True)
    cascade = "stage1" if kind == "stage1" else "full"
    return mc_sample(model, *inputs, T=T, return_samples=True, memory_budget_bytes=case["budget"], cascade=cascade)


def _kinds(case):
    return ("forward", "naive", "fast", "stage1") if case["backbone"] == "casmvsnet" else ("forward", "naive", "fast")


def _time_cases(case):
    model, inputs = build_case(case, torch.device(case["device"]))
    device = inputs[0].device
    _run("forward", model, inputs, case, 1)  # warm-up: kernel selection, allocator
    result, outputs = {}, {}
    for kind in _kinds(case):
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        seconds = []
        for _ in range(case["forward_repeats"] if kind == "forward" else 1):
            _sync(device)
            start = time.perf_counter()
            outputs[kind] = _run(kind, model, inputs, case, case["T"])
            _sync(device)
            seconds.append(time.perf_counter() - start)
        result[f"{kind}_s"] = round(min(seconds), 3)
        if device.type == "cuda":
            result.setdefault("cuda_peak_mb", {})[kind] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    result["naive_ratio"] = round(result["naive_s"] / result["forward_s"], 2)
    result["fast_ratio"] = round(result["fast_s"] / result["forward_s"], 2)
    result["speedup_vs_naive"] = round(result["naive_s"] / result["fast_s"], 2)
    result["max_abs_diff_fast_vs_naive"] = float((outputs["fast"].samples - outputs["naive"].samples).abs().max())
    if "stage1" in outputs:
        # Timing only: the seeded untrained model's samples barely differ, so how close
        # the approximation's labels are to the exact ones means nothing here.
        result["stage1_ratio"] = round(result["stage1_s"] / result["forward_s"], 2)
    with torch.no_grad():
        trunk = model.backbone.trunk(*inputs)
        per_sample = model.backbone.head_bytes_per_sample(trunk)
    result["chunk_size"] = max(1, min(case["T"], case["budget"] // per_sample))
    return result


def _peak_memory(case):
    peaks = {}
    for kind in _kinds(case):
        worker = dict(case, kind=kind)
        completed = subprocess.run([sys.executable, __file__, "--worker", json.dumps(worker)], capture_output=True, text=True, check=False)
        if completed.returncode != 0:
            peaks[kind] = f"failed: {completed.stderr.strip().splitlines()[-1] if completed.stderr else completed.returncode}"
            continue
        peaks[kind] = json.loads(completed.stdout.strip().splitlines()[-1])["peak_mb"]
    return peaks


def _memory_worker(case):
    """In a fresh process: peak resident memory of one cold run of one case."""
    torch.set_num_threads(case["threads"])
    model, inputs = build_case(case, torch.device(case["device"]))
    before = proc_status_kb("VmRSS")
    _run(case["kind"], model, inputs, case, 2 if case["kind"] == "naive" else case["T"])
    return {"peak_mb": round((proc_status_kb("VmHWM") - before) / 1024, 1)}


# --------------------------------------------------------------------------- helpers


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="640x512", help="WxH of the input images")
    parser.add_argument("--views", type=int, default=7)
    parser.add_argument("--depths", type=int, default=192, help="MVSNet's depth planes")
    parser.add_argument("--T", type=int, default=20)
    parser.add_argument("--forward-repeats", type=int, default=3, help="timed deterministic forwards (the minimum is reported)")
    parser.add_argument("--backbones", default="mvsnet,casmvsnet")
    parser.add_argument("--budget", type=int, default=2 * 1024**3, help="memory_budget_bytes of the fast path")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu or cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--quick", action="store_true", help=f"small CPU-friendly case {QUICK}")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.views, args.depths = QUICK["size"], QUICK["views"], QUICK["depths"]
    return args


def _size(text):
    width, height = (int(v) for v in text.lower().split("x"))
    return width, height


def _device(name):
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _device_name(device):
    return torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({os.cpu_count()} cores)"


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


if __name__ == "__main__":
    main()
