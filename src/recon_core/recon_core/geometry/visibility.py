"""Which views see which sample points: in the image, within range, not occluded by the proxy.

The result is a sparse point-view incidence in CSR form (points are rows). Occlusion is tested
with Embree occlusion queries (embreex) from each point towards each candidate view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from recon_core.geometry.camera import ViewSet


@dataclass
class VisibilityConfig:
    """How visibility is decided."""

    max_range: float = 120.0
    """A view farther than this from a point (metres) does not see it."""
    occlusion_offset: float = 0.05
    """Occlusion rays start this far (metres) along the point's normal, so the surface the
    point lies on does not hide it from its own views."""
    front_facing_only: bool = True
    """A view behind the point's surface (normal . (view - point) <= 0) cannot see it."""
    pair_batch: int = 2_000_000
    """Point-view candidates tested per batch: bounds memory on large scenes."""


class RayCaster:
    """An Embree scene of one mesh, built once and queried many times.

    Coordinates are shifted to the mesh's minimum corner before the float32 conversion
    Embree needs, which keeps centimetre precision on city-sized scenes.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.shift = vertices.min(axis=0)
        self.scene = rtcore_scene.EmbreeScene()
        self._mesh_handle = TriangleMesh(  # the scene holds only a weak reference
            scene=self.scene, vertices=(vertices - self.shift).astype(np.float32),
            indices=np.asarray(mesh.faces, dtype=np.int32))

    def occluded(self, origins: np.ndarray, directions: np.ndarray,
                 distances: np.ndarray) -> np.ndarray:
        """True where a ray hits the mesh before ``distances`` (directions are unit vectors)."""
        result = self.scene.run(
            (np.asarray(origins, np.float64) - self.shift).astype(np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            dists=np.array(distances, dtype=np.float32), query="OCCLUDED")
        return np.asarray(result) != -1

    def first_hit(self, origins: np.ndarray,
                  directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(face id or -1, distance or inf) of the first hit along each ray."""
        out = self.scene.run(
            (np.asarray(origins, np.float64) - self.shift).astype(np.float32),
            np.ascontiguousarray(directions, dtype=np.float32), output=1)
        face = np.asarray(out["primID"])
        distance = np.where(face >= 0, np.asarray(out["tfar"], dtype=np.float64), np.inf)
        return face, distance


@dataclass
class Visibility:
    """Sparse point-view incidence: views of point i are view_index[indptr[i]:indptr[i+1]]."""

    indptr: np.ndarray
    view_index: np.ndarray
    num_views: int
    rays_cast: int = field(default=0, compare=False)

    @property
    def num_points(self) -> int:
        return len(self.indptr) - 1

    def counts(self) -> np.ndarray:
        """Number of views that see each point."""
        return np.diff(self.indptr)

    def point_index(self) -> np.ndarray:
        """The point of each stored pair (the row index expanded)."""
        return np.repeat(np.arange(self.num_points), self.counts())

    def views_of(self, point: int) -> np.ndarray:
        return self.view_index[self.indptr[point]:self.indptr[point + 1]]

    @classmethod
    def from_pairs(cls, point_index, view_index, num_points: int, num_views: int,
                   rays_cast: int = 0) -> Visibility:
        point_index = np.asarray(point_index, dtype=np.int64)
        view_index = np.asarray(view_index, dtype=np.int64)
        order = np.lexsort((view_index, point_index))
        indptr = np.zeros(num_points + 1, dtype=np.int64)
        np.cumsum(np.bincount(point_index, minlength=num_points), out=indptr[1:])
        return cls(indptr, view_index[order].astype(np.int32), num_views, rays_cast)


def candidate_pairs(points: np.ndarray, normals: np.ndarray, views: ViewSet,
                    view_slice: slice, config: VisibilityConfig):
    """Point-view pairs of one block of views that pass the image, range and facing tests.

    Works in float32 on a (views, points) block with batched matrix products; the image test
    compares x and y with the frustum's slopes instead of dividing by depth.
    Returns (point index, view index, ray origins, unit directions, distances to the view).
    """
    positions = views.positions[view_slice]
    camera = views.camera
    rel = (points[None, :, :] - positions[:, None, :]).astype(np.float32)   # view -> point
    in_camera = np.matmul(rel, views.rotations[view_slice].astype(np.float32))  # R^T (x - v)
    x, y, z = in_camera[..., 0], in_camera[..., 1], in_camera[..., 2]
    mask = z > 1e-6
    mask &= x >= (-camera.cx / camera.fx) * z
    mask &= x <= ((camera.width - camera.cx) / camera.fx) * z
    mask &= y >= (-camera.cy / camera.fy) * z
    mask &= y <= ((camera.height - camera.cy) / camera.fy) * z
    mask &= np.einsum("bnk,bnk->bn", in_camera, in_camera) <= config.max_range ** 2
    if config.front_facing_only:
        facing = positions @ normals.T - np.einsum("nk,nk->n", normals, points)[None, :]
        mask &= facing > 0
    block_idx, point_idx = np.nonzero(mask)
    origins = points[point_idx] + config.occlusion_offset * normals[point_idx]
    to_view = positions[block_idx] - origins
    ray_length = np.linalg.norm(to_view, axis=1)
    directions = to_view / np.maximum(ray_length, 1e-12)[:, None]
    return point_idx, block_idx + view_slice.start, origins, directions, ray_length


def compute_visibility(points: np.ndarray, normals: np.ndarray, views: ViewSet,
                       caster: RayCaster, config: VisibilityConfig | None = None) -> Visibility:
    """Point-view visibility against the proxy held by ``caster``."""
    config = config or VisibilityConfig()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    num_points, num_views = len(points), len(views)
    if num_points == 0 or num_views == 0:
        return Visibility(np.zeros(num_points + 1, np.int64), np.zeros(0, np.int32), num_views)
    block = max(1, config.pair_batch // max(num_points, 1))
    point_parts, view_parts, rays = [], [], 0
    for start in range(0, num_views, block):
        point_idx, view_idx, origins, directions, length = candidate_pairs(
            points, normals, views, slice(start, min(start + block, num_views)), config)
        if len(point_idx) == 0:
            continue
        visible = ~caster.occluded(origins, directions, length)
        rays += len(point_idx)
        point_parts.append(point_idx[visible])
        view_parts.append(view_idx[visible])
    if not point_parts:
        return Visibility(np.zeros(num_points + 1, np.int64), np.zeros(0, np.int32), num_views,
                          rays)
    return Visibility.from_pairs(np.concatenate(point_parts), np.concatenate(view_parts),
                                 num_points, num_views, rays)
