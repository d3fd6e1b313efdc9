"""Which views see which sample points: in the image, within range, not occluded by the proxy.

The result is a sparse point-view incidence in CSR form (points are rows). Occlusion is tested
with Embree occlusion queries (embreex) from each point towards each candidate view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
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
    """View-cell tests per batch (views x grid cells): bounds memory on large scenes."""
    cull_cell_m: float = 8.0
    """Cell size of the point grid whose cells are culled per view before single points are
    tested (metres; about 16 points per cell at a 2 m sample spacing)."""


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

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """Points in the scene's float32 frame (shifted by ``shift``), as Embree takes them."""
        return (np.asarray(points, np.float64) - self.shift).astype(np.float32)

    def occluded(self, origins: np.ndarray, directions: np.ndarray,
                 distances: np.ndarray) -> np.ndarray:
        """True where a ray hits the mesh before ``distances`` (directions are unit vectors)."""
        return self.occluded_local(self.to_local(origins), directions, distances)

    def occluded_local(self, local_origins: np.ndarray, directions: np.ndarray,
                       distances: np.ndarray) -> np.ndarray:
        """`occluded` for origins already in the scene's float32 frame (`to_local`), as
        `compute_visibility` builds them along with the rays."""
        result = self.scene.run(np.ascontiguousarray(local_origins, dtype=np.float32),
                                np.ascontiguousarray(directions, dtype=np.float32),
                                dists=np.ascontiguousarray(distances, dtype=np.float32),
                                query="OCCLUDED")
        return np.asarray(result) != -1

    def first_hit(self, origins: np.ndarray,
                  directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(face id or -1, distance or inf) of the first hit along each ray."""
        out = self.scene.run(self.to_local(origins),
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

    def rows(self, points: np.ndarray) -> Visibility:
        """The incidence of the given points only, in their order (point k = points[k])."""
        points = np.asarray(points, dtype=np.int64)
        counts = self.indptr[points + 1] - self.indptr[points]
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        starts = np.repeat(self.indptr[points] - indptr[:-1], counts)
        return Visibility(indptr, self.view_index[starts + np.arange(indptr[-1])], self.num_views)

    @classmethod
    def from_pairs(cls, point_index, view_index, num_points: int, num_views: int,
                   rays_cast: int = 0) -> Visibility:
        """The incidence of (point, view) pairs given in any order."""
        point_index = np.asarray(point_index, dtype=np.int64)
        view_index = np.asarray(view_index, dtype=np.int64)
        if np.any(view_index[1:] < view_index[:-1]):
            order = np.argsort(point_index * max(num_views, 1) + view_index)  # by point, then view
            indptr = np.zeros(num_points + 1, dtype=np.int64)
            np.cumsum(np.bincount(point_index, minlength=num_points), out=indptr[1:])
            return cls(indptr, view_index[order].astype(np.int32), num_views, rays_cast)
        # View-major pairs (what `compute_visibility` makes) are a CSR matrix with views as
        # rows; its transpose, one counting sort, has points as rows and their views ascending.
        index_type = np.int32 if len(point_index) < 2**31 else np.int64  # scipy keeps it
        view_indptr = np.zeros(num_views + 1, dtype=index_type)
        np.cumsum(np.bincount(view_index, minlength=num_views), out=view_indptr[1:])
        by_view = scipy.sparse.csr_array((np.ones(len(point_index), dtype=bool),
                                          point_index.astype(index_type), view_indptr),
                                         shape=(num_views, num_points))
        by_point = by_view.tocsc()
        return cls(by_point.indptr.astype(np.int64), by_point.indices.astype(np.int32, copy=False),
                   num_views, rays_cast)


@dataclass
class PointGrid:
    """Sample points bucketed in cubic cells, so that a view tests whole cells against its
    frustum and range before it tests single points. Build it once per point set and pass it
    to every `compute_visibility` call on those points (the planners' evaluator does)."""

    order: np.ndarray
    """Point indices sorted by cell."""
    starts: np.ndarray
    """Where each non-empty cell's points begin in ``order``."""
    counts: np.ndarray
    centres: np.ndarray
    """Centre of each non-empty cell (float64, metres)."""
    radius: float
    """Half the cell diagonal: every point of a cell lies within it of the centre."""
    num_points: int
    origin: np.ndarray
    """The grid's minimum corner."""
    local_points: np.ndarray
    """(3, points): the points as float32 about ``origin`` (millimetres on city-sized scenes),
    in ``order`` and one coordinate per row, so that a view's candidates are gathered from
    runs and tested on contiguous rows; converted once here rather than on every query."""

    @classmethod
    def build(cls, points: np.ndarray, cell_m: float) -> PointGrid:
        if not cell_m > 0:
            raise ValueError(f"cell size must be positive, not {cell_m}")
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        origin = points.min(axis=0) if len(points) else np.zeros(3)
        cell = np.floor((points - origin) / cell_m).astype(np.int64)
        shape = cell.max(axis=0) + 1 if len(points) else np.ones(3, np.int64)
        key = (cell[:, 0] * shape[1] + cell[:, 1]) * shape[2] + cell[:, 2]
        order = np.argsort(key, kind="stable")
        first = np.flatnonzero(np.diff(key[order], prepend=-1))
        counts = np.diff(np.append(first, len(points)))
        cells = cell[order[first]]
        return cls(order, first, counts, origin + (cells + 0.5) * cell_m,
                   float(cell_m * np.sqrt(3.0) / 2.0), len(points), origin,
                   np.ascontiguousarray((points[order] - origin).T, dtype=np.float32))

    def cells_in_view(self, positions: np.ndarray, rotations: np.ndarray, camera,
                      max_range: float) -> np.ndarray:
        """(views, cells): True where a cell's bounding sphere meets the view's frustum and
        range (conservative: no point that passes the exact tests is in a rejected cell).

        Each bound is a half-space or a ball about the view, so each test is one (views, 3) x
        (3, cells) product, in float64 (einsum: BLAS threads only cost time on a product this
        thin); the radius is padded by the float32 rounding of the exact tests (local
        coordinates and the frustum's slopes)."""
        local_views = np.asarray(positions, np.float64) - self.origin
        centres = np.ascontiguousarray((self.centres - self.origin).T)
        scale = max(float(np.abs(centres).max(initial=0.0)),
                    float(np.abs(local_views).max(initial=0.0)))
        radius = self.radius + 8 * float(np.finfo(np.float32).eps) * (scale + max_range)
        x_axis, y_axis, z_axis = np.moveaxis(np.asarray(rotations, np.float64), -1, 0)
        # In front (z > 0), then each side plane through the centre of projection, x = slope * z
        # (or y): (normal into the frustum, its length).
        planes = [(z_axis, 1.0)]
        for axis, slope, sign in ((x_axis, -camera.cx / camera.fx, 1.0),
                                  (x_axis, (camera.width - camera.cx) / camera.fx, -1.0),
                                  (y_axis, -camera.cy / camera.fy, 1.0),
                                  (y_axis, (camera.height - camera.cy) / camera.fy, -1.0)):
            planes.append((sign * (axis - slope * z_axis), np.sqrt(1.0 + slope * slope)))
        ok = np.ones((len(local_views), centres.shape[1]), dtype=bool)
        for normal, length in planes:
            bound = np.einsum("vk,vk->v", normal, local_views) - radius * length
            ok &= np.einsum("vk,kc->vc", normal, centres) >= bound[:, None]
        # |centre - view|^2 <= (range + radius)^2, expanded into one product as well.
        squared = np.einsum("vk,kc->vc", -2.0 * local_views, centres)
        squared += np.einsum("kc,kc->c", centres, centres)
        ok &= squared <= ((max_range + radius) ** 2
                          - np.einsum("vk,vk->v", local_views, local_views))[:, None]
        return ok

    def points_of(self, cells: np.ndarray) -> np.ndarray:
        """Indices of the points in the given cells."""
        return self.order[self.slots_of(cells)]

    def slots_of(self, cells: np.ndarray) -> np.ndarray:
        """Where the points of the given cells are in ``order`` (and ``local_points``)."""
        counts = self.counts[cells]
        first = np.repeat(self.starts[cells] - np.cumsum(counts) + counts, counts)
        return first + np.arange(int(counts.sum()))


def candidate_pairs(points: np.ndarray, normals: np.ndarray, views: ViewSet,
                    view_slice: slice, config: VisibilityConfig, grid: PointGrid | None = None):
    """Point-view pairs of one block of views that pass the image, range and facing tests.

    Returns (point index, view index, ray origins, unit directions, distances to the view);
    the pairs are view-major.
    """
    grid = grid or PointGrid.build(points, config.cull_cell_m)
    point_idx, view_idx = _pairs_in_view(grid, normals, views, view_slice, config)
    origins, directions, ray_length = _rays_to_views(points, normals, views.positions, point_idx,
                                                     view_idx, config.occlusion_offset,
                                                     np.float64)
    return point_idx, view_idx, origins, directions, ray_length


def _pairs_in_view(grid: PointGrid, normals: np.ndarray, views: ViewSet, view_slice: slice,
                   config: VisibilityConfig, chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray]:
    """(point index, view index) of the pairs that pass the image, range and facing tests,
    view-major.

    The grid's cells are culled first; the points of the cells left are then tested in
    float32, comparing x and y with the frustum's slopes instead of dividing by depth, for
    runs of views with about ``chunk`` candidates at a time (few numpy calls per view, and
    temporaries that stay in cache).
    """
    positions = views.positions[view_slice]
    rotations = views.rotations[view_slice].astype(np.float32)
    camera = views.camera
    view_of_cell, cells = np.nonzero(grid.cells_in_view(positions, rotations, camera,
                                                        config.max_range))
    cell_start = np.concatenate([[0], np.cumsum(np.bincount(view_of_cell,
                                                            minlength=len(positions)))])
    candidate_counts = np.bincount(view_of_cell, weights=grid.counts[cells],
                                   minlength=len(positions)).astype(np.int64)
    local_views = (positions - grid.origin).astype(np.float32)[:, :, None]
    left, right = -camera.cx / camera.fx, (camera.width - camera.cx) / camera.fx
    top, bottom = -camera.cy / camera.fy, (camera.height - camera.cy) / camera.fy
    point_parts, pair_counts = [np.zeros(0, np.int64)], np.zeros(len(positions), np.int64)
    for first, last in _runs(candidate_counts, chunk):
        slots = grid.slots_of(cells[cell_start[first]:cell_start[last]])
        candidates = grid.order[slots]
        rel = np.take(grid.local_points, slots, axis=1)    # view -> point, one row per axis
        camera_frame = np.empty_like(rel)
        end = np.cumsum(candidate_counts[first:last])
        for view, stop in zip(range(first, last), end):
            run = slice(stop - candidate_counts[view], stop)
            rel[:, run] -= local_views[view]
            np.matmul(rotations[view].T, rel[:, run], out=camera_frame[:, run])  # R^T (x - v)
        x, y, z = camera_frame
        mask = z > 1e-6
        mask &= x >= left * z
        mask &= x <= right * z
        mask &= y >= top * z
        mask &= y <= bottom * z
        mask &= np.einsum("kn,kn->n", rel, rel) <= config.max_range ** 2
        if config.front_facing_only:
            local_normals = np.take(normals, candidates, axis=0).T.astype(np.float32, order="C")
            mask &= np.einsum("kn,kn->n", local_normals, rel) < 0
        kept = np.flatnonzero(mask)
        point_parts.append(candidates[kept])
        pair_counts[first:last] = np.diff(np.searchsorted(kept, end), prepend=0)
    view_idx = np.repeat(np.arange(view_slice.start, view_slice.start + len(positions)), pair_counts)
    return np.concatenate(point_parts), view_idx


def _runs(sizes: np.ndarray, target: int):
    """(first, last) of consecutive runs of items with about ``target`` in all (at least one
    item each)."""
    ends = np.cumsum(sizes)
    first = 0
    while first < len(sizes):
        last = int(np.searchsorted(ends, ends[first] - sizes[first] + target, side="right"))
        last = max(first + 1, last)
        yield first, last
        first = last


def _rays_to_views(points: np.ndarray, normals: np.ndarray, positions: np.ndarray,
                   point_idx: np.ndarray, view_idx: np.ndarray, occlusion_offset: float,
                   dtype, shift: np.ndarray | None = None, chunk: int = 1 << 14):
    """(origins, unit directions, lengths) as ``dtype`` of the occlusion rays from the points,
    lifted along their normals, to the views; origins about ``shift`` when given (a
    `RayCaster`'s frame). Computed in float64, ``chunk`` rays at a time so that the
    temporaries stay in cache."""
    origins = np.empty((len(point_idx), 3), dtype)
    directions = np.empty((len(point_idx), 3), dtype)
    ray_length = np.empty(len(point_idx), dtype)
    for start in range(0, len(point_idx), chunk):
        part = slice(start, start + chunk)
        origin = np.take(points, point_idx[part], axis=0)
        origin += occlusion_offset * np.take(normals, point_idx[part], axis=0)
        to_view = np.take(positions, view_idx[part], axis=0)
        to_view -= origin
        origins[part] = origin if shift is None else origin - shift
        squares = np.square(to_view, out=origin)
        length = squares[:, 0] + squares[:, 1]            # as np.linalg.norm sums them
        length += squares[:, 2]
        np.sqrt(length, out=length)
        ray_length[part] = length
        np.maximum(length, 1e-12, out=length)
        for axis in range(3):                             # long loops, not rows of three
            np.divide(to_view[:, axis], length, out=directions[part, axis])
    return origins, directions, ray_length


def compute_visibility(points: np.ndarray, normals: np.ndarray, views: ViewSet,
                       caster: RayCaster, config: VisibilityConfig | None = None,
                       grid: PointGrid | None = None) -> Visibility:
    """Point-view visibility against the proxy held by ``caster``; ``grid``: the points'
    `PointGrid` when the caller keeps one (it is built here otherwise)."""
    config = config or VisibilityConfig()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    num_points, num_views = len(points), len(views)
    if num_points == 0 or num_views == 0:
        return Visibility(np.zeros(num_points + 1, np.int64), np.zeros(0, np.int32), num_views)
    if grid is None:
        grid = PointGrid.build(points, config.cull_cell_m)
    elif grid.num_points != num_points:
        raise ValueError(f"the point grid holds {grid.num_points} points, not {num_points}")
    block = max(1, config.pair_batch // len(grid.centres))
    point_parts, view_parts, rays = [], [], 0
    for start in range(0, num_views, block):
        point_idx, view_idx = _pairs_in_view(grid, normals, views,
                                             slice(start, min(start + block, num_views)), config)
        if len(point_idx) == 0:
            continue
        origins, directions, length = _rays_to_views(points, normals, views.positions, point_idx,
                                                     view_idx, config.occlusion_offset,
                                                     np.float32, caster.shift)
        visible = np.flatnonzero(~caster.occluded_local(origins, directions, length))
        rays += len(point_idx)
        point_parts.append(point_idx[visible])
        view_parts.append(view_idx[visible])
    if not point_parts:
        return Visibility(np.zeros(num_points + 1, np.int64), np.zeros(0, np.int32), num_views,
                          rays)
    return Visibility.from_pairs(np.concatenate(point_parts), np.concatenate(view_parts),
                                 num_points, num_views, rays)
