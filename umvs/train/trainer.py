"""The driver side of a training stage: check the config, open the MLflow run, and run
the loop on Ray Train (``TorchTrainer`` over N workers) or in this process.

Bad input (config keys and types, dataset paths, checkpoints) is found here, before a
worker starts. Resume is by run name: the same ``runtime.name`` and ``runtime.storage``
continue from the last checkpoint in the same MLflow run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping

from umvs.config import from_dict, to_dict
from umvs.devices import expected_device_type
from umvs.errors import MissingFileError, UMVSError
from umvs.io import storage
from umvs.train import ray_instance
from umvs.train.config import TrainConfig
from umvs.train.loading import checkpoint_lineage, is_mlflow_spec, is_shipped_spec, resolve_checkpoint
from umvs.train.loop import run_training
from umvs.train.runtime import LocalRuntime
from umvs.train.tracking import (
    TAG_FLOW_CACHE,
    TAG_FLOW_CACHE_MODEL_HASH,
    TAG_FLOW_CHECKPOINT,
    TAG_LABEL_SET,
    TAG_LABEL_SET_CHECKSUM,
    TAG_LABEL_SET_ID,
    MLflowTracker,
    NullTracker,
    SystemMetrics,
    closing_run,
    open_run,
    start_system_metrics,
    stop_system_metrics,
)

log = logging.getLogger(__name__)


@dataclasses.dataclass
class TrainResult:
    """What a finished stage leaves: its last metrics, the folder of its last
    checkpoint, and its MLflow run id (``None`` without tracking)."""

    metrics: dict
    checkpoint: Path | str | None  # a URI where runtime.storage is one
    run_id: str | None
    config: TrainConfig


def train(config: TrainConfig | Mapping[str, Any], *, address: str | None = None) -> TrainResult:
    """Run one stage to completion (or resume it) and return its result.

    ``config`` may be a dict (checked strictly). ``address``: a Ray cluster; ``None``
    starts (or joins) a local Ray; ignored when ``runtime.workers`` is 0 (no Ray).
    """
    config = config if isinstance(config, TrainConfig) else from_dict(TrainConfig, config)
    config = absolute_paths(config)
    check_inputs(config)
    if config.runtime.workers > 0 and address:
        ray_instance.probe(address)  # a dead address fails before a run is opened
    run_id = None
    if config.runtime.mlflow_uri:
        run_id = open_run(
            config.runtime.mlflow_uri,
            config.runtime.experiment,
            config.runtime.name,
            config.stage,
            to_dict(config),
            tags={**lineage_tags(config), **config.runtime.tags, "umvs.model": config.model.name},
            parent_run_id=config.runtime.parent_run_id,
            system_metrics=config.runtime.workers == 0,  # Ray Train workers record their machines' (_worker_entry)
        )
    with closing_run(config.runtime.mlflow_uri, run_id):
        if config.runtime.workers == 0:
            return _train_local(config, run_id)
        return _train_ray(config, run_id, address)


def lineage_tags(config: TrainConfig) -> dict[str, str]:
    """What the stage starts from, as run tags (:mod:`umvs.train.tracking`'s ``TAG_*``):
    the initial checkpoint (spec, run, weights hash), RGB2Flow's checkpoint, the flow
    cache and its model's hash, the label set's folder, id and checksum."""
    uri = config.runtime.mlflow_uri
    tags: dict[str, str] = {}
    if config.init_checkpoint:
        tags.update(checkpoint_lineage(config.init_checkpoint, uri))
    if config.flow_checkpoint:
        tags.update(checkpoint_lineage(config.flow_checkpoint, uri, tag=TAG_FLOW_CHECKPOINT))
    if config.data.flow_cache:
        from umvs.io.flowcache import FlowCache

        tags[TAG_FLOW_CACHE] = config.data.flow_cache
        model_hash = FlowCache(config.data.flow_cache).manifest().get("model_hash")
        if model_hash:
            tags[TAG_FLOW_CACHE_MODEL_HASH] = str(model_hash)
    if config.data.label_set:
        from umvs.io.labelset import read_manifest

        manifest = read_manifest(config.data.label_set)
        tags[TAG_LABEL_SET] = config.data.label_set
        tags[TAG_LABEL_SET_ID] = str(manifest["label_set_id"])
        if manifest.get("content_checksum"):
            tags[TAG_LABEL_SET_CHECKSUM] = str(manifest["content_checksum"])
    return tags


def absolute_paths(config: TrainConfig) -> TrainConfig:
    """Ray workers ``chdir`` into a session folder: make every path absolute."""

    def absolute(path: str | None) -> str | None:
        if not path or "://" in path or is_mlflow_spec(path) or is_shipped_spec(path):
            return path
        return str(Path(path).expanduser().resolve())

    data = config.data
    data = dataclasses.replace(
        data,
        train=dataclasses.replace(data.train, root=absolute(data.train.root) or ""),
        val=None if data.val is None else dataclasses.replace(data.val, root=absolute(data.val.root) or ""),
        flow_cache=absolute(data.flow_cache),
        label_set=absolute(data.label_set),
    )
    uri = config.runtime.mlflow_uri
    if uri and uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    runtime = dataclasses.replace(
        config.runtime,
        storage=absolute(config.runtime.storage) or config.runtime.storage,
        mlflow_uri=uri,
        resume_from=absolute(config.runtime.resume_from),
    )
    return dataclasses.replace(
        config,
        data=data,
        runtime=runtime,
        init_checkpoint=absolute(config.init_checkpoint),
        flow_checkpoint=absolute(config.flow_checkpoint),
    )


def check_inputs(config: TrainConfig) -> None:
    """Every path the stage reads exists (reported here, not as a worker traceback)."""
    required = [("data.train.root", config.data.train.root)]
    if config.data.val is not None:
        required.append(("data.val.root", config.data.val.root))
    for field in ("flow_cache", "label_set"):
        value = getattr(config.data, field)
        if value:
            required.append((f"data.{field}", value))
    for field in ("init_checkpoint", "flow_checkpoint"):
        value = getattr(config, field)
        if value:
            required.append((field, value))
    for field, path in required:
        if is_mlflow_spec(path):
            continue
        if is_shipped_spec(path):
            resolve_checkpoint(path)  # names the shipped weights where there is none of that name
            continue
        if not (storage.exists(path) if storage.is_uri(path) else os.path.exists(path)):
            raise MissingFileError(path, f"the path given as {field}")
    # Building the datasets in the driver checks their layout and files too.
    from umvs.data.datasets import MVSDataset
    from umvs.train.stages import make_task

    task = make_task(config)
    for dataset in (task.train_dataset(), task.val_dataset()):
        while dataset is not None and not isinstance(dataset, MVSDataset):
            dataset = getattr(dataset, "dataset", None)  # the flow / label wrappers' base
        if dataset is not None:
            dataset.check_images()
    if config.init_checkpoint:  # its backbone is the stage's, its weights load strictly
        task.build_model()


def _train_local(config: TrainConfig, run_id: str | None) -> TrainResult:
    runtime = LocalRuntime(config.runtime.storage, config.runtime.name, config.runtime.num_to_keep)
    uri = config.runtime.mlflow_uri
    tracker = MLflowTracker(uri, run_id) if run_id and uri else NullTracker()
    for attempt in range(config.runtime.max_failures + 1):
        try:
            metrics = run_training(config, runtime, tracker)  # resumes from the newest intact checkpoint
            break
        except UMVSError:  # bad input: another attempt fails the same way
            raise
        except Exception as exc:
            if attempt == config.runtime.max_failures:
                raise
            log.warning(
                "training failed (%s: %s); retry %d of %d from the last checkpoint",
                type(exc).__name__,
                exc,
                attempt + 1,
                config.runtime.max_failures,
            )
    with runtime.latest_checkpoint() as folder:
        checkpoint = folder
    return TrainResult(metrics, checkpoint, run_id, config)


def _train_ray(config: TrainConfig, run_id: str | None, address: str | None) -> TrainResult:
    import ray
    import ray.train
    from ray.train.torch import TorchConfig, TorchTrainer

    ray_instance.connect(address, include_dashboard=False)
    use_gpu = config.runtime.gpus_per_worker > 0
    resources = {"CPU": config.runtime.cpus_per_worker}
    if use_gpu:
        resources["GPU"] = config.runtime.gpus_per_worker
    ray_instance.check_fits(
        "runtime.gpus_per_worker / cpus_per_worker", resources["CPU"], resources.get("GPU", 0.0), f"stage {config.stage}"
    )
    # a URI (s3://...): Ray Train writes and reads the checkpoints through its pyarrow filesystem
    filesystem, storage_path = storage.filesystem(config.runtime.storage) if storage.is_uri(config.runtime.storage) else (None, None)
    trainer = TorchTrainer(
        _worker_entry,
        train_loop_config={"config": to_dict(config), "run_id": run_id},
        # NCCL on CUDA, gloo on CPU (logical GPUs included: umvs.devices)
        torch_config=TorchConfig(backend="nccl" if expected_device_type(config.runtime.gpus_per_worker) == "cuda" else "gloo"),
        scaling_config=ray.train.ScalingConfig(num_workers=config.runtime.workers, use_gpu=use_gpu, resources_per_worker=resources),
        run_config=ray.train.RunConfig(
            name=config.runtime.name,
            storage_path=storage_path or config.runtime.storage,
            storage_filesystem=filesystem,
            worker_runtime_env=_storage_runtime_env(config),  # type: ignore[call-arg]  # Ray Train V2's RunConfig
            checkpoint_config=ray.train.CheckpointConfig(num_to_keep=config.runtime.num_to_keep),
            failure_config=ray.train.FailureConfig(max_failures=config.runtime.max_failures),
        ),
    )
    try:
        result = trainer.fit()
    except Exception as exc:  # a worker's bad input reaches the user as the project's error
        cause = ray_instance.project_error(exc)
        if cause is None or cause is exc:
            raise
        raise cause from None
    checkpoint: Path | str | None = None
    if result.checkpoint is not None and storage_path is not None:  # the URI of Ray's path inside the filesystem
        checkpoint = config.runtime.storage.rstrip("/") + result.checkpoint.path[len(storage_path.rstrip("/")) :]
    elif result.checkpoint is not None:
        checkpoint = Path(result.checkpoint.path)
    metrics = dict(result.metrics or {})
    if isinstance(metrics.get("placement"), str):  # rank 0's report: where every worker ran
        metrics["placement"] = json.loads(metrics["placement"])
    return TrainResult(metrics, checkpoint, run_id, config)


def _storage_runtime_env(config: TrainConfig) -> dict:
    """The workers' runtime env where the stage reads or writes a URI: the driver's S3
    settings (:func:`umvs.io.storage.forwarded_env`)."""
    paths = (config.runtime.storage, config.data.label_set, config.init_checkpoint, config.flow_checkpoint, config.runtime.resume_from)
    env = storage.forwarded_env(*paths)
    return {"env_vars": env} if env else {}


def _worker_entry(loop_config: dict) -> None:
    """``train_loop_per_worker``: rebuild the config and run the shared loop."""
    from umvs.train.runtime import RayRuntime

    config = from_dict(TrainConfig, loop_config["config"])
    runtime = RayRuntime(config.runtime.gpus_per_worker)
    run_id = loop_config.get("run_id")
    uri = config.runtime.mlflow_uri
    tracker = MLflowTracker(uri, run_id) if (run_id and uri and runtime.rank == 0) else NullTracker()
    monitor = _node_system_metrics(uri, run_id)
    try:
        run_training(config, runtime, tracker)
    finally:
        if monitor is not None:
            stop_system_metrics(monitor.run_id)


def _node_system_metrics(uri: str | None, run_id: str | None) -> SystemMetrics | None:
    """The system metrics of this worker's machine, recorded by its local rank 0 only
    (Ray Train groups local ranks by node IP: Ray nodes on one machine share a monitor,
    which measures the whole machine anyway): ``system/…`` where the workers share one
    machine, ``system/node<rank>/…`` per machine where they span several."""
    import ray.train

    context = ray.train.get_context()
    if not (uri and run_id) or context.get_local_rank() != 0:
        return None
    several = context.get_local_world_size() < context.get_world_size()
    return start_system_metrics(uri, run_id, node_id=f"node{context.get_node_rank()}" if several else None)
