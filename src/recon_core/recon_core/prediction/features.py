"""The 5-D point-view features the learned predictor consumes (paper, section 4.1).

For point x with unit normal n and a view at v with optical axis a, u = (v - x) / |v - x|:

0. azimuth of u in a local frame on n, over pi (in [-1, 1]); the frame's first tangent is
   horizontal (world up x n), so the azimuth is comparable across walls and roofs;
1. elevation of u above the tangent plane, over 90 deg (in [-1, 1]); the paper notes that it is
   the complement of feature 3 and keeps the pair, and so do we;
2. distance |v - x| over ``max_distance`` (60 m in the authors' code);
3. angle between n and u, over 90 deg;
4. angle between the optical axis a and -u (the ray from the view to the point), over the
   camera's half-diagonal field of view, so points inside the image lie in [0, 1].
"""

from __future__ import annotations

import numpy as np

from recon_core.geometry.camera import ViewSet

FEATURE_NAMES = ("azimuth", "elevation", "distance", "normal_angle", "axis_angle")
NUM_FEATURES = len(FEATURE_NAMES)


def tangent_frame(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t1 horizontal, t2 = n x t1) per unit normal; East for flat roofs."""
    normals = np.asarray(normals, dtype=np.float64)
    t1 = np.cross(np.array([0.0, 0.0, 1.0]), normals)
    flat = np.linalg.norm(t1, axis=1) < 1e-6
    t1[flat] = np.array([1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


def point_view_features(points: np.ndarray, normals: np.ndarray, views: ViewSet,
                        point_index: np.ndarray, view_index: np.ndarray,
                        max_distance: float = 60.0) -> np.ndarray:
    """(P, 5) float32 features for the P pairs (point_index[k], view_index[k])."""
    x = np.asarray(points, dtype=np.float64)[point_index]
    n = np.asarray(normals, dtype=np.float64)[point_index]
    offset = views.positions[view_index] - x
    distance = np.linalg.norm(offset, axis=1)
    u = offset / np.maximum(distance, 1e-12)[:, None]
    t1, t2 = tangent_frame(n)
    cos_normal = np.clip(np.einsum("pk,pk->p", u, n), -1.0, 1.0)
    normal_angle = np.arccos(cos_normal)
    azimuth = np.arctan2(np.einsum("pk,pk->p", u, t2), np.einsum("pk,pk->p", u, t1))
    elevation = np.pi / 2 - normal_angle
    axis = views.optical_axes[view_index]
    axis_angle = np.arccos(np.clip(np.einsum("pk,pk->p", axis, -u), -1.0, 1.0))
    features = np.stack([
        azimuth / np.pi,
        elevation / (np.pi / 2),
        distance / max_distance,
        normal_angle / (np.pi / 2),
        axis_angle / views.camera.half_diagonal_fov,
    ], axis=1)
    return features.astype(np.float32)
