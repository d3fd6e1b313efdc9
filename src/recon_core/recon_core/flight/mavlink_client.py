"""The ground side of the mission bridge: upload, start and watch a mission over MAVLink.

Built on MAVSDK (a second, GROUND_STATION instance; the vehicle is PX4/ArduPilot SITL, a real
autopilot or :mod:`recon_core.flight.vehicle_sim`). MAVSDK's blocking calls wait as long as MAVSDK
likes, so every call here goes through the asynchronous variant and waits with a timeout of its
own: a vehicle that disappears gives an exception, never a hang.

Endpoints are MAVSDK connection URLs. PX4 SITL and the simulated vehicle send to UDP port 14540
on this machine, so the client listens with ``udpin://0.0.0.0:14540``.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins.action.action import Action, ActionResult
from mavsdk.plugins.mission_raw.mission_raw import MissionItem as MavsdkRawItem
from mavsdk.plugins.mission_raw.mission_raw import MissionRaw, MissionRawResult
from mavsdk.plugins.param.param import Param
from mavsdk.plugins.telemetry.telemetry import FlightMode, Telemetry

from recon_core.flight.exports import mission_items_of_plan
from recon_core.flight.mission import RawMissionItem, mission_differences

UPLOAD_SECONDS_PER_ITEM = 0.05
"""Time allowed per item on top of the system timeout (loopback takes ~1 ms per item)."""
HOLD_REPORT_TIMEOUT_S = 2.0
"""How long a refused HOLD is watched for in the vehicle's heartbeat (sent at 1 Hz)."""
OFFLINE_DISCOVERY_TIMEOUT_S = 3.0
"""The stand-in autopilot used for offline plan imports heartbeats at 1 Hz."""


class MavlinkClientError(RuntimeError):
    """Base of the errors below, for callers that treat them alike."""


class LinkError(MavlinkClientError):
    """No vehicle was found, or the link to it is gone."""


class UploadError(MavlinkClientError):
    """The vehicle did not take the mission."""


class StartError(MavlinkClientError):
    """The vehicle did not arm or did not start the mission."""


MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1


def to_mavsdk_item(item: RawMissionItem, mission_type: int = MISSION_TYPE_MISSION) -> MavsdkRawItem:
    """recon_core's MISSION_ITEM_INT -> MAVSDK's; ``current`` marks the first item."""
    return MavsdkRawItem(seq=item.seq, frame=item.frame, command=item.command,
                         current=int(item.seq == 0), autocontinue=item.autocontinue,
                         param1=float(item.param1), param2=float(item.param2),
                         param3=float(item.param3), param4=float(item.param4),
                         x=int(item.x), y=int(item.y), z=float(item.z), mission_type=mission_type)


def from_mavsdk_item(item: MavsdkRawItem) -> RawMissionItem:
    """MAVSDK's MISSION_ITEM_INT -> recon_core's, for comparing what was flown with a plan."""
    return RawMissionItem(seq=item.seq, frame=item.frame, command=item.command,
                       param1=item.param1, param2=item.param2, param3=item.param3,
                       param4=item.param4, x=item.x, y=item.y, z=item.z,
                       autocontinue=item.autocontinue)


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
        self._mission_raw: MissionRaw | None = None
        self._action: Action | None = None
        self._telemetry: Telemetry | None = None
        self._param: Param | None = None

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
        self._mission_raw = MissionRaw(system)
        self._action = Action(system)
        self._telemetry = Telemetry(system)
        self._param = Param(system)

    def close(self) -> None:
        """Release the endpoint (and its UDP port). Idempotent."""
        if self._mavsdk is not None:
            self._mavsdk.destroy()
        self._mavsdk = self._system = None
        self._mission_raw = self._action = self._telemetry = self._param = None

    def is_connected(self) -> bool:
        """Whether the vehicle's heartbeats still arrive (MAVSDK gives up after a few seconds)."""
        return self._system is not None and self._system.is_connected()

    def upload(self, items: Sequence[RawMissionItem]) -> None:
        """Replace the vehicle's mission by these MISSION_ITEM_INTs, exactly as given."""
        if not items:
            raise ValueError("a mission needs at least one item")
        mission_raw = self._require(self._mission_raw, UploadError)
        self._upload("mission", lambda callback: mission_raw.upload_mission_async(
            [to_mavsdk_item(i) for i in items], callback), len(items),
            cancel=mission_raw.cancel_mission_upload)

    def upload_fence(self, items: Sequence[RawMissionItem]) -> None:
        """Replace the vehicle's geofence (MISSION_TYPE_FENCE) by these items."""
        mission_raw = self._require(self._mission_raw, UploadError)
        self._upload("fence", lambda callback: mission_raw.upload_geofence_async(
            [to_mavsdk_item(i, MISSION_TYPE_FENCE) for i in items], callback), len(items))

    def _upload(self, what: str, start: Callable[[Callable], None], count: int,
                cancel: Callable[[], None] | None = None) -> None:
        """Run one MAVSDK upload of ``count`` items; UploadError unless the vehicle took it."""
        if not self.is_connected():
            raise UploadError(f"cannot upload the {what}: no vehicle connected on {self.endpoint}")
        # MAVSDK retries lost items itself; the deadline only catches a vehicle that is gone.
        timeout_s = self.system_timeout_s + UPLOAD_SECONDS_PER_ITEM * count
        uploaded = _call_async(start, timeout_s)
        if uploaded is None:
            if cancel is not None:
                cancel()
            raise UploadError(f"{what} upload of {count} items got no answer in {timeout_s:g} s "
                              f"({self._link_state()})")
        if uploaded[0] != MissionRawResult.SUCCESS:
            raise UploadError(f"{what} upload failed: {uploaded[0].name} ({self._link_state()})")

    def download_fence(self, timeout_s: float | None = None) -> list[RawMissionItem]:
        """The geofence items as the vehicle stores them."""
        mission_raw = self._require(self._mission_raw, LinkError)
        return self._download("fence", mission_raw.download_geofence_async, timeout_s)

    def _download(self, what: str, start: Callable[[Callable], None],
                  timeout_s: float | None) -> list[RawMissionItem]:
        """Run one MAVSDK download; [] when the vehicle holds none, LinkError on failure."""
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        downloaded = _call_async(start, timeout_s)
        if downloaded is None:
            raise LinkError(f"{what} download got no answer in {timeout_s:g} s ({self._link_state()})")
        result, items = downloaded
        if result == MissionRawResult.NO_MISSION_AVAILABLE:
            return []
        if result != MissionRawResult.SUCCESS:
            raise LinkError(f"{what} download failed: {result.name} ({self._link_state()})")
        return [from_mavsdk_item(item) for item in items]

    def install_fence(self, fence: Sequence[RawMissionItem], ceiling_param: str | None,
                      ceiling_m: float) -> None:
        """Upload the geofence (if any) and set the ceiling parameter (if the firmware has one),
        then read both back: UploadError unless the vehicle holds exactly what was sent."""
        if fence:
            self.upload_fence(fence)
            differences = mission_differences(list(fence), self.download_fence())
            if differences:
                raise UploadError("the vehicle's geofence differs from the uploaded one: "
                                  + "; ".join(differences[:3]))
        if ceiling_param:
            stored = self.set_param_float(ceiling_param, ceiling_m)
            if not math.isclose(stored, ceiling_m, abs_tol=0.01):
                raise UploadError(f"{ceiling_param} reads back {stored:g} m, not the {ceiling_m:g} m sent")

    def set_param_float(self, name: str, value: float) -> float:
        """Set an autopilot parameter and return the value the vehicle reports back."""
        param = self._require(self._param, UploadError)
        try:
            param.set_param_float(name, float(value))
            return float(param.get_param_float(name))
        except MavsdkError as error:
            raise UploadError(f"parameter {name}: {error} ({self._link_state()})") from error

    def start(self, timeout_s: float | None = None) -> None:
        """Arm and switch to mission mode (the vehicle takes off to the first waypoint)."""
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        action = self._require(self._action, StartError)
        mission_raw = self._require(self._mission_raw, StartError)
        armed = _call_async(action.arm_async, timeout_s)
        if armed is None or armed[0] != ActionResult.SUCCESS:
            reason = "no answer" if armed is None else armed[0].name
            raise StartError(f"vehicle did not arm: {reason} ({self._link_state()})")
        started = _call_async(mission_raw.start_mission_async, timeout_s)
        if started is None or started[0] != MissionRawResult.SUCCESS:
            reason = "no answer" if started is None else started[0].name
            raise StartError(f"vehicle did not start the mission: {reason} ({self._link_state()})")

    def is_armed(self) -> bool:
        """Whether the vehicle reports itself armed (flying, or about to)."""
        return self._telemetry is not None and self._telemetry.armed()

    def hold(self, timeout_s: float | None = None) -> bool:
        """Pause the mission (the vehicle holds position); whether the vehicle confirmed it."""
        timeout_s = self.system_timeout_s if timeout_s is None else timeout_s
        if self._mission_raw is None:
            return False
        paused = _call_async(self._mission_raw.pause_mission_async, timeout_s)
        if paused is not None and paused[0] == MissionRawResult.SUCCESS:
            return True
        # Refused, yet a vehicle may hold all the same (MAVSDK's own server plugin refuses
        # every HOLD request): its heartbeat's mode is what it does.
        deadline = time.monotonic() + min(timeout_s, HOLD_REPORT_TIMEOUT_S)
        while time.monotonic() < deadline:
            if self._telemetry is not None and self._telemetry.flight_mode() == FlightMode.HOLD:
                return True
            time.sleep(0.05)
        return False

    def progress(self) -> tuple[int, int]:
        """(items done, items in the mission), as last reported by the vehicle."""
        progress = self._require(self._mission_raw, LinkError).mission_progress()
        return max(progress.current, 0), progress.total  # -1 until the vehicle reports one

    def is_finished(self) -> bool:
        """Whether the vehicle reported the last mission item done."""
        try:
            return self._require(self._mission_raw, LinkError).is_mission_finished()
        except MavsdkError:
            return False  # no mission known yet

    def position(self) -> tuple[float, float, float, float] | None:
        """(latitude, longitude, relative altitude, AMSL altitude), None before the first fix."""
        if self._telemetry is None:
            return None
        fix = self._telemetry.position()
        values = (fix.latitude_deg, fix.longitude_deg, fix.relative_altitude_m, fix.absolute_altitude_m)
        return values if all(math.isfinite(value) for value in values) else None

    def attitude(self) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) in degrees, body FRD in NED (MAVLink ATTITUDE); None before the
        vehicle sends one."""
        if self._telemetry is None:
            return None
        euler = self._telemetry.attitude_euler()
        values = (euler.roll_deg, euler.pitch_deg, euler.yaw_deg)
        return values if all(math.isfinite(value) for value in values) else None

    def download(self, timeout_s: float | None = None) -> list[RawMissionItem]:
        """The mission as the vehicle stores it (MISSION_ITEM_INT contents)."""
        mission_raw = self._require(self._mission_raw, LinkError)
        return self._download("mission", mission_raw.download_mission_async, timeout_s)

    def import_qgc_plan(self, path: str | Path) -> list[RawMissionItem]:
        """Mission items of a QGroundControl .plan file as they are uploaded: read by MAVSDK's
        own importer (connected, for the vehicle's autopilot; otherwise for a generic one,
        without any network), with an ArduPilot plan's home item at seq 0
        (:func:`recon_core.flight.exports.mission_items_of_plan`)."""
        if not Path(path).is_file():
            raise FileNotFoundError(path)
        imported = _import_plan(self._mission_raw, path) if self._mission_raw is not None \
            else _import_plan_offline(path)
        return mission_items_of_plan(Path(path), imported)

    def _require(self, plugin, error: type[MavlinkClientError]):
        if plugin is None:
            raise error(f"not connected to a vehicle on {self.endpoint}: call connect() first")
        return plugin

    def _link_state(self) -> str:
        return "vehicle still connected" if self.is_connected() else "vehicle no longer connected"


def free_udp_port() -> int:
    """A UDP port on the loopback interface that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _import_plan(mission_raw: MissionRaw, path: str | Path) -> list[RawMissionItem]:
    try:
        imported = mission_raw.import_qgroundcontrol_mission(str(path)).mission_items
    except MavsdkError as error:
        raise ValueError(f"MAVSDK cannot import {path}: {error.result.name}") from error
    return [from_mavsdk_item(item) for item in imported]


def _import_plan_offline(path: str | Path) -> list[RawMissionItem]:
    """MAVSDK imports plans only through a MissionRaw plugin, which needs a discovered system.

    Without a vehicle, a bare in-process autopilot stands in for one on a free loopback port.
    (raw:// connections would avoid the port, but handing bytes across inside MAVSDK's send
    callbacks deadlocks once both sides answer each other.)
    """
    port = free_udp_port()
    stand_in = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    importer = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        importer.add_any_connection_with_handle(f"udpin://127.0.0.1:{port}")
        stand_in.add_any_connection_with_handle(f"udpout://127.0.0.1:{port}")
        system = importer.first_autopilot(OFFLINE_DISCOVERY_TIMEOUT_S)
        if system is None:
            raise LinkError(f"MAVSDK's stand-in autopilot for plan import did not answer on port {port}")
        return _import_plan(MissionRaw(system), path)
    finally:
        importer.destroy()
        stand_in.destroy()
