"""Labelling and training on the session's two-node cluster survive the loss of the
worker node: its raylet and every process of it are killed (SIGKILL) in the middle of
the job, and the node comes back as a new one. Labelling finishes with every
``(scene, view)`` in the label set exactly once and its files byte for byte those of
an uninterrupted run; training restarts its worker group from its last checkpoint and
ends with the weights of an uninterrupted run.
"""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from test_labeling import mvsnet_checkpoint

from labeling import LabelJobConfig, run_label_job
from labeling.staging import STAGING_DIR
from umvs.devices import LOGICAL_GPUS_ENV
from umvs.io import labelset
from umvs.train.checkpoint import checkpoint_folders, load_checkpoint

REPO = Path(__file__).resolve().parents[1]
#: MC-Dropout passes per view: enough work (seconds a view) for the kill to land mid-job.
T = 32
#: Seconds the node stays dead before it is started again.
DEAD_S = 3.0
#: The training killed: the session's ``pretrained`` run (2 epochs of 3 steps of a micro
#: pre-training, L_fc with on-the-fly flows) on the cluster, and the worker-group
#: restarts it may use.
TRAIN_MAX_FAILURES = 3
#: A driver that trains one run on the cluster and prints its outcome as JSON.
TRAIN_DRIVER = """
import json, os, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_train import tiny_config
from umvs.train.trainer import train
config = tiny_config(Path({data!r}), Path({tmp!r}), "pretrain", {name!r}, runtime={{"max_failures": {max_failures}}},
                     loss={{"use_flow_depth": True}}, flow_checkpoint={flow!r})
result = train(config, address=os.environ["RAY_ADDRESS"])
print("OUTCOME", json.dumps({{"checkpoint": str(result.checkpoint / "checkpoint.pt"), "epoch": result.metrics["epoch"],
                              "placement": result.metrics["placement"]}}))
"""


@pytest.mark.slow
def test_labelling_survives_the_loss_of_the_worker_node(cluster, micro_data, tmp_path):
    checkpoint = mvsnet_checkpoint(tmp_path / "checkpoint", seed=1)
    data = micro_data / "test"
    out = tmp_path / "labels"
    command = [sys.executable, "-m", "jobs.cli", "label", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out)]
    command += ["--workers", "2", "--T", str(T), "--gpus-per-worker", "0.5"]
    env = {**cluster.driver_env(), "RAY_ADDRESS": cluster.address, LOGICAL_GPUS_ENV: "1"}
    driver = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    printed, killed, staged_at_kill, recovery_s = _kill_the_worker_node_during(
        cluster, driver, lambda: len(list((out / STAGING_DIR).glob("*/*.npz")))
    )
    assert killed and staged_at_kill < 10, (killed, staged_at_kill)  # the kill landed while views were left
    summary = json.loads(printed[printed.rindex("\n{\n") :])  # the summary, printed last (worker log lines hold braces too)
    assert summary["complete"] and summary["views"] == 10, summary
    table = pq.read_table(out)
    pairs = collections.Counter(zip(table["scene"].to_pylist(), table["ref_view"].to_pylist()))
    assert sorted(pairs.values()) == [1] * 10  # every (scene, view) exactly once
    assert not (out / STAGING_DIR).exists()

    # the same job uninterrupted, in this process (the same bytes as on actors: test_labeling)
    reference = run_label_job(checkpoint, data, tmp_path / "reference", LabelJobConfig(T=T, workers=0), progress=False)
    ours = labelset.read_manifest(out)
    assert ours["label_set_id"] == reference.label_set_id and ours["content_checksum"] == reference.manifest["content_checksum"]
    for scene in reference.manifest["scenes"]:
        assert labelset.scene_file(out, scene).read_bytes() == labelset.scene_file(reference.root, scene).read_bytes()
    print(f"labelling finished {recovery_s:.1f} s after the worker node was killed ({DEAD_S:g} s dead, then restarted)")


def _kill_the_worker_node_during(cluster, driver: subprocess.Popen, done: Callable[[], int]) -> tuple[str, list[int], int, float]:
    """Kill the worker node once ``done()`` (the units of work committed so far) is
    above 0 while ``driver`` still runs, start it again :data:`DEAD_S` later and wait for
    the driver: ``(printed, killed pids, done() at the kill, seconds from the kill to the
    driver's end)``."""
    try:
        deadline = time.monotonic() + 300
        while not done() and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert driver.poll() is None, driver.communicate()[0][-3000:]
        done_at_kill = done()
        killed = cluster.kill_worker_node()
        killed_at = time.monotonic()
        time.sleep(DEAD_S)
        cluster.restart_worker_node()
        printed, _ = driver.communicate(timeout=600)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 0, printed[-4000:]
    return printed, killed, done_at_kill, time.monotonic() - killed_at


def _train_on_the_cluster(cluster, micro_data, tmp_path, name: str, flow_checkpoint: str) -> subprocess.Popen:
    script = tmp_path / f"train_{name}.py"
    script.write_text(
        TRAIN_DRIVER.format(
            tests=str(REPO / "tests"),
            data=str(micro_data),
            tmp=str(tmp_path),
            name=name,
            max_failures=TRAIN_MAX_FAILURES,
            flow=flow_checkpoint,
        )
    )
    env = {**cluster.driver_env(), "RAY_ADDRESS": cluster.address}
    return subprocess.Popen([sys.executable, str(script)], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _outcome(printed: str) -> dict:
    return json.loads(printed[printed.rindex("OUTCOME ") + len("OUTCOME ") :].splitlines()[0])


@pytest.mark.slow
def test_training_survives_the_loss_of_the_worker_node(cluster, pretrained, micro_data, tmp_path):
    """Two Ray Train workers, one per node; the worker node dies once the first epoch's
    checkpoint is committed and is back after :data:`DEAD_S`. The run ends every epoch
    with the weights, optimizer and scheduler of the same run never interrupted (the
    session's ``pretrained``, on the session's Ray)."""
    config, whole, _ = pretrained
    epochs = config.schedule.epochs
    runs = tmp_path / "runs"
    driver = _train_on_the_cluster(cluster, micro_data, tmp_path, "killed", config.flow_checkpoint)
    printed, killed, committed_at_kill, recovery_s = _kill_the_worker_node_during(
        cluster, driver, lambda: len(checkpoint_folders(runs / "killed"))
    )
    assert killed and committed_at_kill < epochs, (killed, committed_at_kill)  # epochs were left at the kill
    outcome = _outcome(printed)
    assert outcome["epoch"] == epochs - 1
    assert len({w["node_id"] for w in outcome["placement"]}) == 2  # the restarted group spans both nodes again

    a, b = load_checkpoint(whole.checkpoint), load_checkpoint(outcome["checkpoint"])
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert a["optimizer"]["state"][0]["step"] == b["optimizer"]["state"][0]["step"] and a["scheduler"] == b["scheduler"]
    print(f"training finished {recovery_s:.1f} s after the worker node was killed ({DEAD_S:g} s dead, then restarted)")
