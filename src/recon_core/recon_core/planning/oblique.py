"""The industry oblique-photography grid: a nadir and four obliques at every grid station.

Line and photo spacing follow from the forward / side overlap and the nadir footprint at the
flight height above the proxy's ground, as in DJI Terra or Pix4Dcapture's oblique missions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.geometry.terrain import Terrain, terrain_from_mesh


@dataclass
class ObliqueGridConfig:
    """Grid parameters (a PlanAcquisition goal's parameters_yaml overrides them by name)."""

    flight_altitude: float = 60.0
    """Flight altitude in the map frame (m above the origin, which the scene loaders put at
    the proxy's lowest point); the footprint uses the height above that lowest point. Above
    the ground with ``follow_terrain``."""
    front_overlap: float = 0.8
    """Forward overlap of consecutive nadir images along a line (0..1)."""
    side_overlap: float = 0.7
    """Side overlap of nadir images on neighbouring lines (0..1)."""
    oblique_pitch_deg: float = 45.0
    """Oblique camera pitch below the horizon (degrees)."""
    margin: float | None = None
    """Extension of the grid beyond the proxy's footprint (m); None = what makes the obliques
    reach the proxy's edge: flight height / tan(pitch)."""
    heading_deg: float = 0.0
    """Direction of the flight lines, clockwise from North (degrees)."""
    follow_terrain: bool = False
    """``flight_altitude`` is the height above the ground under each station (the proxy's
    terrain), as terrain-following mapping apps fly, instead of map z."""


def grid_stations(bounds_xy: np.ndarray, camera: CameraModel, height: float,
                  config: ObliqueGridConfig) -> tuple[np.ndarray, float, float]:
    """Grid station (x, y) in a lawn-mower order, plus line and photo spacing (m)."""
    for name in ("front_overlap", "side_overlap"):
        value = getattr(config, name)
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{name} must be in [0, 1), got {value}")
    across, along = camera.ground_footprint(height)  # image width across track
    photo_spacing = max(along * (1.0 - config.front_overlap), 1.0)
    line_spacing = max(across * (1.0 - config.side_overlap), 1.0)
    margin = config.margin
    if margin is None:
        margin = height / np.tan(np.radians(max(config.oblique_pitch_deg, 5.0)))
    heading = np.radians(config.heading_deg)
    along_axis = np.array([np.sin(heading), np.cos(heading)])
    across_axis = np.array([np.cos(heading), -np.sin(heading)])
    lo, hi = bounds_xy
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    centre = corners.mean(axis=0)
    a = (corners - centre) @ along_axis
    c = (corners - centre) @ across_axis
    along_ticks = _ticks(a.min() - margin, a.max() + margin, photo_spacing)
    across_ticks = _ticks(c.min() - margin, c.max() + margin, line_spacing)
    stations = []
    for line, offset in enumerate(across_ticks):
        ticks = along_ticks if line % 2 == 0 else along_ticks[::-1]
        stations += [centre + t * along_axis + offset * across_axis for t in ticks]
    return np.asarray(stations), line_spacing, photo_spacing


def _ticks(start: float, stop: float, step: float) -> np.ndarray:
    """Evenly spaced values covering [start, stop], centred on the interval."""
    count = int(np.ceil((stop - start) / step)) + 1
    centre = 0.5 * (start + stop)
    return centre + (np.arange(count) - (count - 1) / 2.0) * step


def plan_oblique_grid(mesh: trimesh.Trimesh, camera: CameraModel,
                      config: ObliqueGridConfig | None = None,
                      terrain: Terrain | None = None) -> ViewSet:
    """Nadir + four obliques (headings of the line, +90, +180, +270) at every station; with
    ``follow_terrain``, each station at ``flight_altitude`` above ``terrain`` (default: the
    proxy's)."""
    config = config or ObliqueGridConfig()
    ground = 0.0 if config.follow_terrain else float(mesh.bounds[0][2])
    height = config.flight_altitude - ground
    if height <= 0:
        raise ValueError(f"flight altitude {config.flight_altitude} m is not above the proxy's "
                         f"ground at {ground:.1f} m")
    stations, _, _ = grid_stations(mesh.bounds[:, :2], camera, height, config)
    headings = config.heading_deg + np.array([0.0, 0.0, 90.0, 180.0, 270.0])
    pitches = np.array([-90.0] + [-config.oblique_pitch_deg] * 4)
    rotations = gimbal_to_optical(headings, pitches)
    altitudes = np.full(len(stations), config.flight_altitude)
    if config.follow_terrain:
        altitudes = altitudes + (terrain or terrain_from_mesh(mesh)).height(stations)
    positions = np.repeat(np.column_stack([stations, altitudes]), len(headings), axis=0)
    return ViewSet(positions, np.tile(rotations, (len(stations), 1, 1)), camera)
