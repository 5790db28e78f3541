"""Evaluation of U-MVS: depth-map metrics, filtering and fusion into point clouds,
DTU-style accuracy / completeness, uncertainty sparsification (AUSE) and plots.

The functions return plain dicts and write files; recording them (MLflow) is the job
layer's business. Submodules: :mod:`~umvs.eval.depth_metrics`,
:mod:`~umvs.eval.fusion`, :mod:`~umvs.eval.pointcloud`, :mod:`~umvs.eval.uncertainty`,
:mod:`~umvs.eval.plots`. The names below are imported from them on first use, so that
``import umvs.eval.depth_metrics`` (e.g. in a training loop's validation) does not load
open3d and matplotlib.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "depth_errors": "depth_metrics",
    "DTUMetricConfig": "config",
    "cloud_to_cloud": "pointcloud",
    "dtu_metrics": "pointcloud",
    "evaluate_ply": "pointcloud",
    "FusionConfig": "config",
    "FusionView": "fusion",
    "fuse_scene": "fusion",
    "fuse_views": "fusion",
    "colorize": "plots",
    "depth_panel": "plots",
    "plot_sparsification": "plots",
    "sparsification": "uncertainty",
    "sparsification_from_maps": "uncertainty",
}

__all__ = [
    "DTUMetricConfig",
    "FusionConfig",
    "FusionView",
    "cloud_to_cloud",
    "colorize",
    "depth_errors",
    "depth_panel",
    "dtu_metrics",
    "evaluate_ply",
    "fuse_scene",
    "fuse_views",
    "plot_sparsification",
    "sparsification",
    "sparsification_from_maps",
]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'umvs.eval' has no attribute {name!r}")
    return getattr(importlib.import_module(f"umvs.eval.{_EXPORTS[name]}"), name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
