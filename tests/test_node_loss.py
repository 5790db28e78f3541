"""A labelling job on the session's two-node cluster survives the loss of the worker
node: its raylet and every process of it are killed (SIGKILL) while views are being
labelled, and the node comes back as a new one. The job finishes, every
``(scene, view)`` is in the label set exactly once, and the files are byte for byte
those of an uninterrupted run.
"""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from test_labeling import mvsnet_checkpoint

from labeling import LabelJobConfig, run_label_job
from labeling.staging import STAGING_DIR
from umvs.devices import LOGICAL_GPUS_ENV
from umvs.io import labelset

REPO = Path(__file__).resolve().parents[1]
#: MC-Dropout passes per view: enough work (seconds a view) for the kill to land mid-job.
T = 32
#: Seconds the node stays dead before it is started again.
DEAD_S = 3.0


@pytest.mark.slow
def test_labelling_survives_the_loss_of_the_worker_node(cluster, ray_session, micro_data, tmp_path):
    checkpoint = mvsnet_checkpoint(tmp_path / "checkpoint", seed=1)
    data = micro_data / "test"
    out = tmp_path / "labels"
    command = [sys.executable, "-m", "jobs.cli", "label", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out)]
    command += ["--workers", "2", "--T", str(T), "--gpus-per-worker", "0.5"]
    env = {**cluster.driver_env(), "RAY_ADDRESS": cluster.address, LOGICAL_GPUS_ENV: "1"}
    driver = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not list((out / STAGING_DIR).glob("*/*.npz")) and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert driver.poll() is None, driver.communicate()[0][-3000:]
        staged_at_kill = len(list((out / STAGING_DIR).glob("*/*.npz")))
        killed = cluster.kill_worker_node()
        killed_at = time.monotonic()
        time.sleep(DEAD_S)
        cluster.restart_worker_node()
        printed, _ = driver.communicate(timeout=600)
    finally:
        if driver.poll() is None:
            driver.kill()
    recovery_s = time.monotonic() - killed_at
    assert driver.returncode == 0, printed[-4000:]
    assert killed and staged_at_kill < 10, (killed, staged_at_kill)  # the kill landed while views were left
    summary = json.loads(printed[printed.rindex("\n{\n") :])  # the summary, printed last (worker log lines hold braces too)
    assert summary["complete"] and summary["views"] == 10, summary
    table = pq.read_table(out)
    pairs = collections.Counter(zip(table["scene"].to_pylist(), table["ref_view"].to_pylist()))
    assert sorted(pairs.values()) == [1] * 10  # every (scene, view) exactly once
    assert not (out / STAGING_DIR).exists()

    reference = run_label_job(checkpoint, data, tmp_path / "reference", LabelJobConfig(T=T, workers=2), progress=False)
    ours = labelset.read_manifest(out)
    assert ours["label_set_id"] == reference.label_set_id and ours["content_checksum"] == reference.manifest["content_checksum"]
    for scene in reference.manifest["scenes"]:
        assert labelset.scene_file(out, scene).read_bytes() == labelset.scene_file(reference.root, scene).read_bytes()
    print(f"labelling finished {recovery_s:.1f} s after the worker node was killed ({DEAD_S:g} s dead, then restarted)")
