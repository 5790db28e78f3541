"""The ``umvs`` command under bad input and faults (issue #15): a one-line error naming
what is wrong and exit status 2, within seconds where the input can be checked before
Ray starts; no traceback, no hang, nothing half-written left behind.

Real components throughout: subprocesses of the CLI where a user's process is what
matters (dead addresses, signals), a read-only and a full tmpfs for outputs, a real
private Ray instance for the token check.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faults import fill, full_filesystem

from jobs.cli import main
from umvs.errors import DatasetFormatError
from umvs.train.ray_instance import RayUnreachableError, probe, project_error

REPO = Path(__file__).resolve().parents[1]
#: The issue's bound for a dead address, start-up of the CLI included.
DEAD_ADDRESS_LIMIT_S = 15.0


def without_ray_env(env: dict | None = None) -> dict:
    """``env`` (default: this process's) without Ray's variables: a fresh user's shell."""
    return {name: value for name, value in (env or os.environ).items() if not name.startswith("RAY_")}


def umvs(*args: str, timeout_s: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    clean = without_ray_env(env)
    return subprocess.run([sys.executable, "-m", "jobs.cli", *args], cwd=REPO, env=clean, capture_output=True, text=True, timeout=timeout_s)


def one_line_error(done: subprocess.CompletedProcess, *needles: str) -> str:
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1, done.stderr[-3000:]
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def read_only_dir():
    """A read-only tmpfs (root writes anywhere else: permission bits don't stop it)."""
    with full_filesystem(64 * 1024) as folder:
        subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)
        yield folder


# ------------------------------------------------------------------- dead addresses


def test_probe_fails_fast_on_a_refused_port_and_on_a_non_grpc_listener():
    import socket

    started = time.monotonic()
    with pytest.raises(RayUnreachableError, match="cannot connect"):
        probe("127.0.0.1:1")
    with socket.socket() as listener:  # accepts, never speaks HTTP/2
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        with pytest.raises(RayUnreachableError, match="does not speak gRPC"):
            probe(f"127.0.0.1:{listener.getsockname()[1]}", timeout_s=1.0)
    with pytest.raises(RayUnreachableError, match="host:port"):
        probe("no-port-here")
    assert time.monotonic() - started < 5


def test_label_and_train_with_a_dead_address_fail_in_seconds_leaving_nothing(micro_data, tmp_path):
    out = tmp_path / "labels"
    started = time.monotonic()
    done = umvs(
        "label",
        "--checkpoint",
        str(tmp_path / "none.pt"),
        "--data",
        str(micro_data / "test"),
        "--out",
        str(out),
        "--address",
        "127.0.0.1:1",
    )
    assert time.monotonic() - started < DEAD_ADDRESS_LIMIT_S
    one_line_error(done, "127.0.0.1:1", "expected a running Ray cluster")
    assert not out.exists()

    started = time.monotonic()
    done = umvs(
        "train", "--stage", "supervised", "--config", "micro", "--data", str(micro_data), "--out", str(tmp_path / "t2"),
        "--workers", "1", "--address", "127.0.0.1:1",
    )  # fmt: skip
    assert time.monotonic() - started < DEAD_ADDRESS_LIMIT_S
    one_line_error(done, "127.0.0.1:1")
    assert not (tmp_path / "t2" / "mlflow.db").exists() or _running_runs(tmp_path / "t2") == []


def _running_runs(folder: Path) -> list[str]:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{folder / 'mlflow.db'}")
    experiments = [e.experiment_id for e in client.search_experiments()]
    return [run.info.run_id for run in client.search_runs(experiments) if run.info.status == "RUNNING"]


def test_mixed_image_sizes_fail_in_the_driver_before_ray_starts(micro_data, tmp_path):
    import shutil

    import cv2

    data = tmp_path / "data"
    shutil.copytree(micro_data, data)
    image_path = sorted((data / "dtu_train" / "Rectified").rglob("*.png"))[1]
    image = cv2.imread(str(image_path))
    cv2.imwrite(str(image_path), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))
    started = time.monotonic()
    done = umvs("train", "--stage", "supervised", "--config", "micro", "--data", str(data), "--out", str(tmp_path / "o"), "--workers", "1")
    assert time.monotonic() - started < DEAD_ADDRESS_LIMIT_S
    one_line_error(done, image_path.name, "like the reference view's")


def test_local_training_retries_a_transient_failure_from_its_checkpoint(micro_data, tmp_path, monkeypatch, one_thread):
    from umvs.train import trainer
    from umvs.train.config import preset

    calls = []
    real = trainer.run_training

    def flaky(config, runtime, tracker):
        calls.append(1)
        if len(calls) == 1:
            raise ConnectionResetError("the network share went away")
        return real(config, runtime, tracker)

    monkeypatch.setattr(trainer, "run_training", flaky)
    config = preset(
        "tiny_cpu",
        "supervised",
        data={"train": {"root": str(micro_data / "dtu_train"), "num_depths": 8}, "val": None},
        model={"mvsnet": {"num_depths": 8}},
        schedule={"epochs": 1, "max_steps_per_epoch": 1},
        runtime={"name": "flaky", "workers": 0, "storage": str(tmp_path), "mlflow_uri": None, "max_failures": 1},
    )
    result = trainer.train(config)
    assert len(calls) == 2 and result.checkpoint is not None


# ------------------------------------------------------------------- signals


@pytest.mark.slow  # a training subprocess
def test_sigterm_ends_training_promptly_and_marks_its_run_killed(micro_data, tmp_path):
    from mlflow.tracking import MlflowClient

    out = tmp_path / "train"
    args = ["train", "--stage", "supervised", "--config", "micro", "--data", str(micro_data), "--out", str(out), "--workers", "0"]
    env = without_ray_env()
    proc = subprocess.Popen(
        [sys.executable, "-m", "jobs.cli", *args, "--epochs", "500"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not list(out.rglob("checkpoint*")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)  # an epoch has ended: the run is open and training
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
        assert time.monotonic() - signalled < 15
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr and "interrupted" in stderr
    client = MlflowClient(f"sqlite:///{out / 'mlflow.db'}")
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert runs and {run.info.status for run in runs} == {"KILLED"}


# ------------------------------------------------------------------- outputs


@pytest.mark.parametrize("command", ["synth", "import", "fuse", "train"])
def test_an_output_that_cannot_be_written_is_one_line_naming_it(command, read_only_dir, micro_data, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for out in (read_only_dir / "out", blocker / "out"):
        capsys.readouterr()
        code = main(_output_command(command, out, micro_data, tmp_path))
        err = capsys.readouterr().err
        assert code == 2, err
        assert "Traceback" not in err and str(out.parent) in err and "/." not in err.split("error:", 1)[1], err
    assert not any(p.name.startswith(".") for p in tmp_path.rglob("*"))


def _output_command(command: str, out: Path, micro_data: Path, tmp_path: Path) -> list[str]:
    if command == "synth":
        return ["synth", "--preset", "micro", "--scenes", "1", "--out", str(out)]
    if command == "import":
        return ["import", "neus", str(REPO / "data" / "real" / "dtu_scan37"), str(out)]
    if command == "fuse":
        scan = sorted(p.name for p in (micro_data / "test").iterdir() if p.is_dir())[0]
        return [
            "fuse",
            "--data",
            str(micro_data / "test"),
            "--predictions",
            str(_predictions(micro_data, tmp_path, scan)),
            "--scan",
            scan,
            "--ply",
            str(out / "cloud.ply"),
        ]
    return [
        "train",
        "--stage",
        "supervised",
        "--config",
        "micro",
        "--data",
        str(micro_data),
        "--out",
        str(out),
        "--workers",
        "0",
        "--epochs",
        "1",
    ]


def _predictions(micro_data: Path, tmp_path: Path, scan: str) -> Path:
    """Ground-truth depth as the predictions of every view (confidence 1)."""
    import numpy as np

    from umvs.io.pfm import read_pfm, write_pfm

    folder = tmp_path / "predictions"
    for depth_file in sorted((micro_data / "test" / scan / "depth_gt").glob("*.pfm")):
        depth = read_pfm(depth_file)
        write_pfm(folder / scan / "depth_est" / depth_file.name, depth)
        write_pfm(folder / scan / "confidence" / depth_file.name, np.ones_like(depth))
    return folder


def test_a_full_disk_is_one_line_and_leaves_no_temp_file(capsys):
    with full_filesystem(256 * 1024) as folder:
        fill(folder, leave_bytes=8 * 1024)
        code = main(["synth", "--preset", "micro", "--scenes", "1", "--out", str(folder / "data")])
        err = capsys.readouterr().err
        assert code == 2 and "No space left on device" in err and "Traceback" not in err, err
        leftovers = [p for p in folder.rglob("*") if p.name != ".filler" and p.is_file() and p.name.startswith(".")]
        assert leftovers == []


def test_eval_model_without_a_checkpoint_is_a_config_error(capsys):
    assert main(["eval", "--model", "pretrain"]) == 2
    assert "--model: expected NAME=CHECKPOINT, got 'pretrain'" in capsys.readouterr().err


# ------------------------------------------------------------------- Ray


def test_project_error_is_found_inside_ray_train_and_ray_data_wrappers():
    from ray.exceptions import RayTaskError, UserCodeException
    from ray.train.v2.api.exceptions import ControllerError, WorkerGroupError

    bad = DatasetFormatError("scan1/cams/00000000_cam.txt", "a finite depth_min", line=9, found="nan")
    assert project_error(WorkerGroupError("workers failed", {0: RuntimeError("other"), 1: bad})) is bad
    assert project_error(ControllerError(WorkerGroupError("w", {0: bad}))) is bad
    wrapped = RayTaskError("map_batches", "traceback text", UserCodeException("UDF failed"))
    wrapped.cause.__cause__ = bad
    assert project_error(wrapped) is bad
    assert project_error(RuntimeError("no project error inside")) is None


def test_private_ray_instance_refuses_a_driver_without_its_token(ray_session):
    address = ray_session.get_runtime_context().gcs_address
    code = f"import ray\nray.init(address={address!r}, log_to_driver=False)\nprint('CONNECTED')"
    env = without_ray_env()
    env["RAY_AUTH_MODE"] = "disabled"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=90)
    assert "CONNECTED" not in done.stdout
    assert done.returncode != 0


def test_a_failed_private_start_leaves_none_of_its_processes(tmp_path):
    """What a private Ray start that timed out does before it tries again: every
    process naming its temp folder ends, others are left alone."""
    from umvs.train.ray_instance import _kill_processes_of

    sleeper = [sys.executable, "-c", "import time; time.sleep(120)"]
    theirs = subprocess.Popen([*sleeper, str(tmp_path / "ray" / "session_1")])
    other = subprocess.Popen([*sleeper, str(tmp_path.parent / "another")])
    try:
        _kill_processes_of(tmp_path / "ray")  # reaps it too: its sleep of 120 s is over at once
        theirs.wait(timeout=5)
        assert other.poll() is None
    finally:
        theirs.kill()
        other.kill()
