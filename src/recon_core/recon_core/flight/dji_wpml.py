"""DJI waypoint missions: a KMZ with WPML (``wpmz/template.kml`` and ``wpmz/waylines.wpml``).

WPML (DJI's Waypoint Markup Language, namespace ``http://www.dji.com/wpmz/1.0.2``) is the
format DJI Pilot 2 and FlightHub 2 import. ``waylines.wpml`` is what the aircraft executes;
``template.kml`` is the editable template DJI Pilot 2 expects beside it. Both hold the same
waypoints here, one per viewpoint:

* position (WGS84 longitude, latitude) and height above the take-off point
  (``executeHeightMode`` / ``heightMode`` ``relativeToStartPoint``, as MAVLink's relative frame);
* the aircraft heading (``smoothTransition`` to the camera heading, in -180..180 degrees);
* fly straight and stop at the point (``toPointAndStopWithDiscontinuityCurvature``), then, on
  arrival, rotate the gimbal to the viewpoint's pitch and take one photo (``reachPoint``
  action group in sequence);
* the mission climbs safely to the first waypoint and goes home when done.
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

from recon_core.atomic_files import atomic_path
from recon_core.flight.mission import MissionWaypoint

KML_NS = "http://www.opengis.net/kml/2.2"
WPML_NS = "http://www.dji.com/wpmz/1.0.2"
ET.register_namespace("", KML_NS)
ET.register_namespace("wpml", WPML_NS)


@dataclass(frozen=True)
class DjiAircraft:
    """The enum values WPML's ``droneInfo`` and ``payloadInfo`` name an aircraft and camera by."""

    drone_enum: int
    drone_sub_enum: int
    payload_enum: int


DJI_AIRCRAFT = {
    "mavic3e": DjiAircraft(77, 0, 66),  # Mavic 3 Enterprise, its wide camera
    "mavic3m": DjiAircraft(77, 2, 68),  # Mavic 3 Multispectral, its RGB camera
    "matrice3d": DjiAircraft(91, 0, 80),  # Matrice 3D (DJI Dock 2)
}
"""Aircraft by name, with the values of DJI's WPML enum tables."""


def _wpml(parent: ET.Element, tag: str, text=None) -> ET.Element:
    element = ET.SubElement(parent, f"{{{WPML_NS}}}{tag}")
    if text is not None:
        element.text = _format(text)
    return element


def _format(value) -> str:
    if isinstance(value, float):
        return f"{value:.9g}"
    return str(value)


def _mission_config(document: ET.Element, aircraft: DjiAircraft, speed_m_s: float,
                    takeoff_security_height_m: float) -> None:
    config = _wpml(document, "missionConfig")
    _wpml(config, "flyToWaylineMode", "safely")  # climb first, then fly level to waypoint 0
    _wpml(config, "finishAction", "goHome")
    _wpml(config, "exitOnRCLost", "executeLostAction")
    _wpml(config, "executeRCLostAction", "goBack")
    _wpml(config, "takeOffSecurityHeight", float(takeoff_security_height_m))
    _wpml(config, "globalTransitionalSpeed", float(speed_m_s))
    drone = _wpml(config, "droneInfo")
    _wpml(drone, "droneEnumValue", aircraft.drone_enum)
    _wpml(drone, "droneSubEnumValue", aircraft.drone_sub_enum)
    payload = _wpml(config, "payloadInfo")
    _wpml(payload, "payloadEnumValue", aircraft.payload_enum)
    _wpml(payload, "payloadPositionIndex", 0)


def _heading_180(heading_deg: float) -> float:
    """WPML headings run -180..180 degrees (0 = North, clockwise); ours run 0..360."""
    return (heading_deg + 180.0) % 360.0 - 180.0


def _placemark(folder: ET.Element, index: int, wp: MissionWaypoint, template: bool) -> None:
    placemark = ET.SubElement(folder, f"{{{KML_NS}}}Placemark")
    point = ET.SubElement(placemark, f"{{{KML_NS}}}Point")
    coordinates = ET.SubElement(point, f"{{{KML_NS}}}coordinates")
    coordinates.text = f"{wp.longitude_deg:.9f},{wp.latitude_deg:.9f}"
    _wpml(placemark, "index", index)
    if template:
        _wpml(placemark, "height", float(wp.relative_altitude_m))
        _wpml(placemark, "useGlobalHeight", 0)
        _wpml(placemark, "useGlobalSpeed", 0)
        _wpml(placemark, "useGlobalHeadingParam", 0)
        _wpml(placemark, "useGlobalTurnParam", 0)
    else:
        _wpml(placemark, "executeHeight", float(wp.relative_altitude_m))
    _wpml(placemark, "waypointSpeed", float(wp.speed_m_s))
    heading = _wpml(placemark, "waypointHeadingParam")
    _wpml(heading, "waypointHeadingMode", "smoothTransition")
    _wpml(heading, "waypointHeadingAngle", round(_heading_180(wp.gimbal_yaw_deg), 3))
    _wpml(heading, "waypointHeadingPathMode", "followBadArc")  # the shorter way round
    turn = _wpml(placemark, "waypointTurnParam")
    _wpml(turn, "waypointTurnMode", "toPointAndStopWithDiscontinuityCurvature")
    _wpml(turn, "waypointTurnDampingDist", 0)
    _wpml(placemark, "useStraightLine", 1)
    group = _wpml(placemark, "actionGroup")
    _wpml(group, "actionGroupId", index)
    _wpml(group, "actionGroupStartIndex", index)
    _wpml(group, "actionGroupEndIndex", index)
    _wpml(group, "actionGroupMode", "sequence")
    trigger = _wpml(group, "actionTrigger")
    _wpml(trigger, "actionTriggerType", "reachPoint")
    gimbal = _wpml(group, "action")
    _wpml(gimbal, "actionId", 0)
    _wpml(gimbal, "actionActuatorFunc", "gimbalRotate")
    params = _wpml(gimbal, "actionActuatorFuncParam")
    _wpml(params, "gimbalHeadingYawBase", "aircraft")
    _wpml(params, "gimbalRotateMode", "absoluteAngle")
    _wpml(params, "gimbalPitchRotateEnable", 1)
    _wpml(params, "gimbalPitchRotateAngle", round(float(wp.gimbal_pitch_deg), 3))
    _wpml(params, "gimbalRollRotateEnable", 0)
    _wpml(params, "gimbalRollRotateAngle", 0)
    _wpml(params, "gimbalYawRotateEnable", 0)  # the aircraft heading points the camera
    _wpml(params, "gimbalYawRotateAngle", 0)
    _wpml(params, "gimbalRotateTimeEnable", 0)
    _wpml(params, "gimbalRotateTime", 0)
    _wpml(params, "payloadPositionIndex", 0)
    photo = _wpml(group, "action")
    _wpml(photo, "actionId", 1)
    _wpml(photo, "actionActuatorFunc", "takePhoto")
    params = _wpml(photo, "actionActuatorFuncParam")
    _wpml(params, "payloadPositionIndex", 0)
    _wpml(params, "fileSuffix", f"view_{index:05d}")


def _document(waypoints: list[MissionWaypoint], aircraft: DjiAircraft, speed_m_s: float,
              takeoff_security_height_m: float, template: bool) -> bytes:
    root = ET.Element(f"{{{KML_NS}}}kml")
    document = ET.SubElement(root, f"{{{KML_NS}}}Document")
    if template:
        now_ms = int(time.time() * 1000)
        _wpml(document, "author", "recon-planner")
        _wpml(document, "createTime", now_ms)
        _wpml(document, "updateTime", now_ms)
    _mission_config(document, aircraft, speed_m_s, takeoff_security_height_m)
    folder = ET.SubElement(document, f"{{{KML_NS}}}Folder")
    if template:
        _wpml(folder, "templateType", "waypoint")
    _wpml(folder, "templateId", 0)
    if template:
        system = _wpml(folder, "waylineCoordinateSysParam")
        _wpml(system, "coordinateMode", "WGS84")
        _wpml(system, "heightMode", "relativeToStartPoint")
    else:
        _wpml(folder, "executeHeightMode", "relativeToStartPoint")
        _wpml(folder, "waylineId", 0)
    _wpml(folder, "autoFlightSpeed", float(speed_m_s))
    for index, wp in enumerate(waypoints):
        _placemark(folder, index, wp, template)
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def write_dji_kmz(path: Path, waypoints: list[MissionWaypoint], speed_m_s: float,
                  aircraft: str = "mavic3e", takeoff_security_height_m: float = 20.0) -> None:
    """The waypoints as a DJI KMZ (see the module docstring); written whole, then moved."""
    if not waypoints:
        raise ValueError("a DJI mission needs at least one waypoint")
    if aircraft not in DJI_AIRCRAFT:
        raise ValueError(f"unknown DJI aircraft {aircraft!r}; expected one of {', '.join(DJI_AIRCRAFT)}")
    model = DJI_AIRCRAFT[aircraft]
    path = Path(path)
    with atomic_path(path) as partial, \
            zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("wpmz/template.kml",
                         _document(waypoints, model, speed_m_s, takeoff_security_height_m, True))
        archive.writestr("wpmz/waylines.wpml",
                         _document(waypoints, model, speed_m_s, takeoff_security_height_m, False))
