"""MVSNet's view selection: which source views go with each reference view.

MVSNet scores a pair of views by the sparse points both see,
``s(i, j) = Σ_p G(θ_ij(p))``, where ``θ_ij(p)`` is the angle at ``p`` between the two
camera centres and ``G`` is a piecewise Gaussian that favours a baseline angle of
about ``θ0 = 5°``::

    G(θ) = exp(-(θ - θ0)² / (2 σ1²))   if θ <= θ0   (σ1 = 1)
           exp(-(θ - θ0)² / (2 σ2²))   otherwise    (σ2 = 10)

Without sparse points, :func:`scores_from_poses` scores pairs by the angle between
viewing directions and the baseline, with the same ``G``.

Example:
    >>> import numpy as np
    >>> centers = np.array([[0.0, 0, -10], [1.0, 0, -10], [8.0, 0, -6]])
    >>> points = np.zeros((1, 3))
    >>> visible = np.ones((3, 1), bool)
    >>> pairs = select_views(scores_from_points(points, visible, centers), 2)
    >>> [src for src, _ in pairs[0]]
    [1, 2]
"""

from __future__ import annotations

import numpy as np

from umvs.io.pairs import ViewPairs

#: The preferred triangulation angle of MVSNet's score, in degrees.
THETA0_DEG = 5.0
#: Widths of the piecewise Gaussian below and above ``THETA0_DEG``, in degrees.
SIGMA_BELOW_DEG = 1.0
SIGMA_ABOVE_DEG = 10.0


def angle_weight(theta_deg: np.ndarray) -> np.ndarray:
    """MVSNet's piecewise Gaussian ``G(θ)`` of the triangulation angle in degrees."""
    theta_deg = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta_deg <= THETA0_DEG, SIGMA_BELOW_DEG, SIGMA_ABOVE_DEG)
    return np.exp(-((theta_deg - THETA0_DEG) ** 2) / (2.0 * sigma**2))


def scores_from_points(points: np.ndarray, visible: np.ndarray, centers: np.ndarray, chunk: int | None = None) -> np.ndarray:
    """Pairwise scores ``(V, V)`` (symmetric, zero diagonal) from sparse points
    ``(N, 3)``, their visibility ``(V, N)`` and the camera centres ``(V, 3)``."""
    points = np.asarray(points, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    num_views = len(centers)
    if chunk is None:  # keep the (V, V, chunk) angle table near 16 M entries
        chunk = max(1, 2**24 // max(1, num_views**2))
    scores = np.zeros((num_views, num_views))
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk]
        vis = visible[:, start : start + chunk].astype(np.float64)
        rays = centers[:, None, :] - p[None]  # (V, n, 3)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
        cos = np.einsum("ind,jnd->ijn", rays, rays).clip(-1.0, 1.0)
        weight = angle_weight(np.degrees(np.arccos(cos)))
        scores += np.einsum("ijn,in,jn->ij", weight, vis, vis)
    np.fill_diagonal(scores, 0.0)
    return scores


def scores_from_poses(centers: np.ndarray, view_dirs: np.ndarray, look_at: np.ndarray | None = None) -> np.ndarray:
    """Pairwise scores without sparse points: ``G`` of the angle the two centres make
    at the point the cameras look at (the least-squares meeting point of their
    optical axes unless ``look_at`` is given), times the cosine between their viewing
    directions (zero when they face away from each other)."""
    centers = np.asarray(centers, dtype=np.float64)
    view_dirs = np.asarray(view_dirs, dtype=np.float64)
    view_dirs = view_dirs / np.linalg.norm(view_dirs, axis=1, keepdims=True)
    target = closest_point_to_axes(centers, view_dirs) if look_at is None else np.asarray(look_at, dtype=np.float64)
    scores = scores_from_points(target[None], np.ones((len(centers), 1), bool), centers)
    facing = np.clip(view_dirs @ view_dirs.T, 0.0, 1.0)
    scores = scores * facing
    np.fill_diagonal(scores, 0.0)
    return scores


def closest_point_to_axes(centers: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every optical axis ``c + t·d``."""
    eye = np.eye(3)
    normal = np.zeros((3, 3))
    rhs = np.zeros(3)
    for c, d in zip(centers, view_dirs):
        projector = eye - np.outer(d, d)
        normal += projector
        rhs += projector @ c
    return np.linalg.lstsq(normal, rhs, rcond=None)[0]


def select_views(scores: np.ndarray, num_sources: int = 10) -> ViewPairs:
    """The ``num_sources`` best-scoring other views of each view, best first
    (ties broken by view id)."""
    num_views = len(scores)
    pairs: ViewPairs = {}
    for ref in range(num_views):
        others = [j for j in range(num_views) if j != ref]
        ranked = sorted(others, key=lambda j: (-scores[ref, j], j))[:num_sources]
        pairs[ref] = [(j, float(scores[ref, j])) for j in ranked]
    return pairs
