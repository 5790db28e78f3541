"""The cluster's tracking server (:mod:`cluster.tracking_server`) as a real ``mlflow
server`` process: a run logged through it reads back, its artifacts under the artifact
root and its store on the server's own disk; a training that loses the server in the
middle finishes with its checkpoint and one warning; a server that does not answer is
a clear error before a run starts; jobs find the server through MLFLOW_TRACKING_URI.

The module's server is stopped by its last test (the training that loses it)."""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from cluster.tracking_server import RECORD_NAME, TrackingServer, server_uri
from umvs.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
from umvs.train.tracking import MLflowTracker, TrackingUnavailableError, close_run, open_run

REPO = Path(__file__).resolve().parents[1]
#: The promise for a tracking URI that does not answer: a clear error within seconds.
DEAD_SERVER_LIMIT_S = 8.0
#: The training that loses its server: 2 epochs of 1 step on the micro set.
EPOCHS, STEPS, PLANES = 2, 1, 16

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracking")
    with TrackingServer(root / "head", root / "shared" / "mlartifacts") as running:
        yield running


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cluster.tracking_server", *args], cwd=REPO, capture_output=True, text=True, timeout=60)


# -- without a server --------------------------------------------------------------------


def test_open_run_on_a_dead_server_is_a_clear_error_within_seconds():
    uri = server_uri("127.0.0.1", _free_port())
    started = time.monotonic()
    with pytest.raises(TrackingUnavailableError) as caught:
        open_run(uri, "tests", "never", "pretrain", {})
    assert time.monotonic() - started < DEAD_SERVER_LIMIT_S
    assert uri in str(caught.value) and "MLFLOW_TRACKING_URI" in str(caught.value)


def test_jobs_take_the_tracking_uri_from_the_config_then_the_environment(tmp_path, monkeypatch):
    from jobs.common import tracking_uri
    from jobs.config import PipelineConfig

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking_uri(PipelineConfig(out=str(tmp_path))) == f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5999")
    assert tracking_uri(PipelineConfig(out=str(tmp_path))) == "http://127.0.0.1:5999"
    assert tracking_uri(PipelineConfig(out=str(tmp_path), mlflow_uri="http://10.0.0.5:5000")) == "http://10.0.0.5:5000"


def test_cli_without_a_server(tmp_path):
    assert _cli("uri", "--host", "10.0.0.5", "--port", "5000").stdout.strip() == "http://10.0.0.5:5000"
    assert _cli("status", "--root", str(tmp_path)).returncode == 1
    assert _cli("stop", "--root", str(tmp_path)).returncode == 0
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        bad = _cli("start", "--root", str(tmp_path), "--port", str(taken.getsockname()[1]))
    assert bad.returncode == 2 and "in use" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr


# -- the module's server -----------------------------------------------------------------


@pytest.mark.slow
def test_server_binds_loopback_and_keeps_its_store_on_its_own_disk(server):
    assert server.uri.startswith("http://127.0.0.1:") and server.answers()
    assert server.db_path.is_file() and server.db_path.parent == server.root
    record = json.loads((server.root / RECORD_NAME).read_text())
    assert record["uri"] == server.uri and record["pid"] == server.pid
    pids = {proc.pid for proc in server.processes()}
    assert server.pid in pids and len(pids) == 2, "expected `mlflow server` and its uvicorn, no job runner"
    loaded = TrackingServer.load(server.root)
    assert {proc.pid for proc in loaded.processes()} == pids


@pytest.mark.slow
def test_a_run_logged_to_the_server_reads_back(server, tmp_path):
    run_id = open_run(server.uri, "tests", "round-trip", "pretrain", {"optim": {"lr": 0.5}})
    tracker = MLflowTracker(server.uri, run_id)
    tracker.log_metrics({"train/total": 1.5, "val/mae": 0.25}, step=3)
    tracker.log_dict({"scenes": 2}, "summary.json")
    (tmp_path / "model.pt").write_bytes(b"weights")
    tracker.log_artifact(tmp_path / "model.pt", "checkpoint")
    tracker.set_tags({"umvs.label_set.complete": True})
    close_run(server.uri, run_id)

    client = MlflowClient(server.uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.params["optim.lr"] == "0.5"
    assert {k: v for k, v in run.data.metrics.items() if not k.startswith("system/")} == {"train/total": 1.5, "val/mae": 0.25}
    assert "system/cpu_utilization_percentage" in run.data.metrics  # open_run's system metrics, through the server
    assert run.data.tags["umvs.label_set.complete"] == "True"
    assert sorted(a.path for a in client.list_artifacts(run_id)) == ["checkpoint", "summary.json"]
    # The artifacts land under the artifact root: <root>/<experiment>/<run>/artifacts/...
    (stored,) = Path(server.artifact_root).rglob("model.pt")
    assert stored.read_bytes() == b"weights" and stored.parent.parent.parent.name == run_id
    assert not list(server.root.rglob("model.pt")), "artifacts must not land beside the store"


@pytest.mark.slow
def test_training_finishes_when_its_server_dies_in_the_middle(server, micro_data, tmp_path, caplog):
    """The server is stopped as epoch 1 starts (from a handler of the loop's log): the
    rest of the run's tracking fails, one warning says so, the training finishes with
    its last checkpoint, and what was logged before stays in the server's store."""
    from umvs.train.config import preset
    from umvs.train.trainer import train

    config = preset(
        "tiny_cpu",
        "pretrain",
        data={"train": {"root": str(micro_data / "dtu_train"), "num_depths": PLANES}, "val": None},
        model={"mvsnet": {"num_depths": PLANES}},
        schedule={"epochs": EPOCHS, "max_steps_per_epoch": STEPS, "log_every": 1},
        runtime={
            "name": "loses-its-server",
            "storage": str(tmp_path / "runs"),
            "workers": 0,
            "mlflow_uri": server.uri,
            "experiment": "tests",
        },
        loss={"use_flow_depth": False},
    )
    stopped: list[float] = []

    class StopServerAtEpoch1(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if not stopped and record.getMessage().startswith("epoch 1 step"):
                server.stop()
                stopped.append(time.monotonic())

    loop_log = logging.getLogger("umvs.train.loop")
    handler = StopServerAtEpoch1()
    loop_log.addHandler(handler)
    try:
        with caplog.at_level(logging.INFO, logger="umvs.train.loop"), caplog.at_level(logging.INFO, logger="umvs.train.tracking"):
            result = train(config)
    finally:
        loop_log.removeHandler(handler)
    finished = time.monotonic()

    assert stopped, "the server was never stopped: the loop's log did not reach epoch 1"
    assert not server.answers() and server.processes() == []
    assert load_checkpoint(result.checkpoint)["epoch"] == EPOCHS - 1
    warnings = [r for r in caplog.records if r.name == "umvs.train.tracking" and r.levelno >= logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert server.uri in warnings[0].getMessage() and "the work goes on" in warnings[0].getMessage()
    assert finished - stopped[0] < 30.0, "a dead server must cost seconds, not minutes"

    # Epoch 0 reached the store before the server died (read from its SQLite file).
    store = MlflowClient(server.backend_uri)
    run = store.get_run(result.run_id)
    assert run.data.metrics["epoch/train/total"] > 0 and run.info.status == "RUNNING"
    history = store.get_metric_history(result.run_id, "step/total")
    assert [m.step for m in history] == list(range(1, STEPS + 2)), "epoch 0's steps and the step that stopped the server"
    checkpoints = [path for path in Path(server.artifact_root).rglob(CHECKPOINT_FILE) if result.run_id in str(path)]
    assert len(checkpoints) == 1, "epoch 0's checkpoint, logged before the server died"
