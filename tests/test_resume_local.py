"""Checkpoints and resume that survive faults, in one process (``workers: 0``, no Ray):
a run SIGKILLed after a checkpoint's commit, or in the middle of one, resumes to the
uninterrupted run's weights bit for bit; a damaged newest checkpoint is skipped with a
warning naming it; the shuffle of an epoch does not depend on where the run started;
a pipeline stage that stopped part-way resumes on the next run."""

from __future__ import annotations

import json
import logging
import subprocess
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from faults import count_calls, run_killed_at, run_python

from umvs.errors import DatasetFormatError
from umvs.io import storage
from umvs.train.checkpoint import (
    CHECKPOINT_FILE,
    checkpoint_folders,
    checkpoint_hash,
    commit_checkpoint,
    load_resumable,
    newest_intact,
    save_checkpoint,
)
from umvs.train.runtime import EpochRandomSampler, LocalRuntime, _intact_predecessor, epoch_seed

#: The repository root: the subprocesses import ``umvs`` and ``jobs`` from there.
ROOT = Path(__file__).resolve().parents[1]
#: The run every kill test interrupts: 2 epochs of 2 steps on the micro set, 16 planes.
EPOCHS = 2
PLANES = 16


def training_code(data: Path, storage: Path, name: str) -> str:
    """``python -c`` code that trains (or resumes) the run ``name`` to the end."""
    changes = {
        "data": {"train": {"root": str(data / "dtu_train"), "num_depths": PLANES}, "val": None},
        "model": {"mvsnet": {"num_depths": PLANES}},
        "schedule": {"epochs": EPOCHS, "max_steps_per_epoch": 2, "log_every": 1},
        "runtime": {"name": name, "storage": str(storage), "workers": 0, "mlflow_uri": None},
        "loss": {"use_flow_depth": False},
    }
    return textwrap.dedent(
        f"""
        import torch
        torch.set_num_threads(1)
        from umvs.train.config import preset
        from umvs.train.trainer import train
        train(preset("tiny_cpu", "pretrain", **{changes!r}))
        """
    )


def run_to_end(code: str) -> subprocess.CompletedProcess:
    done = run_python(code, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-4000:]
    return done


def final_hash(storage: Path, name: str) -> str:
    folders = checkpoint_folders(storage / name)
    assert folders and folders[-1].name == f"checkpoint_{EPOCHS - 1:06d}", folders
    return checkpoint_hash(folders[-1])


@pytest.fixture(scope="module")
def uninterrupted(micro_data, tmp_path_factory):
    """The weights' hash of the run never killed, and the renames one epoch makes."""
    storage = tmp_path_factory.mktemp("whole")
    code = training_code(micro_data, storage, "whole")
    calls = count_calls(code, cwd=ROOT)
    assert calls % EPOCHS == 0, calls
    return final_hash(storage, "whole"), calls // EPOCHS


#: Renames an epoch makes: the checkpoint file, its SHA-256 record, then its folder.
PER_EPOCH = 3
#: Every commit point of the run: (n, when) kills it at its n-th rename, before it takes
#: effect, and after the last one.
COMMIT_POINTS = [(n, "before") for n in range(1, PER_EPOCH * EPOCHS + 1)] + [(PER_EPOCH * EPOCHS, "after")]


@pytest.mark.slow  # training subprocesses
@pytest.mark.parametrize(("n", "when"), COMMIT_POINTS)
def test_killed_at_every_commit_point_resumes_to_the_same_weights(uninterrupted, micro_data, tmp_path, n, when):
    expected, per_epoch = uninterrupted
    assert per_epoch == PER_EPOCH
    code = training_code(micro_data, tmp_path, "run")
    killed = run_killed_at(code, n=n, when=when, cwd=ROOT)
    assert killed.returncode == -9, killed.stderr[-4000:]
    folder = tmp_path / "run"
    committed = (n - 1) // per_epoch + (when == "after")  # checkpoint folders renamed into place
    assert [f.name for f in checkpoint_folders(folder)] == [f"checkpoint_{e:06d}" for e in range(committed)]
    if n % per_epoch == 0 and when == "before":  # the folder was written whole, never renamed
        (leftover,) = folder.glob(f".checkpoint_{committed:06d}.*")
        assert load_resumable(leftover)["epoch"] == committed
    run_to_end(code)
    assert final_hash(tmp_path, "run") == expected
    assert not list(folder.glob(".checkpoint_*"))


@pytest.mark.slow  # training subprocesses
def test_a_truncated_newest_checkpoint_is_skipped_with_a_warning(uninterrupted, micro_data, tmp_path):
    expected, per_epoch = uninterrupted
    code = training_code(micro_data, tmp_path, "run")
    assert run_killed_at(code, n=2 * per_epoch, when="after", cwd=ROOT).returncode == -9  # the last epoch committed
    damaged = tmp_path / "run" / "checkpoint_000001" / CHECKPOINT_FILE
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    resumed = run_to_end(code)
    assert f"skipping the damaged checkpoint {damaged}" in resumed.stderr
    assert final_hash(tmp_path, "run") == expected


# --------------------------------------------------------------------------- the parts, in process


def tiny_checkpoint(folder: Path, epoch: int) -> Path:
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1)
    save_checkpoint(folder, model=model, optimizer=optimizer, scheduler=scheduler, epoch=epoch, step=10 * epoch, config={})
    return folder


@pytest.mark.parametrize("damage", ["empty", "truncated", "no optimizer", "missing"])
def test_newest_intact_names_each_skipped_checkpoint(tmp_path, caplog, damage):
    run = tmp_path / "run"
    good = tiny_checkpoint(run / "checkpoint_000000", 0)
    bad = tiny_checkpoint(run / "checkpoint_000001", 1)
    path = bad / CHECKPOINT_FILE
    if damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "no optimizer":
        content = torch.load(path, weights_only=True)
        torch.save({**content, "optimizer": None}, path)
    else:
        path.unlink()
    with caplog.at_level(logging.WARNING, logger="umvs.train.checkpoint"):
        folder, state = newest_intact(checkpoint_folders(run))
    assert folder == good and state["epoch"] == 0
    assert str(path) in caplog.text


def test_local_runtime_resumes_from_the_newest_intact_and_clears_leftovers(tmp_path):
    runtime = LocalRuntime(str(tmp_path), "run", num_to_keep=2)
    for epoch in range(3):
        runtime.report({}, tiny_checkpoint(tmp_path / f"new{epoch}", epoch), epoch)
    assert [f.name for f in checkpoint_folders(runtime.folder)] == ["checkpoint_000001", "checkpoint_000002"]
    (runtime.folder / "checkpoint_000002" / CHECKPOINT_FILE).write_bytes(b"")
    (runtime.folder / ".checkpoint_000003.abc.tmp").mkdir()
    with runtime.latest_checkpoint() as folder:
        assert folder == runtime.folder / "checkpoint_000001"
    assert not list(runtime.folder.glob(".checkpoint_*"))
    runtime.report({}, tiny_checkpoint(tmp_path / "again", 2), 2)  # the damaged epoch, trained again
    assert load_resumable(runtime.folder / "checkpoint_000002")["epoch"] == 2


def test_commit_replaces_a_folder_whole(tmp_path):
    target = commit_checkpoint(tiny_checkpoint(tmp_path / "a", 1), tmp_path / "run" / "checkpoint_000001")
    (target / "stale.txt").write_text("from the damaged copy")
    commit_checkpoint(tiny_checkpoint(tmp_path / "b", 1), target)
    assert sorted(p.name for p in target.iterdir()) == [CHECKPOINT_FILE, CHECKPOINT_FILE + ".sha256"]
    assert sorted(p.name for p in target.parent.iterdir()) == ["checkpoint_000001"]


def test_a_damaged_ray_checkpoint_falls_back_to_the_previous_one_beside_it(tmp_path, caplog):
    """What :class:`RayRuntime` does when ``ray.train.get_checkpoint()`` is damaged."""
    run = tmp_path / "run"
    tiny_checkpoint(run / "checkpoint_000000", 0)
    tiny_checkpoint(run / "checkpoint_000002", 2)  # newer than Ray's latest: not Ray's, not taken
    latest = run / "checkpoint_000001"
    latest.mkdir()
    local = SimpleNamespace(path=str(latest), filesystem=SimpleNamespace(type_name="local"))
    with caplog.at_level(logging.WARNING):
        assert _intact_predecessor(local, "empty") == run / "checkpoint_000000"
    assert str(latest / CHECKPOINT_FILE) in caplog.text
    remote = SimpleNamespace(path=str(latest), filesystem=SimpleNamespace(type_name="s3"))
    with pytest.raises(DatasetFormatError, match="checkpoint_000001/checkpoint.pt.*s3"):
        _intact_predecessor(remote, "empty")
    first = SimpleNamespace(path=str(run / "checkpoint_000000"), filesystem=local.filesystem)
    with pytest.raises(DatasetFormatError, match="checkpoint_000000/checkpoint.pt"):
        _intact_predecessor(first, "empty")


def test_epoch_seeds_do_not_depend_on_the_start_epoch():
    assert [epoch_seed(7, e) for e in range(4)] == [epoch_seed(7, e) for e in range(4)]
    assert len({epoch_seed(7, e) for e in range(4)} | {epoch_seed(8, 0)}) == 5

    def orders(start: int) -> list[list[int]]:
        sampler = EpochRandomSampler(range(16), seed=7)
        drawn = []
        for epoch in range(start, 4):
            sampler.set_epoch(epoch)
            drawn.append(list(sampler))
        return drawn

    assert orders(0)[2:] == orders(2) and orders(0)[3:] == orders(3)
    runtime = LocalRuntime("unused", "run")
    loaders = [runtime.loader(list(range(16)), 4, shuffle=True, seed=7) for _ in range(2)]
    runtime.set_epoch(loaders[0], 0)
    runtime.set_epoch(loaders[0], 1)
    runtime.set_epoch(loaders[1], 1)
    assert [b.tolist() for b in loaders[0]] == [b.tolist() for b in loaders[1]]


# --------------------------------------------------------------------------- a pipeline stage


def stage_code(data: Path, out: Path | str, crash_at_step: int | None, mlflow_uri: str | None = None) -> str:
    """``python -c`` code running the ``supervised`` stage of a tiny pipeline (its
    ``out`` a folder or a URI)."""
    recipe = {
        "preset": "tiny_cpu",
        "data": str(data),
        "out": str(out),
        "mlflow_uri": mlflow_uri,
        "name": "resume",
        "workers": 0,
        "steps": ["supervised"],
        "stages": {
            "supervised": {
                "schedule": {"epochs": 2, "max_steps_per_epoch": 1},
                "data": {"train": {"num_depths": PLANES}},
                "model": {"mvsnet": {"num_depths": PLANES}},
            }
        },
    }
    return textwrap.dedent(
        f"""
        import json, torch
        torch.set_num_threads(1)
        from jobs.config import PipelineConfig
        from jobs.stage import run_stage
        from umvs.config import from_dict
        changes = {{"runtime": {{"crash_at_step": {crash_at_step!r}, "mlflow_uri": None}}, "data": {{"val": None}}}}
        outcome = run_stage(from_dict(PipelineConfig, {recipe!r}), "supervised", **changes)
        print(json.dumps(outcome))
        """
    )


def committed_at(path) -> object:
    """What changes when a file is written again: a local file's inode (each commit
    renames a new one in), an object's modification time."""
    if storage.is_uri(path):
        fs, inner = storage.filesystem(path)
        return fs.get_file_info(inner).mtime
    return Path(path).stat().st_ino


@pytest.mark.slow  # training subprocesses
@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_stopped_stage_resumes_on_the_next_pipeline_run(where, micro_data, tmp_path, request):
    out = tmp_path if where == "local" else request.getfixturevalue("s3").uri("pipeline")
    tracking = f"sqlite:///{tmp_path / 'mlflow.db'}"  # a URI out has no folder for the default store
    code = stage_code(micro_data, out, crash_at_step=1, mlflow_uri=tracking)  # exits at epoch 1's first step, once
    crashed = run_python(code, cwd=ROOT)
    assert crashed.returncode == 1, crashed.stderr[-4000:]
    (first,) = checkpoint_folders(storage.join(out, "runs", "resume-supervised"))
    committed = committed_at(storage.join(first, CHECKPOINT_FILE))
    again = run_to_end(code)
    assert "[supervised] resuming from" in again.stdout and "1 of 2 epochs done" in again.stdout
    outcome = json.loads(again.stdout.splitlines()[-1])
    assert outcome["metrics"]["step"] == 2 and outcome["metrics"]["train/steps"] == 1
    assert outcome["checkpoint"] == str(storage.join(out, "runs", "resume-supervised", "checkpoint_000001", CHECKPOINT_FILE))
    assert committed_at(storage.join(first, CHECKPOINT_FILE)) == committed  # epoch 0 was not trained again
