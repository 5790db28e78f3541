"""Every costly step of the chain runs on the cluster's workers with the resources it
asked for, spread over both nodes: read from inside each worker, actor and task (its
node id and the resources Ray assigned to it), as the session's chain recorded it.

The chain ran with ``gpus_per_worker: 0.5`` on a head + worker cluster that declares
one logical GPU per node (tests/conftest.py); and the GPU paths that meet no CUDA.
"""

from __future__ import annotations

import time

import pytest
import torch
from conftest import CHAIN_GPUS

from jobs.config import Resources
from jobs.remote import run_calls
from umvs.devices import LOGICAL_GPUS_ENV, DeviceUnavailableError, expected_device_type, worker_device
from umvs.errors import ConfigError

#: What each worker, actor and task of the chain asked for (micro.yaml: 1 CPU each).
ASKED = {"CPU": 1.0, "GPU": CHAIN_GPUS}
#: Fusion and scoring use the CPUs only.
ASKED_CPU_ONLY = {"CPU": 1.0}


def chain_placements(chain) -> dict[str, tuple[list[dict], dict]]:
    """step -> (the placement records of its workers, what each asked for)."""
    steps = chain["steps"]
    found = {stage: (steps[stage]["placement"], ASKED) for stage in ("flow", "pretrain", "posttrain", "supervised") if stage in steps}
    found["flow_cache"] = (steps["flow"]["flow_cache_placement"], ASKED)
    found["label"] = (steps["label"]["placement"], ASKED)
    # evaluation: one round of prediction tasks for all models, then one of fusion tasks
    evaluated = chain["evaluation"].values()
    found["evaluate: predict"] = ([r for metrics in evaluated for r in metrics["placement"]["predict"]], ASKED)
    found["evaluate: fuse"] = ([r for metrics in evaluated for r in metrics["placement"]["fuse"]], ASKED_CPU_ONLY)
    return found


def test_every_step_ran_with_its_resources_on_both_nodes(chain):
    nodes = set(chain["nodes"])
    placements = chain_placements(chain)
    assert {"flow", "pretrain", "posttrain", "flow_cache", "label"} <= set(placements)
    assert any(step.startswith("evaluate") for step in placements)
    for step, (records, asked) in placements.items():
        assert records, step
        for record in records:
            assert record["resources"] == asked, (step, record)
            assert record["device"] == "cpu", (step, record)  # logical GPUs: computed on the CPU
        assert {record["node_id"] for record in records} == nodes, (step, records)


def test_training_workers_are_distinct_processes_one_per_node(chain):
    for stage in ("pretrain", "posttrain"):
        records = chain["steps"][stage]["placement"]
        assert len(records) == 2 and len({(r["node_id"], r["pid"]) for r in records}) == 2


def test_a_worker_given_a_gpu_computes_on_cuda_or_fails_clearly(monkeypatch):
    monkeypatch.delenv(LOGICAL_GPUS_ENV, raising=False)
    assert expected_device_type(0.5) == "cuda" and expected_device_type(0) == "cpu"
    assert str(worker_device(0)) == "cpu"
    if torch.cuda.is_available():
        assert worker_device(0.5).type == "cuda"
    else:
        with pytest.raises(DeviceUnavailableError, match=r"a labelling actor was given 0\.5 GPU\(s\) on .* sees no CUDA device"):
            worker_device(0.5, "a labelling actor")
    monkeypatch.setenv(LOGICAL_GPUS_ENV, "1")
    assert str(worker_device(0.5)) == "cpu" and expected_device_type(0.5) == "cpu"


def test_a_ray_task_given_a_gpu_computes_on_cuda_or_fails_with_the_projects_error(ray_session):
    # the session's Ray declares one logical GPU, without UMVS_LOGICAL_GPUS: as a GPU node
    call = [{"gpus": 0.5, "what": "an evaluation task"}]
    if torch.cuda.is_available():
        (device,) = run_calls(worker_device, call, Resources(1, 0.5, 1.0), what="t", field="f")
        assert device.type == "cuda"
        return
    with pytest.raises(DeviceUnavailableError, match="an evaluation task was given 0.5 GPU"):
        run_calls(worker_device, call, Resources(1, 0.5, 1.0), what="t", field="f")


def test_a_request_no_node_can_meet_fails_at_once(ray_session):
    started = time.monotonic()
    with pytest.raises(
        ConfigError, match=r"resources\.evaluate: expected what one node of the cluster has \(2 CPU \+ 1 GPU\), got 1 CPU \+ 4 GPU"
    ):
        run_calls(worker_device, [{"gpus": 4.0}], Resources(1, 4.0, 1.0), what="predict", field="resources.evaluate")
    assert time.monotonic() - started < 5.0
