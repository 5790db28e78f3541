"""The pseudo-labelling job (stage 2): Ray Data runs MC-Dropout over every
``(scene, reference view)`` of a dataset; the actors stage each view's labels in the
label set, a worker writes each finished scene's Parquet file
(:mod:`labeling.staging`), and the driver commits only the manifest, scene by scene
(:mod:`umvs.io.labelset`). No label map passes through the driver.

:func:`run_label_job` checks everything before any worker starts or any file is
written (checkpoint loads strictly, dataset opens, the output folder is empty, new, or
a label set of the same identity), skips committed scenes whose files still have the
SHA-256 the manifest records, removes what a killed run left and any damaged scene
file (named in a warning and in the result, and labelled again), runs
``map_batches(MCLabeler, ActorPoolStrategy)`` over the pending items sorted by scene,
and commits each scene as soon as all its views are in. MLflow, with a tracking URI,
gets one run per label set, found again by name on resume. The content checksum it
reports is computed from the files at the end.

Labels depend only on the checkpoint, the data and the label config, so a resumed job
writes the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from labeling.compute import LabelConfig, MCLabeler, split_rows, view_seed
from labeling.config import LabelJobConfig, LabelTracking
from labeling.model import LabelModel, load_label_model, resolve_checkpoint
from labeling.report import HISTOGRAM_EDGES, histogram_figure, map_images, total_histogram
from labeling.staging import clear_staging, finalize_scene
from umvs.config import from_dict, to_dict
from umvs.data.datasets import DTU_STANDARD_LIGHT, DatasetConfig, MVSDataset, dataset_summary
from umvs.devices import expected_device_type
from umvs.errors import ConfigError, DatasetFormatError
from umvs.io import labelset, storage
from umvs.io.layouts import DTUTrainLayout, detect_layout
from umvs.models.outputs import stage_scales
from umvs.progress import Progress, configure_worker, drop_log_lines
from umvs.train import ray_instance

__all__ = ["CRASH_EXIT_CODE", "LabelJobResult", "label_dataset_config", "label_identity", "run_label_job"]

log = logging.getLogger(__name__)

#: MLflow stage name of labelling runs (``umvs.stage`` tag).
STAGE = "label"
#: Reference + source views when neither the caller nor the checkpoint says (MVSNet's test setting).
DEFAULT_NUM_VIEWS = 5
#: Dataset fields a label job takes from the checkpoint's training data config.
INHERITED_DATA_FIELDS = (
    "num_views",
    "num_depths",
    "interval_scale",
    "resize_to",
    "max_size",
    "divisible_by",
    "repeat_sources",
)
#: Dataset fields that do not change any label's content (left out of the identity, so
#: a label set can grow by scenes and follow its data to another folder).
NON_CONTENT_DATA_FIELDS = ("root", "scans", "scan_list", "seed", "load_gt")
#: Seconds for every actor of the pool to start (load model and data) before labelling.
ACTOR_START_TIMEOUT_S = 600
#: Calls queued at one actor. Ray Data prefers the actor beside a call's input block,
#: and every block is made on the driver's node: with more than one call in flight the
#: actor on that node would take the calls of the others. (A call is one block of
#: ``batch_size`` views, seconds of work: the wait for the next one is small.)
MAX_CALLS_IN_FLIGHT = 1
#: Exit status of the injected crash (``crash_after_scenes``).
CRASH_EXIT_CODE = 17


class MCLabelerActor(MCLabeler):
    """:class:`~labeling.compute.MCLabeler` as a labelling actor: its log lines reach the
    driver tagged ``[label worker HOST:PID]`` (the worker the manifest names)."""

    def __init__(self, *args: Any, **kwargs: Any):
        configure_worker(STAGE, f"worker {os.uname().nodename}:{os.getpid()}")
        super().__init__(*args, **kwargs)


@dataclasses.dataclass
class LabelJobResult:
    """What a label job did.

    Attributes:
        root: the label set's folder (a Path) or URI.
        label_set_id: its id (a hash of its identity).
        run_id: the MLflow run (``None`` without tracking).
        labelled: scenes labelled by this run, in commit order.
        skipped: scenes already committed before it.
        views: views labelled by this run.
        wall_s: seconds from submitting the Ray pipeline to the last commit.
        first_row_s: seconds until the first rows came back.
        startup_s: seconds until the first actor had loaded the model and data.
        views_per_s: ``views / wall_s`` (start-up included).
        steady_views_per_s: ``views / (wall_s - startup_s)``: throughput once a
            worker is up (Ray's scheduling, transfers and the commits included).
        workers: distinct actor processes that produced rows.
        manifest: the final manifest.
        damaged: scenes the manifest listed whose files had changed since their
            commit (→ what was wrong); removed and labelled again by this run.
        content_checksum: the set's checksum computed from its files after the run
            (:meth:`umvs.io.labelset.LabelSet.checksum`), not copied from the manifest.
        placement: where each actor of this run ran, read inside it
            (:func:`umvs.train.ray_instance.placement`: node, resources, device).
    """

    root: Path | str
    label_set_id: str
    run_id: str | None
    labelled: list[str]
    skipped: list[str]
    views: int
    wall_s: float
    first_row_s: float
    startup_s: float
    views_per_s: float
    steady_views_per_s: float
    workers: int
    manifest: dict
    damaged: dict[str, str] = dataclasses.field(default_factory=dict)
    content_checksum: str | None = None
    placement: list[dict] = dataclasses.field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Plain figures for a CLI to print (no manifest)."""
        return {
            "label_set": str(self.root),
            "label_set_id": self.label_set_id,
            "run_id": self.run_id,
            "scenes_labelled": len(self.labelled),
            "scenes_skipped": len(self.skipped),
            "scenes_damaged": dict(self.damaged),
            "views": self.views,
            "rows": self.manifest.get("num_rows"),
            "complete": self.manifest.get("complete"),
            "content_checksum": self.content_checksum,
            "wall_s": round(self.wall_s, 3),
            "startup_s": round(self.startup_s, 3),
            "views_per_s": round(self.views_per_s, 4),
            "steady_views_per_s": round(self.steady_views_per_s, 4),
            "workers": self.workers,
        }


def run_label_job(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike | DatasetConfig,
    out: str | os.PathLike,
    config: LabelJobConfig = LabelJobConfig(),
    *,
    tracking: LabelTracking = LabelTracking(),
    model: str | None = None,
    dataset_overrides: Mapping[str, Any] | None = None,
    address: str | None = None,
    progress: bool = True,
    crash_after_scenes: int | None = None,
) -> LabelJobResult:
    """Label every ``(scene, reference view)`` of ``data`` with ``config.T``
    MC-Dropout passes of ``checkpoint``'s model into the label set ``out`` (resuming it).

    Args:
        checkpoint: a ``checkpoint.pt``, a folder with one, ``runs:/<run_id>`` or a
            bare MLflow run id (needs ``tracking.uri``).
        data: a dataset folder (DTU training layout or test layout, detected by
            :func:`umvs.io.layouts.detect_layout`) or a :class:`DatasetConfig`. For a
            folder, views / depth planes / sizes follow the checkpoint's training data
            config, then ``dataset_overrides``.
        out: the label set's folder (new, empty, or this label set to resume): a
            local path or a URI pyarrow knows (``s3://bucket/labels``; see
            :mod:`umvs.io.storage`), which the actors write to directly.
        config: the label config (T, seed, ξ, cascade: the label set's identity;
            ``cascade="stage1"`` only for a CasMVSNet checkpoint) and the execution
            (actors, their GPUs / CPUs / threads, items per call, logged samples).
        tracking: the MLflow store, experiment and run, and the runs it links to;
            ``tracking.uri = None`` disables tracking.
        model: the backbone the caller expects (``"mvsnet"`` / ``"casmvsnet"``);
            ``None`` takes the checkpoint's. A mismatch raises.
        dataset_overrides: :class:`DatasetConfig` fields to change (e.g. ``num_views``).
        address: Ray cluster address (``None``: the running one, else a local one).
        progress: show a progress bar over scenes.
        crash_after_scenes: fault injection for tests: after this many commits the
            process exits at once (``os._exit``), like a killed job.

    Returns:
        :class:`LabelJobResult`.

    Raises:
        MissingFileError, DatasetFormatError, ConfigError: bad checkpoint, data or
            options (before anything is written).
        LabelSetMismatchError: ``out`` holds a label set made differently.
    """
    label_config = config.label_config()
    if crash_after_scenes is not None and not (isinstance(crash_after_scenes, int) and crash_after_scenes >= 1):
        raise ConfigError("crash_after_scenes", "None or an integer >= 1", crash_after_scenes)
    if address:
        ray_instance.probe(address)  # a dead address fails in seconds, before anything is written
    resolved = resolve_checkpoint(str(checkpoint), tracking.uri)
    try:
        label_model = load_label_model(resolved.path, model)
    finally:
        resolved.cleanup()
    if label_config.cascade != "full" and label_model.name != "casmvsnet":
        raise ConfigError(
            "cascade", f"'full' for a {label_model.name} checkpoint (only CasMVSNet has later stages)", repr(label_config.cascade)
        )
    model_run_id = tracking.model_run_id or resolved.run_id
    dataset_config = label_dataset_config(data, label_model, dataset_overrides)
    dataset = MVSDataset(dataset_config)  # raises naming a missing image / cam file
    dataset.check_images()  # an empty or odd-sized view fails here, not in an actor
    identity = label_identity(label_model, dataset_config, label_config, device=expected_device_type(config.gpus_per_worker))
    root = storage.absolute(out)
    manifest = labelset.open_label_set(
        root,
        identity,
        config={
            "label": to_dict(label_config),
            "dataset": to_dict(dataset_config),
            "model": identity["model"],
            "histogram_edges_log10": list(HISTOGRAM_EDGES),
        },
        checkpoint={
            "spec": str(checkpoint),
            "hash": label_model.checkpoint_hash,
            "run_id": model_run_id,
            "aleatoric_trained": label_model.aleatoric_trained,
        },
        expected_scenes=dict(collections.Counter(item.scene for item in dataset.items)),
    )
    manifest, damaged = _clean_partial(root, manifest)
    job = _Job(
        root,
        manifest,
        dataset,
        label_model,
        label_config,
        progress=progress,
        sample_images=config.sample_images,
        crash_after_scenes=crash_after_scenes,
        damaged=damaged,
    )
    job.open_tracking(
        tracking,
        model_run_id,
        params={
            "label": to_dict(label_config),
            "dataset": dataset_summary_params(dataset),
            "model": identity["model"],
            "execution": config.execution(),
            "checkpoint": {"spec": str(checkpoint), "hash": label_model.checkpoint_hash},
        },
    )
    try:
        if job.pending_scenes and config.workers == 0:
            job.run_in_process(config)
        elif job.pending_scenes:
            started_ray = ray_instance.connect(address)
            try:
                job.run_pipeline(config)
            finally:
                if started_ray:
                    import ray

                    ray.shutdown()
        return job.finish()
    except BaseException as exc:
        job.fail("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")  # SIGINT / SIGTERM: KILLED
        raise


def label_dataset_config(
    data: str | os.PathLike | DatasetConfig, label_model: LabelModel, overrides: Mapping[str, Any] | None = None
) -> DatasetConfig:
    """The dataset config a label job reads: ``data`` as given, or a folder with the
    layout detected and the checkpoint's training data settings; then ``overrides``.
    Ground truth is never loaded; the DTU training layout uses one light (DTU's
    standard light 3 where the first scan has it, else its lowest), so each
    ``(scene, ref_view)`` is one item."""
    if isinstance(data, DatasetConfig):
        values = to_dict(data)
    else:
        root = Path(data).resolve()
        train = ((label_model.train_config.get("data") or {}).get("train") or {}) if label_model.train_config else {}
        layout = detect_layout(root)
        values = {
            "root": str(root),
            "layout": layout,
            "num_views": DEFAULT_NUM_VIEWS,
            **({"num_depths": label_model.backbone_config["num_depths"]} if "num_depths" in label_model.backbone_config else {}),
            **{key: train[key] for key in INHERITED_DATA_FIELDS if key in train},
            # the resolution contract: the model's stages, whatever the training data said
            "num_stages": len(stage_scales(label_model.name)),
            "stage_scales": list(stage_scales(label_model.name)),
            "light": DTUTrainLayout(root).standard_light() if layout == "dtu_train" else DTU_STANDARD_LIGHT,
        }
    values.update(dict(overrides or {}))
    values["load_gt"] = False
    if values.get("root"):
        values["root"] = str(Path(values["root"]).resolve())
    config = from_dict(DatasetConfig, values, prefix="dataset.")
    if not isinstance(config.light, int):
        raise ConfigError("dataset.light", "one light index for labelling (labels must not depend on a light draw)", repr(config.light))
    return config


def label_identity(
    label_model: LabelModel, dataset_config: DatasetConfig, label_config: LabelConfig, device: str = "cpu"
) -> dict[str, Any]:
    """What makes two label sets the same: schema, checkpoint weights, model config,
    T / seed / ξ (and its unit where it is not the paper's squared depth units, so that
    a set labelled before the unit existed keeps its identity), the device type (CUDA
    draws other dropout masks than the CPU from the same seeds), and the data settings
    that change labels (not the folder)."""
    dataset = {key: value for key, value in to_dict(dataset_config).items() if key not in NON_CONTENT_DATA_FIELDS}
    label = {key: value for key, value in to_dict(label_config).items() if key != "memory_budget_bytes"}
    if label["uncertainty_unit"] == "depth":
        del label["uncertainty_unit"]
    label["device"] = device
    return {
        "schema_version": labelset.SCHEMA_VERSION,
        "checkpoint_hash": label_model.checkpoint_hash,
        "model": {"name": label_model.name, "config": label_model.backbone_config},
        "label": label,
        "dataset": dataset,
    }


def dataset_summary_params(dataset: MVSDataset) -> dict[str, Any]:
    """A dataset's summary without the scan list (params stay short)."""
    summary = dataset_summary(dataset)
    summary.pop("scans", None)
    return summary


# --------------------------------------------------------------------------- the driver


class _Job:
    """The driver's state: pending scenes, rows in flight, commits, tracking."""

    def __init__(
        self,
        root: Path | str,
        manifest: dict,
        dataset: MVSDataset,
        label_model: LabelModel,
        label_config: LabelConfig,
        progress: bool,
        sample_images: int,
        crash_after_scenes: int | None,
        damaged: dict[str, str],
    ):
        self.root, self.manifest, self.dataset = root, manifest, dataset
        self.label_model, self.label_config = label_model, label_config
        self.progress, self.sample_images, self.crash_after_scenes = progress, sample_images, crash_after_scenes
        self.expected = collections.Counter(item.scene for item in dataset.items)
        scenes = list(self.expected)  # in dataset order
        self.skipped = [scene for scene in scenes if scene in manifest["scenes"]]
        self.pending_scenes = [scene for scene in scenes if scene not in manifest["scenes"]]
        self.labelled: list[str] = []
        self.damaged = dict(damaged)
        self.views = 0
        self.placements: dict[str, dict] = {}  # worker (host:pid) -> where it ran, read inside it
        self.wall_s = self.first_row_s = self.startup_s = 0.0
        self.tracker = None
        self.run_id: str | None = None
        self.tracking_uri: str | None = None

    # ----------------------------------------------------------------- tracking

    def open_tracking(self, tracking: LabelTracking, model_run_id: str | None, params: dict) -> None:
        if not tracking.uri:
            return
        from umvs.train.tracking import MLflowTracker, open_run

        tags = {
            "umvs.label_set_id": self.manifest["label_set_id"],
            "umvs.label_set": str(self.root),
            "umvs.checkpoint_hash": self.label_model.checkpoint_hash,
        }
        if model_run_id:
            tags["umvs.model_run_id"] = model_run_id
        name = tracking.run_name or f"label-{self.manifest['label_set_id']}"
        parent = tracking.parent_run_id or model_run_id
        self.run_id = open_run(tracking.uri, tracking.experiment, name, STAGE, params, tags=tags, parent_run_id=parent)
        self.tracking_uri = tracking.uri
        self.tracker = MLflowTracker(tracking.uri, self.run_id)
        self.manifest["mlflow"] = {"tracking_uri": tracking.uri, "experiment": tracking.experiment, "run_id": self.run_id, "run_name": name}
        labelset.write_manifest(self.root, self.manifest)

    def fail(self, status: str = "FAILED") -> None:
        if self.run_id:
            from umvs.train.tracking import close_run

            try:
                close_run(self.tracking_uri, self.run_id, status=status)
            except Exception:  # never hide the job's own error behind a tracking one
                log.exception("could not mark MLflow run %s failed", self.run_id)

    # ----------------------------------------------------------------- the pipeline

    def run_pipeline(self, config: LabelJobConfig) -> None:
        import ray

        workers, gpus_per_worker = config.workers, config.gpus_per_worker
        cpus = _cpus_per_worker(ray.cluster_resources(), workers, gpus_per_worker, config.cpus_per_worker, config.threads_per_worker)
        ray_instance.check_fits("label.gpus_per_worker / cpus_per_worker", cpus, gpus_per_worker, "the labelling actors")
        # each scene's file is written on a worker once its views are staged (I/O only: no CPU reserved)
        remote_env = _storage_runtime_env(self.root)
        finalize = ray.remote(finalize_scene).options(num_cpus=0, max_retries=3, name="umvs.label.finalize_scene", **remote_env)
        write_args = self._write_args()
        items = self._pending_items()
        context = ray.data.DataContext.get_current()
        bars = context.enable_progress_bars
        context.enable_progress_bars = False  # the job's own bar counts scenes
        drop_log_lines("ray.data._internal.progress", "Progress bars disabled")  # Ray Data's note that they are off
        original = context.raise_original_map_exception
        context.raise_original_map_exception = True  # an actor's UMVSError, not Ray's wrapper
        wait = context.wait_for_min_actors_s
        # every actor up (model loaded) before the first batch: the views spread over all
        # of them, and a pool the cluster cannot place fails instead of waiting forever
        context.wait_for_min_actors_s = ACTOR_START_TIMEOUT_S
        try:
            # one block a call: Ray hands out blocks, so the calls spread over the actors
            blocks = max(1, -(-len(items) // config.batch_size))
            pipeline = ray.data.from_items(items, override_num_blocks=blocks).map_batches(
                MCLabelerActor,
                fn_constructor_kwargs=self._labeler_kwargs(config),
                compute=ray.data.ActorPoolStrategy(size=workers, max_tasks_in_flight_per_actor=MAX_CALLS_IN_FLIGHT),
                batch_size=config.batch_size,
                batch_format="numpy",
                num_cpus=cpus,
                **({"num_gpus": gpus_per_worker} if gpus_per_worker > 0 else {}),
                **remote_env,
            )
        finally:
            context.enable_progress_bars = bars
            context.raise_original_map_exception = original
            context.wait_for_min_actors_s = wait
        buffers: dict[str, dict[int, dict]] = collections.defaultdict(dict)
        started, started_clock = time.perf_counter(), time.time()
        ready_at = float("inf")
        total = len(self.skipped) + len(self.pending_scenes)
        with Progress(total, "label scenes", "scene", initial=len(self.skipped), enabled=self.progress) as bar:
            writes: dict[Any, tuple[str, list[dict]]] = {}  # finalize_scene task -> (scene, its rows)

            def commit_written(timeout: float | None) -> None:
                done, _ = ray.wait(list(writes), num_returns=len(writes) if timeout is None else 1, timeout=timeout)
                for ref in done:
                    scene, rows = writes.pop(ref)
                    self._commit(scene, ray.get(ref), rows)
                    self.wall_s = time.perf_counter() - started
                    bar.update(1)

            try:
                for batch in pipeline.iter_batches(batch_size=None, batch_format="numpy"):
                    if not self.first_row_s:
                        self.first_row_s = time.perf_counter() - started
                    ready_at = min(ready_at, float(np.min(batch["ready_at"])))
                    self.startup_s = max(0.0, ready_at - started_clock)
                    for scene, rows in self._complete_scenes(batch, buffers):
                        writes[finalize.remote(str(self.root), scene, sorted(int(r["ref_view"]) for r in rows), *write_args)] = (
                            scene,
                            rows,
                        )
                    if writes:
                        commit_written(timeout=0)
                if writes:
                    commit_written(timeout=None)
            except ray.exceptions.GetTimeoutError as exc:
                if "starting actors" not in str(exc):
                    raise
                raise ConfigError(
                    "label.workers / gpus_per_worker / cpus_per_worker",
                    f"a pool the cluster can start within {ACTOR_START_TIMEOUT_S} s",
                    f"{workers} actors x ({cpus:g} CPU + {gpus_per_worker:g} GPU) not all started",
                ) from None
            except Exception as exc:
                cause = ray_instance.project_error(exc)
                if cause is not None and cause is not exc:
                    raise cause from None
                raise
        self._check_complete(buffers)

    def run_in_process(self, config: LabelJobConfig) -> None:
        """``workers: 0``: every pending view labelled in this process by one
        :class:`MCLabeler` (``gpus_per_worker`` and ``threads_per_worker`` as an
        actor's), each scene written and committed as the pool's are: the same files."""
        buffers: dict[str, dict[int, dict]] = collections.defaultdict(dict)
        items = self._pending_items()
        threads = torch.get_num_threads()
        started, started_clock = time.perf_counter(), time.time()
        try:
            labeler = MCLabeler(**self._labeler_kwargs(config))
            self.startup_s = max(0.0, labeler.ready_at - started_clock)
            total = len(self.skipped) + len(self.pending_scenes)
            with Progress(total, "label scenes", "scene", initial=len(self.skipped), enabled=self.progress) as bar:
                for start in range(0, len(items), config.batch_size):
                    chunk = items[start : start + config.batch_size]
                    batch = labeler({key: np.asarray([item[key] for item in chunk]) for key in chunk[0]})
                    if not self.first_row_s:
                        self.first_row_s = time.perf_counter() - started
                    for scene, rows in self._complete_scenes(batch, buffers):
                        written = finalize_scene(str(self.root), scene, sorted(int(r["ref_view"]) for r in rows), *self._write_args())
                        self._commit(scene, written, rows)
                        self.wall_s = time.perf_counter() - started
                        bar.update(1)
        finally:
            torch.set_num_threads(threads)  # the labeler fixes the threads of its process
        self._check_complete(buffers)

    def _pending_items(self) -> list[dict[str, Any]]:
        """The dataset items of the scenes still to label, with their MC seeds."""
        pending = set(self.pending_scenes)
        return [
            {
                "index": index,
                "scene": item.scene,
                "ref_view": item.ref_view,
                "view_seed": view_seed(self.label_config.seed, item.scene, item.ref_view),
            }
            for index, item in enumerate(self.dataset.items)
            if item.scene in pending
        ]

    def _labeler_kwargs(self, config: LabelJobConfig) -> dict[str, Any]:
        """What builds one :class:`MCLabeler` (plain values and the state dict)."""
        return {
            "model_name": self.label_model.name,
            "backbone_config": self.label_model.backbone_config,
            "state_dict": self.label_model.state_dict,
            "dataset_config": to_dict(self.dataset.config),
            "label_config": to_dict(self.label_config),
            "gpus": config.gpus_per_worker,
            "threads": config.threads_per_worker,
            "staging_root": str(self.root),
        }

    def _write_args(self) -> tuple[dict, str]:
        """The arguments of :func:`finalize_scene` after its scene and views."""
        return to_dict(self.label_config), self.label_model.checkpoint_hash

    def _complete_scenes(self, batch: Mapping[str, np.ndarray], buffers: dict[str, dict[int, dict]]) -> list[tuple[str, list[dict]]]:
        """Add a labelled batch's rows to ``buffers`` (scene -> ref view -> row) and
        take out the scenes now complete: ``[(scene, its rows)]``."""
        complete = []
        for row in split_rows(batch):
            scene = str(row["scene"])
            buffers[scene][int(row["ref_view"])] = row
            if len(buffers[scene]) == self.expected[scene]:
                complete.append((scene, list(buffers.pop(scene).values())))
        return complete

    def _check_complete(self, buffers: dict[str, dict[int, dict]]) -> None:
        if buffers:
            incomplete = ", ".join(f"{s} ({len(rows)}/{self.expected[s]} views)" for s, rows in sorted(buffers.items()))
            raise DatasetFormatError(self.root, "every view of every scene labelled", found=f"incomplete scenes {incomplete}")

    def _commit(self, scene: str, written: dict, rows: list[dict]) -> None:
        """Record a scene whose file a worker wrote (``written``: its record and
        figures, from :func:`labeling.staging.finalize_scene`)."""
        seconds = float(sum(float(row["seconds"]) for row in rows))
        workers = sorted({str(row["worker"]) for row in rows})
        image_size = (int(rows[0]["image_height"]), int(rows[0]["image_width"]))
        record = written["record"]
        self.manifest = labelset.record_scene(
            self.root,
            self.manifest,
            scene,
            record,
            compute_s=seconds,
            workers=workers,
            image_size=list(image_size),
            depth_scale=record["height"] / image_size[0],
            committed_at=time.time(),
        )
        self.labelled.append(scene)
        self.views += int(record["rows"])
        for row in rows:  # one record per actor process (host:pid)
            if str(row["worker"]) not in self.placements:
                self.placements[str(row["worker"])] = json.loads(str(row["placement"]))
        self._log_scene(scene, written["stats"], seconds)
        if self.crash_after_scenes is not None and len(self.labelled) >= self.crash_after_scenes:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(CRASH_EXIT_CODE)  # a real abrupt exit: no cleanup, no atexit, like a kill

    def _log_scene(self, scene: str, stats: dict[str, float], seconds: float) -> None:
        if self.tracker is None:
            return
        step = len(self.manifest["scenes"])
        views = max(int(stats["scene_views"]), 1)
        self.tracker.log_metrics({"scene_compute_s": seconds, "scene_s_per_view": seconds / views, **stats}, step=step)
        if len(self.labelled) <= self.sample_images:  # read back from the file a worker wrote
            labels = labelset.read_scene(self.root, scene, verify_sha256=self.manifest["scenes"][scene]["sha256"])
            row = labels.row(int(labels.ref_view[0]))
            images = map_images(row["depth"], row["uncertainty"], row["certain_mask"], (row["depth_min"], row["depth_max"]))
            for name, image in images.items():
                self.tracker.log_image(image, key=f"labels/{name}", step=step)

    # ----------------------------------------------------------------- the end

    def finish(self) -> LabelJobResult:
        expected = self.manifest.get("expected_scenes", {})
        self.manifest["complete"] = all(scene in self.manifest["scenes"] for scene in expected)
        labelset.write_manifest(self.root, self.manifest)
        clear_staging(self.root)
        self.manifest = labelset.read_manifest(self.root)
        checksum = labelset.LabelSet(self.root).checksum()  # raises if a file changed during the run
        views_per_s = self.views / self.wall_s if self.wall_s > 0 else 0.0
        steady_s = self.wall_s - self.startup_s
        steady = self.views / steady_s if self.views and steady_s > 0 else 0.0
        if self.tracker is not None:
            self.tracker.log_dict({"actors": [self.placements[w] for w in sorted(self.placements)]}, "placement.json")
            counts = total_histogram(self.manifest["scenes"])
            self.tracker.log_metrics(
                {
                    "views_per_s": views_per_s,
                    "steady_views_per_s": steady,
                    "views": self.views,
                    "wall_s": self.wall_s,
                    "first_row_s": self.first_row_s,
                    "startup_s": self.startup_s,
                    "scenes_labelled": len(self.labelled),
                    "scenes_skipped": len(self.skipped),
                    "scenes_damaged": len(self.damaged),
                    "label_set_rows": self.manifest["num_rows"],
                    "workers_seen": len(self.placements),
                },
                step=len(self.manifest["scenes"]),
            )
            self.tracker.log_dict(
                {
                    "edges_log10": list(HISTOGRAM_EDGES),
                    "total": counts,
                    "scenes": {s: r.get("u_hist") for s, r in sorted(self.manifest["scenes"].items())},
                },
                "histograms/uncertainty.json",
            )
            histogram = histogram_figure(counts, f"label set {self.manifest['label_set_id']}")
            self.tracker.log_image_artifact(histogram, "histograms/uncertainty.png")
            self._log_manifest()
            self.tracker.set_tags({"umvs.label_set.complete": self.manifest["complete"], "umvs.label_set.checksum": checksum})
            from umvs.train.tracking import close_run

            close_run(self.tracking_uri, self.run_id)
        return LabelJobResult(
            root=self.root,
            label_set_id=self.manifest["label_set_id"],
            run_id=self.run_id,
            labelled=list(self.labelled),
            skipped=list(self.skipped),
            views=self.views,
            wall_s=self.wall_s,
            first_row_s=self.first_row_s,
            startup_s=self.startup_s,
            views_per_s=views_per_s,
            steady_views_per_s=steady,
            workers=len(self.placements),
            manifest=self.manifest,
            damaged=dict(self.damaged),
            content_checksum=checksum,
            placement=[self.placements[worker] for worker in sorted(self.placements)],
        )

    def _log_manifest(self) -> None:
        """The manifest as the run's ``label_set/_manifest.json`` artifact."""
        manifest = storage.join(self.root, labelset.MANIFEST_FILE)
        if not storage.is_uri(manifest):
            self.tracker.log_artifact(manifest, "label_set")
            return
        import tempfile

        with tempfile.TemporaryDirectory() as folder:
            local = Path(folder) / labelset.MANIFEST_FILE
            local.write_bytes(storage.read_bytes(manifest))
            self.tracker.log_artifact(local, "label_set")


# --------------------------------------------------------------------------- helpers


def _storage_runtime_env(root: Path | str) -> dict[str, Any]:
    """Ray options that give the actors and tasks writing to a URI the driver's S3
    settings (:func:`umvs.io.storage.forwarded_env`); none for a local folder."""
    env = storage.forwarded_env(root)
    return {"runtime_env": {"env_vars": env}} if env else {}


def _clean_partial(root: Path | str, manifest: dict) -> tuple[dict, dict[str, str]]:
    """Drop what a killed run left, and the files of recorded scenes that are not the
    ones committed (forgetting their records); returns the manifest and those damaged
    scenes with what was wrong. Records from before SHA-256s were kept gain one."""
    if clear_staging(root):
        log.info("label set %s: removed the staged views of a stopped run", root)
    damaged = labelset.check_committed(root, manifest)
    committed = set(manifest["scenes"]) - set(damaged)
    for scene, problem in damaged.items():
        log.warning("label set %s: scene %s is damaged (%s): removing its file and labelling it again", root, scene, problem)
    removed = labelset.remove_partial(root, manifest, committed)
    if removed:
        log.info("label set %s: removed %d partial or damaged entries", root, len(removed))
    manifest = labelset.add_missing_sha256(root, labelset.forget_scenes(manifest, damaged), committed)
    labelset.write_manifest(root, manifest)
    return labelset.read_manifest(root), damaged


def _cpus_per_worker(resources: Mapping[str, float], workers: int, gpus: float, cpus: float | None, threads: int) -> float:
    """Ray CPUs per actor: as asked, else ``threads`` (1 with GPUs) capped so that the
    whole pool fits the cluster's CPUs (the pool waits forever for resources it
    cannot get)."""
    total = float(resources.get("CPU", 0.0))
    if cpus is not None:
        if total and cpus * workers > total:
            log.warning("%d workers x %g CPUs exceed the cluster's %g CPUs: the pool waits for more nodes", workers, cpus, total)
        return float(cpus)
    wanted = 1.0 if gpus > 0 else float(threads)
    return min(wanted, total / workers) if total else wanted
