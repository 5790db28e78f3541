"""Labels written where they are made.

An actor labels one view and writes it at once to the label set's staging area,
``<root>/.staging/scene=<scene>/<ref_view:08d>.npz`` (atomically: temp name, then
rename); only a small row of figures goes back to the driver. When every view of a
scene is staged, the driver starts :func:`finalize_scene` on a worker: it reads the
staged views, writes the scene's Parquet file (:func:`umvs.io.labelset.write_scene`,
the same bytes as a file written from the rows in one process), removes the staged
views and returns the manifest record. The driver then commits only that record.

The staging area belongs to the running job: a resumed job removes it
(:func:`clear_staging`) and labels every uncommitted scene again.
"""

from __future__ import annotations

import io
import os
import socket
import time
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from labeling.report import uncertainty_histogram
from umvs.errors import DatasetFormatError
from umvs.io import labelset, storage

__all__ = ["STAGING_DIR", "clear_staging", "finalize_scene", "stage_view", "staged_view_path"]

#: The staging area's folder in a label set (a dot name: no reader lists it).
STAGING_DIR = ".staging"
#: Arrays of one staged view: the four maps ``(h, w)`` and ``src_views (S,)``.
_ARRAYS = ("depth", "uncertainty", "aleatoric_var", "certain_mask", "src_views")
#: Scalars of one staged view.
_SCALARS = ("ref_view", "view_seed", "depth_min", "depth_max")


def _staged_scene(root: str | Path, scene: str) -> Path | str:
    return storage.join(root, STAGING_DIR, f"scene={scene}")


def staged_view_path(root: str | Path, scene: str, ref_view: int) -> Path | str:
    return storage.join(_staged_scene(root, scene), f"{int(ref_view):08d}.npz")


def stage_view(root: str | Path, scene: str, row: Mapping[str, Any]) -> Path | str:
    """Write one labelled view (``row`` with the maps as arrays and the scalars of
    :data:`_SCALARS`) to the staging area (the label set's filesystem), atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, **{name: np.asarray(row[name]) for name in _ARRAYS + _SCALARS})
    return storage.write_bytes(staged_view_path(root, scene, int(row["ref_view"])), buffer.getvalue())


def finalize_scene(root: str, scene: str, ref_views: list[int], label: Mapping[str, Any], checkpoint_hash: str) -> dict[str, Any]:
    """Write scene ``scene``'s Parquet file from its staged views ``ref_views`` and
    return ``{"record": its manifest record (with the uncertainty histogram and
    the writer), "stats": figures for tracking}``. Runs on a worker; the staged views
    are removed once the file is in place.

    Raises:
        DatasetFormatError: a staged view is missing or unreadable.
    """
    started = time.perf_counter()
    views = [_read_staged(root, scene, view) for view in ref_views]
    shapes = sorted({tuple(v["depth"].shape) for v in views})
    if len(shapes) != 1:
        raise DatasetFormatError(f"scene {scene}", "images of one size in a scene (label maps share one (h, w))", found=str(shapes))
    labels = labelset.SceneLabels.from_maps(
        scene,
        ref_view=[int(v["ref_view"]) for v in views],
        src_views=np.stack([v["src_views"].astype(np.int64) for v in views]),
        depth=np.stack([v["depth"] for v in views]),
        uncertainty=np.stack([v["uncertainty"] for v in views]),
        aleatoric_var=np.stack([v["aleatoric_var"] for v in views]),
        certain_mask=np.stack([v["certain_mask"] for v in views]).astype(bool),
        xi=float(label["xi"]),
        depth_min=[float(v["depth_min"]) for v in views],
        depth_max=[float(v["depth_max"]) for v in views],
        T=int(label["T"]),
        seed=int(label["seed"]),
        view_seed=[int(v["view_seed"]) for v in views],
        checkpoint_hash=checkpoint_hash,
    )
    record = labelset.write_scene(root, labels)
    record.update(u_hist=uncertainty_histogram(labels.uncertainty), written_by=f"{socket.gethostname()}:{os.getpid()}")
    storage.remove(_staged_scene(root, scene))
    finite = np.isfinite(labels.uncertainty)
    stats = {
        "scene_views": len(labels),
        "scene_mean_uncertainty": float(labels.uncertainty[finite].mean()) if finite.any() else float("nan"),
        "scene_certain_fraction": float(labels.certain_mask.mean()),
        "scene_mean_aleatoric_var": float(labels.aleatoric_var.mean()),
        "scene_write_s": time.perf_counter() - started,
    }
    return {"record": record, "stats": stats}


def clear_staging(root: str | Path) -> bool:
    """Remove the staging area a stopped job left; True if there was one."""
    folder = storage.join(root, STAGING_DIR)
    if not storage.exists(folder):
        return False
    storage.remove(folder)
    return True


def _read_staged(root: str, scene: str, ref_view: int) -> dict[str, np.ndarray]:
    path = staged_view_path(root, scene, ref_view)
    try:
        with np.load(io.BytesIO(storage.read_bytes(path)), allow_pickle=False) as data:
            return {name: data[name] for name in _ARRAYS + _SCALARS}
    except FileNotFoundError:
        raise DatasetFormatError(path, f"the staged labels of scene {scene}, view {ref_view}", found="no such file") from None
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DatasetFormatError(path, "a staged view (.npz of maps and scalars)", found=f"{type(exc).__name__}: {exc}") from None
