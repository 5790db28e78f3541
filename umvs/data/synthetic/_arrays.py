"""Small array helpers shared by the synthetic modules: unit vectors and sums in a fixed
order (so that results, and the written bytes, do not depend on how they are grouped)."""

from __future__ import annotations

import numpy as np


def unit(vectors: np.ndarray) -> np.ndarray:
    """``vectors (..., 3)`` scaled to unit length along the last axis (float64)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def sum_in_order(arrays: list[np.ndarray]) -> np.ndarray:
    """``arrays[0] + arrays[1] + ...``, left to right (as ``sum``: the same rounding)."""
    total = arrays[0]
    for array in arrays[1:]:
        total = total + array
    return total
