"""From planned viewpoints to a MAVLink mission, and the checks before one may fly.

A mission is, in order:

* ArduPilot only: item 0, the home position (MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL, AMSL).
  ArduPilot reserves seq 0 for home and never flies it; whatever is uploaded there is lost;
* MAV_CMD_NAV_TAKEOFF (22): a vertical climb above the take-off point to the first
  viewpoint's altitude (both firmwares refuse or improvise an AUTO start on the ground without
  one; the climb is checked for clearance like every leg);
* MAV_CMD_DO_CHANGE_SPEED (178);
* three items per viewpoint (MAV_FRAME_GLOBAL_RELATIVE_ALT for the waypoint,
  MAV_FRAME_MISSION for the commands):
  - MAV_CMD_NAV_WAYPOINT (16): hold, acceptance radius, yaw = camera heading, lat, lon, alt;
  - MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (1000): pitch, yaw (earth frame, YAW_LOCK flag);
  - MAV_CMD_IMAGE_START_CAPTURE (2000): one image;
* MAV_CMD_NAV_RETURN_TO_LAUNCH (20: fly home, land, disarm).

A continuation (``takeoff=False``), which replaces the rest of a mission in flight after a
re-plan, has no take-off item: the vehicle is already in the air, and flies from where it
holds to the first viewpoint; that leg is checked like every other (``validate_mission``'s
``start``).

Altitudes stay relative to home (computed from the planned map z) also when the plan counts
heights above ground: the vehicle's own terrain data (MAV_FRAME_GLOBAL_TERRAIN_ALT) is not the
ground the plan's clearances were checked against.

The same raw items are uploaded by the bridge and written to the QGC .plan export (where, as
QGroundControl does for ArduPilot, the home item lives in ``plannedHomePosition``), so what is
flown is what is exported. Mission progress (MISSION_CURRENT) counts items from seq 0 on both
firmwares, ArduPilot's home included.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import enu_to_geodetic, optical_to_gimbal
from recon_core.planning.constraints import (
    FlightConstraints,
    SafetyChecker,
    flight_path,
    polygon_from_flat,
)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
GIMBAL_MANAGER_FLAGS_YAW_LOCK = 16
SPEED_TYPE_GROUND = 1
FIRMWARES = ("px4", "ardupilot", "generic")
"""Autopilot firmwares a mission can be made for ("generic": a plain MAVLink mission, as PX4)."""
POSTAMBLE_ITEMS = 1
"""Items after the last viewpoint: return to launch."""
ITEMS_PER_VIEWPOINT = 3
"""Raw items per photo viewpoint: waypoint, gimbal, capture."""


def check_firmware(firmware: str) -> str:
    """``firmware`` if it is one of FIRMWARES, else a ValueError that lists them."""
    if firmware not in FIRMWARES:
        raise ValueError(f"unknown firmware {firmware!r}; expected one of {', '.join(FIRMWARES)}")
    return firmware


def preamble_items(firmware: str = "px4", takeoff: bool = True) -> int:
    """Items before the first viewpoint: [home (ArduPilot),] [take-off,] speed change."""
    return (2 if check_firmware(firmware) == "ardupilot" else 1) + int(takeoff)


def mission_item_count(num_viewpoints: int, firmware: str = "px4", takeoff: bool = True) -> int:
    """How many MAVLink items a mission of this many viewpoints has."""
    return preamble_items(firmware, takeoff) + ITEMS_PER_VIEWPOINT * num_viewpoints + POSTAMBLE_ITEMS


def viewpoints_done(items_done: int, num_viewpoints: int, firmware: str = "px4",
                    takeoff: bool = True) -> int:
    """Viewpoints photographed once the vehicle reports ``items_done`` items complete (its
    current item's seq)."""
    done = max(items_done - preamble_items(firmware, takeoff), 0) // ITEMS_PER_VIEWPOINT
    return int(min(done, num_viewpoints))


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


def waypoints_to_raw_items(waypoints: list[MissionWaypoint], hold_s: float = 1.0,
                           firmware: str = "px4", home_lla: tuple[float, float, float] | None = None,
                           takeoff: bool = True) -> list[RawMissionItem]:
    """The MAVLink items of a waypoint list for ``firmware`` (see the module docstring); the
    mission flies at the first waypoint's speed. ``home_lla`` (latitude, longitude, altitude
    AMSL of the take-off point) is ArduPilot's item 0 and is required for it. Without
    ``takeoff``: a continuation for a vehicle in the air."""
    if not waypoints:
        raise ValueError("a mission needs at least one waypoint")
    items: list[RawMissionItem] = []
    if check_firmware(firmware) == "ardupilot":
        if home_lla is None:
            raise ValueError("an ArduPilot mission needs the home position (its item 0)")
        lat, lon, alt = home_lla
        items.append(RawMissionItem(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0,
                                    int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt)))
    first = waypoints[0]
    if takeoff:
        # Take-off straight up (lat/lon 0: here; yaw NaN: keep the heading) to the first altitude.
        items.append(RawMissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_TAKEOFF,
                                    0.0, 0.0, 0.0, math.nan, 0, 0, first.relative_altitude_m))
    items.append(RawMissionItem(len(items), MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED,
                                SPEED_TYPE_GROUND, first.speed_m_s, -1.0))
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


LIVE_LIMITS = ("min_altitude", "max_altitude", "altitude_above_ground", "min_distance_to_proxy",
               "geofence", "max_items", "max_leg_m", "speed", "home")
"""The bridge's safety limits that may change while it runs (between missions)."""


def bridge_limits(values: dict) -> tuple[MissionLimits, np.ndarray, float]:
    """(limits, home, speed) from the bridge's LIVE_LIMITS parameter values; ValueError naming
    the first one that is wrong, so a parameter change is applied whole or refused."""
    home = np.asarray(values["home"], dtype=float)
    if home.shape != (3,) or not np.all(np.isfinite(home)):
        raise ValueError("home must be [x, y, z] in map metres")
    for name in ("min_altitude", "max_altitude", "min_distance_to_proxy", "max_leg_m", "speed"):
        if not math.isfinite(float(values[name])):
            raise ValueError(f"{name} must be a finite number")
    if not values["min_altitude"] < values["max_altitude"]:
        raise ValueError(f"the altitude band [{values['min_altitude']}, {values['max_altitude']}] m "
                         "is empty")
    for name in ("min_distance_to_proxy", "max_leg_m", "speed", "max_items"):
        if not values[name] > 0:
            raise ValueError(f"{name} must be positive, got {values[name]}")
    constraints = FlightConstraints(min_altitude=float(values["min_altitude"]),
                                    max_altitude=float(values["max_altitude"]),
                                    min_distance_to_proxy=float(values["min_distance_to_proxy"]),
                                    geofence=polygon_from_flat(values["geofence"]),
                                    above_ground=bool(values.get("altitude_above_ground", False)))
    fence_ceiling_m(constraints, float(home[2]))
    limits = MissionLimits(constraints, max_items=int(values["max_items"]),
                           max_leg_m=float(values["max_leg_m"]))
    return limits, home, float(values["speed"])


def goal_limits(limits: MissionLimits, geofence_flat, above_ground: bool) -> MissionLimits:
    """The limits one ExecuteMission goal flies under: the bridge's, with the goal's own
    geofence (map metres, flat x0, y0, ...; empty = the bridge's) and its altitude band above
    ground when it asks. A goal can narrow the bridge's fence, never leave it (ValueError)."""
    import shapely

    fence = polygon_from_flat(geofence_flat)
    if fence:
        polygon = shapely.Polygon(fence)
        if not polygon.is_valid or polygon.area <= 0:
            raise ValueError("the goal's geofence intersects itself or has no area")
        bridge_fence = limits.constraints.geofence
        if bridge_fence and not shapely.Polygon(bridge_fence).buffer(1e-6).contains(polygon):
            raise ValueError("the goal's geofence leaves the bridge's geofence")
    constraints = dataclasses.replace(limits.constraints,
                                      geofence=fence or limits.constraints.geofence,
                                      above_ground=limits.constraints.above_ground or above_ground)
    return dataclasses.replace(limits, constraints=constraints)


def validate_mission(views: ViewSet, limits: MissionLimits, safety: SafetyChecker | None,
                     home: np.ndarray | None = None, firmware: str = "px4",
                     start: np.ndarray | None = None) -> list[str]:
    """Every reason the mission must not fly; empty when it may. Without a proxy (``safety``
    None) the clearance check cannot be made, and that is itself a reason. With ``home`` (the
    take-off point, map metres) the take-off climb, the leg to the first viewpoint and the
    return are checked like every other leg; with ``start`` too (a continuation in the air),
    the leg from the vehicle's position to the first viewpoint instead of the climb."""
    problems: list[str] = []
    if len(views) == 0:
        return ["the mission has no viewpoints"]
    if not np.all(np.isfinite(views.positions)):
        return ["viewpoint positions contain NaN or inf"]
    items = mission_item_count(len(views), firmware, takeoff=start is None)
    if items > limits.max_items:
        problems.append(f"{items} mission items, over the limit of {limits.max_items}")
    if start is not None and (home is None or not np.all(np.isfinite(start))):
        return problems + ["a continuation needs home and a finite start position"]
    path = views.positions if home is None else \
        flight_path(views.positions, home, limits.constraints.min_distance_to_proxy, start)
    begin = ["take-off", "above home"] if start is None else ["vehicle position"]
    names = [str(i) for i in range(len(views))] if home is None else \
        begin + [str(i) for i in range(len(views))] + ["return above home"]
    legs = np.linalg.norm(np.diff(path, axis=0), axis=1)
    if len(legs) and legs.max() > limits.max_leg_m:
        worst = int(legs.argmax())
        problems.append(f"leg {names[worst]} -> {names[worst + 1]} is "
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
        legs = safety.unsafe_legs(path, limits.constraints)
        for index in legs[:10]:
            problems.append(f"leg {names[index]} -> {names[index + 1]} passes within "
                            f"{limits.constraints.min_distance_to_proxy} m of the proxy or through it"
                            + (", or leaves the geofence" if limits.constraints.geofence else ""))
        if len(legs) > 10:
            problems.append(f"... and {len(legs) - 10} more unsafe legs")
    return problems


FENCE_CEILING_PARAMS = {"px4": "GF_MAX_VER_DIST", "ardupilot": "FENCE_ALT_MAX"}
"""The autopilot parameter that holds the fence's ceiling, metres above home: PX4's
"maximum vertical distance from home", ArduPilot's "maximum altitude". A MAVLink fence
(MISSION_TYPE_FENCE) holds polygons and circles, no altitude; a generic vehicle gets none."""


def fence_items(polygon: list[tuple[float, float]], origin: tuple[float, float, float]
                ) -> list[RawMissionItem]:
    """A map-frame inclusion polygon as the MAVLink fence items a vehicle stores
    (MISSION_TYPE_FENCE): one MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION per vertex, param1 =
    the vertex count, in MAV_FRAME_GLOBAL (a fence vertex has no altitude)."""
    vertices = np.asarray(polygon, dtype=float)
    if vertices.ndim != 2 or vertices.shape[1] != 2 or len(vertices) < 3:
        raise ValueError("a fence polygon needs at least 3 (x, y) vertices")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("fence vertices contain NaN or inf")
    lla = enu_to_geodetic(np.column_stack([vertices, np.zeros(len(vertices))]), origin).reshape(-1, 3)
    return [RawMissionItem(seq, MAV_FRAME_GLOBAL, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                           float(len(vertices)), 0.0, 0.0, 0.0,
                           int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0)
            for seq, (lat, lon, _) in enumerate(lla)]


def fence_ceiling_m(constraints: FlightConstraints, home_z: float,
                    ground_top_z: float | None = None) -> float:
    """The altitude band's top as the fence ceiling: metres above the take-off point. A band
    above ground tops out over the highest ground (``ground_top_z``, map z; home's without)."""
    top = constraints.max_altitude
    if constraints.above_ground:
        top += home_z if ground_top_z is None else ground_top_z
    ceiling = top - home_z
    if not ceiling > 0:
        raise ValueError(f"the altitude band's top ({constraints.max_altitude} m) is not above "
                         f"the take-off point ({home_z} m)")
    return float(ceiling)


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
