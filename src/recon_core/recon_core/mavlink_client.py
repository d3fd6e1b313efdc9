"""The ground side of the mission bridge: upload, start and watch a mission over MAVLink.

Built on MAVSDK (a second, GROUND_STATION instance; the vehicle is PX4/ArduPilot SITL, a real
autopilot or :mod:`recon_core.vehicle_sim`). MAVSDK's blocking calls wait as long as MAVSDK
likes, so every call here goes through the asynchronous variant and waits with a timeout of its
own: a vehicle that disappears gives an exception, never a hang.

Endpoints are MAVSDK connection URLs. PX4 SITL and the simulated vehicle send to UDP port 14540
on this machine, so the client listens with ``udpin://0.0.0.0:14540``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins.action.action import Action, ActionResult
from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan, MissionResult
from mavsdk.plugins.mission_raw.mission_raw import MissionRaw, MissionRawResult
from mavsdk.plugins.mission_raw.mission_raw import MissionItem as RawMissionItem
from mavsdk.plugins.telemetry.telemetry import Telemetry

from recon_core.mission_items import MissionWaypoint

OFFLINE_DISCOVERY_TIMEOUT_S = 3.0
"""The in-process stand-in used for offline plan imports heartbeats at 1 Hz."""


class MavlinkClientError(RuntimeError):
    """Base of the errors below, for callers that treat them alike."""


class LinkError(MavlinkClientError):
    """No vehicle was found, or the link to it is gone."""


class UploadError(MavlinkClientError):
    """The vehicle did not take the mission."""


class StartError(MavlinkClientError):
    """The vehicle did not arm or did not start the mission."""


def waypoint_to_mission_item(waypoint: MissionWaypoint) -> MissionItem:
    """One MAVSDK mission item per waypoint: the vehicle turns to the camera heading and the
    gimbal only pitches (its yaw is relative to the vehicle in MAVSDK's gimbal items).

    MAVSDK expands it to NAV_WAYPOINT (16, yaw in param4), DO_CHANGE_SPEED (178), gimbal
    manager items (1001 configure, 1000 pitch/yaw) and IMAGE_START_CAPTURE (2000).
    """
    take_photo = MissionItem.CameraAction.TAKE_PHOTO
    return MissionItem(
        latitude_deg=waypoint.latitude_deg,
        longitude_deg=waypoint.longitude_deg,
        relative_altitude_m=waypoint.relative_altitude_m,
        speed_m_s=waypoint.speed_m_s,
        is_fly_through=False,
        gimbal_pitch_deg=waypoint.gimbal_pitch_deg,
        gimbal_yaw_deg=0.0,
        yaw_deg=waypoint.gimbal_yaw_deg,
        camera_action=take_photo if waypoint.take_photo else MissionItem.CameraAction.NONE,
        acceptance_radius_m=waypoint.acceptance_radius_m,
    )


class _Waiter:
    """Collects the result of one MAVSDK *_async call; safe to abandon on timeout."""

    def __init__(self):
        self._done = threading.Event()
        self._args: tuple = ()

    def __call__(self, *args) -> None:
        self._args = args[:-1]  # the last one is MAVSDK's user_data
        self._done.set()

    def wait(self, timeout_s: float) -> tuple | None:
        return self._args if self._done.wait(timeout_s) else None


def _call_async(start: Callable[[Callable], None], timeout_s: float) -> tuple | None:
    """Start a MAVSDK *_async call; its callback's arguments, or None when it timed out."""
    waiter = _Waiter()
    start(waiter)
    return waiter.wait(timeout_s)


class MissionClient:
    """One vehicle over one MAVLink endpoint, e.g. ``udpin://0.0.0.0:14540``.

    ``system_timeout_s`` bounds every call that waits on the vehicle unless the call takes a
    timeout of its own; uploads time out after that long without progress.
    """

    def __init__(self, endpoint: str, system_timeout_s: float = 10.0):
        if system_timeout_s <= 0:
            raise ValueError("system_timeout_s must be positive")
        self.endpoint = endpoint
        self.system_timeout_s = system_timeout_s
        self._mavsdk: Mavsdk | None = None
        self._system = None
        self._mission: Mission | None = None
        self._mission_raw: MissionRaw | None = None
        self._action: Action | None = None
        self._telemetry: Telemetry | None = None

    def __enter__(self) -> MissionClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def connect(self, timeout_s: float | None = None) -> None:
        """Open the endpoint and wait for an autopilot; a second call starts afresh."""
        self.close()
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            mavsdk.add_any_connection_with_handle(self.endpoint)
        except MavsdkError as error:
            mavsdk.destroy()
            raise LinkError(f"cannot open MAVLink endpoint {self.endpoint}: {error}") from error
        system = mavsdk.first_autopilot(timeout_s)
        if system is None:
            mavsdk.destroy()
            raise LinkError(f"no autopilot heartbeat on {self.endpoint} within {timeout_s:g} s "
                            "(is the vehicle or simulator running and sending to this port?)")
        self._mavsdk = mavsdk
        self._system = system
        self._mission = Mission(system)
        self._mission_raw = MissionRaw(system)
        self._action = Action(system)
        self._telemetry = Telemetry(system)

    def close(self) -> None:
        """Release the endpoint (and its UDP port). Idempotent."""
        if self._mavsdk is not None:
            self._mavsdk.destroy()
        self._mavsdk = self._system = None
        self._mission = self._mission_raw = self._action = self._telemetry = None

    def is_connected(self) -> bool:
        """Whether the vehicle's heartbeats still arrive (MAVSDK gives up after a few seconds)."""
        return self._system is not None and self._system.is_connected()

    def upload(self, waypoints: Sequence[MissionWaypoint]) -> None:
        """Replace the vehicle's mission by one item group per waypoint."""
        if not waypoints:
            raise ValueError("a mission needs at least one waypoint")
        mission = self._require(self._mission, UploadError)
        if not self.is_connected():
            raise UploadError(f"cannot upload the mission: no vehicle connected on {self.endpoint}")
        plan = MissionPlan([waypoint_to_mission_item(waypoint) for waypoint in waypoints])

        finished = threading.Event()
        outcome = MissionResult.UNKNOWN
        last_activity = time.monotonic()

        def on_progress(result, _progress, _user_data) -> None:
            nonlocal outcome, last_activity
            last_activity = time.monotonic()
            if result != MissionResult.NEXT:
                outcome = result
                finished.set()

        # A deadline on inactivity rather than on the whole upload: long missions over slow
        # radios keep going as long as items keep flowing.
        mission.upload_mission_with_progress_async(plan, on_progress)
        while not finished.wait(0.1):
            if time.monotonic() - last_activity > self.system_timeout_s:
                mission.cancel_mission_upload()
                raise UploadError(f"mission upload stalled for {self.system_timeout_s:g} s "
                                  f"({self._link_state()})")
        if outcome != MissionResult.SUCCESS:
            raise UploadError(f"mission upload failed: {outcome.name} ({self._link_state()})")

    def start(self, timeout_s: float | None = None) -> None:
        """Arm and switch to mission mode (the vehicle takes off to the first waypoint)."""
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        action = self._require(self._action, StartError)
        mission = self._require(self._mission, StartError)
        armed = _call_async(action.arm_async, timeout_s)
        if armed is None or armed[0] != ActionResult.SUCCESS:
            reason = "no answer" if armed is None else armed[0].name
            raise StartError(f"vehicle did not arm: {reason} ({self._link_state()})")
        started = _call_async(mission.start_mission_async, timeout_s)
        if started is None or started[0] != MissionResult.SUCCESS:
            reason = "no answer" if started is None else started[0].name
            raise StartError(f"vehicle did not start the mission: {reason} ({self._link_state()})")

    def progress(self) -> tuple[int, int]:
        """(waypoints done, waypoints in the mission), as last reported by the vehicle."""
        progress = self._require(self._mission, LinkError).mission_progress()
        return progress.current, progress.total

    def is_finished(self) -> bool:
        """Whether the vehicle reported the last mission item done."""
        try:
            return self._require(self._mission, LinkError).is_mission_finished()
        except MavsdkError:
            return False  # no mission known yet

    def position(self) -> tuple[float, float, float, float] | None:
        """(latitude, longitude, relative altitude, AMSL altitude), None before the first fix."""
        if self._telemetry is None:
            return None
        fix = self._telemetry.position()
        values = (fix.latitude_deg, fix.longitude_deg, fix.relative_altitude_m, fix.absolute_altitude_m)
        return values if all(math.isfinite(value) for value in values) else None

    def download_raw(self, timeout_s: float | None = None) -> list[RawMissionItem]:
        """The mission as the vehicle stores it (MISSION_ITEM_INT contents)."""
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        mission_raw = self._require(self._mission_raw, LinkError)
        downloaded = _call_async(mission_raw.download_mission_async, timeout_s)
        if downloaded is None:
            raise LinkError(f"mission download got no answer in {timeout_s:g} s ({self._link_state()})")
        result, items = downloaded
        if result == MissionRawResult.NO_MISSION_AVAILABLE:
            return []
        if result != MissionRawResult.SUCCESS:
            raise LinkError(f"mission download failed: {result.name} ({self._link_state()})")
        return items

    def import_qgc_plan(self, path: str | Path) -> list[RawMissionItem]:
        """Mission items of a QGroundControl .plan file, as MAVSDK's own importer reads them.

        Connected, it imports for the vehicle's autopilot (ArduPilot gets a home item first);
        otherwise for a generic autopilot, without any network.
        """
        if not Path(path).is_file():
            raise FileNotFoundError(path)
        if self._mission_raw is not None:
            return _import_plan(self._mission_raw, path)
        return _import_plan_offline(path)

    def _require(self, plugin, error: type[MavlinkClientError]):
        if plugin is None:
            raise error(f"not connected to a vehicle on {self.endpoint}: call connect() first")
        return plugin

    def _link_state(self) -> str:
        return "vehicle still connected" if self.is_connected() else "vehicle no longer connected"


def _import_plan(mission_raw: MissionRaw, path: str | Path) -> list[RawMissionItem]:
    try:
        return mission_raw.import_qgroundcontrol_mission(str(path)).mission_items
    except MavsdkError as error:
        raise ValueError(f"MAVSDK cannot import {path}: {error.result.name}") from error


def _import_plan_offline(path: str | Path) -> list[RawMissionItem]:
    """MAVSDK imports plans only through a MissionRaw plugin, which needs a discovered system.

    Without a vehicle, an in-process autopilot stand-in is wired to the importer over raw://
    connections (bytes handed across in memory, no sockets).
    """
    stand_in = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    importer = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    # Subscribed before the raw:// connections exist, or the first heartbeats are lost.
    to_importer = stand_in.subscribe_raw_bytes_to_be_sent(importer.pass_received_raw_bytes)
    to_stand_in = importer.subscribe_raw_bytes_to_be_sent(stand_in.pass_received_raw_bytes)
    try:
        stand_in.add_any_connection_with_handle("raw://")
        importer.add_any_connection_with_handle("raw://")
        stand_in.server_component()
        system = importer.first_autopilot(OFFLINE_DISCOVERY_TIMEOUT_S)
        if system is None:
            raise LinkError("MAVSDK's in-process stand-in for plan import did not come up")
        return _import_plan(MissionRaw(system), path)
    finally:
        # Both directions go before either instance: a late callback into a destroyed one crashes.
        stand_in.unsubscribe_raw_bytes_to_be_sent(to_importer)
        importer.unsubscribe_raw_bytes_to_be_sent(to_stand_in)
        importer.destroy()
        stand_in.destroy()
