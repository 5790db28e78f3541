"""Fault injection across the outputs (issue #15): a label set killed at every commit
point resumes to the bytes of an uninterrupted one; a flipped byte in every kind of
file a later step reads back (label scene and manifest, checkpoint and its record, flow
cache pair and manifest) is detected; a full filesystem under a label set or a
checkpoint loses nothing already committed.

Training killed at every commit point: tests/test_resume_local.py. A real label job
killed after a commit: tests/test_labeling.py.
"""

from __future__ import annotations

import inspect
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from faults import count_calls, fill, flip_byte, full_filesystem, run_killed_at

from umvs.errors import UMVSError
from umvs.io import labelset
from umvs.io.flowcache import FlowCache
from umvs.io.labelset import LabelSet
from umvs.train.checkpoint import CHECKPOINT_FILE, DIGEST_SUFFIX, load_checkpoint, newest_intact, save_checkpoint

REPO = Path(__file__).resolve().parents[1]
SCENES = ("scan1", "scan2", "scan3")
IDENTITY = {"checkpoint_hash": "c0ffee", "label": {"T": 4, "seed": 0, "xi": 0.3}}


def scene_labels(scene: str):
    import numpy as np  # noqa: F811 -- this function also runs alone, in LABEL_CODE

    from umvs.io.labelset import SceneLabels

    rng = np.random.default_rng(int(scene[-1]))
    n, shape = 3, (6, 8)
    return SceneLabels.from_maps(
        scene,
        ref_view=[0, 1, 2],
        src_views=[[1, 2], [0, 2], [0, 1]],
        depth=rng.uniform(400, 900, (n, *shape)),
        uncertainty=rng.uniform(0.0, 3.0, (n, *shape)).astype(np.float32),
        aleatoric_var=rng.uniform(0.5, 1.5, (n, *shape)),
        xi=0.3,
        depth_min=[425.0] * n,
        depth_max=[935.0] * n,
        T=4,
        seed=0,
        view_seed=[100, 101, 102],
        checkpoint_hash="c0ffee",
    )


def label_scenes(root, resume: bool = False) -> None:
    """A label job's commits, in the order the job makes them; with ``resume``, first
    what the job does with a folder it finds (labeling.job._clean_partial)."""
    from umvs.io import labelset

    manifest = labelset.open_label_set(root, IDENTITY, config={"T": 4}, expected_scenes={s: 3 for s in SCENES})
    if resume:
        from labeling.job import _clean_partial

        manifest, _ = _clean_partial(root, manifest)
    for scene in SCENES:
        if scene not in manifest["scenes"]:
            manifest = labelset.commit_scene(root, manifest, scene_labels(scene), compute_s=1.0)


#: A fresh label job's commits, in a subprocess that imports no torch.
LABEL_CODE = "\n".join(
    [
        "import os",
        f"SCENES, IDENTITY = {SCENES!r}, {IDENTITY!r}",
        textwrap.dedent(inspect.getsource(scene_labels)),
        textwrap.dedent(inspect.getsource(label_scenes)),
        "label_scenes(os.environ['LABELS'])",
    ]
)


@pytest.fixture(scope="module")
def uninterrupted_labels(tmp_path_factory) -> tuple[Path, int]:
    root = tmp_path_factory.mktemp("whole") / "labels"
    calls = count_calls(LABEL_CODE, env={**_env(), "LABELS": str(root)})
    return root, calls


def _env() -> dict[str, str]:
    import os

    return {**os.environ, "PYTHONPATH": str(REPO)}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.parquet"))}


def test_label_set_killed_at_every_commit_point_resumes_to_the_same_bytes(uninterrupted_labels, tmp_path):
    whole, calls = uninterrupted_labels
    assert calls >= 2 * len(SCENES)  # per scene at least its file and the manifest
    expected = _files(whole)
    points = [(n, "before") for n in range(1, calls + 1)] + [(calls, "after")]
    for n, when in points:
        root = tmp_path / f"{n}-{when}" / "labels"
        killed = run_killed_at(LABEL_CODE, n=n, when=when, env={**_env(), "LABELS": str(root)})
        assert killed.returncode == -9, killed.stderr[-3000:]
        if (root / labelset.MANIFEST_FILE).is_file():  # what survived is whole: readable, checksums right
            manifest = labelset.read_manifest(root)
            for scene in labelset.committed_scenes(root, manifest):
                labelset.read_scene(root, scene, verify_checksum=manifest["scenes"][scene]["checksum"])
        label_scenes(root, resume=True)
        assert _files(root) == expected, (n, when)
        assert not [p for p in root.rglob(".*") if p.is_file()], (n, when)  # no temp file left
        assert LabelSet(root).checksum() == LabelSet(whole).checksum()


# --------------------------------------------------------------------------- flipped bytes


def test_a_flipped_byte_in_a_label_scene_or_manifest_is_detected(uninterrupted_labels, tmp_path):
    import shutil

    whole, _ = uninterrupted_labels
    for kind in ("scene", "manifest"):
        root = tmp_path / kind
        shutil.copytree(whole, root)
        target = labelset.scene_file(root, "scan2") if kind == "scene" else root / labelset.MANIFEST_FILE
        flip_byte(target, seed=3)
        with pytest.raises(UMVSError):
            LabelSet(root).verify()
        if kind == "scene":  # resume finds it and labels the scene again
            label_scenes(root, resume=True)
            assert _files(root) == _files(whole)


def _training_checkpoint(folder: Path, epoch: int) -> Path:
    model = torch.nn.Linear(4, 2)
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1)
    return save_checkpoint(folder, model=model, optimizer=optimizer, scheduler=scheduler, epoch=epoch, step=epoch, config={})


def test_a_flipped_byte_in_a_checkpoint_or_its_record_is_detected_and_resume_skips_it(tmp_path, caplog):
    older = _training_checkpoint(tmp_path / "checkpoint_000000", 0)
    for damaged in (CHECKPOINT_FILE, CHECKPOINT_FILE + DIGEST_SUFFIX):
        newer = _training_checkpoint(tmp_path / "checkpoint_000001", 1)
        target = newer.parent / damaged
        flip_byte(target, offset=len(target.read_bytes()) // 2 if damaged == CHECKPOINT_FILE else 0)
        with pytest.raises(UMVSError, match="SHA-256"):
            load_checkpoint(newer)
        folder, content = newest_intact([older.parent, newer.parent])
        assert folder == older.parent and content["epoch"] == 0
        assert f"skipping the damaged checkpoint {newer}" in caplog.text


def test_a_flipped_byte_in_the_flow_cache_is_detected(tmp_path):
    cache = FlowCache(tmp_path / "flows")
    flow = np.linspace(-3, 3, 2 * 16 * 20, dtype=np.float32).reshape(2, 16, 20)
    path = cache.write("scan1", 0, 1, flow, -flow)
    cache.write_manifest(scale=0.25, pairs=1)
    for seed in range(5):  # header, CRC-covered data: every flip is found
        original = path.read_bytes()
        flip_byte(path, seed=seed)
        with pytest.raises(UMVSError):
            cache.read("scan1", 0, 1)
        path.write_bytes(original)
    flip_byte(tmp_path / "flows" / "manifest.json", offset=2)
    with pytest.raises(UMVSError):
        cache.manifest()


# --------------------------------------------------------------------------- a full filesystem


def test_a_full_filesystem_under_a_label_set_loses_nothing_committed(tmp_path):
    with full_filesystem(512 * 1024) as folder:
        root = folder / "labels"
        manifest = labelset.open_label_set(root, IDENTITY, config={"T": 4}, expected_scenes={s: 3 for s in SCENES})
        manifest = labelset.commit_scene(root, manifest, scene_labels("scan1"), compute_s=1.0)
        before = _files(root)
        fill(folder)
        with pytest.raises(OSError) as raised:  # the project's OutputError, which is an OSError
            labelset.commit_scene(root, manifest, scene_labels("scan2"), compute_s=1.0)
        assert isinstance(raised.value, UMVSError) and "No space left" in str(raised.value)
        assert "/." not in str(raised.value)  # names the scene's file, not a temp name
        (folder / ".filler").unlink()
        assert _files(root) == before
        assert labelset.committed_scenes(root, labelset.read_manifest(root)) == {"scan1"}
        assert not [p for p in root.rglob(".*") if p.is_file()]


def test_a_full_filesystem_under_a_checkpoint_keeps_the_previous_one(tmp_path):
    with full_filesystem(2 * 1024 * 1024) as folder:
        older = _training_checkpoint(folder / "checkpoint_000000", 0)
        fill(folder, leave_bytes=1024)
        with pytest.raises(UMVSError, match="No space left"):
            _training_checkpoint(folder / "checkpoint_000001", 1)
        (folder / ".filler").unlink()
        assert load_checkpoint(older)["epoch"] == 0
        assert not list(folder.rglob(".*.tmp*"))
