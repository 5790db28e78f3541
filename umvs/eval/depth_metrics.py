"""Depth-map errors against ground truth, in scene units and in depth-plane intervals.

Valid pixels have ground truth (``gt > 0``, finite) inside the optional ``mask``. A batch
``(B, H, W)`` is pooled: every valid pixel counts once (not a mean of per-map means).

Example:
    >>> import numpy as np
    >>> gt = np.full((2, 3), 500.0); gt[0, 0] = 0.0          # one pixel without GT
    >>> pred = gt + np.array([[9.0, 1.0, 3.0], [1.0, 5.0, 1.0]])
    >>> m = depth_errors(pred, gt, interval=2.5)
    >>> m["count"], m["mean_abs"], m["median_abs"], m["pct_within_2"], m["pct_within_1_intervals"]
    (5, 2.2, 1.0, 60.0, 60.0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from umvs.errors import ShapeError, UMVSError

__all__ = [
    "DEFAULT_INTERVAL_THRESHOLDS",
    "DEFAULT_THRESHOLDS",
    "abs_error_map",
    "depth_errors",
    "valid_mask",
]

#: Thresholds in scene units (DTU practice: 2, 4 and 8 mm).
DEFAULT_THRESHOLDS = (2.0, 4.0, 8.0)

#: Thresholds in depth-plane intervals (1, 2 and 3 hypothesis spacings).
DEFAULT_INTERVAL_THRESHOLDS = (1.0, 2.0, 3.0)


def depth_errors(
    pred: Any,
    gt: Any,
    mask: Any = None,
    interval: Any = None,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    interval_thresholds: Sequence[float] = DEFAULT_INTERVAL_THRESHOLDS,
) -> dict[str, float]:
    """Errors of predicted depth against ground truth.

    Args:
        pred: ``(H, W)`` or ``(B, H, W)`` predicted depth (numpy or torch).
        gt: same shape; ``<= 0`` or non-finite means "no ground truth".
        interval: the depth-plane spacing: a number, ``(B,)`` one per map, or an array
            of ``pred``'s shape; ``None`` leaves out the interval figures.
        thresholds: scene-unit thresholds, keys ``pct_within_{t:g}``.
        interval_thresholds: thresholds in intervals, keys ``pct_within_{t:g}_intervals``.

    Returns:
        ``count`` (valid pixels), ``mean_abs``, ``median_abs``, ``rmse``, the
        ``pct_within_*`` percentages (0-100) and, with ``interval``,
        ``mean_abs_intervals``. With no valid pixel every figure is NaN and ``count``
        is 0 (an empty mask is a state, not an error).

    Raises:
        ShapeError: shapes that differ or are not 2-D / 3-D.
        UMVSError: a non-finite prediction on a valid pixel.
    """
    pred_np, gt_np = _as_array(pred), _as_array(gt)
    if pred_np.ndim not in (2, 3):
        raise ShapeError("pred", "(H, W) or (B, H, W)", pred_np.shape)
    if gt_np.shape != pred_np.shape:
        raise ShapeError("gt", f"the shape of pred {pred_np.shape}", gt_np.shape)
    valid = valid_mask(gt_np, mask)
    errors = np.abs(pred_np[valid] - gt_np[valid])
    if not np.all(np.isfinite(errors)):
        bad = int((~np.isfinite(errors)).sum())
        raise UMVSError(f"pred: expected finite depth on every valid pixel, found {bad} non-finite values")
    result: dict[str, float] = {"count": int(errors.size)}
    result.update(_summary(errors, thresholds, ""))
    if interval is not None:
        intervals = _interval_per_pixel(interval, pred_np.shape)[valid]
        if np.any(intervals <= 0) or not np.all(np.isfinite(intervals)):
            raise UMVSError("interval: expected positive finite depth intervals")
        in_intervals = errors / intervals
        summary = _summary(in_intervals, interval_thresholds, "_intervals")
        result["mean_abs_intervals"] = summary["mean_abs_intervals"]
        result.update({k: v for k, v in summary.items() if k.startswith("pct_within_")})
    return result


def valid_mask(gt: Any, mask: Any = None) -> np.ndarray:
    """Bool array: pixels with ground truth (``gt > 0``, finite) inside ``mask``."""
    gt_np = _as_array(gt)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt_np) & (gt_np > 0)
    if mask is not None:
        mask_np = _as_array(mask).astype(bool)
        if mask_np.shape != gt_np.shape:
            raise ShapeError("mask", f"the shape of gt {gt_np.shape}", mask_np.shape)
        valid &= mask_np
    return valid


def abs_error_map(pred: Any, gt: Any, mask: Any = None) -> np.ndarray:
    """``|pred - gt|`` float32 of ``pred``'s shape, NaN where not valid (see :func:`valid_mask`)."""
    pred_np, gt_np = _as_array(pred), _as_array(gt)
    if gt_np.shape != pred_np.shape:
        raise ShapeError("gt", f"the shape of pred {pred_np.shape}", gt_np.shape)
    valid = valid_mask(gt_np, mask)
    error = np.full(pred_np.shape, np.nan, dtype=np.float32)
    error[valid] = np.abs(pred_np[valid] - gt_np[valid])
    return error


# --------------------------------------------------------------------------- helpers


def _summary(errors: np.ndarray, thresholds: Sequence[float], suffix: str) -> dict[str, float]:
    if errors.size == 0:
        out = {f"mean_abs{suffix}": math.nan, "median_abs": math.nan, "rmse": math.nan}
        out.update({f"pct_within_{t:g}{suffix}": math.nan for t in thresholds})
        return out
    out = {
        f"mean_abs{suffix}": float(errors.mean()),
        "median_abs": float(np.median(errors)),
        "rmse": float(np.sqrt(np.mean(errors**2))),
    }
    out.update({f"pct_within_{t:g}{suffix}": float(100.0 * np.mean(errors < t)) for t in thresholds})
    return out


def _interval_per_pixel(interval: Any, shape: tuple[int, ...]) -> np.ndarray:
    values = _as_array(interval)
    if values.ndim == 1 and len(shape) == 3 and values.shape[0] == shape[0]:
        values = values.reshape(-1, 1, 1)  # one interval per map of the batch
    try:
        return np.broadcast_to(values, shape)
    except ValueError:
        raise ShapeError("interval", f"a number, (B,) or {shape}", values.shape) from None


def _as_array(value: Any) -> np.ndarray:
    """numpy float64 view of a numpy array, torch tensor or number."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    return array if array.dtype == bool else array.astype(np.float64, copy=False)
