"""MLflow tracking for training stages, kept at the edge of the library.

The driver opens (or, on resume, finds again) the stage's run and logs the whole config
as params; rank 0 of the workers logs metrics, maps and checkpoints to that run
through :class:`MLflowTracker`; every other rank gets a :class:`NullTracker`.
Everything goes through ``MlflowClient`` with an explicit run id, so nothing depends on
MLflow's process-global "active run".

What a user sees in MLflow's UI:

- maps that change over a run (depth / uncertainty / error panels per epoch, labels per
  scene) go through MLflow's image logging with a key and a step
  (:meth:`MLflowTracker.log_image`), so the UI's image cards have a step slider and the
  same key lines up across runs; one-off figures (a histogram, a plot) stay PNG
  artifacts (:meth:`MLflowTracker.log_image_artifact`);
- every run opened by :func:`open_run` records system metrics (CPU, memory, disk,
  network, and GPU where MLflow's GPU monitor finds one) until :func:`close_run`, through
  MLflow's ``SystemMetricsMonitor`` bound to the run's id (:class:`SystemMetrics`); a
  training on Ray records them in its workers instead, one monitor per machine;
- runs carry their lineage as tags (the ``TAG_*`` names below): the parent pipeline
  run, the checkpoint they started from (spec, run, weights hash), the label set (id,
  checksum), the flow cache's model;
- a pipeline's final model is an MLflow model registered under the pipeline's name
  (:func:`register_model`), loadable with ``mlflow.pytorch.load_model("models:/NAME/VERSION")``.

Local default: a SQLite store with a project-local artifact folder
(:func:`local_tracking_uri`); any tracking URI (an MLflow server) works the same. A new
SQLite store starts as a copy of an empty, migrated one kept per MLflow version in the
user's cache (:func:`mlflow_client`): MLflow would otherwise run its schema migrations
for every new store.

Tracking never ends a training. :func:`open_run` fails at once, before any work, where
the store does not answer; after that every logging call of :class:`MLflowTracker` and
the run's end (:func:`close_run`) retry a failure a few times, then drop that call with
a warning, at most one per :data:`WARN_EVERY_S` for one tracking URI. While a server is
down, calls are dropped without trying for :data:`RETRY_AFTER_S`, so a dead server costs
a few seconds a minute, not one wait per call. MLflow's own HTTP retries (7 by default,
with a 120 s timeout) are bounded by :data:`HTTP_LIMITS` unless the environment sets
them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Callable, Iterator, MutableMapping

import numpy as np

from umvs.config import flatten
from umvs.errors import UMVSError
from umvs.io import storage

log = logging.getLogger(__name__)

#: Tag names that link runs: the lineage flow run → stage-1 run → label set → stage-3 run.
TAG_RUN_NAME = "umvs.run_name"
TAG_STAGE = "umvs.stage"
#: The run a run is nested under: a pipeline step's is the pipeline's run.
TAG_PARENT = "mlflow.parentRunId"
#: A registered model version's pipeline run.
TAG_PIPELINE_RUN = "umvs.pipeline_run"
#: The checkpoint a run's model started from (training: ``init_checkpoint``), or the one
#: it labelled or evaluated with: its spec (a path, ``runs:/…`` or ``models:/…``), the
#: MLflow run that trained it, and the SHA-256 of its weights
#: (:func:`umvs.train.checkpoint.checkpoint_hash`).
TAG_CHECKPOINT = "umvs.checkpoint"
TAG_CHECKPOINT_RUN = "umvs.checkpoint_run"
TAG_CHECKPOINT_HASH = "umvs.checkpoint_hash"
#: The same three for RGB2Flow's checkpoint (flows computed on the fly).
TAG_FLOW_CHECKPOINT = "umvs.flow_checkpoint"
#: The flow cache a run read, and the weights hash of the RGB2Flow model that wrote it.
TAG_FLOW_CACHE = "umvs.flow_cache"
TAG_FLOW_CACHE_MODEL_HASH = "umvs.flow_cache.model_hash"
#: The label set a run wrote or read: its folder, its id, the checksum of its content.
TAG_LABEL_SET = "umvs.label_set"
TAG_LABEL_SET_ID = "umvs.label_set_id"
TAG_LABEL_SET_CHECKSUM = "umvs.label_set.checksum"

#: Seconds between two samples of a run's system metrics (MLflow's default);
#: ``MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL`` overrides it.
SYSTEM_METRICS_INTERVAL_S = 10.0
#: ``false`` (or ``0``) here turns system metrics off; unset, they are on. (MLflow's own
#: variable: for ``mlflow.start_run`` it is off unless set.)
SYSTEM_METRICS_SWITCH = "MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING"
#: The artifact folder of a registered model in its run, and where the project's
#: checkpoint file sits inside the MLflow model (an ``extra_files`` entry).
MODEL_ARTIFACT = "model"
MODEL_CHECKPOINT_FILE = "extra_files/checkpoint.pt"

#: MLflow's limit on a param value's length.
MAX_PARAM_LENGTH = 6000

#: Tries of one logging call, and the pause before the first retry (doubled each retry).
LOG_ATTEMPTS = 3
LOG_BACKOFF_S = 0.5
#: After a call failed every try, the calls of the next this many seconds are dropped
#: without trying; the first one after that tries once.
RETRY_AFTER_S = 60.0
#: At most one warning this often per tracking URI; the others go to the INFO log.
WARN_EVERY_S = 300.0
#: Bounds on MLflow's HTTP client, whose defaults retry a dead server for minutes (7
#: retries, 120 s to connect or answer): no retries of its own under ours, and 20 s to
#: connect or to answer (a checkpoint's upload through the server's artifact proxy too).
HTTP_LIMITS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}
#: The answer limit of :func:`check_tracking_server`.
PROBE_TIMEOUT_S = 5.0


class TrackingUnavailableError(UMVSError, ConnectionError):
    """The tracking server does not answer (raised before a run starts)."""

    def __init__(self, uri: str, reason: str):
        self.uri = uri
        self.reason = reason
        super().__init__(f"MLflow tracking server {uri}: {reason} (the tracking URI comes from mlflow_uri, else MLFLOW_TRACKING_URI)")

    def __reduce__(self):
        return (type(self), (self.uri, self.reason))


def is_remote(tracking_uri: str | None) -> bool:
    """Whether ``tracking_uri`` names an MLflow server (``http(s)://``)."""
    if not tracking_uri:
        return False
    return tracking_uri.split("://", 1)[0].lower() in ("http", "https")


def bound_http_retries(env: MutableMapping[str, str] | None = None) -> None:
    """Put :data:`HTTP_LIMITS` into ``env`` (default: this process's environment) where
    it sets none of them itself."""
    target = os.environ if env is None else env
    for name, value in HTTP_LIMITS.items():
        target.setdefault(name, value)


def check_tracking_server(tracking_uri: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Raise :class:`TrackingUnavailableError` unless the server at ``tracking_uri``
    answers HTTP within ``timeout_s`` (any status: an auth proxy's 401 is an answer)."""
    url = tracking_uri.rstrip("/") + "/health"
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # the URI itself, never a proxy
    try:
        with opener.open(urllib.request.Request(url, method="GET"), timeout=timeout_s):
            return
    except urllib.error.HTTPError:
        return
    except (urllib.error.URLError, OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        raise TrackingUnavailableError(tracking_uri, f"no answer from {url} within {timeout_s:g} s ({reason})") from None


def viewing_hint(tracking_uri: str) -> str:
    """How a user opens the runs of ``tracking_uri`` in MLflow's UI."""
    if is_remote(tracking_uri):
        return f"open {tracking_uri} in a browser (the tracking server's UI)"
    return f"mlflow ui --backend-store-uri {tracking_uri} --host 127.0.0.1"


def local_tracking_uri(folder: str | os.PathLike) -> str:
    """``sqlite:////abs/folder/mlflow.db`` — absolute, so Ray workers (which chdir)
    reach the same store."""
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


def mlflow_client(tracking_uri: str):
    """An ``MlflowClient`` of ``tracking_uri``; a SQLite store that does not exist yet
    is first created from the cached empty store (:func:`_template_store`)."""
    from mlflow.tracking import MlflowClient

    path = tracking_uri[len("sqlite:///") :]
    if tracking_uri.startswith("sqlite:///") and path and "?" not in path and path != ":memory:":
        create_sqlite_store(Path(path).absolute())
    return MlflowClient(tracking_uri)


def create_sqlite_store(db: Path, default_artifacts: str | None = None) -> None:
    """Put a copy of the empty migrated store at ``db`` unless a file is there, with
    MLflow's Default experiment's artifacts at ``default_artifacts`` (default:
    ``mlartifacts/0`` beside the store). The copy lands under a temp name and is
    hard-linked into place, so a store another process created meanwhile is never
    overwritten; where that fails, MLflow creates the store itself."""
    if db.exists() or not db.parent.is_dir():
        return
    try:
        template = _template_store()
        with tempfile.TemporaryDirectory(dir=db.parent, prefix=".mlflow-") as tmp:
            copy = Path(tmp) / db.name
            shutil.copyfile(template, copy)
            location = default_artifacts or (db.parent / "mlartifacts" / "0").as_uri()
            with sqlite3.connect(copy) as con:
                con.execute("UPDATE experiments SET artifact_location = ? WHERE experiment_id = 0", (location,))
            con.close()
            os.link(copy, db)
    except (OSError, sqlite3.Error) as exc:
        if not db.exists():
            log.debug("no template MLflow store for %s (%s): MLflow creates it", db, exc)


def _template_store() -> Path:
    """An empty SQLite store with this MLflow version's schema, in ``$UMVS_CACHE_DIR``
    (default ``~/.cache/umvs``), created once (temp name, then rename)."""
    import mlflow
    from mlflow.tracking import MlflowClient

    cache = Path(os.environ.get("UMVS_CACHE_DIR") or Path.home() / ".cache" / "umvs")
    template = cache / f"mlflow-{mlflow.__version__}-empty.db"
    if template.is_file():
        return template
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache, prefix=".mlflow-") as tmp:
        fresh = Path(tmp) / template.name
        MlflowClient(f"sqlite:///{fresh}").search_experiments()  # runs the migrations
        os.replace(fresh, template)
    return template


def ensure_experiment(tracking_uri: str, name: str, artifact_root: str | None = None) -> str:
    """The experiment's id, creating it (with an explicit artifact location next to
    a SQLite store) when missing. Call it in the driver, before workers log."""
    client = mlflow_client(tracking_uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        return experiment.experiment_id
    if artifact_root is None and tracking_uri.startswith("sqlite:///"):
        artifact_root = (Path(tracking_uri[len("sqlite:///") :]).parent / "mlartifacts").resolve().as_uri()
    return client.create_experiment(name, artifact_location=artifact_root)


def open_run(
    tracking_uri: str,
    experiment: str,
    run_name: str,
    stage: str,
    params: dict,
    tags: dict | None = None,
    parent_run_id: str | None = None,
    *,
    system_metrics: bool = True,
) -> str:
    """The run id of the stage ``run_name``: an unfinished or finished run with that
    name is reused (resume; ``tags`` are set on it again, so its lineage is the latest
    call's), else a new one is created with ``params`` logged. Tags whose value is
    ``None`` are left out.

    ``system_metrics``: this process records the run's system metrics until
    :func:`close_run` (:func:`start_system_metrics`); ``False`` where the work runs
    elsewhere and records them there (Ray Train workers)."""
    from mlflow.entities import Param, RunTag

    if is_remote(tracking_uri):
        bound_http_retries()
        check_tracking_server(tracking_uri)
    client = mlflow_client(tracking_uri)
    experiment_id = ensure_experiment(tracking_uri, experiment)
    given = {k: str(v) for k, v in (tags or {}).items() if v is not None}
    if parent_run_id:
        given[TAG_PARENT] = parent_run_id
    existing = client.search_runs(
        [experiment_id], filter_string=f"tags.`{TAG_RUN_NAME}` = '{run_name}' and tags.`{TAG_STAGE}` = '{stage}'", max_results=1
    )
    if existing:
        run_id = existing[0].info.run_id
        client.update_run(run_id, status="RUNNING")
        if given:
            client.log_batch(run_id, tags=[RunTag(k, v) for k, v in given.items()])
    else:
        all_tags = {TAG_RUN_NAME: run_name, TAG_STAGE: stage, "mlflow.runName": run_name, **given}
        run_id = client.create_run(experiment_id, tags=all_tags, run_name=run_name).info.run_id
        flat = [Param(k[:250], _param_value(v)) for k, v in sorted(flatten(params).items())]
        for start in range(0, len(flat), 100):  # MLflow takes at most 100 params a batch
            client.log_batch(run_id, params=flat[start : start + 100], tags=[RunTag(k, v) for k, v in ({} if start else all_tags).items()])
    if system_metrics:
        start_system_metrics(tracking_uri, run_id)
    return run_id


@contextlib.contextmanager
def closing_run(tracking_uri: str | None, run_id: str | None) -> Iterator[None]:
    """End the run when the block ends: FINISHED, KILLED on an interrupt (SIGINT, or
    SIGTERM through the CLI's handler), FAILED on any other error."""
    status = "FAILED"
    try:
        yield
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        if tracking_uri and run_id:
            close_run(tracking_uri, run_id, status)


def close_run(tracking_uri: str, run_id: str, status: str = "FINISHED") -> None:
    """Stop this process's system metrics of the run (:func:`start_system_metrics`) and
    set the run's end status. A store that does not answer is retried, then warned
    about: the work the run tracked is done either way."""
    from mlflow.tracking import MlflowClient

    stop_system_metrics(run_id)  # its last sample lands before the run ends
    if is_remote(tracking_uri):
        bound_http_retries()
    client = MlflowClient(tracking_uri)
    _guarded(tracking_uri, f"ending run {run_id} as {status}", lambda: client.set_terminated(run_id, status=status), always_try=True)


class NullTracker:
    """Tracks nothing (ranks other than 0, or no tracking URI)."""

    run_id: str | None = None

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        pass

    def log_image(self, image: np.ndarray, key: str, step: int) -> None:
        pass

    def log_image_artifact(self, image: np.ndarray, artifact_file: str) -> None:
        pass

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        pass

    def log_dict(self, content: dict, artifact_file: str) -> None:
        pass

    def set_tags(self, tags: dict[str, Any]) -> None:
        pass


class MLflowTracker(NullTracker):
    """Logs to one existing run through ``MlflowClient``. A call that fails is retried,
    then dropped with a rate-limited warning (:func:`_guarded`); none raises."""

    def __init__(self, tracking_uri: str, run_id: str):
        from mlflow.tracking import MlflowClient

        if is_remote(tracking_uri):
            bound_http_retries()  # in a Ray worker too, which builds its own tracker
        self.client = MlflowClient(tracking_uri)
        self.tracking_uri = tracking_uri
        self.run_id = run_id
        self._run: str = run_id  # the run every call logs to (never None here)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [Metric(_metric_key(k), float(v), now, int(step)) for k, v in metrics.items() if np.isfinite(v)]
        for start in range(0, len(batch), 1000):
            chunk = batch[start : start + 1000]
            self._call(f"logging {len(chunk)} metrics at step {step}", functools.partial(self.client.log_batch, self._run, metrics=chunk))

    def log_image(self, image: np.ndarray, key: str, step: int) -> None:
        """One image of the series ``key`` at ``step``: MLflow's image logging, whose
        UI card walks the steps with a slider and compares one key across runs.

        ``image``: RGB ``(H, W, 3)`` or grey ``(H, W)``, float in [0, 1] or uint8.
        ``key``: characters MLflow does not take in a key become ``_``."""
        pixels = image_uint8(image)
        name = image_key(key)
        self._call(
            f"logging image {name} at step {step}",
            lambda: self.client.log_image(self._run, pixels, key=name, step=int(step), synchronous=True),
        )

    def log_image_artifact(self, image: np.ndarray, artifact_file: str) -> None:
        """A one-off image (a histogram, a plot) as the PNG artifact ``artifact_file``."""
        from umvs.io.images import write_image

        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / Path(artifact_file).name
            write_image(path, image)
            parent = str(Path(artifact_file).parent)
            self._call(
                f"logging {artifact_file}", lambda: self.client.log_artifact(self._run, str(path), None if parent == "." else parent)
            )

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        """Log the file ``path``: a local file, or one on an object store (a URI, copied
        here first)."""
        if storage.is_uri(path):
            try:
                with storage.local_file(path) as local:
                    self.log_artifact(local, artifact_path)
            except OSError as exc:  # the store, not the tracking: warned, as a failed log is
                log.warning("%s was not logged to run %s: it could not be read (%s)", path, self._run, exc)
            return
        self._call(f"logging {Path(path).name}", lambda: self.client.log_artifact(self._run, str(path), artifact_path))

    def log_dict(self, content: dict, artifact_file: str) -> None:
        text = json.dumps(content, indent=2, sort_keys=True, default=str)
        self._call(f"logging {artifact_file}", lambda: self.client.log_text(self._run, text, artifact_file))

    def set_tags(self, tags: dict[str, Any]) -> None:
        for key, value in tags.items():
            self._call(f"setting tag {key}", functools.partial(self.client.set_tag, self._run, key, str(value)))

    def _call(self, what: str, call: Callable[[], Any]) -> None:
        _guarded(self.tracking_uri, f"{what} (run {self._run})", call)


def image_uint8(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` or ``(H, W, 3)`` uint8 pixels of a float image in [0, 1] (clipped, NaN
    as 0) or of a uint8 one, as :func:`umvs.io.images.write_image` writes them."""
    pixels = np.asarray(image)
    if not (pixels.ndim == 2 or (pixels.ndim == 3 and pixels.shape[2] == 3)):
        raise ValueError(f"an (H, W) grey or (H, W, 3) RGB image to log, not shape {pixels.shape}")
    if pixels.dtype == np.uint8:
        return pixels
    return (np.clip(np.nan_to_num(pixels.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def image_key(key: str) -> str:
    """``key`` with every character MLflow's image keys do not take (it takes letters,
    digits, ``_ - . /`` and spaces) as ``_``.

    Example:
        >>> image_key("val/scan1:3 depth")
        'val/scan1_3 depth'
    """
    return "".join(c if c.isascii() and (c.isalnum() or c in "_-./ ") else "_" for c in key) or "_"


# --------------------------------------------------------------------------- system metrics


class SystemMetrics:
    """MLflow's ``SystemMetricsMonitor`` on one run, by id: a thread that samples CPU,
    memory, disk, network (and GPU where MLflow's GPU monitor finds one) every
    :data:`SYSTEM_METRICS_INTERVAL_S` and logs ``system/…`` metrics (``system/<node>/…``
    with ``node_id``), steps continuing those already in the run (a resumed run).

    :meth:`stop` also logs one last sample, of the time since the previous one: MLflow's
    thread drops the samples of an interval that a stop cuts short, and a run shorter
    than the interval would otherwise record nothing.
    """

    def __init__(self, tracking_uri: str, run_id: str, node_id: str | None = None, interval_s: float | None = None):
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        self.tracking_uri = tracking_uri
        self.run_id = run_id
        self.monitor = SystemMetricsMonitor(
            run_id,
            sampling_interval=interval_s or SYSTEM_METRICS_INTERVAL_S,
            resume_logging=True,
            node_id=node_id,
            tracking_uri=tracking_uri,
        )

    def start(self) -> SystemMetrics:
        self.monitor.start()
        return self

    def stop(self) -> None:
        self.monitor.finish()  # joins the thread (it wakes at once)
        monitor = self.monitor

        def last_sample() -> None:
            for part in monitor.monitors:
                part.clear_metrics()
            monitor.collect_metrics()
            monitor.publish_metrics(monitor.aggregate_metrics())
            monitor.mlflow_logger.flush()

        _guarded(self.tracking_uri, f"logging the last system metrics (run {self.run_id})", last_sample)


#: The monitors this process runs, by run id (:func:`open_run` starts, :func:`close_run` stops).
_MONITORS: dict[str, SystemMetrics] = {}


def system_metrics_enabled() -> bool:
    """Off where :data:`SYSTEM_METRICS_SWITCH` says ``false`` / ``0`` / ``no``, else on."""
    return os.environ.get(SYSTEM_METRICS_SWITCH, "true").strip().lower() not in ("false", "0", "no", "off")


def start_system_metrics(tracking_uri: str, run_id: str, node_id: str | None = None) -> SystemMetrics | None:
    """Record ``run_id``'s system metrics from this process until :func:`stop_system_metrics`
    (or :func:`close_run`); ``None`` where they are off or the monitor cannot start (a
    warning: the run goes on without them). Starting a run's monitor twice keeps the first."""
    if not system_metrics_enabled():
        return None
    if run_id in _MONITORS:
        return _MONITORS[run_id]
    if is_remote(tracking_uri):
        bound_http_retries()  # stop() joins the thread: a dead server must not hold it for minutes
    try:
        monitor = SystemMetrics(tracking_uri, run_id, node_id=node_id).start()
    except Exception as exc:  # psutil or MLflow failing here must not stop the work
        log.warning("no system metrics for run %s: %s: %s", run_id, type(exc).__name__, exc)
        return None
    _MONITORS[run_id] = monitor
    return monitor


def stop_system_metrics(run_id: str) -> None:
    """Stop the monitor of ``run_id`` that this process runs, if any."""
    monitor = _MONITORS.pop(run_id, None)
    if monitor is not None:
        monitor.stop()


# --------------------------------------------------------------------------- registered models


def register_model(tracking_uri: str, run_id: str, name: str, checkpoint: str | os.PathLike, tags: dict[str, Any] | None = None) -> dict:
    """Log the depth network of ``checkpoint`` to ``run_id`` as an MLflow model and
    register it as a version of the registered model ``name``; returns ``{name,
    version, model_uri, checkpoint_hash, new}``. A version of ``name`` whose weights
    hash (:data:`TAG_CHECKPOINT_HASH`) is the checkpoint's is returned as it is
    (``new: False``): a pipeline run again registers nothing twice.

    The model is ``mlflow.pytorch``'s pickle format with a signature
    (:func:`depth_model_signature`): the loaded ``nn.Module`` is the whole network, its
    MC-Dropout layers included, where the default ``pt2`` format traces one eval-mode
    forward of a fixed input example and keeps neither. It loads where ``umvs`` is
    importable: ``mlflow.pytorch.load_model("models:/<name>/<version>")``. The project's
    checkpoint file travels inside it (:data:`MODEL_CHECKPOINT_FILE`), so
    :func:`umvs.train.loading.resolve_checkpoint` takes ``models:/<name>/<version>``
    wherever a checkpoint is taken.
    """
    import mlflow.pytorch
    import torch

    from umvs.train.checkpoint import checkpoint_hash
    from umvs.train.loading import load_model

    client = registry_client(tracking_uri)
    weights = checkpoint_hash(checkpoint)
    for version in _model_versions(client, name):
        if version.tags.get(TAG_CHECKPOINT_HASH) == weights:
            return _version_record(name, version.version, weights, new=False)
    loaded = load_model(str(checkpoint), kind="depth")
    experiment_id = client.get_run(run_id).info.experiment_id
    requirements = [f"torch=={torch.__version__}", f"numpy=={np.__version__}", _requirement("cloudpickle"), _requirement("umvs")]
    with _fluent_store(tracking_uri, experiment_id), _quiet("mlflow.pytorch"):
        info = mlflow.pytorch.log_model(
            loaded.model,
            name=MODEL_ARTIFACT,
            run_id=run_id,
            signature=depth_model_signature(),
            serialization_format="pickle",
            pip_requirements=[r for r in requirements if r],
            extra_files=[str(loaded.path)],
            registered_model_name=name,
            await_registration_for=0,
            tags={TAG_CHECKPOINT_HASH: weights, "umvs.model": loaded.name},
        )
    version = str(info.registered_model_version)
    for key, value in {TAG_CHECKPOINT_HASH: weights, "umvs.model": loaded.name, **(tags or {})}.items():
        if value is not None:
            client.set_model_version_tag(name, version, key, str(value))
    return _version_record(name, version, weights, new=True)


def _version_record(name: str, version: str, weights: str, *, new: bool) -> dict:
    return {"name": name, "version": str(version), "model_uri": f"models:/{name}/{version}", "checkpoint_hash": weights, "new": new}


def depth_model_signature():
    """The ``ModelSignature`` of :class:`umvs.models.aleatoric.UncertaintyMVS`'s
    ``forward``: ``images (B, V, 3, H, W)``, ``K (B, V, 3, 3)``, ``world_to_cam (B, V,
    4, 4)``, ``depth_values (B, D)`` (float32; view 0 is the reference) to ``depth``,
    ``confidence`` and ``log_var (B, h, w)`` at the backbone's final scale."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    f32 = np.dtype(np.float32)
    inputs = Schema(
        [
            TensorSpec(f32, (-1, -1, 3, -1, -1), "images"),
            TensorSpec(f32, (-1, -1, 3, 3), "K"),
            TensorSpec(f32, (-1, -1, 4, 4), "world_to_cam"),
            TensorSpec(f32, (-1, -1), "depth_values"),
        ]
    )
    outputs = Schema([TensorSpec(f32, (-1, -1, -1), key) for key in ("depth", "confidence", "log_var")])
    return ModelSignature(inputs=inputs, outputs=outputs)


def registry_client(tracking_uri: str):
    """An ``MlflowClient`` whose model registry is ``tracking_uri``'s (unless
    ``MLFLOW_REGISTRY_URI`` names another); a new SQLite store starts from the cached
    empty one, as in :func:`mlflow_client`."""
    from mlflow.tracking import MlflowClient

    if is_remote(tracking_uri):
        bound_http_retries()
    mlflow_client(tracking_uri)
    return MlflowClient(tracking_uri, registry_uri=os.environ.get("MLFLOW_REGISTRY_URI") or tracking_uri)


def _model_versions(client, name: str) -> list:
    """Every version of the registered model ``name`` (none where it does not exist)."""
    safe = name.replace("'", "\\'")
    return list(client.search_model_versions(f"name = '{safe}'"))


@contextlib.contextmanager
def _fluent_store(tracking_uri: str, experiment_id: str) -> Iterator[None]:
    """``MLFLOW_TRACKING_URI`` and ``MLFLOW_EXPERIMENT_ID`` for the block, then as they
    were: ``mlflow.pytorch.log_model`` finds its store and the logged model's experiment
    only through MLflow's process-wide settings, and this project sets none of them."""
    names = {"MLFLOW_TRACKING_URI": tracking_uri, "MLFLOW_EXPERIMENT_ID": experiment_id}
    # log_model downloads what it logged with a tqdm bar, redrawn by \r into any log
    names["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = os.environ.get("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    before = {name: os.environ.get(name) for name in names}
    os.environ.update(names)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def _quiet(logger: str) -> Iterator[None]:
    """Only errors from ``logger`` in the block (``mlflow.pytorch`` warns of the pickle
    format on every save; :func:`register_model` says why it is the one chosen)."""
    target = logging.getLogger(logger)
    level = target.level
    target.setLevel(logging.ERROR)
    try:
        yield
    finally:
        target.setLevel(level)


def _requirement(package: str) -> str | None:
    """``package==<installed version>``, or ``None`` where it is not installed."""
    from importlib import metadata

    try:
        return f"{package}=={metadata.version(package)}"
    except metadata.PackageNotFoundError:
        return None


@dataclasses.dataclass
class _Outage:
    """What this process knows of one tracking URI's failures."""

    down_until: float | None = None  # monotonic time; None: the store answers
    warned_at: float | None = None
    dropped: int = 0


#: Per tracking URI, shared by the trackers and run ends of this process.
_OUTAGES: dict[str, _Outage] = {}


def _guarded(tracking_uri: str, what: str, call: Callable[[], Any], always_try: bool = False) -> None:
    """Run one tracking call: retried on a transient failure (a connection, a timeout,
    a 5xx or 429 answer), dropped on any other MLflow error; a dropped call is counted
    and warned about (:func:`_report`). While the URI is down, calls are dropped without
    trying until :data:`RETRY_AFTER_S` has passed (``always_try``: the run's end, which
    always tries), and the first one after that tries only once."""
    outage = _OUTAGES.setdefault(tracking_uri, _Outage())
    if not always_try and outage.down_until is not None and time.monotonic() < outage.down_until:
        outage.dropped += 1
        return
    attempts = LOG_ATTEMPTS if (outage.down_until is None or always_try) else 1
    for attempt in range(attempts):
        try:
            call()
        except tracking_errors() as exc:
            if not is_transient(exc):
                outage.dropped += 1
                _report(tracking_uri, outage, what, exc, attempt + 1)
                return
            if attempt + 1 == attempts:
                outage.dropped += 1
                outage.down_until = time.monotonic() + RETRY_AFTER_S
                _report(tracking_uri, outage, what, exc, attempts)
                return
            time.sleep(LOG_BACKOFF_S * 2**attempt)
        else:
            if outage.down_until is not None:
                log.info("MLflow tracking at %s answers again; %d tracking calls were dropped meanwhile", tracking_uri, outage.dropped)
                outage.down_until, outage.dropped = None, 0
            return


def _report(tracking_uri: str, outage: _Outage, what: str, exc: BaseException, tries: int) -> None:
    """Warn of a dropped call, or only log it at INFO where a warning for this URI was
    given less than :data:`WARN_EVERY_S` ago."""
    now = time.monotonic()
    quiet = outage.warned_at is not None and now - outage.warned_at < WARN_EVERY_S
    lines = str(exc).strip().splitlines()
    detail = lines[0][:200] if lines else ""
    log.log(
        logging.INFO if quiet else logging.WARNING,
        "MLflow tracking at %s: %s failed %d time(s) (%s: %s); dropped, the work goes on "
        "(%d tracking calls dropped so far; at most one such warning per %g s)",
        tracking_uri,
        what,
        tries,
        type(exc).__name__,
        detail,
        outage.dropped,
        WARN_EVERY_S,
    )
    if not quiet:
        outage.warned_at = now


def tracking_errors() -> tuple[type[BaseException], ...]:
    """What a tracking call raises when the store fails: MLflow's errors (its HTTP
    client wraps connection errors and timeouts in them), requests' and the OS's."""
    import requests
    from mlflow.exceptions import MlflowException

    return (MlflowException, requests.RequestException, OSError)


def is_transient(exc: BaseException) -> bool:
    """A failure that a retry may get past: anything but an MLflow error that maps to
    a 4xx answer other than 408 (timeout) and 429 (too many requests)."""
    from mlflow.exceptions import MlflowException

    if not isinstance(exc, MlflowException):
        return True
    status = exc.get_http_status_code()
    return status >= 500 or status in (408, 429)


def _param_value(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (list, tuple, dict)) else str(value)
    return text[:MAX_PARAM_LENGTH]


def _metric_key(key: str) -> str:
    """MLflow allows ``/`` in metric names, not ``:`` or spaces."""
    return "".join(c if c.isalnum() or c in "_-./" else "_" for c in key)
