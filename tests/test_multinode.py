"""``jobs/pipeline.py`` submitted through the Jobs API to a local two-node cluster
(the session's head and worker node, separate ``ray start`` processes on this
machine): Ray Train places one worker per node, and the outputs land in the shared
folder."""

from __future__ import annotations

import io
import json

import yaml

from cluster.submit import submit
from jobs.config import CONFIG_DIR


def test_pipeline_job_on_two_node_cluster(cluster, micro_data, tmp_path):
    config = yaml.safe_load((CONFIG_DIR / "micro.yaml").read_text())
    out = tmp_path / "shared"
    config.update(data=str(micro_data), out=str(out), name="multinode", steps=["flow", "pretrain", "label", "evaluate"])
    config_file = tmp_path / "micro_multinode.yaml"
    config_file.write_text(yaml.safe_dump(config))

    log = io.StringIO()
    result = submit(
        cluster.dashboard_url,
        ["python", "-m", "jobs.pipeline", "--config", str(config_file)],
        working_dir=".",
        token=cluster.token,
        timeout_s=600,
        out=log,
    )
    assert result["status"] == "SUCCEEDED", result["logs_tail"]
    outcome = json.loads((out / "pipeline.json").read_text())
    assert set(outcome["steps"]) == {"flow", "pretrain", "label", "evaluate"}
    assert (out / "runs" / "multinode-pretrain").is_dir()
    assert list((out / "labels").rglob("*.parquet"))
    assert list((out / "predictions" / "pretrain").glob("*.ply"))
    assert outcome["steps"]["pretrain"]["metrics"]["ddp/params_in_sync"] == 1.0
    assert "pipeline finished" in log.getvalue()
