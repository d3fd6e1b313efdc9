"""The vehicle-independent mission a bridge uploads: one waypoint per viewpoint."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MissionWaypoint:
    """One mission item: fly to a WGS84 position, point the gimbal, take one photo."""

    latitude_deg: float
    longitude_deg: float
    relative_altitude_m: float
    """Altitude above the home / take-off position (MAVLink's MAV_FRAME_GLOBAL_RELATIVE_ALT)."""
    speed_m_s: float
    gimbal_pitch_deg: float
    """0 = horizontal, -90 = nadir."""
    gimbal_yaw_deg: float
    """Camera heading, degrees clockwise from North (the vehicle turns to it)."""
    take_photo: bool = True
    acceptance_radius_m: float = 1.0
