"""Ground truth: how well a reconstruction matches the true scene, per proxy sample point.

Accuracy of a reconstructed point is its distance to the true surface; completeness of a true
surface sample is its distance to the nearest reconstructed point (README, simulation lab; paper 4.3).
Two per-point targets on the proxy samples follow the paper's two training phases:

* ``accuracy_target`` (phase 1): R_j = |Q_j| / sum over q in Q_j of acc_q, with Q_j the
  reconstructed points within ``tau`` of proxy point j; NaN where Q_j is empty (the paper drops
  those points).
* ``completeness_target`` (phase 2): the fraction of true-surface samples within
  ``radius`` of proxy point j whose completeness distance is under ``threshold``; 0 where no
  true surface is near (an inaccurate proxy region gets a low value).
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from recon_core.metrics import ReconstructionQuality, nearest_distances, quality_from_distances

TAU_M = 0.2
"""Phase-1 neighbourhood of a proxy point (paper: tau = 0.2 m)."""
COMPLETENESS_MAX_M = 1.0
"""Completeness distances are searched this far; a true sample with no reconstructed point
within it gets inf (10x the largest completeness threshold in use; the search is bounded for
speed, see metrics.nearest_distances)."""
ACCURACY_FLOOR_M = 0.005
"""Accuracies below this count as this, so R stays finite on exact points."""
SKY_ELEVATIONS_DEG = (30.0, 50.0, 70.0)
"""Elevations of the rays that test whether a surface sample can be seen from the air (12
azimuths each, plus one ray at the zenith): a drone above the scene sees it from about these."""


def _sky_directions() -> np.ndarray:
    elevation, azimuth = np.meshgrid(np.radians(SKY_ELEVATIONS_DEG), np.radians(np.arange(0.0, 360.0, 30.0)))
    ring = np.column_stack([(np.cos(elevation) * np.cos(azimuth)).ravel(),
                            (np.cos(elevation) * np.sin(azimuth)).ravel(), np.sin(elevation).ravel()])
    return np.vstack([[0.0, 0.0, 1.0], ring])


SKY_DIRECTIONS = _sky_directions()


@dataclass
class GroundTruth:
    """Per-point errors of one reconstruction against the true scene."""

    accuracy_m: np.ndarray
    """Per reconstructed point: distance to the true surface."""
    completeness_m: np.ndarray
    """Per true-surface sample: distance to the nearest reconstructed point (inf beyond
    COMPLETENESS_MAX_M)."""
    truth_samples: np.ndarray
    """The true-surface samples (M, 3) the completeness refers to."""
    quality: ReconstructionQuality


def sky_exposed(caster, positions: np.ndarray, normals: np.ndarray,
                offset_m: float = 0.02) -> np.ndarray:
    """Which surface samples some ray into the sky (SKY_DIRECTIONS) leaves without hitting
    the mesh of ``caster`` (a visibility.RayCaster).

    The others (party walls between touching buildings, terrain running on under buildings,
    the inside of overlapping crowns) no flight can see: as completeness samples they would
    count as misses of every plan, as proxy samples they would teach nothing.
    """
    positions = np.asarray(positions, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    origins = positions + offset_m * normals
    exposed = np.zeros(len(positions), dtype=bool)
    for direction in SKY_DIRECTIONS:
        todo = np.flatnonzero(~exposed & (normals @ direction > 0.0))  # rays leave the front side
        if len(todo):
            exposed[todo] = ~caster.occluded(origins[todo], np.tile(direction, (len(todo), 1)),
                                             np.full(len(todo), 1e5))
    return exposed


def evaluate(reconstructed: np.ndarray, true_mesh: trimesh.Trimesh, truth_samples: np.ndarray,
             threshold: float = 0.05, max_completeness_m: float = COMPLETENESS_MAX_M) -> GroundTruth:
    """Accuracy against the true *surface* (exact point-to-triangle distance, libigl's AABB
    tree: ~200 k points/s on this machine, 5x trimesh's), completeness against dense samples
    of it."""
    reconstructed = np.ascontiguousarray(np.asarray(reconstructed, dtype=np.float64).reshape(-1, 3))
    if len(reconstructed):
        squared = igl.point_mesh_squared_distance(
            reconstructed, np.ascontiguousarray(true_mesh.vertices, dtype=np.float64),
            np.ascontiguousarray(true_mesh.faces, dtype=np.int64))[0]
        accuracy = np.sqrt(squared)
    else:
        accuracy = np.zeros(0)
    completeness = nearest_distances(truth_samples, reconstructed, max_completeness_m)
    return GroundTruth(accuracy, completeness, np.asarray(truth_samples, float),
                       quality_from_distances(accuracy, completeness, threshold))


def accuracy_target(proxy_points: np.ndarray, reconstructed: np.ndarray, accuracy_m: np.ndarray,
                    tau: float = TAU_M) -> np.ndarray:
    """Phase-1 label per proxy point (higher = better reconstructed); NaN where no
    reconstructed point lies within tau."""
    proxy_points = np.asarray(proxy_points, float).reshape(-1, 3)
    out = np.full(len(proxy_points), np.nan)
    if len(reconstructed) == 0:
        return out
    neighbours = cKDTree(reconstructed).query_ball_point(proxy_points, r=tau)
    errors = np.maximum(np.asarray(accuracy_m, float), ACCURACY_FLOOR_M)
    for j, near in enumerate(neighbours):
        if near:
            out[j] = len(near) / errors[near].sum()
    return out


def completeness_target(proxy_points: np.ndarray, truth_samples: np.ndarray,
                        completeness_m: np.ndarray, radius: float = 1.0,
                        threshold: float = 0.05) -> np.ndarray:
    """Phase-2 label per proxy point in [0, 1]."""
    proxy_points = np.asarray(proxy_points, float).reshape(-1, 3)
    covered = np.asarray(completeness_m, float) <= threshold
    neighbours = cKDTree(truth_samples).query_ball_point(proxy_points, r=radius)
    return np.array([covered[near].mean() if near else 0.0 for near in neighbours])
