"""MLflow tracking for training stages, kept at the edge of the library.

The driver opens (or, on resume, finds again) the stage's run and logs the whole config
as params; rank 0 of the workers logs metrics, PNG maps and checkpoints to that run
through :class:`MLflowTracker`; every other rank gets a :class:`NullTracker`.
Everything goes through ``MlflowClient`` with an explicit run id, so nothing depends on
MLflow's process-global "active run".

Local default: a SQLite store with a project-local artifact folder
(:func:`local_tracking_uri`); any tracking URI (an MLflow server) works the same. A new
SQLite store starts as a copy of an empty, migrated one kept per MLflow version in the
user's cache (:func:`mlflow_client`): MLflow would otherwise run its schema migrations
for every new store.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from umvs.config import flatten

log = logging.getLogger(__name__)

#: Tag names that link runs: the lineage flow run → stage-1 run → label set → stage-3 run.
TAG_RUN_NAME = "umvs.run_name"
TAG_STAGE = "umvs.stage"
TAG_PARENT = "mlflow.parentRunId"

#: MLflow's limit on a param value's length.
MAX_PARAM_LENGTH = 6000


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
        _create_sqlite_store(Path(path).absolute())
    return MlflowClient(tracking_uri)


def _create_sqlite_store(db: Path) -> None:
    """Put a copy of the empty migrated store at ``db`` unless a file is there. The
    copy lands under a temp name and is hard-linked into place, so a store another
    process created meanwhile is never overwritten; where that fails, MLflow creates
    the store itself."""
    if db.exists() or not db.parent.is_dir():
        return
    try:
        template = _template_store()
        with tempfile.TemporaryDirectory(dir=db.parent, prefix=".mlflow-") as tmp:
            copy = Path(tmp) / db.name
            shutil.copyfile(template, copy)
            default_artifacts = (db.parent / "mlartifacts" / "0").as_uri()  # MLflow's Default experiment, beside the store
            with sqlite3.connect(copy) as con:
                con.execute("UPDATE experiments SET artifact_location = ? WHERE experiment_id = 0", (default_artifacts,))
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
    tracking_uri: str, experiment: str, run_name: str, stage: str, params: dict, tags: dict | None = None, parent_run_id: str | None = None
) -> str:
    """The run id of the stage ``run_name``: an unfinished or finished run with that
    name is reused (resume), else a new one is created with ``params`` logged."""
    from mlflow.entities import Param, RunTag

    client = mlflow_client(tracking_uri)
    experiment_id = ensure_experiment(tracking_uri, experiment)
    existing = client.search_runs(
        [experiment_id], filter_string=f"tags.`{TAG_RUN_NAME}` = '{run_name}' and tags.`{TAG_STAGE}` = '{stage}'", max_results=1
    )
    if existing:
        run_id = existing[0].info.run_id
        client.update_run(run_id, status="RUNNING")
        return run_id
    all_tags = {TAG_RUN_NAME: run_name, TAG_STAGE: stage, "mlflow.runName": run_name, **(tags or {})}
    if parent_run_id:
        all_tags[TAG_PARENT] = parent_run_id
    run = client.create_run(experiment_id, tags=all_tags, run_name=run_name)
    flat = [Param(k[:250], _param_value(v)) for k, v in sorted(flatten(params).items())]
    for start in range(0, len(flat), 100):  # MLflow takes at most 100 params a batch
        client.log_batch(
            run.info.run_id, params=flat[start : start + 100], tags=[RunTag(k, str(v)) for k, v in ({} if start else all_tags).items()]
        )
    return run.info.run_id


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
    from mlflow.tracking import MlflowClient

    MlflowClient(tracking_uri).set_terminated(run_id, status=status)


class NullTracker:
    """Tracks nothing (ranks other than 0, or no tracking URI)."""

    run_id: str | None = None

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        pass

    def log_image(self, image: np.ndarray, artifact_file: str) -> None:
        pass

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        pass

    def log_dict(self, content: dict, artifact_file: str) -> None:
        pass

    def set_tags(self, tags: dict[str, Any]) -> None:
        pass


class MLflowTracker(NullTracker):
    """Logs to one existing run through ``MlflowClient``."""

    def __init__(self, tracking_uri: str, run_id: str):
        from mlflow.tracking import MlflowClient

        self.client = MlflowClient(tracking_uri)
        self.run_id = run_id
        self._run: str = run_id  # the run every call logs to (never None here)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [Metric(_metric_key(k), float(v), now, int(step)) for k, v in metrics.items() if np.isfinite(v)]
        for start in range(0, len(batch), 1000):
            self.client.log_batch(self._run, metrics=batch[start : start + 1000])

    def log_image(self, image: np.ndarray, artifact_file: str) -> None:
        from umvs.io.images import write_image

        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / Path(artifact_file).name
            write_image(path, image)
            parent = str(Path(artifact_file).parent)
            self.client.log_artifact(self._run, str(path), None if parent == "." else parent)

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self._run, str(path), artifact_path)

    def log_dict(self, content: dict, artifact_file: str) -> None:
        self.client.log_text(self._run, json.dumps(content, indent=2, sort_keys=True, default=str), artifact_file)

    def set_tags(self, tags: dict[str, Any]) -> None:
        for key, value in tags.items():
            self.client.set_tag(self._run, key, str(value))


def _param_value(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (list, tuple, dict)) else str(value)
    return text[:MAX_PARAM_LENGTH]


def _metric_key(key: str) -> str:
    """MLflow allows ``/`` in metric names, not ``:`` or spaces."""
    return "".join(c if c.isalnum() or c in "_-./" else "_" for c in key)
