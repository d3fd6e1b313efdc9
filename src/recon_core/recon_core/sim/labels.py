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

import logging
import math
from dataclasses import dataclass

import cv2
import igl
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from recon_core.metrics import (
    DEFAULT_THRESHOLD_M,
    ReconstructionQuality,
    nearest_distances,
    quality_from_distances,
)

log = logging.getLogger(__name__)

TAU_M = 0.2
"""Phase-1 neighbourhood of a proxy point (paper: tau = 0.2 m). It sets how many reconstructed
points one proxy sample averages over (the dense cloud keeps one point per 5 cm voxel, so
about 50 on a surface), not a pixel size, so it is not scaled with the GSD."""
THRESHOLD_GSD = 3.0
"""Completeness, precision and F-score threshold in ground sample distances. The paper
thresholds at 10 cm and gives no GSD; its real flights are survey drones whose 20 MP cameras
give 1.5-3 cm/px at usual heights, so its 10 cm is about 3-6 pixels. The simulation lab
renders 0.1-0.5 Mpx images (13 cm/px at 60 m for the default preset), where 10 cm is under
one pixel and would grade stereo noise instead of coverage: thresholds are 3 GSD of the
dataset's reference flight instead (README, simulation lab)."""

COMPLETENESS_MAX_M = 1.0
"""Completeness distances are searched this far; a true sample with no reconstructed point
within it gets inf (10x the largest completeness threshold in use; the search is bounded for
speed, see metrics.nearest_distances)."""
ACCURACY_FLOOR_M = 0.005
"""Accuracies below this count as this, so R stays finite on exact points."""
SKY_ELEVATIONS_DEG = (30.0, 50.0, 70.0)
"""Elevations of the rays that test whether a surface sample can be seen from above (12
azimuths each, plus one ray at the zenith): such a ray must leave the scene."""
LEVEL_ELEVATIONS_DEG = (-10.0, 0.0, 10.0)
"""Elevations of the rays for a drone level with or below the sample (12 azimuths each): what
faces down (soffits, overhangs, cantilevers) is seen only from these. Such a ray cannot leave
the scene downwards, so it must stay free for DRONE_STANDOFF_M."""
DRONE_STANDOFF_M = 15.0
"""How far a level or downward ray must run free: about the distance a drone keeps from what
it photographs. A soffit 6 m up passes (its -10 degree rays meet the ground 34 m out); the
underside of something 1 m above the ground does not (6 m)."""


DRONE_MIN_HEIGHT_M = 2.0
"""Level and downward rays count only for samples this far above the lowest sample (the
ground): a drone cannot fly level with the underside of the terrain."""


def _ring_directions(elevations_deg) -> np.ndarray:
    elevation, azimuth = np.meshgrid(np.radians(elevations_deg), np.radians(np.arange(0.0, 360.0, 30.0)))
    return np.column_stack([(np.cos(elevation) * np.cos(azimuth)).ravel(),
                            (np.cos(elevation) * np.sin(azimuth)).ravel(), np.sin(elevation).ravel()])


SKY_DIRECTIONS = np.vstack([[0.0, 0.0, 1.0], _ring_directions(SKY_ELEVATIONS_DEG)])
LEVEL_DIRECTIONS = _ring_directions(LEVEL_ELEVATIONS_DEG)


def ground_sample_distance(distance_m: float, focal_px: float) -> float:
    """Metres per pixel at ``distance_m`` along the optical axis (nadir: the height above the
    ground) for a focal length of ``focal_px`` pixels."""
    return float(distance_m) / float(focal_px)


def threshold_for_gsd(gsd_m: float) -> float:
    """The completeness / F-score threshold (m) at a resolution of ``gsd_m`` (THRESHOLD_GSD)."""
    if not (math.isfinite(gsd_m) and gsd_m > 0):
        raise ValueError(f"ground sample distance must be positive, got {gsd_m}")
    return THRESHOLD_GSD * float(gsd_m)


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
    """Which surface samples a drone could see: some ray from the front side of the sample
    leaves the scene upwards (SKY_DIRECTIONS) or runs free for DRONE_STANDOFF_M level with or
    below it (LEVEL_DIRECTIONS), through the mesh of ``caster`` (a visibility.RayCaster).

    The others (party walls between touching buildings, terrain running on under buildings,
    the inside of overlapping crowns) no flight can see: as completeness samples they would
    count as misses of every plan, as proxy samples they would teach nothing. Surfaces facing
    down (soffits, cantilevers) count: a drone level with them sees them.
    """
    positions = np.asarray(positions, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    origins = positions + offset_m * normals
    exposed = np.zeros(len(positions), dtype=bool)
    # a drone level with a sample flies above the ground: nothing at ground level qualifies
    # (the underside of a terrain slab, of a low step) however free its rays run
    airborne = positions[:, 2] > (positions[:, 2].min() if len(positions) else 0.0) + DRONE_MIN_HEIGHT_M
    for directions, reach, eligible in ((SKY_DIRECTIONS, 1e5, np.ones(len(positions), bool)),
                                        (LEVEL_DIRECTIONS, DRONE_STANDOFF_M, airborne)):
        for direction in directions:
            todo = np.flatnonzero(~exposed & eligible & (normals @ direction > 0.0))  # front side
            if len(todo):
                exposed[todo] = ~caster.occluded(origins[todo], np.tile(direction, (len(todo), 1)),
                                                 np.full(len(todo), reach))
    return exposed


@dataclass
class Alignment:
    """The similarity that moves a reconstruction onto the true surface, and what it says
    about the georeferencing: a real flight's cloud is placed by its GNSS-grade camera centres,
    so it sits off the truth by a flight-wide offset, scale and rotation."""

    scale: float
    rotation: np.ndarray
    """(3, 3)"""
    translation: np.ndarray
    """(3,) aligned = scale * rotation @ point + translation"""
    offset_m: np.ndarray
    """(3,) how far the cloud's centroid moved (east, north, up): the georeferencing offset."""
    rotation_deg: float
    rms_before_m: float
    """RMS distance of the inlier points to the truth before and after."""
    rms_after_m: float
    points_used: int
    iterations: int
    model: str = "similarity"
    """What was fitted: "similarity" (7 dof), "translation" (3 dof) where the similarity ran
    off (a cloud whose shape fixes neither its scale nor its rotation, e.g. a few hundred
    points on one roof), or "none" (too few points)."""

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, float) @ self.rotation.T + self.translation

    def as_dict(self) -> dict:
        return {"version": ALIGNMENT_VERSION, "offset_m": [float(v) for v in self.offset_m],
                "offset_norm_m": float(np.linalg.norm(self.offset_m)),
                "scale_error": float(self.scale - 1.0), "rotation_deg": float(self.rotation_deg),
                "rms_before_m": self.rms_before_m, "rms_after_m": self.rms_after_m,
                "points_used": self.points_used, "iterations": self.iterations,
                "model": self.model}


ALIGNMENT_VERSION = 3
"""Bumped when align_to_truth changes what it returns (2: the trust region; 3: a similarity
that runs off is replaced by a translation, not by no alignment): a dataset run resumed over
flights aligned by another version aligns and labels them again."""
ALIGN_MAX_POINTS = 200_000
"""Points of the cloud the alignment fits (a seeded subset of larger clouds)."""
ALIGN_MAX_DISTANCE_M = 1.0
"""Points farther than this from the truth never take part: blunders, not georeferencing."""
ALIGN_MAX_STEP_SCALE = 0.01
"""Largest scale change (and, in radians, rotation) of one Gauss-Newton step: a trust region.
Scaling a flat cloud about its centroid leaves its point-to-plane residuals unchanged, so a
cloud of a few hundred roof and ground points once took a step that shrank it to a point."""
ALIGN_MAX_SCALE_ERROR = 0.05
"""A similarity farther than this from scale 1 is no georeferencing error: the fit has run
off, and a translation replaces it. GNSS-fitted flights are off by well under 1 % (at most
0.35 % over the 12 flights of format 5 checked on 2026-12-25), while the dense cloud of a
20-view nadir plan over a 60 m scene, mostly ground and two roof levels, drifted to -11.5 %
and 2 m along the ground (0.15 let that through; README, "Format 6")."""
ALIGN_MAX_ROTATION_DEG = 5.0
"""Likewise for the rotation (GNSS-fitted flights are off by well under a degree)."""


def _identity_alignment(points_used: int) -> Alignment:
    return Alignment(1.0, np.eye(3), np.zeros(3), np.zeros(3), 0.0, float("nan"), float("nan"),
                     points_used, 0, "none")


def align_to_truth(points: np.ndarray, true_mesh: trimesh.Trimesh, max_iterations: int = 30,
                   trim_factor: float = 2.5, stages: int = 2, seed: int = 0) -> Alignment:
    """Robust similarity ICP of a reconstructed cloud to the true surface, as reconstruction
    benchmarks (Tanks and Temples, ETH3D) align before they score.

    Point-to-plane Gauss-Newton over the 7 dof (scale, rotation, translation about the cloud's
    centroid): each round pairs points with their closest points on the true triangles
    (libigl) and solves the linearised, lightly damped normal equations over the pairs within
    the stage's trim distance, so directions the scene does not constrain (sliding along a
    flat ground) stay put. The trim distance is ``trim_factor`` x the median distance at the
    start of each of the ``stages`` (capped at ALIGN_MAX_DISTANCE_M) and fixed within it: a
    trim that follows the median every round rewards shrinking the cloud (it sheds the edges
    it then misfits), which drifted a nadir flight's scale by 8 % in 100 rounds. Point-to-point
    ICP slides along the ground far too slowly. Steps are bounded (ALIGN_MAX_STEP_SCALE). A
    similarity beyond ALIGN_MAX_SCALE_ERROR or ALIGN_MAX_ROTATION_DEG has run off (the trust
    region only slows a drift the cloud's shape does not stop): a translation (3 dof) is fitted
    instead. Fewer than 50 points leave the cloud as is.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    if len(points) > ALIGN_MAX_POINTS:
        points = points[np.random.default_rng(seed).choice(len(points), ALIGN_MAX_POINTS, replace=False)]
    if len(points) < 50:
        return _identity_alignment(len(points))
    fit = _point_to_plane_icp(points, true_mesh, max_iterations, trim_factor, stages, "similarity")
    if abs(fit.scale - 1.0) > ALIGN_MAX_SCALE_ERROR or fit.rotation_deg > ALIGN_MAX_ROTATION_DEG:
        log.warning("similarity alignment to the truth ran off (scale %.3f, rotation %.1f deg after "
                    "%d rounds): fitting a translation instead", fit.scale, fit.rotation_deg,
                    fit.iterations)
        fit = _point_to_plane_icp(points, true_mesh, max_iterations, trim_factor, stages,
                                  "translation")
    return fit


def _point_to_plane_icp(points: np.ndarray, true_mesh: trimesh.Trimesh, max_iterations: int,
                        trim_factor: float, stages: int, model: str) -> Alignment:
    """The Gauss-Newton rounds of :func:`align_to_truth`, over the unknowns of ``model``
    (scale, rotation, translation: columns 0, 1-3 and 4-6 of the system)."""
    vertices = np.ascontiguousarray(true_mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(true_mesh.faces, dtype=np.int64)
    face_normals = np.asarray(true_mesh.face_normals, dtype=np.float64)
    centroid = points.mean(axis=0)
    extent = max(float(np.sqrt(np.mean(np.sum((points - centroid) ** 2, axis=1)))), 1e-6)
    scale, rotation, translation = 1.0, np.eye(3), np.zeros(3)
    current = points
    free = {"similarity": np.arange(7), "translation": np.arange(4, 7)}[model]

    def closest(cloud):
        squared, face, nearest = igl.point_mesh_squared_distance(np.ascontiguousarray(cloud), vertices, faces)
        return np.sqrt(squared), face, nearest

    distance, face, nearest = closest(current)
    first_trim = min(trim_factor * max(float(np.median(distance)), 1e-4), ALIGN_MAX_DISTANCE_M)
    rms_before = float(np.sqrt(np.mean(distance[distance <= first_trim] ** 2)))
    iterations = 0
    for _ in range(stages):
        trim = min(trim_factor * max(float(np.median(distance)), 1e-4), ALIGN_MAX_DISTANCE_M)
        for _ in range(max_iterations):
            inlier = distance <= trim
            if inlier.sum() < 50:
                break
            iterations += 1
            arm = (current[inlier] - centroid) / extent  # unit-free lever arms condition the system
            normal = face_normals[face[inlier]]
            residual = np.einsum("ij,ij->i", normal, current[inlier] - nearest[inlier])
            jacobian = np.column_stack([np.einsum("ij,ij->i", normal, arm), np.cross(arm, normal),
                                        normal])[:, free]
            unknowns = jacobian.shape[1]
            hessian = jacobian.T @ jacobian
            hessian += 1e-6 * np.trace(hessian) / unknowns * np.eye(unknowns)
            step = np.zeros(7)
            step[free] = -np.linalg.solve(hessian, jacobian.T @ residual)
            largest = max(abs(step[0]), float(np.linalg.norm(step[1:4]))) / extent
            if largest > ALIGN_MAX_STEP_SCALE:
                step *= ALIGN_MAX_STEP_SCALE / largest
            step_scale = 1.0 + step[0] / extent  # the arms were divided by extent
            step_rotation = cv2.Rodrigues(step[1:4].reshape(3, 1) / extent)[0]
            # p' = s R (p - c) + c + t, written as p' = s R p + (c + t - s R c)
            offset = centroid + step[4:] - step_scale * step_rotation @ centroid
            current = step_scale * current @ step_rotation.T + offset
            scale, rotation = step_scale * scale, step_rotation @ rotation
            translation = step_scale * step_rotation @ translation + offset
            distance, face, nearest = closest(current)
            if np.linalg.norm(step[4:]) < 1e-4 and np.linalg.norm(step[:4]) / extent < 1e-6:
                break
    inlier = distance <= min(trim_factor * max(float(np.median(distance)), 1e-4), ALIGN_MAX_DISTANCE_M)
    rms_after = float(np.sqrt(np.mean(distance[inlier] ** 2))) if inlier.any() else float("nan")
    offset_m = scale * rotation @ centroid + translation - centroid
    angle = math.degrees(math.acos(float(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))
    return Alignment(float(scale), rotation, translation, offset_m, angle, rms_before, rms_after,
                     int(inlier.sum()), iterations, model)


def evaluate(reconstructed: np.ndarray, true_mesh: trimesh.Trimesh, truth_samples: np.ndarray,
             threshold: float = DEFAULT_THRESHOLD_M,
             max_completeness_m: float = COMPLETENESS_MAX_M) -> GroundTruth:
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
                        threshold: float = DEFAULT_THRESHOLD_M) -> np.ndarray:
    """Phase-2 label per proxy point in [0, 1]."""
    proxy_points = np.asarray(proxy_points, float).reshape(-1, 3)
    covered = np.asarray(completeness_m, float) <= threshold
    neighbours = cKDTree(truth_samples).query_ball_point(proxy_points, r=radius)
    return np.array([covered[near].mean() if near else 0.0 for near in neighbours])
