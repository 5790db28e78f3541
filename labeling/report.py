"""What a labelling job shows in MLflow: uncertainty histograms and sample maps.

Histograms are kept per scene in the label set's manifest (counts over fixed
``log10 U`` bins), so the whole set's histogram is complete however many runs it took.

Example:
    >>> counts = uncertainty_histogram(np.array([[1e-4, 0.5], [10.0, np.inf]]))
    >>> len(counts) == len(HISTOGRAM_EDGES) + 1, counts[0], counts[-1], sum(counts)
    (True, 1, 1, 4)
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

#: Bin edges of ``log10 U``: U from 1e-3 to 1e5 depth-units², 0.25 decades a bin.
HISTOGRAM_EDGES = tuple(np.round(np.arange(-3.0, 5.0 + 1e-9, 0.25), 2).tolist())


def uncertainty_histogram(uncertainty: np.ndarray) -> list[int]:
    """Counts of ``log10 U``: ``[below the first edge (or U <= 0), one per bin, at or
    above the last edge (or not finite)]`` -- ``len(HISTOGRAM_EDGES) + 1`` entries."""
    values = np.asarray(uncertainty, dtype=np.float64).reshape(-1)
    finite = np.isfinite(values) & (values > 0)
    logs = np.log10(values[finite])
    edges = np.asarray(HISTOGRAM_EDGES)
    inner, _ = np.histogram(logs, bins=edges)
    below = int((logs < edges[0]).sum()) + int((np.isfinite(values) & (values <= 0)).sum())
    above = int((logs >= edges[-1]).sum()) + int((~np.isfinite(values)).sum())
    inner[-1] -= int((logs == edges[-1]).sum())  # np.histogram closes the last bin
    return [below, *map(int, inner), above]


def total_histogram(records: Mapping[str, Mapping]) -> list[int]:
    """The sum of the scenes' histograms (manifest records with ``u_hist``)."""
    total = np.zeros(len(HISTOGRAM_EDGES) + 1, dtype=np.int64)
    for record in records.values():
        if "u_hist" in record:
            total += np.asarray(record["u_hist"], dtype=np.int64)
    return total.tolist()


def histogram_figure(counts: Sequence[int], title: str) -> np.ndarray:
    """An RGB ``(H, W, 3)`` uint8 bar chart of a histogram (matplotlib's Agg canvas, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    edges = np.asarray(HISTOGRAM_EDGES)
    figure = Figure(figsize=(6, 3), dpi=100)
    canvas = FigureCanvasAgg(figure)
    axis = figure.add_subplot()
    axis.bar(edges[:-1], counts[1:-1], width=np.diff(edges), align="edge", color="#3a6ea5")
    axis.set_xlabel("log10 U (Eq. 10)")
    axis.set_ylabel("pixels")
    axis.set_title(f"{title}  (below: {counts[0]}, above/non-finite: {counts[-1]})", fontsize=9)
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def map_images(depth: np.ndarray, uncertainty: np.ndarray, mask: np.ndarray, depth_range: tuple[float, float]) -> dict[str, np.ndarray]:
    """PNG-ready maps of one label: depth over its hypothesis range, ``log U`` over
    its own robust range, the certain mask. Colour maps of :mod:`umvs.eval.plots`
    where it is installed, else grey ``(h, w)`` maps in [0, 1].

    Example:
        >>> maps = map_images(np.full((2, 3), 500.0), np.ones((2, 3)), np.ones((2, 3), bool), (425.0, 935.0))
        >>> sorted(maps), maps["mask"].shape[:2]
        (['depth', 'mask', 'uncertainty'], (2, 3))
    """
    low, high = depth_range
    log_u = np.log(np.where(np.asarray(uncertainty) > 0, uncertainty, np.nan))
    mask_image = np.asarray(mask, dtype=np.float32)
    try:
        from umvs.eval.plots import DEPTH_CMAP, UNCERTAINTY_CMAP, colorize
    except ImportError:  # the evaluation package is optional here
        finite = log_u[np.isfinite(log_u)]
        u_low, u_high = np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0)
        return {
            "depth": np.clip((depth - low) / max(high - low, 1e-12), 0.0, 1.0).astype(np.float32),
            "uncertainty": np.nan_to_num(np.clip((log_u - u_low) / max(u_high - u_low, 1e-12), 0.0, 1.0), nan=1.0).astype(np.float32),
            "mask": mask_image,
        }
    return {
        "depth": colorize(depth, vmin=low, vmax=high, cmap=DEPTH_CMAP),
        "uncertainty": colorize(log_u, cmap=UNCERTAINTY_CMAP),
        "mask": mask_image,
    }
