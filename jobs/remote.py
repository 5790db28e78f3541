"""Run a step's per-scene work as Ray tasks with the step's resources, or in this
process.

A pipeline with Ray Train workers (``workers > 0``) runs every costly step on the
cluster: each call of ``fn`` becomes a Ray task asking for the step's CPUs and GPUs,
spread over the nodes; the driver only schedules and collects. With ``workers: 0`` the
same ``fn`` runs here, one call after the other. ``fn`` must be a module-level function
of plain arguments (it is pickled by reference) that writes its outputs itself to
storage every node sees and returns a small, picklable summary. A task's log lines
reach the driver tagged with the step and the call (``[fuse 2/8]``).
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Sequence

from jobs.config import Resources
from umvs.io import storage
from umvs.progress import Progress, configure_worker

log = logging.getLogger(__name__)


def run_calls(
    fn: Callable[..., Any],
    calls: Sequence[dict[str, Any]],
    resources: Resources,
    *,
    what: str,
    field: str,
    address: str | None = None,
    targets: Sequence[Any] = (),
) -> list[Any]:
    """``[fn(**call) for call in calls]``, as Ray tasks, or here where
    ``resources.workers`` is 0; results in the order of ``calls``. The finished calls
    are counted in a progress display named ``what``. ``targets``: the outputs and
    inputs the calls write or read; where one is a URI, the tasks get this process's
    S3 settings in their runtime env (:func:`umvs.io.storage.forwarded_env`: the
    nodes may lack them).

    Raises:
        the project's error a task raised (not Ray's wrapper);
        ConfigError: naming ``field`` when no node can ever run one task.
    """
    if not resources.workers:
        results = []
        with Progress(len(calls), what, "scene") as bar:
            for call in calls:
                results.append(fn(**call))
                bar.update(1)
        return results
    import ray

    from umvs.train import ray_instance

    ray_instance.connect(address, include_dashboard=False)
    ray_instance.check_fits(field, resources.cpus, resources.gpus, what)
    env = storage.forwarded_env(*targets)
    remote = ray.remote(_tagged_call).options(
        runtime_env={"env_vars": env} if env else None,
        num_cpus=resources.cpus,
        num_gpus=resources.gpus,
        scheduling_strategy="SPREAD",
        max_retries=3,  # a lost worker or node: the call runs again elsewhere
        name=f"umvs.{what}",
    )
    refs = [remote.remote(fn, call, f"{what} {index + 1}/{len(calls)}") for index, call in enumerate(calls)]
    order = {ref: index for index, ref in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    pending = list(refs)
    try:
        with Progress(len(refs), what, "scene") as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    results[order[ref]] = ray.get(ref)
                bar.update(len(done))
    except Exception as exc:
        for ref in pending:
            ray.cancel(ref)
        cause = ray_instance.project_error(exc)
        if cause is not None and cause is not exc:
            raise cause from None
        raise
    return results


def _tagged_call(fn: Callable[..., Any], call: dict[str, Any], tag: str) -> Any:
    """A Ray task: ``fn(**call)``, its log lines tagged ``tag``."""
    configure_worker(tag)
    return fn(**call)
