"""PNG renderings for reports: colour-mapped depth, error and uncertainty maps, a
side-by-side panel per view, the sparsification plot, fusion's trade-off and loss curves.

Images are ``uint8 (H, W, 3)`` RGB arrays; files are written atomically. Plots use
matplotlib's Agg canvas directly: no pyplot, so no global backend is switched.

Example:
    >>> import numpy as np
    >>> rgb = colorize(np.array([[0.0, 1.0], [2.0, np.nan]]), vmin=0, vmax=2)
    >>> rgb.shape, rgb.dtype, rgb[1, 1].tolist()
    ((2, 2, 3), dtype('uint8'), [0, 0, 0])
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from umvs.errors import ShapeError, UMVSError
from umvs.eval.depth_metrics import _as_array
from umvs.eval.tradeoff import Measure
from umvs.io.atomic import atomic_path
from umvs.io.images import write_image

__all__ = [
    "DEPTH_CMAP",
    "ERROR_CMAP",
    "UNCERTAINTY_CMAP",
    "colorize",
    "depth_panel",
    "error_map",
    "plot_loss_curves",
    "plot_sparsification",
    "plot_tradeoff",
    "save_png",
]

#: Colour maps: perceptually uniform, and different per quantity so tiles can't be confused.
DEPTH_CMAP = "viridis"
ERROR_CMAP = "inferno"
UNCERTAINTY_CMAP = "magma"

#: Automatic colour ranges span these percentiles of the valid values (robust to outliers).
AUTO_RANGE_PERCENTILES = (2.0, 98.0)

#: Colour of pixels without a value (no depth, masked out).
INVALID_RGB = (0, 0, 0)

#: White gap between the tiles of a panel, in pixels.
PANEL_GAP_PX = 2

#: Size (inches) and resolution of the sparsification plot.
PLOT_SIZE_IN = (5.0, 4.0)
PLOT_DPI = 120

#: Axis labels of the scores a trade-off plot can show.
SCORE_LABELS = {
    "accuracy": "DTU accuracy (mm)",
    "completeness": "DTU completeness (mm)",
    "hull_consistency": "visual-hull consistency",
    "mask_coverage": "mask coverage",
    "num_points": "points",
}

#: Size (inches) of one stage's axes in the loss-curve plot.
LOSS_AXES_IN = (3.2, 2.6)


def colorize(
    values: Any,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = DEPTH_CMAP,
    mask: Any = None,
    invalid_rgb: tuple[int, int, int] = INVALID_RGB,
) -> np.ndarray:
    """Map ``values (H, W)`` through a matplotlib colour map to ``uint8 (H, W, 3)``.

    Non-finite values and pixels outside ``mask`` get ``invalid_rgb``. ``vmin`` /
    ``vmax`` default to the :data:`AUTO_RANGE_PERCENTILES` of the valid values.
    """
    array = _as_array(values)
    if array.ndim != 2:
        raise ShapeError("values", "(H, W)", array.shape)
    valid = np.isfinite(array)
    if mask is not None:
        mask_np = _as_array(mask).astype(bool)
        if mask_np.shape != array.shape:
            raise ShapeError("mask", f"the shape of values {array.shape}", mask_np.shape)
        valid &= mask_np
    low, high = _value_range(array[valid], vmin, vmax)
    scaled = np.clip((np.where(valid, array, low) - low) / max(high - low, 1e-12), 0.0, 1.0)
    rgba = matplotlib.colormaps[cmap](scaled)
    rgb = (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~valid] = invalid_rgb
    return rgb


def error_map(pred: Any, gt: Any, mask: Any = None, vmax: float | None = None, cmap: str = ERROR_CMAP) -> np.ndarray:
    """``|pred - gt|`` coloured from 0 to ``vmax`` (default: the 98th percentile);
    pixels without ground truth or outside ``mask`` are :data:`INVALID_RGB`."""
    pred_np, gt_np = _as_array(pred), _as_array(gt)
    if pred_np.shape != gt_np.shape:
        raise ShapeError("gt", f"the shape of pred {pred_np.shape}", gt_np.shape)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt_np) & (gt_np > 0)
    error = np.where(valid, np.abs(pred_np - gt_np), np.nan)
    return colorize(error, 0.0, vmax, cmap, mask)


def depth_panel(
    image: Any,
    depth_pred: Any,
    depth_gt: Any = None,
    uncertainty: Any = None,
    mask: Any = None,
    *,
    depth_range: tuple[float, float] | None = None,
    error_max: float | None = None,
) -> np.ndarray:
    """Tiles side by side at the depth map's resolution ``(h, w)``: the image, the
    predicted depth, then (with ``depth_gt``) the ground truth and the error map, then
    (with ``uncertainty``) the uncertainty.

    Args:
        image: ``(H, W, 3)`` float in [0, 1] or uint8, any resolution (resized to ``(h, w)``).
        depth_pred: ``(h, w)``; ``depth_gt``, ``uncertainty``, ``mask``: ``(h, w)`` or None.
        mask: pixels to show in the prediction, error and uncertainty tiles (e.g. the
            fusion filter); the others are :data:`INVALID_RGB`.
        depth_range: colour range of both depth tiles; default from the ground truth
            (or the prediction without it).

    Returns:
        ``uint8 (h, k*w + (k-1)*PANEL_GAP_PX, 3)``.
    """
    pred = _as_array(depth_pred)
    if pred.ndim != 2:
        raise ShapeError("depth_pred", "(h, w)", pred.shape)
    height, width = pred.shape
    pred_valid = np.isfinite(pred) & (pred > 0)
    if depth_range is None:
        reference = pred[pred_valid] if depth_gt is None else _valid_values(_as_array(depth_gt))
        depth_range = _value_range(reference, None, None)
    tiles = [_image_tile(image, height, width), colorize(np.where(pred_valid, pred, np.nan), *depth_range, DEPTH_CMAP, mask)]
    if depth_gt is not None:
        gt = _as_array(depth_gt)
        if gt.shape != pred.shape:
            raise ShapeError("depth_gt", f"the shape of depth_pred {pred.shape}", gt.shape)
        tiles.append(colorize(np.where(gt > 0, gt, np.nan), *depth_range, DEPTH_CMAP))
        tiles.append(error_map(pred, gt, mask, error_max))
    if uncertainty is not None:
        unc = _as_array(uncertainty)
        if unc.shape != pred.shape:
            raise ShapeError("uncertainty", f"the shape of depth_pred {pred.shape}", unc.shape)
        tiles.append(colorize(unc, None, None, UNCERTAINTY_CMAP, mask))
    gap = np.full((height, PANEL_GAP_PX, 3), 255, dtype=np.uint8)
    row = [tiles[0]]
    for tile in tiles[1:]:
        row += [gap, tile]
    return np.concatenate(row, axis=1)


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write a ``uint8 (H, W, 3)`` image as PNG (atomically)."""
    if Path(path).suffix.lower() != ".png":
        raise UMVSError(f"{path}: expected a .png file name")
    return write_image(path, rgb)


def plot_sparsification(
    results: Mapping[str, Any],
    path: str | os.PathLike,
    title: str | None = None,
) -> Path:
    """Plot sparsification curves as a PNG (the paper-style uncertainty figure).

    Args:
        results: one :func:`umvs.eval.uncertainty.sparsification` result, or a mapping
            ``label -> result`` to compare several uncertainties. Each is drawn solid
            with its oracle dashed in the same colour and the random curve dotted; the
            legend gives AUSE.
    """
    named = {"uncertainty": results} if "curve" in results else dict(results)
    if not named:
        raise UMVSError("plot_sparsification: expected at least one sparsification result")
    figure = Figure(figsize=PLOT_SIZE_IN, dpi=PLOT_DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    colors = matplotlib.colormaps["tab10"].colors  # type: ignore[attr-defined]  # a ListedColormap
    drawn_oracles: list[np.ndarray] = []
    for index, (label, result) in enumerate(named.items()):
        color = colors[index % len(colors)]
        percent = 100.0 * np.asarray(result["fractions"])
        axes.plot(percent, result["curve"], color=color, label=f"{label} (AUSE {result['ause']:.3g})")
        oracle = np.asarray(result["oracle"])
        if not any(o.shape == oracle.shape and np.allclose(o, oracle) for o in drawn_oracles):  # same errors: one oracle
            axes.plot(percent, oracle, color=color, linestyle="--", label=f"{label} oracle" if len(named) > 1 else "oracle")
            drawn_oracles.append(oracle)
        if index == 0:
            axes.plot(percent, result["random"], color="grey", linestyle=":", label="random")
    first = next(iter(named.values()))
    unit = "normalised " if first.get("normalized") else ""
    axes.set_xlabel("pixels removed (%)")
    axes.set_ylabel(f"{unit}{first.get('metric', 'mae').upper()} of the remaining pixels")
    axes.set_xlim(0, 100)
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    if title:
        axes.set_title(title)
    figure.tight_layout()
    if Path(path).suffix.lower() != ".png":
        raise UMVSError(f"{path}: expected a .png file name")
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return Path(path)


def plot_tradeoff(
    curves: Mapping[str, Any],
    path: str | os.PathLike,
    accuracy: Measure | None,
    completeness: Measure | None,
    title: str | None = None,
) -> Path:
    """Plot each model's clouds at several fusion settings as one line, completeness
    across and accuracy up, both axes turned so that up and right are better (DTU's
    distances run downwards), each point labelled with its confidence drop, as a PNG.

    Args:
        curves: ``model -> [{"drop": share, <score>: value, ...}, ...]``
            (:func:`jobs.evaluate.pool_tradeoff`); a point without both scores is left out.
        accuracy, completeness: the scores drawn; ``None`` (no score of accuracy, e.g.
            no ground truth and no masks): the point count against the drop instead.
    """
    if not curves:
        raise UMVSError("plot_tradeoff: expected at least one model's curve")
    if Path(path).suffix.lower() != ".png":
        raise UMVSError(f"{path}: expected a .png file name")
    figure = Figure(figsize=PLOT_SIZE_IN, dpi=PLOT_DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    colors = matplotlib.colormaps["tab10"].colors  # type: ignore[attr-defined]  # a ListedColormap
    x_key, y_key = ("drop", "num_points") if accuracy is None or completeness is None else (completeness.key, accuracy.key)
    for index, (model, curve) in enumerate(curves.items()):
        points = [(entry[x_key], entry[y_key], entry["drop"]) for entry in curve if x_key in entry and y_key in entry]
        if x_key == "drop":
            points = [(100.0 * x, y, drop) for x, y, drop in points]
        if not points:
            continue
        xs, ys, drops = zip(*sorted(points))
        axes.plot(xs, ys, marker="o", color=colors[index % len(colors)], label=model)
        if x_key != "drop":
            for x, y, drop in zip(xs, ys, drops):
                axes.annotate(f"{drop:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize="x-small")
    if x_key == "drop":
        axes.set_xlabel("pixels the confidence test drops per view (%)")
        axes.set_ylabel(SCORE_LABELS["num_points"])
    else:
        assert accuracy is not None and completeness is not None
        axes.set_xlabel(SCORE_LABELS.get(completeness.key, completeness.key) + ("" if completeness.higher_is_better else ", axis reversed"))
        axes.set_ylabel(SCORE_LABELS.get(accuracy.key, accuracy.key) + ("" if accuracy.higher_is_better else ", axis reversed"))
        if not completeness.higher_is_better:
            axes.invert_xaxis()
        if not accuracy.higher_is_better:
            axes.invert_yaxis()
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small", title="labels: confidence drop; up, right: better" if x_key != "drop" else None, title_fontsize="x-small")
    if title:
        axes.set_title(title)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return Path(path)


def plot_loss_curves(
    curves: Mapping[str, tuple[Any, Any]], path: str | os.PathLike, ylabel: str = "loss", xlabel: str | Mapping[str, str] = "step"
) -> Path:
    """Plot one training curve per stage, each in its own axes (stages' losses differ
    in scale), side by side, as a PNG.

    Args:
        curves: ``stage -> (steps (K,), values (K,))``; a stage with no value is drawn
            as empty axes titled "no values".
        xlabel: the x axis' label, or ``stage -> label`` (default "step").
    """
    if not curves:
        raise UMVSError("plot_loss_curves: expected at least one stage's curve")
    if Path(path).suffix.lower() != ".png":
        raise UMVSError(f"{path}: expected a .png file name")
    figure = Figure(figsize=(LOSS_AXES_IN[0] * len(curves), LOSS_AXES_IN[1]), dpi=PLOT_DPI)
    FigureCanvasAgg(figure)
    for index, (stage, (steps, values)) in enumerate(curves.items()):
        axes = figure.add_subplot(1, len(curves), index + 1)
        steps_np, values_np = np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64)
        if steps_np.shape != values_np.shape or steps_np.ndim != 1:
            raise ShapeError(f"{stage} values", f"the shape of its steps {steps_np.shape}", values_np.shape)
        if len(values_np):
            axes.plot(steps_np, values_np, marker="." if len(values_np) < 20 else None)
            if len(values_np) == 1:  # matplotlib would span +-0.05 around a single step
                axes.set_xlim(steps_np[0] - 1, steps_np[0] + 1)
                axes.set_xticks([steps_np[0]])
            axes.set_title(stage, fontsize="medium")
        else:
            axes.set_title(f"{stage}: no values", fontsize="medium")
        axes.set_xlabel(xlabel if isinstance(xlabel, str) else xlabel.get(stage, "step"))
        if index == 0:
            axes.set_ylabel(ylabel)
        axes.grid(alpha=0.3)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return Path(path)


# --------------------------------------------------------------------------- helpers


def _image_tile(image: Any, height: int, width: int) -> np.ndarray:
    array = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ShapeError("image", "(H, W, 3)", array.shape)
    if array.dtype != np.uint8:
        array = (np.clip(np.nan_to_num(array.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if array.shape[:2] != (height, width):
        shrinking = array.shape[0] > height
        array = cv2.resize(array, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    return array


def _valid_values(array: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return array[np.isfinite(array) & (array > 0)]


def _value_range(values: np.ndarray, vmin: float | None, vmax: float | None) -> tuple[float, float]:
    if values.size:
        low_auto, high_auto = np.percentile(values, AUTO_RANGE_PERCENTILES)
    else:
        low_auto, high_auto = 0.0, 1.0
    low = float(low_auto) if vmin is None else float(vmin)
    high = float(high_auto) if vmax is None else float(vmax)
    if high <= low and (vmin is None or vmax is None):
        high = low + 1.0  # a constant map: any range shows it in one colour
    return low, high
