"""From planned viewpoints to a MAVLink mission, and the checks before one may fly.

A mission starts with one MAV_CMD_DO_CHANGE_SPEED (178) item and ends with
MAV_CMD_NAV_RETURN_TO_LAUNCH (20: fly home, land, disarm). In between, every viewpoint becomes
three MAVLink mission items (MAV_FRAME_GLOBAL_RELATIVE_ALT for the waypoint,
MAV_FRAME_MISSION for the commands):

* MAV_CMD_NAV_WAYPOINT (16): hold, acceptance radius, yaw = camera heading, lat, lon, alt;
* MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (1000): pitch, yaw (earth frame, YAW_LOCK flag);
* MAV_CMD_IMAGE_START_CAPTURE (2000): one image.

The same raw items are uploaded by the bridge and written to the QGC .plan export, so what
is flown is what is exported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import enu_to_geodetic, optical_to_gimbal
from recon_core.planning.constraints import FlightConstraints, SafetyChecker

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
GIMBAL_MANAGER_FLAGS_YAW_LOCK = 16
SPEED_TYPE_GROUND = 1
PREAMBLE_ITEMS = 1
"""Items before the first viewpoint: the speed change."""
POSTAMBLE_ITEMS = 1
"""Items after the last viewpoint: return to launch."""
ITEMS_PER_VIEWPOINT = 3
"""Raw items per photo viewpoint: waypoint, gimbal, capture."""


def mission_item_count(num_viewpoints: int) -> int:
    """How many MAVLink items a mission of this many viewpoints has."""
    return PREAMBLE_ITEMS + ITEMS_PER_VIEWPOINT * num_viewpoints + POSTAMBLE_ITEMS


def viewpoints_done(items_done: int, num_viewpoints: int) -> int:
    """Viewpoints photographed once the vehicle reports ``items_done`` items complete."""
    return int(min(max(items_done - PREAMBLE_ITEMS, 0) // ITEMS_PER_VIEWPOINT, num_viewpoints))


@dataclass(frozen=True)
class MissionWaypoint:
    """One viewpoint as the vehicle flies it: a WGS84 position, the gimbal, one photo."""

    latitude_deg: float
    longitude_deg: float
    relative_altitude_m: float
    """Altitude above the home / take-off position (MAVLink's MAV_FRAME_GLOBAL_RELATIVE_ALT)."""
    speed_m_s: float
    gimbal_pitch_deg: float
    """0 = horizontal, -90 = nadir."""
    gimbal_yaw_deg: float
    """Camera heading, degrees clockwise from North (the vehicle turns to it)."""
    acceptance_radius_m: float = 1.0


@dataclass(frozen=True)
class RawMissionItem:
    """A MAVLink MISSION_ITEM_INT, as MAVSDK's mission_raw plugin and QGC plans hold it."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    """Latitude * 1e7 for global frames."""
    y: int = 0
    """Longitude * 1e7 for global frames."""
    z: float = 0.0
    """Altitude (m) in the item's frame."""
    autocontinue: int = 1


def viewpoints_to_waypoints(views: ViewSet, origin: tuple[float, float, float],
                            home_altitude: float = 0.0, speed_m_s: float = 8.0,
                            acceptance_radius_m: float = 1.0) -> list[MissionWaypoint]:
    """ENU viewpoints -> WGS84 waypoints; relative altitude is above ``home_altitude`` (map z
    of the take-off point), which is what MAV_FRAME_GLOBAL_RELATIVE_ALT means."""
    lla = enu_to_geodetic(views.positions, origin).reshape(-1, 3)
    heading, pitch = optical_to_gimbal(views.rotations)
    heading, pitch = np.atleast_1d(heading), np.atleast_1d(pitch)
    return [MissionWaypoint(float(lat), float(lon), float(z - home_altitude), float(speed_m_s),
                            float(p), float(h), float(acceptance_radius_m))
            for (lat, lon, _), z, p, h in zip(lla, views.positions[:, 2], pitch, heading)]


def waypoints_to_raw_items(waypoints: list[MissionWaypoint], hold_s: float = 1.0
                           ) -> list[RawMissionItem]:
    """The MAVLink items of a waypoint list (see the module docstring); the mission flies at
    the first waypoint's speed."""
    if not waypoints:
        raise ValueError("a mission needs at least one waypoint")
    items = [RawMissionItem(0, MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED, SPEED_TYPE_GROUND,
                            waypoints[0].speed_m_s, -1.0)]
    for wp in waypoints:
        lat, lon = int(round(wp.latitude_deg * 1e7)), int(round(wp.longitude_deg * 1e7))
        items.append(RawMissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_WAYPOINT,
                                    hold_s, wp.acceptance_radius_m, 0.0, wp.gimbal_yaw_deg,
                                    lat, lon, wp.relative_altitude_m))
        items.append(RawMissionItem(len(items), MAV_FRAME_MISSION,
                                    MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, wp.gimbal_pitch_deg,
                                    wp.gimbal_yaw_deg, 0.0, 0.0,
                                    GIMBAL_MANAGER_FLAGS_YAW_LOCK, 0, 0.0))
        items.append(RawMissionItem(len(items), MAV_FRAME_MISSION, MAV_CMD_IMAGE_START_CAPTURE,
                                    0.0, 0.0, 1.0, 0.0, 0, 0, 0.0))
    items.append(RawMissionItem(len(items), MAV_FRAME_MISSION, MAV_CMD_NAV_RETURN_TO_LAUNCH))
    return items


@dataclass
class MissionLimits:
    """What the bridge accepts before upload."""

    constraints: FlightConstraints
    max_items: int = 2_000
    """Most MAVLink items in one mission (autopilots store a bounded number)."""
    max_leg_m: float = 500.0
    """Longest straight leg between consecutive viewpoints (m): a longer one is a planning
    error, not a mission."""


def validate_mission(views: ViewSet, limits: MissionLimits, safety: SafetyChecker | None
                     ) -> list[str]:
    """Every reason the mission must not fly; empty when it may. Without a proxy (``safety``
    None) the clearance check cannot be made, and that is itself a reason."""
    problems: list[str] = []
    if len(views) == 0:
        return ["the mission has no viewpoints"]
    if not np.all(np.isfinite(views.positions)):
        return ["viewpoint positions contain NaN or inf"]
    items = mission_item_count(len(views))
    if items > limits.max_items:
        problems.append(f"{items} mission items, over the limit of {limits.max_items}")
    legs = np.linalg.norm(np.diff(views.positions, axis=0), axis=1)
    if len(legs) and legs.max() > limits.max_leg_m:
        problems.append(f"leg {int(legs.argmax())} -> {int(legs.argmax()) + 1} is "
                        f"{legs.max():.0f} m, over the limit of {limits.max_leg_m:.0f} m")
    if safety is None:
        problems.append("no proxy received yet: cannot check the distance to buildings")
        return problems
    report = safety.check(views.positions, limits.constraints)
    for index in np.nonzero(~report.ok)[0][:10]:
        problems.append(f"viewpoint {index} at {np.round(views.positions[index], 1).tolist()}: "
                        + "; ".join(report.reasons(index)))
    bad = int((~report.ok).sum())
    if bad > 10:
        problems.append(f"... and {bad - 10} more unsafe viewpoints")
    if bad == 0:  # legs are only worth checking between safe viewpoints
        legs = safety.unsafe_legs(views.positions, limits.constraints)
        for index in legs[:10]:
            problems.append(f"leg {index} -> {index + 1} passes within "
                            f"{limits.constraints.min_distance_to_proxy} m of the proxy or through it")
        if len(legs) > 10:
            problems.append(f"... and {len(legs) - 10} more unsafe legs")
    return problems


def mission_differences(expected: list[RawMissionItem], actual: list[RawMissionItem],
                        rel_tol: float = 1e-6) -> list[str]:
    """How two item lists differ, empty when they are the same mission (params compared at
    MAVLink's float32 precision, positions exactly): e.g. a plan file against what a vehicle
    holds."""
    if len(expected) != len(actual):
        return [f"{len(expected)} items expected, {len(actual)} found"]
    differences = []
    for want, got in zip(expected, actual, strict=True):
        for name in ("seq", "frame", "command", "x", "y", "autocontinue"):
            if getattr(want, name) != getattr(got, name):
                differences.append(f"item {want.seq}: {name} {getattr(want, name)} != {getattr(got, name)}")
        for name in ("param1", "param2", "param3", "param4", "z"):
            a, b = float(getattr(want, name)), float(getattr(got, name))
            if not (math.isclose(a, b, rel_tol=rel_tol, abs_tol=1e-6) or (math.isnan(a) and math.isnan(b))):
                differences.append(f"item {want.seq}: {name} {a} != {b}")
    return differences
