"""What the side-by-side benchmarks share: one measured run of a script or module in a
fresh process.

The child's peak resident set is read from its own ``/proc/self/status`` (``VmHWM``)
when it exits: a forked child's ``ru_maxrss`` starts from its parent's resident set,
so a parent holding the case's data would inflate every child's figure.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Runs ``sys.argv[2]`` (a script path, or a module name when ``sys.argv[1]`` is
#: ``module``) as ``__main__`` with the arguments after it, then writes its VmHWM (kB)
#: to the file named by ``UMVS_BENCH_PEAK_FILE``.
_LAUNCHER = """
import atexit, os, runpy, sys

def _peak():
    with open("/proc/self/status") as status:
        kb = next(line for line in status if line.startswith("VmHWM")).split()[1]
    with open(os.environ["UMVS_BENCH_PEAK_FILE"], "w") as out:
        out.write(kb)

atexit.register(_peak)
kind, target = sys.argv[1], sys.argv[2]
sys.argv = sys.argv[2:]
if kind == "module":
    runpy.run_module(target, run_name="__main__", alter_sys=True)
else:
    sys.path.insert(0, os.path.dirname(os.path.abspath(target)))
    runpy.run_path(target, run_name="__main__")
"""


def measured_run(target: str, args: list[str], cwd: Path, *, module: bool = False) -> dict:
    """Run ``target`` (a script, or a module with ``module=True``) with ``args`` in a
    fresh interpreter; ``wall_s``, ``cpu_s`` (user + system, all threads), ``peak_rss_mb``
    and ``stdout``. Exits with the child's stderr if it fails."""
    with tempfile.TemporaryDirectory() as folder:
        peak_file = Path(folder) / "peak"
        command = [sys.executable, "-c", _LAUNCHER, "module" if module else "script", target, *args]
        env = {**os.environ, "UMVS_BENCH_PEAK_FILE": str(peak_file)}
        with open(Path(folder) / "out", "w+") as out, open(Path(folder) / "err", "w+") as err:
            started = time.perf_counter()
            process = subprocess.Popen(command, cwd=cwd, stdout=out, stderr=err, env=env)
            _, status, usage = os.wait4(process.pid, 0)
            wall = time.perf_counter() - started
            out.seek(0), err.seek(0)
            if os.waitstatus_to_exitcode(status) != 0 or not peak_file.is_file():
                raise SystemExit(f"{target} {' '.join(args)} failed:\n{err.read()[-3000:]}")
            return {
                "wall_s": round(wall, 2),
                "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
                "peak_rss_mb": round(int(peak_file.read_text()) / 1024, 1),
                "stdout": out.read(),
            }
