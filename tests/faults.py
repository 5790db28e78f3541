"""Fault injection for tests: kill a process at a commit point, flip a byte, fill a disk.

Commit points are the project's atomic renames (``os.replace``/``os.rename``): a job run
through :func:`run_killed_at` is SIGKILLed at the n-th one, just before or just after
it takes effect, which is where a crash can leave a half-committed state.

The killed jobs run as processes of their own, forked by :func:`run_python` from a
server that has imported torch and the training code once, not imported again by a
fresh ``python -c`` for every run.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import pytest

#: Prepended to the code a subprocess runs: wraps ``os.<call>`` so that its n-th call
#: kills the process with SIGKILL (``when``: before or after the call), or counts calls
#: into the file ``UMVS_FAULT_COUNT`` when n is 0.
_PRELUDE = """
import os, signal
_call, _n, _when = os.environ["UMVS_FAULT_CALL"], int(os.environ["UMVS_FAULT_N"]), os.environ["UMVS_FAULT_WHEN"]
_real = getattr(os, _call)
_seen = [0]
def _faulty(*args, **kwargs):
    _seen[0] += 1
    if _n == 0:
        with open(os.environ["UMVS_FAULT_COUNT"], "w") as f:
            f.write(str(_seen[0]))
    if _seen[0] == _n and _when == "before":
        os.kill(os.getpid(), signal.SIGKILL)
    result = _real(*args, **kwargs)
    if _seen[0] == _n and _when == "after":
        os.kill(os.getpid(), signal.SIGKILL)
    return result
setattr(os, _call, _faulty)
"""


#: What the fork server imports once, before it forks a process per :func:`run_python`.
PRELOAD = ["torch", "umvs.train.trainer", "jobs.stage"]


def run_python(
    code: str, *, cwd: str | os.PathLike | None = None, env: dict[str, str] | None = None, timeout_s: float = 120
) -> subprocess.CompletedProcess:
    """``python -c code`` as a process forked from a server holding :data:`PRELOAD`:
    its own pid, environment (``env``, default this one's) and working folder, its
    output captured; ``returncode`` as :mod:`subprocess` gives it (-9: SIGKILLed).
    Raises :class:`subprocess.TimeoutExpired` (the process killed) after ``timeout_s``."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    with tempfile.TemporaryDirectory(prefix="umvs-run-") as folder:
        out, err = Path(folder) / "stdout", Path(folder) / "stderr"
        environment = dict(os.environ if env is None else env)
        process = context.Process(target=_run_code, args=(code, str(cwd or os.getcwd()), environment, out, err))
        process.start()
        process.join(timeout_s)
        if process.exitcode is None:
            process.kill()
            process.join()
            raise subprocess.TimeoutExpired(["python", "-c", code], timeout_s)
        return subprocess.CompletedProcess(["python", "-c", code], process.exitcode, out.read_text(), err.read_text())


def _run_code(code: str, cwd: str, env: dict[str, str], out: Path, err: Path) -> None:
    """The forked process: ``code`` run as ``python -c`` runs it, its output in files."""
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        file = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(file, fd)
        os.close(file)
    sys.stdout, sys.stderr = open(1, "w", closefd=False), open(2, "w", buffering=1, closefd=False)
    sys.argv = ["-c"]
    exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})


def run_killed_at(
    code: str,
    *,
    call: str = "os.replace",
    n: int,
    when: str = "after",
    cwd: str | os.PathLike | None = None,
    env: dict[str, str] | None = None,
    timeout_s: float = 120,
) -> subprocess.CompletedProcess:
    """Run ``code`` (:func:`run_python`); its n-th ``call`` (1-based) SIGKILLs it ``when`` ("before"
    or "after" the call takes effect). ``returncode`` is -9 where the kill happened."""
    if when not in ("before", "after"):
        raise ValueError(f"when must be 'before' or 'after', got {when!r}")
    name = call.removeprefix("os.")
    fault_env = dict(os.environ if env is None else env, UMVS_FAULT_CALL=name, UMVS_FAULT_N=str(n), UMVS_FAULT_WHEN=when)
    return run_python(_PRELUDE + code, cwd=cwd, env=fault_env, timeout_s=timeout_s)


def count_calls(code: str, *, call: str = "os.replace", cwd: str | os.PathLike | None = None, env: dict[str, str] | None = None) -> int:
    """How many times ``python -c code`` calls ``call`` when nothing is killed (so a
    test can kill it at every one). Raises AssertionError if the code fails."""
    with tempfile.TemporaryDirectory() as folder:
        counter = Path(folder) / "count"
        run_env = dict(os.environ if env is None else env, UMVS_FAULT_COUNT=str(counter))
        done = run_killed_at(code, call=call, n=0, cwd=cwd, env=run_env)
        assert done.returncode == 0, done.stderr[-4000:]
        return int(counter.read_text()) if counter.exists() else 0


def flip_byte(path: str | os.PathLike, offset: int | None = None, *, seed: int = 0) -> int:
    """XOR one byte of ``path`` with 0xFF (default: a seeded offset in the file's middle
    half) and return its offset."""
    data = bytearray(Path(path).read_bytes())
    if not data:
        raise ValueError(f"{path}: cannot flip a byte of an empty file")
    if offset is None:
        quarter = len(data) // 4
        offset = quarter + (seed * 2654435761) % max(1, len(data) - 2 * quarter)
    data[offset] ^= 0xFF
    Path(path).write_bytes(bytes(data))
    return offset


@contextlib.contextmanager
def full_filesystem(size_bytes: int = 256 * 1024) -> Iterator[Path]:
    """A folder on a tmpfs of ``size_bytes``; writes past its size fail with ENOSPC.
    Mounting needs root (or CAP_SYS_ADMIN), as the suite has in CI and in the
    project's container: without it the test fails, saying so."""
    folder = Path(tempfile.mkdtemp(prefix="umvs-full-"))
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(folder)], capture_output=True, text=True)
    if mounted.returncode != 0:
        folder.rmdir()
        pytest.fail(f"cannot mount a {size_bytes}-byte tmpfs (run the suite as root): {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)
        with contextlib.suppress(OSError):
            folder.rmdir()


def fill(folder: Path, leave_bytes: int = 0) -> None:
    """Fill ``folder``'s filesystem until at most ``leave_bytes`` are free."""
    stat = os.statvfs(folder)
    free = stat.f_bavail * stat.f_frsize
    with contextlib.suppress(OSError), open(folder / ".filler", "wb") as f:
        f.write(b"\0" * max(0, free - leave_bytes))
