"""bench/gpu_check.py on the CPU: ``--device cpu --small`` runs every check of the GPU
run (bfloat16 autocast, gloo) and passes; each check can fail; ``--device cuda`` where
there is no CUDA ends with one line and exit status 2."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.py"
BACKBONES = {"mvsnet", "casmvsnet"}
TIMED = ("train_step_fp32", "train_step_amp", "forward_fp32", "forward_amp")


def _gpu_check():
    """The script as a module, for the tests that break one of its checks."""
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def report() -> dict:
    command = [sys.executable, str(SCRIPT), "--device", "cpu", "--small", "--threads", "1", "--repeats", "1"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    lines = completed.stdout.strip().splitlines()
    assert len(lines) == 1, "one JSON line"
    return json.loads(lines[0])


@pytest.mark.slow  # both backbones, every check and timing: ~15 s of CPU
def test_cpu_run_passes_every_check(report):
    assert report["bench"] == "gpu_check" and report["device"] == "cpu" and report["small"] is True
    assert report["passed"] is True
    checks = report["checks"]
    assert set(checks["amp"]) == BACKBONES and set(checks["mc"]) == BACKBONES
    for backbone, by_dtype in checks["amp"].items():
        assert list(by_dtype) == ["bfloat16"], backbone  # CPU autocast: bfloat16
        result = by_dtype["bfloat16"]
        assert result["passed"] and result["finite"], backbone
        assert set(result["tolerance"]) == {"depth_mae", "depth_max", "grad_rel"}
        for key, limit in result["tolerance"].items():
            assert 0 < result[key] <= limit, (backbone, key)  # AMP rounds: never exactly float32
    for backbone, result in checks["mc"].items():
        assert result["passed"] and result["samples_differ"] and result["T"] >= 2, backbone
        for key in ("samples", "mean", "epistemic_var", "aleatoric_var"):
            assert 0 <= result[f"max_diff_{key}"] <= result["tolerance"], (backbone, key)
    expected = {"backend": "gloo", "all_reduce_float32": True, "all_reduce_bfloat16": True, "broadcast": True, "passed": True}
    assert checks["distributed"] == expected


@pytest.mark.slow
def test_cpu_run_times_both_backbones_at_both_shapes(report):
    assert set(report["timings"]) == BACKBONES
    for backbone, timings in report["timings"].items():
        assert timings["amp_dtype"] == "bfloat16"
        for key in (*TIMED, f"mc_T{report['sizes']['timed_samples']}"):
            assert timings[key]["s"] > 0 and timings[key]["peak_mib"] is None, (backbone, key)  # CUDA only
        assert timings["mc_ratio_to_forward"] > 0
    sizes = report["sizes"]
    assert sizes["train_views"] < sizes["test_views"] and sizes["width"] % 32 == sizes["height"] % 32 == 0
    assert report["torch"] == torch.__version__ and report["wall_s"] > 0


def test_cuda_where_there_is_none_is_one_line_and_exit_2():
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # no CUDA device, even on a GPU machine
    completed = subprocess.run([sys.executable, str(SCRIPT), "--device", "cuda"], capture_output=True, text=True, env=env, timeout=120)
    assert completed.returncode == 2
    assert completed.stdout == ""
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in completed.stderr, completed.stderr
    assert lines[0].startswith("gpu_check: error: --device cuda: no CUDA device here")
    assert "--device cpu --small" in lines[0]


@pytest.mark.usefixtures("one_thread")
def test_mc_check_fails_when_the_fast_sampler_draws_other_masks(monkeypatch):
    gpu_check = _gpu_check()
    fast = gpu_check.mc_sample
    monkeypatch.setattr(gpu_check, "mc_sample", lambda *args, seed, **kwargs: fast(*args, seed=seed + 1, **kwargs))
    result = gpu_check._mc_check("mvsnet", torch.device("cpu"), gpu_check.SMALL)
    assert result["passed"] is False and result["samples_differ"] is True
    assert result["max_diff_samples"] > 100 * result["tolerance"]


@pytest.mark.usefixtures("one_thread")
def test_amp_check_fails_outside_its_tolerances(monkeypatch):
    gpu_check = _gpu_check()
    monkeypatch.setattr(gpu_check, "AMP_TOLERANCES", {"bfloat16": {"depth_mae": 1e-6, "depth_max": 1.0, "grad_rel": 1.0}})
    result = gpu_check._amp_check("mvsnet", torch.device("cpu"), gpu_check.SMALL)["bfloat16"]
    assert result["finite"] is True and result["passed"] is False
    assert result["depth_mae"] > 1e-6


def test_one_failed_check_fails_the_run(monkeypatch, capsys):
    gpu_check = _gpu_check()
    passing = {"passed": True}
    monkeypatch.setattr(gpu_check, "_amp_check", lambda *args: {"bfloat16": dict(passing)})
    monkeypatch.setattr(gpu_check, "_mc_check", lambda name, *args: {"passed": name != "casmvsnet"})
    monkeypatch.setattr(gpu_check, "_distributed_check", lambda *args: dict(passing))
    monkeypatch.setattr(gpu_check, "_timings", lambda *args: {})
    assert gpu_check.main(["--device", "cpu", "--small"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["passed"] is False and report["checks"]["mc"]["casmvsnet"] == {"passed": False}
