"""How well an uncertainty map ranks the true error: sparsification curves and AUSE.

The *sparsification curve* is the error of the pixels left after removing the fraction
``f`` that ``U`` calls most uncertain; the *oracle* curve removes by true error. AUSE,
the area between them (trapezoid rule), is 0 for a perfect ranking whatever its scale
(Ilg et al., ECCV 2018; Poggi et al., CVPR 2020). AURG, the area between the (constant)
random curve and the uncertainty curve, is positive for better than chance.

Ties in ``U`` are handled exactly: a cut inside a group of equal uncertainty takes the
group's mean, the expectation over its orders (a constant ``U`` gives the random curve).
``normalize=True`` divides the curves by the error of all pixels, so AUSE is comparable
across scenes.

Example:
    >>> import numpy as np
    >>> errors = np.array([1.0, 2.0, 3.0, 4.0])
    >>> oracle = sparsification(errors, errors, fractions=[0.0, 0.25, 0.5, 0.75])
    >>> oracle["curve"].tolist(), oracle["ause"]
    ([2.5, 2.0, 1.5, 1.0], 0.0)
    >>> worst = sparsification(errors, -errors, fractions=[0.0, 0.25, 0.5, 0.75])
    >>> worst["curve"].tolist(), worst["ause"]
    ([2.5, 3.0, 3.5, 4.0], 1.125)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from umvs.errors import ShapeError, UMVSError
from umvs.eval.depth_metrics import _as_array, valid_mask

__all__ = ["DEFAULT_FRACTIONS", "Metric", "sparsification", "sparsification_from_maps"]

#: Removed fractions 0, 0.01, ..., 0.99: every percent, keeping at least 1 % of the pixels.
DEFAULT_FRACTIONS = tuple(np.round(np.linspace(0.0, 0.99, 100), 10).tolist())

Metric = Literal["mae", "rmse", "bad"]


def sparsification(
    errors: Any,
    uncertainty: Any,
    fractions: Sequence[float] | None = None,
    metric: Metric = "mae",
    threshold: float | None = None,
    normalize: bool = False,
) -> dict[str, Any]:
    """Sparsification curves of ``uncertainty`` against the true ``errors``.

    Args:
        errors: ``(N,)`` (any shape, flattened) per-pixel errors; their absolute value counts.
        uncertainty: same size; larger means less certain.
        fractions: removed fractions in ``[0, 1)``, increasing; default
            :data:`DEFAULT_FRACTIONS`. ``round(f * N)`` pixels are removed, at least one kept.
        metric: ``"mae"``, ``"rmse"`` or ``"bad"`` (fraction with ``|e| > threshold``,
            scene units).

    Returns:
        ``fractions (F,)``, ``curve (F,)`` (by uncertainty), ``oracle (F,)`` (by true
        error), ``random (F,)``, ``ause`` and ``aurg`` (floats), ``metric``,
        ``normalized``, ``count`` (N).

    Raises:
        ShapeError: sizes that differ. UMVSError: no pixels, non-finite values, bad fractions.
    """
    err = np.abs(_flat(errors, "errors"))
    unc = _flat(uncertainty, "uncertainty")
    if unc.size != err.size:
        raise ShapeError("uncertainty", f"{err.size} values (one per error)", np.shape(uncertainty))
    if err.size == 0:
        raise UMVSError("sparsification: expected at least one pixel, found none (empty mask?)")
    if not (np.all(np.isfinite(err)) and np.all(np.isfinite(unc))):
        raise UMVSError("sparsification: expected finite errors and uncertainties (mask invalid pixels first)")
    fracs = _check_fractions(DEFAULT_FRACTIONS if fractions is None else fractions)
    quantity = _per_pixel(err, metric, threshold)
    keep = np.maximum(err.size - np.rint(fracs * err.size).astype(np.int64), 1)

    curve = _finish(_kept_means(quantity, unc, keep), metric)
    oracle = _finish(_kept_means(quantity, err, keep), metric)
    random = np.full_like(curve, _finish(np.array([quantity.mean()]), metric)[0])
    if normalize:
        scale = random[0]
        if scale <= 0:
            raise UMVSError("sparsification: cannot normalize, the error of all pixels is 0")
        curve, oracle, random = curve / scale, oracle / scale, random / scale
    return {
        "fractions": fracs,
        "curve": curve,
        "oracle": oracle,
        "random": random,
        "ause": _trapezoid(curve - oracle, fracs),
        "aurg": _trapezoid(random - curve, fracs),
        "metric": metric,
        "normalized": bool(normalize),
        "count": int(err.size),
    }


def sparsification_from_maps(depth_pred: Any, depth_gt: Any, uncertainty: Any, mask: Any = None, **kwargs: Any) -> dict[str, Any]:
    """:func:`sparsification` of ``|depth_pred - depth_gt|`` on the pixels with ground
    truth (``gt > 0``) inside ``mask``; all maps ``(H, W)`` or ``(B, H, W)``.
    ``kwargs`` go to :func:`sparsification`."""
    pred, gt, unc = _as_array(depth_pred), _as_array(depth_gt), _as_array(uncertainty)
    if pred.shape != gt.shape or unc.shape != gt.shape:
        raise ShapeError("depth_pred/uncertainty", f"the shape of depth_gt {gt.shape}", (pred.shape, unc.shape))
    valid = valid_mask(gt, mask)
    return sparsification(pred[valid] - gt[valid], unc[valid], **kwargs)


# --------------------------------------------------------------------------- helpers


def _kept_means(quantity: np.ndarray, ranking: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Mean of ``quantity`` over the ``keep[i]`` pixels of lowest ``ranking``; a cut
    inside a group of equal ``ranking`` takes the group's mean for its share."""
    order = np.argsort(ranking, kind="stable")
    ranks, values = ranking[order], quantity[order]
    prefix = np.concatenate([[0.0], np.cumsum(values)])
    last = ranks[keep - 1]  # the ranking value of the last kept pixel
    start = np.searchsorted(ranks, last, side="left")
    end = np.searchsorted(ranks, last, side="right")
    group_mean = (prefix[end] - prefix[start]) / (end - start)
    kept_sum = prefix[start] + (keep - start) * group_mean
    return kept_sum / keep


def _per_pixel(errors: np.ndarray, metric: str, threshold: float | None) -> np.ndarray:
    if metric == "mae":
        return errors
    if metric == "rmse":
        return errors**2
    if metric == "bad":
        if threshold is None or not threshold > 0:
            raise UMVSError(f"sparsification: metric 'bad' needs a positive threshold, got {threshold!r}")
        return (errors > threshold).astype(np.float64)
    raise UMVSError(f"sparsification: metric expected one of 'mae', 'rmse', 'bad', got {metric!r}")


def _finish(means: np.ndarray, metric: str) -> np.ndarray:
    return np.sqrt(means) if metric == "rmse" else means


def _check_fractions(fractions: Sequence[float]) -> np.ndarray:
    fracs = np.asarray(fractions, dtype=np.float64).reshape(-1)
    if fracs.size < 2 or np.any(fracs < 0) or np.any(fracs >= 1) or np.any(np.diff(fracs) <= 0):
        raise UMVSError(f"sparsification: fractions expected >= 2 increasing values in [0, 1), got {fracs.tolist()}")
    return fracs


def _trapezoid(values: np.ndarray, x: np.ndarray) -> float:
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(x)))


def _flat(value: Any, name: str) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64).reshape(-1)
