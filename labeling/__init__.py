"""Pseudo-labelling on Ray Data (stage 2 of U-MVS): MC-Dropout over every
``(scene, reference view)`` of a dataset, sharded over an actor pool, committed scene
by scene into a versioned, resumable Parquet label set (format:
:mod:`umvs.io.labelset`).

* :func:`run_label_job` -- the job (``umvs label``), :class:`LabelJobResult`;
* :class:`LabelJobConfig`, :class:`LabelTracking` -- its options (torch-free:
  :mod:`labeling.config`);
* :func:`resolve_checkpoint`, :func:`load_label_model` -- the stage-1 model from a
  path or an MLflow run, loaded strictly;
* :class:`LabelConfig`, :class:`MCLabeler`, :func:`label_sample`, :func:`view_seed`
  -- the per-view work, also usable without Ray.

Nothing here runs at import time, and the names below are imported from their modules
when first used, so ``import labeling.config`` loads neither torch nor Ray.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from umvs.lazy import lazy_exports

if TYPE_CHECKING:
    from labeling.compute import LabelConfig, MCLabeler, label_sample, view_seed
    from labeling.config import LabelJobConfig, LabelTracking
    from labeling.job import CRASH_EXIT_CODE, LabelJobResult, label_dataset_config, label_identity, run_label_job
    from labeling.model import LabelModel, ResolvedCheckpoint, load_label_model, resolve_checkpoint

#: Exported name -> the submodule that defines it.
_EXPORTS = {
    "CRASH_EXIT_CODE": "job",
    "LabelConfig": "compute",
    "LabelJobConfig": "config",
    "LabelJobResult": "job",
    "LabelModel": "model",
    "LabelTracking": "config",
    "MCLabeler": "compute",
    "ResolvedCheckpoint": "model",
    "label_dataset_config": "job",
    "label_identity": "job",
    "label_sample": "compute",
    "load_label_model": "model",
    "resolve_checkpoint": "model",
    "run_label_job": "job",
    "view_seed": "compute",
}

__all__ = [
    "CRASH_EXIT_CODE",
    "LabelConfig",
    "LabelJobConfig",
    "LabelJobResult",
    "LabelModel",
    "LabelTracking",
    "MCLabeler",
    "ResolvedCheckpoint",
    "label_dataset_config",
    "label_identity",
    "label_sample",
    "load_label_model",
    "resolve_checkpoint",
    "run_label_job",
    "view_seed",
]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
