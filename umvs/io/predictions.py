"""Depth predictions on disk: what inference writes and fusion reads.

Layout (:class:`PredictionLayout`)::

    {out}/{scan}/depth_est/{vid:08d}.pfm      # predicted depth, 0 = none
    {out}/{scan}/confidence/{vid:08d}.pfm     # photometric confidence in [0, 1]
    {out}/{scan}/uncertainty/{vid:08d}.pfm    # optional: the uncertainty U (Eq. 10)
    {out}/mvsnet{N:03d}_l3.ply                # the fused cloud of scan N (DTU's name)

Maps are float32 ``(h, w)`` PFMs; confidence and uncertainty have their depth map's size.

Example:
    >>> PredictionLayout("/out").depth("scan1", 3).as_posix()
    '/out/scan1/depth_est/00000003.pfm'
    >>> PredictionLayout("/out").point_cloud("scan24").as_posix()
    '/out/mvsnet024_l3.ply'
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError, ShapeError
from umvs.io.dtu_eval import result_ply_name
from umvs.io.layouts import scan_number
from umvs.io.pfm import read_pfm, write_pfm

__all__ = [
    "DepthPrediction",
    "PredictionLayout",
    "as_map",
    "read_depth_prediction",
    "read_depth_predictions",
    "write_depth_predictions",
]


@dataclasses.dataclass
class DepthPrediction:
    """One view's network output: ``depth (h, w)`` and optional ``confidence`` and
    ``uncertainty`` of the same shape, float32."""

    depth: np.ndarray
    confidence: np.ndarray | None = None
    uncertainty: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class PredictionLayout:
    """Where predicted depth, confidence, uncertainty and fused clouds live under ``root``."""

    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    def depth(self, scan: str, view: int) -> Path:
        return self.root / scan / "depth_est" / f"{view:08d}.pfm"

    def confidence(self, scan: str, view: int) -> Path:
        return self.root / scan / "confidence" / f"{view:08d}.pfm"

    def uncertainty(self, scan: str, view: int) -> Path:
        return self.root / scan / "uncertainty" / f"{view:08d}.pfm"

    def point_cloud(self, scan: str) -> Path:
        """``mvsnet{N:03d}_l3.ply`` for a scan name with a number (DTU's name), else ``{scan}.ply``."""
        try:
            return self.root / result_ply_name(scan_number(scan))
        except DatasetFormatError:
            return self.root / f"{scan}.ply"

    def views(self, scan: str) -> list[int]:
        """Sorted view ids with a depth map on disk."""
        folder = self.root / scan / "depth_est"
        if not folder.is_dir():
            raise MissingFileError(folder, "a folder of predicted depth maps {vid:08d}.pfm")
        return sorted(int(p.stem) for p in folder.glob("*.pfm") if p.stem.isdigit())


def write_depth_predictions(
    root: str | os.PathLike,
    scan: str,
    view: int,
    depth: Any,
    confidence: Any = None,
    uncertainty: Any = None,
) -> dict[str, Path]:
    """Write one view's ``depth (h, w)`` and optional ``confidence`` / ``uncertainty``
    (same shape; numpy or torch) as PFMs in :class:`PredictionLayout`; returns the paths by kind."""
    layout = PredictionLayout(root)
    depth_np = as_map(depth, "depth")
    paths = {"depth": write_pfm(layout.depth(scan, view), depth_np)}
    for kind, value in (("confidence", confidence), ("uncertainty", uncertainty)):
        if value is not None:
            array = as_map(value, kind)
            if array.shape != depth_np.shape:
                raise ShapeError(kind, f"the depth map's shape {depth_np.shape}", array.shape)
            paths[kind] = write_pfm(getattr(layout, kind)(scan, view), array)
    return paths


def read_depth_predictions(
    root: str | os.PathLike,
    scan: str,
    views: list[int] | None = None,
    *,
    require_confidence: bool = False,
    require_uncertainty: bool = False,
) -> dict[int, DepthPrediction]:
    """Read the predictions of ``views`` (default: every depth map on disk) of one scan.

    Confidence and uncertainty maps are read where they exist; ``require_*`` makes a
    missing one an error. Raises :class:`MissingFileError` naming the file and view,
    :class:`DatasetFormatError` for a map whose size differs from its depth map's.
    """
    layout = PredictionLayout(root)
    views = layout.views(scan) if views is None else list(views)
    if not views:
        raise DatasetFormatError(layout.root / scan / "depth_est", "predicted depth maps {vid:08d}.pfm", found="none")
    return {
        view: read_depth_prediction(root, scan, view, require_confidence=require_confidence, require_uncertainty=require_uncertainty)
        for view in views
    }


def read_depth_prediction(
    root: str | os.PathLike,
    scan: str,
    view: int,
    *,
    require_confidence: bool = False,
    require_uncertainty: bool = False,
    referenced_by: str | os.PathLike | None = None,
) -> DepthPrediction:
    """Read one view's prediction; see :func:`read_depth_predictions`.

    ``referenced_by``: the file that asked for this view (e.g. ``pair.txt``), named in
    the error when a file is missing.
    """
    layout = PredictionLayout(root)
    why = f" ({referenced_by} lists view {view})" if referenced_by is not None else ""
    depth_path = layout.depth(scan, view)
    if not depth_path.is_file():
        raise MissingFileError(depth_path, f"the predicted depth map of view {view} of {scan}{why}")
    depth = read_pfm(depth_path)
    if depth.ndim != 2:
        raise DatasetFormatError(depth_path, "a one-channel (Pf) depth map", found=f"shape {depth.shape}")
    maps: dict[str, np.ndarray | None] = {}
    for kind, needed in (("confidence", require_confidence), ("uncertainty", require_uncertainty)):
        path = getattr(layout, kind)(scan, view)
        if not path.is_file():
            if needed:
                raise MissingFileError(path, f"the {kind} map of view {view} of {scan}{why}")
            maps[kind] = None
            continue
        array = read_pfm(path)
        if array.shape != depth.shape:
            raise DatasetFormatError(
                path, f"a {kind} map of its depth map's size {depth.shape[1]}x{depth.shape[0]}", found=f"shape {array.shape}"
            )
        maps[kind] = array
    return DepthPrediction(depth, maps["confidence"], maps["uncertainty"])


def as_map(value: Any, name: str) -> np.ndarray:
    """``value`` (a numpy array, or a tensor: anything with ``.detach()``) as a float32
    ``(H, W)`` array; :class:`ShapeError` naming ``name`` for any other shape."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    array = np.asarray(value, dtype=np.float32)
    if array.ndim != 2:
        raise ShapeError(name, "(H, W)", array.shape)
    return array
