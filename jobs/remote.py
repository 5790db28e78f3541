"""Run a step's per-scene work as Ray tasks with the step's resources, or in this
process.

A pipeline with Ray Train workers (``workers > 0``) runs every costly step on the
cluster: each call of ``fn`` becomes a Ray task asking for the step's CPUs and GPUs,
spread over the nodes; the driver only schedules and collects. With ``workers: 0`` the
same ``fn`` runs here, one call after the other. ``fn`` must be a module-level function
of plain arguments (it is pickled by reference) that writes its outputs itself to
storage every node sees and returns a small, picklable summary.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any, Callable, Sequence

from jobs.config import Resources

log = logging.getLogger(__name__)


def run_calls(
    fn: Callable[..., Any],
    calls: Sequence[dict[str, Any]],
    resources: Resources,
    *,
    what: str,
    field: str,
    address: str | None = None,
) -> list[Any]:
    """``[fn(**call) for call in calls]``, as Ray tasks, or here where
    ``resources.workers`` is 0; results in the order of ``calls``. Each finished call
    prints a progress line (``[what] 3/8 done, 12 s``).

    Raises:
        the project's error a task raised (not Ray's wrapper);
        ConfigError: naming ``field`` when no node can ever run one task.
    """
    started = time.perf_counter()
    if not resources.workers:
        results = []
        for index, call in enumerate(calls):
            results.append(fn(**call))
            _progress(what, index + 1, len(calls), started)
        return results
    import ray

    from umvs.train import ray_instance

    ray_instance.connect(address, include_dashboard=False)
    ray_instance.check_fits(field, resources.cpus, resources.gpus, what)
    remote = ray.remote(fn).options(
        num_cpus=resources.cpus,
        num_gpus=resources.gpus,
        scheduling_strategy="SPREAD",
        max_retries=3,  # a lost worker or node: the call runs again elsewhere
        name=f"umvs.{what}",
    )
    refs = [remote.remote(**call) for call in calls]
    order = {ref: index for index, ref in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                results[order[ref]] = ray.get(ref)
            _progress(what, len(refs) - len(pending), len(refs), started)
    except Exception as exc:
        for ref in pending:
            ray.cancel(ref)
        cause = ray_instance.project_error(exc)
        if cause is not None and cause is not exc:
            raise cause from None
        raise
    return results


def _progress(what: str, done: int, total: int, started: float) -> None:
    print(f"[{what}] {done}/{total} done, {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
