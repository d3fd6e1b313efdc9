"""Heuristic reconstructability: Smith et al. 2018 and the visible-view count."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.visibility import Visibility


@dataclass
class SmithConfig:
    """Constants of Smith et al. 2018, "Aerial path planning for urban scene reconstruction"
    (values as in public implementations)."""

    k1: float = 32.0
    """Steepness of the parallax term w1."""
    alpha1: float = math.pi / 16
    """Triangulation angle (radians) at which w1 reaches 0.5: below it, depth is poorly
    constrained."""
    k3: float = 8.0
    """Steepness of the matchability term w3."""
    alpha3: float = math.pi / 4
    """Triangulation angle (radians) at which w3 falls to 0.5: above it, matching degrades."""
    dmax: float = 120.0
    """Distance (metres) at which the resolution term w2 reaches zero."""
    pair_batch: int = 4_000_000
    """View pairs evaluated per batch: bounds memory for well-covered points."""


def _pair_blocks(visibility: Visibility, max_pairs: int):
    """Yield (point index, first slot, second slot) arrays over all pairs of each point's views.

    Points are grouped by their number of views k so every group uses one triangle index
    pattern of size k(k-1)/2: the loop runs over distinct counts and batches, never per point.
    """
    counts = visibility.counts()
    for k in np.unique(counts[counts >= 2]):
        first, second = np.triu_indices(k, 1)
        group = np.nonzero(counts == k)[0]
        per_batch = max(1, max_pairs // len(first))
        for start in range(0, len(group), per_batch):
            points = group[start:start + per_batch]
            base = visibility.indptr[points][:, None]
            yield (np.repeat(points, len(first)), (base + first).ravel(),
                   (base + second).ravel())


def smith_reconstructability(points: np.ndarray, normals: np.ndarray,
                             view_positions: np.ndarray, visibility: Visibility,
                             config: SmithConfig | None = None) -> np.ndarray:
    """Sum over all pairs of views that see p of :func:`smith_pair_terms`."""
    config = config or SmithConfig()
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    view_positions = np.asarray(view_positions, dtype=np.float64)
    values = np.zeros(visibility.num_points)
    pair_view = visibility.view_index
    for point, slot_a, slot_b in _pair_blocks(visibility, config.pair_batch):
        terms = smith_pair_terms(points[point], normals[point], view_positions[pair_view[slot_a]],
                                 view_positions[pair_view[slot_b]], config)
        values += np.bincount(point, weights=terms, minlength=len(values))
    return values


def smith_pair_terms(points: np.ndarray, normals: np.ndarray, positions_a: np.ndarray,
                     positions_b: np.ndarray, config: SmithConfig) -> np.ndarray:
    """max(w1 w2 w3 cos_theta, 0) of each pair of views (positions_a[k], positions_b[k]) of
    points[k]. With u_i the unit direction from p to view i and d_i = |v_i - p|:
    alpha = angle(u_1, u_2); w1 = sigmoid(k1 (alpha - alpha1));
    w2 = 1 - min(max(d_1, d_2) / dmax, 1); w3 = 1 - sigmoid(k3 (alpha - alpha3));
    cos_theta = min(n . u_1, n . u_2). A point's value is the sum over its pairs, so adding or
    removing one view changes it by that view's pairs alone (planning.evaluation)."""
    to_a = positions_a - points
    to_b = positions_b - points
    dist_a = np.linalg.norm(to_a, axis=1)
    dist_b = np.linalg.norm(to_b, axis=1)
    u_a, u_b = to_a / dist_a[:, None], to_b / dist_b[:, None]
    alpha = np.arccos(np.clip(np.einsum("pk,pk->p", u_a, u_b), -1.0, 1.0))
    w1 = 1.0 / (1.0 + np.exp(-config.k1 * (alpha - config.alpha1)))
    w2 = 1.0 - np.minimum(np.maximum(dist_a, dist_b) / config.dmax, 1.0)
    w3 = 1.0 - 1.0 / (1.0 + np.exp(-config.k3 * (alpha - config.alpha3)))
    cos_theta = np.minimum(np.einsum("pk,pk->p", normals, u_a), np.einsum("pk,pk->p", normals, u_b))
    return np.maximum(w1 * w2 * w3 * cos_theta, 0.0)


def visible_view_count(visibility: Visibility) -> np.ndarray:
    """The simplest baseline: how many views see each point."""
    return visibility.counts().astype(np.float64)
