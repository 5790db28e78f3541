"""Bad input and faults, tried on the ``umvs`` command as a careful new user would.

    python bench/hostile.py               # every case, about 10 minutes on 2 cores
    python bench/hostile.py --only pair   # the cases whose name contains "pair"

Each case damages a copy of a tiny synthetic dataset (or a label set, a checkpoint, an
output folder, an address), runs one ``umvs`` subcommand as a subprocess and sorts the
outcome: ``clear error`` (exit status 2, one ``error:`` line, no traceback),
``traceback``, ``hang`` (past the case's limit), ``silent`` (exit 0 on bad input, or a
wrong result), ``recovered`` (a fault undone: the result equals an undisturbed run's)
and ``lost`` (data committed before the fault is gone). Prints a table, the cases
that were not a clear error or a recovery, and one JSON line.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

OUTCOMES = ("clear error", "traceback", "hang", "silent", "recovered", "lost")
#: Seconds a case may take before it counts as a hang (the CLI's start-up included).
LIMIT_S = 60.0


@dataclasses.dataclass
class Work:
    root: Path
    data: Path  # a clean micro dataset (test layout inside ``test/``)
    checkpoint: Path  # a random-init MVSNet checkpoint folder
    labels: Path | None = None  # a finished label set of ``data``

    def copy(self, name: str) -> Path:
        target = self.root / "cases" / name
        shutil.copytree(self.data, target)
        return target


def umvs(*args: str, timeout_s: float = LIMIT_S, cwd: Path = REPO) -> tuple[str, subprocess.CompletedProcess | None]:
    env = {name: value for name, value in os.environ.items() if not name.startswith("RAY_")}
    try:
        done = subprocess.run(
            [sys.executable, "-m", "jobs.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return "hang", None
    if "Traceback" in done.stderr:
        return "traceback", done
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    if done.returncode == 2 and len(errors) == 1:
        return "clear error", done
    if done.returncode == 0:
        return "silent", done
    return "traceback", done  # another exit: a crash without Python's traceback


# --------------------------------------------------------------------- the cases


def _scan(data: Path) -> Path:
    return data / "test" / "scan1"


def _label(work: Work, data: Path, out: Path | None = None, *extra: str, timeout_s: float = LIMIT_S) -> tuple:
    out = out or data.parent / f"{data.name}-labels"
    args = ["--checkpoint", str(work.checkpoint), "--data", str(data / "test"), "--out", str(out), "--T", "2", *extra]
    return umvs("label", *args, timeout_s=timeout_s)


def train_args(data: str | Path, *extra: str) -> list[str]:
    """``umvs train`` of the micro config on ``data`` (supervised unless ``extra`` says)."""
    args = ["train", "--config", "micro", "--data", str(data), *extra]
    return args if "--stage" in extra else [*args, "--stage", "supervised"]


def _edit(path: Path, edit: Callable[[bytes], bytes]) -> None:
    path.write_bytes(edit(path.read_bytes()))


def _cam_case(edit: Callable[[str], str]) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        data = work.copy(name)
        cam = _scan(data) / "cams" / "00000001_cam.txt"
        cam.write_text(edit(cam.read_text()))
        return _label(work, data)

    return run


def _cam_bytes(work: Work, name: str):
    data = work.copy(name)
    _edit(_scan(data) / "cams" / "00000001_cam.txt", lambda b: b[:20] + b"\xff\xfe\x80" + b[20:])
    return _label(work, data)


def _pair_case(edit: Callable[[list[str]], list[str]]) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        data = work.copy(name)
        pair = _scan(data) / "pair.txt"
        pair.write_text("\n".join(edit(pair.read_text().splitlines())) + "\n")
        return _label(work, data)

    return run


def _self_source(lines: list[str]) -> list[str]:
    fields = lines[2].split()
    fields[1] = lines[1].strip()  # the first source of view 0 is view 0
    lines[2] = " ".join(fields)
    return lines


def _image_case(edit: Callable[[bytes], bytes], view: int = 1) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        data = work.copy(name)
        _edit(_scan(data) / "images" / f"{view:08d}.jpg", edit)
        return _label(work, data)

    return run


def _image_resized(work: Work, name: str):
    import cv2

    data = work.copy(name)
    path = _scan(data) / "images" / "00000002.jpg"
    image = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))
    return _label(work, data)


def _image_missing(work: Work, name: str):
    data = work.copy(name)
    (_scan(data) / "images" / "00000003.jpg").unlink()
    return _label(work, data)


def _train_mixed_sizes(work: Work, name: str):
    import cv2

    data = work.copy(name)
    images = sorted((data / "dtu_train" / "Rectified").rglob("*.png"))
    image = cv2.imread(str(images[1]))
    cv2.imwrite(str(images[1]), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))
    out = data.parent / f"{name}-out"
    return umvs(*train_args(data, "--out", str(out), "--workers", "1"))


def _checkpoint_case(edit: Callable[[Path], None]) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        shutil.copytree(work.checkpoint, folder)
        edit(folder / "checkpoint.pt")
        data = work.copy(name + "-data")
        return umvs("label", "--checkpoint", str(folder), "--data", str(data / "test"), "--out", str(folder / "labels"))

    return run


def _pickle_bomb(path: Path) -> None:
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch /tmp/umvs-hostile-pwned",))

    path.write_bytes(pickle.dumps({"model": Evil()}))


def _no_config(path: Path) -> None:
    import torch

    state = torch.load(path, weights_only=True)
    state.pop("config", None)
    torch.save(state, path)


def _wrong_init(work: Work, name: str):
    from umvs.models import CasMVSNetConfig, build_model
    from umvs.train.checkpoint import save_checkpoint

    folder = work.root / "cases" / name
    save_checkpoint(folder, model=build_model("casmvsnet", CasMVSNetConfig()), epoch=0, step=0, config={"model": {"name": "casmvsnet"}})
    out = work.root / "cases" / f"{name}-out"
    return umvs(*train_args(str(work.data), "--out", str(out), "--workers", "0", "--init", str(folder)))


def _colmap_case(cameras: str, images: str, make_escape: bool = False) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        (folder / "sparse").mkdir(parents=True)
        (folder / "images").mkdir()
        shutil.copy(_scan(work.data) / "images" / "00000000.jpg", folder / "images" / "a.jpg")
        if make_escape:
            (folder / "secret.jpg").write_bytes((folder / "images" / "a.jpg").read_bytes())
        (folder / "sparse" / "cameras.txt").write_text(cameras)
        (folder / "sparse" / "images.txt").write_text(images)
        (folder / "sparse" / "points3D.txt").write_text("1 0 0 5 255 255 255 0.1 1 0\n")
        return umvs("import", "colmap", str(folder / "sparse"), str(folder / "images"), str(folder / "out"))

    return run


_GOOD_CAMERA = "1 PINHOLE 96 64 80 80 48 32\n"
_GOOD_IMAGE = "1 1 0 0 0 0 0 0 1 a.jpg\n0 0 -1\n"


def _neus_case(write: Callable[[Path], None]) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        (folder / "image").mkdir(parents=True)
        shutil.copy(_scan(work.data) / "images" / "00000000.jpg", folder / "image" / "000000.png")
        write(folder / "cameras_sphere.npz")
        return umvs("import", "neus", str(folder), str(folder / "out"))

    return run


def _npz_with_object(path: Path) -> None:
    import numpy as np

    with open(path, "wb") as f:
        np.savez(f, world_mat_0=np.array([{"evil": 1}], dtype=object), scale_mat_0=np.eye(4))


def _npz_missing_key(path: Path) -> None:
    import numpy as np

    with open(path, "wb") as f:
        np.savez(f, world_mat_0=np.eye(4))


def _fuse_case(edit: Callable[[Path], None], scan: str = "scan1") -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        import numpy as np

        from umvs.io.pfm import read_pfm, write_pfm

        data = work.copy(name)
        predictions = data.parent / f"{name}-pred"
        for depth_file in sorted((_scan(data) / "depth_gt").glob("*.pfm")):
            depth = read_pfm(depth_file)
            write_pfm(predictions / "scan1" / "depth_est" / depth_file.name, depth)
            write_pfm(predictions / "scan1" / "confidence" / depth_file.name, np.ones_like(depth))
        edit(predictions / "scan1")
        return umvs("fuse", "--data", str(data / "test"), "--predictions", str(predictions), "--scan", scan)

    return run


def _ply_case(content: bytes) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        folder.mkdir(parents=True)
        (folder / "cloud.ply").write_bytes(content)
        (folder / "eval").mkdir()
        return umvs("eval", "--ply", str(folder / "cloud.ply"), "--scan", "1", "--eval-root", str(folder / "eval"))

    return run


def _read_only_out(command: str) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        folder.mkdir(parents=True)
        blocker = folder / "a-file"
        blocker.write_text("")
        out = blocker / "out"
        if command == "synth":
            return umvs("synth", "--preset", "micro", "--scenes", "1", "--out", str(out))
        if command == "import":
            return umvs("import", "neus", str(REPO / "data" / "real" / "dtu_scan37"), str(out))
        return umvs(*train_args(work.data, "--out", str(out), "--workers", "0"))

    return run


def _dead_address(command: str, address: str = "127.0.0.1:1") -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        if command == "label":
            return _label(work, work.data, work.root / "cases" / name, "--address", address)
        if command == "submit":
            return umvs("submit", "--address", address, "--", "python", "-c", "print(1)")
        out = work.root / "cases" / name
        return umvs(*train_args(str(work.data), "--out", str(out), "--workers", "1", "--address", address))

    return run


def _silent_listener() -> str:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    _LISTENERS.append(listener)
    return f"127.0.0.1:{listener.getsockname()[1]}"


_LISTENERS: list[socket.socket] = []


def _bad_config(text: str) -> Callable[[Work, str], tuple]:
    def run(work: Work, name: str):
        folder = work.root / "cases" / name
        folder.mkdir(parents=True)
        (folder / "bad.yaml").write_text(text)
        out = str(folder / "out")
        return umvs(
            "train", "--stage", "supervised", "--config", str(folder / "bad.yaml"), "--data", str(work.data), "--out", out, "--workers", "0"
        )

    return run


def _damaged_label_resume(work: Work, name: str):
    """Flip bytes inside a committed scene file, resume: the scene must be redone."""
    from umvs.io import labelset

    assert work.labels is not None
    out = work.root / "cases" / name
    shutil.copytree(work.labels, out)
    scene_file = labelset.scene_file(out, "scan1")
    data = bytearray(scene_file.read_bytes())
    for offset in range(len(data) // 2, len(data) // 2 + 64):
        data[offset] ^= 0xFF
    scene_file.write_bytes(bytes(data))
    outcome, done = _label(work, work.data, out, timeout_s=300)
    if outcome != "silent":
        return outcome, done
    same = scene_file.read_bytes() == labelset.scene_file(work.labels, "scan1").read_bytes()
    return ("recovered" if same else "silent"), done


def _damaged_label_posttrain(work: Work, name: str):
    from umvs.io import labelset

    assert work.labels is not None
    out = work.root / "cases" / name
    shutil.copytree(work.labels, out)
    scene_file = labelset.scene_file(out, "scan1")
    data = bytearray(scene_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    scene_file.write_bytes(bytes(data))
    return umvs(
        *train_args(
            str(work.data),
            "--stage",
            "posttrain",
            "--out",
            str(out / "train"),
            "--workers",
            "0",
            "--labels",
            str(out),
            "--init",
            str(work.checkpoint),
            "--epochs",
            "1",
        )
    )


def _garbage_manifest(work: Work, name: str):
    assert work.labels is not None
    out = work.root / "cases" / name
    shutil.copytree(work.labels, out)
    from umvs.io import labelset

    (out / labelset.MANIFEST_FILE).write_text('{"format": "umvs-labels", "scenes": [1, 2')
    return _label(work, work.data, out)


def _killed_training_resumes(work: Work, name: str):
    """kill -9 after the first epoch's checkpoint, resume: weights equal an undisturbed run."""
    import torch

    out = work.root / "cases" / name
    common = train_args(work.data, "--workers", "0", "--epochs", "3")
    outcome, reference = umvs(*common, "--out", str(out / "a"), "--resume", "run", timeout_s=300)
    if outcome != "silent":
        return outcome, reference
    env = {name: value for name, value in os.environ.items() if not name.startswith("RAY_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "jobs.cli", *common, "--out", str(out / "b"), "--resume", "run"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 200
    while time.monotonic() < deadline and proc.poll() is None and not list((out / "b").rglob("checkpoint.pt")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    outcome, done = umvs(*common, "--out", str(out / "b"), "--resume", "run", timeout_s=300)
    if outcome != "silent":
        return outcome, done

    def final(folder: Path) -> dict:
        newest = max(folder.rglob("checkpoint.pt"), key=lambda p: p.stat().st_mtime)
        return torch.load(newest, weights_only=True)["model"]

    a, b = final(out / "a"), final(out / "b")
    same = a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    return ("recovered" if same else "silent"), done


def _truncated_newest_checkpoint(work: Work, name: str):
    out = work.root / "cases" / name
    common = train_args(work.data, "--workers", "0", "--out", str(out))
    outcome, done = umvs(*common, "--epochs", "2", "--resume", "run", timeout_s=300)
    if outcome != "silent":
        return outcome, done
    newest = max(out.rglob("checkpoint.pt"), key=lambda p: p.stat().st_mtime)
    newest.write_bytes(newest.read_bytes()[:100])
    outcome, done = umvs(*common, "--epochs", "3", "--resume", "run", timeout_s=300)
    return ("recovered" if outcome == "silent" else outcome), done


def _sigterm_training(work: Work, name: str):
    out = work.root / "cases" / name
    env = {name: value for name, value in os.environ.items() if not name.startswith("RAY_")}
    args = train_args(str(work.data), "--out", str(out), "--workers", "0", "--epochs", "500")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jobs.cli", *args], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not list(out.rglob("checkpoint.pt")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    try:
        _, stderr = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return "hang", None
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{out / 'mlflow.db'}")
    statuses = {run.info.status for run in client.search_runs([e.experiment_id for e in client.search_experiments()])}
    ok = proc.returncode == 130 and "Traceback" not in stderr and statuses <= {"KILLED", "FAILED"}
    return ("clear error" if ok else "silent"), None


CASES: dict[str, Callable[[Work, str], tuple]] = {
    # cam files
    "cam: non-UTF-8 bytes": _cam_bytes,
    "cam: NaN depth_min": _cam_case(lambda t: _replace_depth(t, 0, "nan")),
    "cam: depth_min > depth_max": _cam_case(lambda t: _replace_depth(t, 0, "1e9")),
    "cam: inf in the extrinsic": _cam_case(lambda t: t.replace(t.split()[1], "inf", 1)),
    "cam: a row of the extrinsic missing": _cam_case(lambda t: "\n".join(t.splitlines()[:2] + t.splitlines()[3:])),
    "cam: words for numbers": _cam_case(lambda t: t.replace(t.split()[2], "abc", 1)),
    "cam: empty file": _cam_case(lambda t: ""),
    # pair.txt
    "pair: a view is its own source": _pair_case(_self_source),
    "pair: source view out of range": _pair_case(lambda ls: [ls[0], ls[1], ls[2].replace(ls[2].split()[1], "99", 1), *ls[3:]]),
    "pair: count larger than the entries": _pair_case(lambda ls: ["9", *ls[1:]]),
    "pair: empty file": _pair_case(lambda ls: []),
    "pair: words for numbers": _pair_case(lambda ls: [ls[0], "x", *ls[2:]]),
    # images
    "image: zero bytes": _image_case(lambda b: b""),
    "image: random bytes": _image_case(lambda b: os.urandom(len(b))),
    "image: truncated": _image_case(lambda b: b[: len(b) // 3]),
    "image: another size than the reference": _image_resized,
    "image: missing": _image_missing,
    "train: mixed image sizes (--workers 1)": _train_mixed_sizes,
    # checkpoints
    "checkpoint: malicious pickle": _checkpoint_case(_pickle_bomb),
    "checkpoint: truncated": _checkpoint_case(lambda p: p.write_bytes(p.read_bytes()[:200])),
    "checkpoint: random bytes": _checkpoint_case(lambda p: p.write_bytes(os.urandom(4096))),
    "checkpoint: without its config": _checkpoint_case(_no_config),
    "train: wrong-architecture --init": _wrong_init,
    # importers
    "colmap: WIDTH 0": _colmap_case("1 PINHOLE 0 64 80 80 48 32\n", _GOOD_IMAGE),
    "colmap: unknown camera model": _colmap_case("1 FISHEYE_X 96 64 80 80 48 32\n", _GOOD_IMAGE),
    "colmap: NAME escapes the images folder": _colmap_case(_GOOD_CAMERA, _GOOD_IMAGE.replace("a.jpg", "../secret.jpg"), True),
    "colmap: absolute NAME": _colmap_case(_GOOD_CAMERA, _GOOD_IMAGE.replace("a.jpg", "/etc/hostname")),
    "colmap: words for numbers": _colmap_case("1 PINHOLE w h 80 80 48 32\n", _GOOD_IMAGE),
    "neus: not a zip": _neus_case(lambda p: p.write_bytes(b"not an npz file at all")),
    "neus: pickled object array": _neus_case(_npz_with_object),
    "neus: missing scale_mat": _neus_case(_npz_missing_key),
    # fusion and evaluation inputs
    "fuse: --scan with ../": _fuse_case(lambda p: None, scan="../scan1"),
    "fuse: truncated PFM": _fuse_case(lambda p: _edit(p / "depth_est" / "00000001.pfm", lambda b: b[: len(b) // 2])),
    "fuse: PFM with a bad header": _fuse_case(lambda p: _edit(p / "depth_est" / "00000001.pfm", lambda b: b"PX" + b[2:])),
    "fuse: PFM of another size": _fuse_case(lambda p: _other_size_pfm(p / "depth_est" / "00000001.pfm")),
    "eval: garbage PLY": _ply_case(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"),
    "eval: not a PLY": _ply_case(os.urandom(300)),
    # outputs
    "synth: --out under a file": _read_only_out("synth"),
    "import: out under a file": _read_only_out("import"),
    "train: --out under a file": _read_only_out("train"),
    # configs and flags
    "config: YAML syntax error": _bad_config("stages: [unclosed\n"),
    "config: unknown key": _bad_config("name: x\nbogus_key: 1\n"),
    "config: wrong type": _bad_config("name: x\nstages:\n  supervised:\n    schedule:\n      epochs: many\n"),
    "eval: --model without =": lambda w, n: umvs("eval", "--model", "pretrain"),
    "train: --workers -1": lambda w, n: umvs(*train_args(w.data, "--workers", "-1", "--out", str(w.root / "cases" / n))),
    # addresses
    "label: dead --address": _dead_address("label"),
    "train: dead --address": _dead_address("train"),
    "submit: dead --address": _dead_address("submit"),
    "label: --address that is not Ray": lambda w, n: _dead_address("label", _silent_listener())(w, n),
    # label sets and resume
    "labels: 64 flipped bytes, then resume": _damaged_label_resume,
    "labels: a flipped byte, then post-train": _damaged_label_posttrain,
    "labels: garbage manifest, then resume": _garbage_manifest,
    "train: kill -9 after an epoch, resume": _killed_training_resumes,
    "train: truncated newest checkpoint, resume": _truncated_newest_checkpoint,
    "train: SIGTERM": _sigterm_training,
}


def _replace_depth(text: str, index: int, value: str) -> str:
    lines = text.splitlines()
    depth_line = max(i for i, line in enumerate(lines) if line.strip())
    fields = lines[depth_line].split()
    fields[index] = value
    lines[depth_line] = " ".join(fields)
    return "\n".join(lines) + "\n"


def _other_size_pfm(path: Path) -> None:
    import numpy as np

    from umvs.io.pfm import write_pfm

    write_pfm(path, np.ones((7, 5), np.float32))


# --------------------------------------------------------------------- driver


def prepare(root: Path) -> Work:
    from umvs.models import MVSNetConfig, build_model
    from umvs.train.checkpoint import save_checkpoint

    data = root / "data"
    outcome, done = umvs("synth", "--preset", "micro", "--scenes", "1", "--out", str(data), timeout_s=300)
    assert outcome == "silent", done.stderr if done else "synth hung"
    import torch

    torch.manual_seed(0)
    checkpoint = save_checkpoint(
        root / "checkpoint",
        model=build_model("mvsnet", MVSNetConfig(num_depths=16)),
        epoch=0,
        step=0,
        config={"model": {"name": "mvsnet", "mvsnet": {"num_depths": 16}}},
    )
    work = Work(root, data, Path(checkpoint).parent if Path(checkpoint).is_file() else Path(checkpoint))
    outcome, done = _label(work, data, root / "labels", timeout_s=600)
    work.labels = root / "labels" if outcome == "silent" else None
    if work.labels is None:
        print(f"could not build the label set ({outcome}): {done.stderr[-2000:] if done else ''}", file=sys.stderr)
    return work


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="run the cases whose name contains this text")
    parser.add_argument("--work", default=None, help="folder for the cases (default: a temp folder, removed)")
    args = parser.parse_args(argv)
    root = Path(args.work or tempfile.mkdtemp(prefix="umvs-hostile-"))
    started = time.monotonic()
    work = prepare(root)
    rows = []
    for name, run in CASES.items():
        if args.only and args.only not in name:
            continue
        case_started = time.monotonic()
        try:
            outcome, done = run(work, name.replace(":", "").replace(" ", "_").replace("/", "_"))
        except Exception as exc:  # the bench's own set-up failed: report, go on
            outcome, done = "traceback", None
            print(f"{name}: set-up failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        rows.append((name, outcome, time.monotonic() - case_started, _message(done)))
        print(f"{outcome:12s} {time.monotonic() - case_started:6.1f} s  {name}", file=sys.stderr, flush=True)
    counts = collections.Counter(outcome for _, outcome, _, _ in rows)
    print(f"{'outcome':14s}count")
    for outcome in OUTCOMES:
        print(f"{outcome:14s}{counts.get(outcome, 0)}")
    print(f"{'tried':14s}{len(rows)}")
    for name, outcome, seconds, message in rows:
        if outcome not in ("clear error", "recovered"):
            print(f"  {outcome}: {name} ({seconds:.1f} s) {message}")
    print(
        json.dumps(
            {
                "bench": "hostile",
                "tried": len(rows),
                **{k: counts.get(k, 0) for k in OUTCOMES},
                "wall_s": round(time.monotonic() - started, 1),
                "cases": {n: o for n, o, _, _ in rows},
            }
        )
    )
    if not args.work:
        shutil.rmtree(root, ignore_errors=True)
    return 0


def _message(done: subprocess.CompletedProcess | None) -> str:
    if done is None:
        return ""
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    return lines[-1][:200] if lines else ""


if __name__ == "__main__":
    sys.exit(main())
