"""Flight constraints and the safety checks every planner and the mission bridge share."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from shapely import contains_xy
from shapely.geometry import Polygon

from recon_core.geometry.frames import geodetic_to_enu
from recon_core.geometry.terrain import Terrain, terrain_from_mesh
from recon_core.geometry.visibility import RayCaster


@dataclass
class FlightConstraints:
    """What a plan must respect. Altitudes are metres above the map origin."""

    min_altitude: float = 20.0
    """Lowest allowed viewpoint (m above the map origin)."""
    max_altitude: float = 120.0
    """Highest allowed viewpoint (m); 120 m is the EU/US open-category ceiling above ground."""
    min_distance_to_proxy: float = 8.0
    """Minimum clearance between a viewpoint and the proxy surface (m)."""
    max_images: int = 0
    """Most viewpoints in the plan; 0 = no limit."""
    max_flight_time_s: float = 0.0
    """Longest estimated flight (s) at ``speed``; 0 = no limit."""
    speed: float = 8.0
    """Cruise speed used for flight-time estimates (m/s)."""
    geofence: list[tuple[float, float]] = field(default_factory=list)
    """Polygon (x, y) in map metres the plan must stay inside; empty = no fence."""
    above_ground: bool = False
    """The altitude band counts height above the ground under each viewpoint (the proxy's
    terrain, geometry.terrain) instead of map z."""


def geofence_from_geojson(path: Path, origin: tuple[float, float, float]) -> list[tuple[float, float]]:
    """The map-frame fence of a GeoJSON file (RFC 7946: longitude, latitude in WGS84) holding
    one Polygon: a bare geometry, a Feature, or a FeatureCollection of one Feature. Only the
    exterior ring is used (a MAVLink inclusion fence has no holes); the closing vertex that
    GeoJSON repeats is dropped."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot read the geofence {path}: {error}") from error
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        features = data.get("features") or []
        if len(features) != 1:
            raise ValueError(f"{path}: a geofence FeatureCollection must hold exactly one "
                             f"Feature, not {len(features)}")
        data = features[0]
    if isinstance(data, dict) and data.get("type") == "Feature":
        data = data.get("geometry")
    if not isinstance(data, dict) or data.get("type") != "Polygon":
        raise ValueError(f"{path}: the geofence must be a GeoJSON Polygon")
    try:
        ring = np.asarray(data["coordinates"][0], dtype=float)[:, :2]
    except (KeyError, IndexError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: the Polygon has no readable exterior ring") from error
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    if len(ring) < 3 or not np.all(np.isfinite(ring)):
        raise ValueError(f"{path}: the exterior ring needs at least 3 finite vertices")
    if np.any(np.abs(ring[:, 0]) > 180) or np.any(np.abs(ring[:, 1]) > 90):
        raise ValueError(f"{path}: coordinates must be longitude, latitude in degrees (RFC 7946)")
    lla = np.column_stack([ring[:, 1], ring[:, 0], np.full(len(ring), origin[2])])
    enu = geodetic_to_enu(lla, origin).reshape(-1, 3)
    polygon = [(float(x), float(y)) for x, y, _ in enu]
    if not Polygon(polygon).is_valid:
        raise ValueError(f"{path}: the geofence polygon intersects itself")
    return polygon


def polygon_from_flat(flat) -> list[tuple[float, float]]:
    """A flat [x0, y0, x1, y1, ...] list (a ROS parameter) -> polygon. Empty or one value
    (``[0.0]``: ROS 2 parameters cannot be empty double arrays) means no polygon; anything else
    must be at least 3 (x, y) vertices."""
    values = [float(v) for v in flat]
    if len(values) <= 1:
        return []
    if len(values) % 2:
        raise ValueError(f"a polygon needs an even number of values (x, y pairs), got {len(values)}")
    if len(values) < 6:
        raise ValueError(f"a polygon needs at least 3 vertices, got {len(values) // 2}")
    return list(zip(values[0::2], values[1::2]))


@dataclass
class SafetyReport:
    """Per-viewpoint verdicts; ``ok`` is their conjunction."""

    in_altitude_band: np.ndarray
    clearance_m: np.ndarray
    inside_proxy: np.ndarray
    in_geofence: np.ndarray
    constraints: FlightConstraints

    @classmethod
    def concatenate(cls, reports: list[SafetyReport]) -> SafetyReport:
        """One report of consecutive chunks checked under the same constraints."""
        fields = ("in_altitude_band", "clearance_m", "inside_proxy", "in_geofence")
        return cls(*(np.concatenate([getattr(r, f) for r in reports]) for f in fields),
                   reports[0].constraints)

    @property
    def ok(self) -> np.ndarray:
        return (self.in_altitude_band & ~self.inside_proxy & self.in_geofence
                & (self.clearance_m >= self.constraints.min_distance_to_proxy))

    def reasons(self, index: int) -> list[str]:
        """Human-readable reasons why viewpoint ``index`` is unsafe."""
        c, out = self.constraints, []
        if not self.in_altitude_band[index]:
            out.append(f"outside the altitude band [{c.min_altitude}, {c.max_altitude}] m"
                       + (" above ground" if c.above_ground else ""))
        if self.inside_proxy[index]:
            out.append("inside the proxy (a building or under the ground)")
        elif self.clearance_m[index] < c.min_distance_to_proxy:
            out.append(f"{self.clearance_m[index]:.1f} m from the proxy, under the minimum "
                       f"{c.min_distance_to_proxy} m")
        if not self.in_geofence[index]:
            out.append("outside the geofence")
        return out


class ProximityIndex:
    """Exact "closer than d to the proxy" tests, fast enough for an optimiser's inner loop.

    ``trimesh``'s closest-point query costs ~3.5 ms a call on a city block; planners test one
    candidate pose at a time thousands of times. The proxy's triangles, split to at most
    ``max_edge`` metres, go into a k-d tree of centroids: only triangles whose bounding sphere
    reaches within d of a position are measured exactly.
    """

    def __init__(self, mesh: trimesh.Trimesh, max_edge: float = 6.0):
        vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge)
        self.triangles = np.asarray(vertices, dtype=float)[faces]
        self.centroids = self.triangles.mean(axis=1)
        self.radii = np.linalg.norm(self.triangles - self.centroids[:, None], axis=2).max(axis=1)
        self.max_radius = float(self.radii.max()) if len(self.radii) else 0.0
        self.tree = cKDTree(self.centroids)

    def closer_than(self, positions: np.ndarray, distance: float) -> np.ndarray:
        """True where a position is strictly closer than ``distance`` to the proxy surface."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        near = np.zeros(len(positions), dtype=bool)
        if len(positions) == 0 or len(self.centroids) == 0:
            return near
        lists = self.tree.query_ball_point(positions, distance + self.max_radius)
        counts = np.array([len(found) for found in lists])
        if counts.sum() == 0:
            return near
        which = np.repeat(np.arange(len(positions)), counts)
        triangle = np.concatenate([np.asarray(found, dtype=np.int64) for found in lists])
        reach = np.linalg.norm(positions[which] - self.centroids[triangle], axis=1)
        keep = reach < distance + self.radii[triangle]
        which, triangle = which[keep], triangle[keep]
        if len(which) == 0:
            return near
        closest = trimesh.triangles.closest_point(self.triangles[triangle], positions[which])
        gap = np.linalg.norm(closest - positions[which], axis=1)
        near[which[gap < distance]] = True
        return near


EDGE_SHIFT_M = np.array([1.3e-4, 0.7e-4, 0.0])
"""Horizontal shift of the two rays of :meth:`SafetyChecker.inside` (m): off every round
coordinate, far below any clearance that matters."""


CLIMB_MARGIN_M = 0.5
"""The take-off climb is checked from this far above the clearance over home."""
PLANNING_MARGIN_M = 0.25
"""Extra clearance (m) the planners' fast checks keep (SafetyChecker.viewpoints_ok and
legs_ok), so that what they accept is not refused by the bridge's exact check over rounding."""


def flight_path(positions: np.ndarray, home: np.ndarray, min_distance_m: float,
                start: np.ndarray | None = None) -> np.ndarray:
    """The path the vehicle flies through the viewpoints at ``positions``, as checkable
    points: the take-off climb from ``min_distance_m`` above ``home`` (lower, the ground
    itself is within the clearance) to the first viewpoint's altitude, or, for a continuation
    in the air, the vehicle's position ``start``; the viewpoints; and the return at the last
    one's altitude to above home (the vertical descent to land follows). The planners' tours
    (planning.pipeline.safe_tour) and the mission bridge check the same path."""
    home = np.asarray(home, float)
    positions = np.asarray(positions, float).reshape(-1, 3)
    first, last = positions[0], positions[-1]
    if start is not None:
        begin = np.asarray(start, float).reshape(1, 3)
    else:
        begin = [[home[0], home[1], min(home[2] + min_distance_m + CLIMB_MARGIN_M, first[2])],
                 [home[0], home[1], first[2]]]
    return np.vstack([begin, positions, [home[0], home[1], last[2]]])


def flown_path(positions: np.ndarray, home: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """The whole path the vehicle flies, for its length and time: from home on the ground
    straight up to the first viewpoint's altitude (a continuation in the air: from the
    vehicle's position ``start`` to the first viewpoint), the viewpoints in order, back at the
    last one's altitude to above home, and down to land. :func:`flight_path` is the part of it
    that is checked for clearance."""
    home = np.asarray(home, float).reshape(3)
    positions = np.asarray(positions, float).reshape(-1, 3)
    begin = [home] if start is None else [np.asarray(start, float).reshape(3)]
    if len(positions) == 0:
        return np.vstack([*begin, home])
    if start is None:
        begin.append([home[0], home[1], positions[0, 2]])
    return np.vstack([*begin, positions, [home[0], home[1], positions[-1, 2]], home])


class SafetyChecker:
    """Clearance, inside-the-proxy, altitude-band and geofence tests against one proxy."""

    def __init__(self, mesh: trimesh.Trimesh, caster: RayCaster | None = None):
        self.mesh = mesh
        self.caster = caster or RayCaster(mesh)
        self._proximity = trimesh.proximity.ProximityQuery(mesh)
        self._index: ProximityIndex | None = None
        self._terrain: Terrain | None = None

    @property
    def terrain(self) -> Terrain:
        """The proxy's ground (built on first use)."""
        if self._terrain is None:
            self._terrain = terrain_from_mesh(self.mesh, self.caster)
        return self._terrain

    def band_height(self, positions: np.ndarray, constraints: FlightConstraints) -> np.ndarray:
        """What the altitude band is compared with: map z, or the height above ground."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        return self.terrain.height_above(positions) if constraints.above_ground else positions[:, 2]

    def viewpoints_ok(self, positions: np.ndarray, constraints: FlightConstraints,
                      margin: float = PLANNING_MARGIN_M) -> np.ndarray:
        """The verdict of :meth:`check` (``ok``) for candidate poses, ~50x faster; ``margin``
        metres of extra clearance keep a pose accepted here from being refused by the exact
        check over rounding."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        if self._index is None:
            self._index = ProximityIndex(self.mesh)
        z = self.band_height(positions, constraints)
        ok = (z >= constraints.min_altitude) & (z <= constraints.max_altitude)
        if constraints.geofence and ok.any():
            ok[ok] = contains_xy(Polygon(constraints.geofence), positions[ok, 0], positions[ok, 1])
        if ok.any():
            ok[ok] = ~self._index.closer_than(positions[ok],
                                              constraints.min_distance_to_proxy + margin)
        if ok.any():
            ok[ok] = ~self.inside(positions[ok])
        return ok

    def legs_ok(self, starts: np.ndarray, ends: np.ndarray, constraints: FlightConstraints,
                step_m: float = 2.0, margin: float = PLANNING_MARGIN_M) -> np.ndarray:
        """Per leg start -> end, True when every point along it passes :meth:`viewpoints_ok`
        apart from the altitude band (a straight leg between two heights in the band stays in
        it); a leg between two views inside a non-convex geofence can leave it, so the fence
        is tested along the leg. The fast counterpart of :meth:`unsafe_legs` for many legs."""
        starts = np.asarray(starts, dtype=float).reshape(-1, 3)
        ends = np.asarray(ends, dtype=float).reshape(-1, 3)
        if len(starts) == 0:
            return np.zeros(0, dtype=bool)
        samples = np.maximum(np.ceil(np.linalg.norm(ends - starts, axis=1) / step_m), 1).astype(int)
        leg = np.repeat(np.arange(len(starts)), samples + 1)
        fraction = np.concatenate([np.linspace(0.0, 1.0, n + 1) for n in samples])[:, None]
        points = starts[leg] + fraction * (ends[leg] - starts[leg])
        if self._index is None:
            self._index = ProximityIndex(self.mesh)
        bad = self._index.closer_than(points, constraints.min_distance_to_proxy + margin)
        bad |= self._outside_fence(points, constraints)
        bad[~bad] = self.inside(points[~bad])
        ok = ~self._crosses_surface(starts, ends)
        ok[np.unique(leg[bad])] = False
        return ok

    def _crosses_surface(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """True where the straight leg start -> end meets the proxy's surface. The samples
        every ``step_m`` test the clearance around points; under a clearance of half the step,
        a leg could pass through a thin wall or a roof's slab between two of them."""
        vectors = ends - starts
        length = np.linalg.norm(vectors, axis=1)
        crosses = np.zeros(len(starts), dtype=bool)
        moving = length > 1e-9
        if moving.any():
            crosses[moving] = self.caster.occluded(starts[moving], vectors[moving] / length[moving, None],
                                                   length[moving])
        return crosses

    def clearance(self, positions: np.ndarray) -> np.ndarray:
        """Distance (m) from each position to the nearest point of the proxy surface."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        if len(positions) == 0:
            return np.zeros(0)
        return self._proximity.on_surface(positions)[1]

    def inside(self, positions: np.ndarray) -> np.ndarray:
        """True where a position is enclosed: the first surface straight above it is seen from
        its back (under a roof) or the first surface below is hit from behind (under ground).

        Each vertical ray is cast twice, from the position shifted by ``EDGE_SHIFT_M`` to
        either side, and both must agree: a ray along a roof's edge can slip between its
        triangles and meet the building's floor from behind (Embree's non-watertight test; it
        happened on an AMD EPYC CPU above a tower's edge and not on the Intel build machine)."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        if len(positions) == 0:
            return np.zeros(0, dtype=bool)
        normals = self.mesh.face_normals
        enclosed = np.zeros(len(positions), dtype=bool)
        for direction in ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0]):
            rays = np.tile(direction, (len(positions), 1))
            both = np.ones(len(positions), dtype=bool)
            for side in (1.0, -1.0):
                face, _ = self.caster.first_hit(positions + side * EDGE_SHIFT_M, rays)
                hit = face >= 0
                from_behind = np.zeros(len(positions), dtype=bool)
                from_behind[hit] = normals[face[hit]] @ np.asarray(direction) > 0
                both &= from_behind
            enclosed |= both
        return enclosed

    def unsafe_legs(self, positions: np.ndarray, constraints: FlightConstraints,
                    step_m: float = 2.0) -> np.ndarray:
        """Indices i of the legs positions[i] -> positions[i + 1] that pass inside the proxy or
        through its surface, closer to it than the minimum distance, or outside the geofence:
        safe viewpoints can still be joined by a line through a building or across a
        non-convex fence's edge."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        if len(positions) < 2:
            return np.zeros(0, dtype=np.int64)
        starts, ends = positions[:-1], positions[1:]
        samples = np.maximum(np.ceil(np.linalg.norm(ends - starts, axis=1) / step_m), 1).astype(int)
        leg = np.repeat(np.arange(len(starts)), samples + 1)
        fraction = np.concatenate([np.linspace(0.0, 1.0, n + 1) for n in samples])[:, None]
        points = starts[leg] + fraction * (ends[leg] - starts[leg])
        bad = (self.clearance(points) < constraints.min_distance_to_proxy) | self.inside(points) \
            | self._outside_fence(points, constraints)
        return np.union1d(np.unique(leg[bad]), np.nonzero(self._crosses_surface(starts, ends))[0])

    @staticmethod
    def _outside_fence(points: np.ndarray, constraints: FlightConstraints) -> np.ndarray:
        if not constraints.geofence:
            return np.zeros(len(points), dtype=bool)
        return ~contains_xy(Polygon(constraints.geofence), points[:, 0], points[:, 1])

    def check(self, positions: np.ndarray, constraints: FlightConstraints) -> SafetyReport:
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        z = self.band_height(positions, constraints)
        band = (z >= constraints.min_altitude) & (z <= constraints.max_altitude)
        if constraints.geofence:
            fence = Polygon(constraints.geofence)
            in_fence = contains_xy(fence, positions[:, 0], positions[:, 1])
        else:
            in_fence = np.ones(len(positions), dtype=bool)
        return SafetyReport(band, self.clearance(positions), self.inside(positions), in_fence,
                            constraints)


def safe_takeoff_point(safety: SafetyChecker, min_distance_m: float, top_z: float,
                       near: tuple[float, float] = (0.0, 0.0), radius_m: float = 200.0,
                       step_m: float = 5.0, geofence: list[tuple[float, float]] | None = None
                       ) -> np.ndarray | None:
    """The open-ground point nearest ``near`` (map x, y) from which the vertical climb to
    ``top_z`` keeps ``min_distance_m`` from the proxy (what :func:`flight_path` checks), on a
    ``step_m`` grid within ``radius_m`` (and inside ``geofence``, if given); None if there is
    none. Ground is the proxy's first surface below, facing up and within 2 m of its lowest
    point (a roof is no take-off site)."""
    offsets = np.arange(-radius_m, radius_m + step_m / 2, step_m)
    grid = np.array([(near[0] + dx, near[1] + dy) for dx in offsets for dy in offsets
                     if math.hypot(dx, dy) <= radius_m])
    if geofence:
        grid = grid[contains_xy(Polygon(geofence), grid[:, 0], grid[:, 1])]
        if len(grid) == 0:
            return None
    grid = grid[np.argsort(np.hypot(grid[:, 0] - near[0], grid[:, 1] - near[1]), kind="stable")]
    lowest = float(safety.mesh.bounds[0, 2])
    above = np.column_stack([grid, np.full(len(grid), top_z + 1.0)])
    face, distance = safety.caster.first_hit(above, np.tile([0.0, 0.0, -1.0], (len(grid), 1)))
    for k in range(len(grid)):
        ground = top_z + 1.0 - float(distance[k]) if face[k] >= 0 else lowest
        if face[k] >= 0 and (safety.mesh.face_normals[face[k]][2] < 0.7 or ground > lowest + 2.0):
            continue
        start = ground + min_distance_m + CLIMB_MARGIN_M
        if start >= top_z:
            continue
        column = np.array([[grid[k, 0], grid[k, 1], start], [grid[k, 0], grid[k, 1], top_z]])
        # With the planners' margin, so that a plan from here passes their own leg check too.
        clearance = FlightConstraints(min_distance_to_proxy=min_distance_m + PLANNING_MARGIN_M)
        if len(safety.unsafe_legs(column, clearance)) == 0:
            return np.array([grid[k, 0], grid[k, 1], ground])
    return None
