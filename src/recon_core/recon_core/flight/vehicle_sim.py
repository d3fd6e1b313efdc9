"""A simulated vehicle (not an autopilot) for testing the mission bridge without PX4 or ArduPilot.

MAVSDK's server plugins do the MAVLink protocol work (heartbeats, mission transfer, command
acks); this module adds straight-line kinematics on top, so that a ground station sees a vehicle
that takes a mission, arms, flies it waypoint by waypoint and reports progress and positions. It
also records where every photo was triggered, which is what tests of a mission export check.

``firmware`` picks the mission rules the simulator enforces where PX4 and ArduPilot differ
(a simulator of those rules, not of either autopilot):

* ``ardupilot``: item 0 is the home position and is never flown (the vehicle starts at seq 1,
  so whatever else was uploaded there is lost, as on ArduPilot); an AUTO start on the ground
  needs MAV_CMD_NAV_TAKEOFF as the first flown item, else the vehicle stays on the ground
  ("Missing Takeoff Cmd", as ArduPilot Copter says; here in ``refusal`` and on stderr);
* ``px4``: every item is flown from seq 0; a mission without a take-off item climbs straight
  to its first waypoint.

Both refuse to start (the vehicle stays on the ground) a mission holding a command or
frame outside the ones this project writes and the simulator flies (SUPPORTED_COMMANDS,
SUPPORTED_FRAMES), instead of silently skipping it.

Fences: a geofence upload (MISSION_TYPE_FENCE inclusion polygons) is kept apart from the
mission, and the firmware's ceiling parameter (FENCE_CEILING_PARAMS, metres above home; 0 = no
ceiling) is served. Leaving the polygon or climbing over the ceiling in flight is a breach: the
vehicle returns to launch and lands (ArduPilot's default FENCE_ACTION; on PX4, GF_ACTION 3),
taking no more photos, and the breach is logged in ``fence_breaches``.

Capture log: with ``capture_log`` (``--capture-log FILE``) every photo is also appended to that
file as it fires, one JSON object a line (the ``photo_log`` entry plus ``photo_index``, its
0-based count in this run), flushed at once: the camera's trigger feed (or its SD card), which
another process can tail during the flight (``recon_core.sim.inflight_camera``). start()
truncates it; lines are appended at the file's end, so another writer's lines survive.

Like PX4 SITL, the simulator sends to a UDP port on which the ground station listens: a client
connects to ``udpin://0.0.0.0:<port>`` (or ``udpin://127.0.0.1:<port>``) for both.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import pymap3d
import shapely
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action_server.action_server import (
    ActionServer,
    ActionServerResult,
    AllowableFlightModes,
    FlightMode,
)
from mavsdk.plugins.mission_raw_server.mission_raw_server import (
    MissionItem,
    MissionRawServer,
    MissionRawServerResult,
)
from mavsdk.plugins.param_server.param_server import ParamServer
from mavsdk.plugins.telemetry_server.telemetry_server import (
    AngularVelocityBody,
    EulerAngle,
    Heading,
    LandedState,
    Position,
    TelemetryServer,
    VelocityNed,
    VtolState,
)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_MOUNT_CONTROL = 205
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_IMAGE_START_CAPTURE = 2000
GIMBAL_MANAGER_FLAGS_YAW_LOCK = 16
"""Set in a gimbal manager command: yaw is an earth-frame heading, else relative to the vehicle."""
FIRMWARES = ("px4", "ardupilot")
SUPPORTED_COMMANDS = {MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_TAKEOFF,
                      MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_DO_MOUNT_CONTROL,
                      MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, MAV_CMD_IMAGE_START_CAPTURE}
SUPPORTED_FRAMES = {0, 2, 3, 5, 6}
"""MAV_FRAME_GLOBAL, _MISSION, _GLOBAL_RELATIVE_ALT and their _INT forms."""
ABSOLUTE_ALTITUDE_FRAMES = {0, 5}
"""MAV_FRAME_GLOBAL and MAV_FRAME_GLOBAL_INT: z is AMSL; every other global frame is taken as
relative to home."""

TAKEOFF_ALTITUDE_PARAM = "MIS_TAKEOFF_ALT"
MISSION_TYPE_FENCE = 1
MISSION_TYPE_ALL = 255
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
FENCE_CEILING_PARAMS = {"px4": "GF_MAX_VER_DIST", "ardupilot": "FENCE_ALT_MAX"}
"""Each firmware's fence ceiling parameter: PX4's maximum vertical distance from home,
ArduPilot's maximum altitude (above home)."""
IN_AIR_ABOVE_M = 0.5


@dataclass
class _Kinematics:
    """Where the simulated vehicle is, in metres East/North/Up of home."""

    east: float = 0.0
    north: float = 0.0
    up: float = 0.0
    heading_deg: float = 0.0
    velocity_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)


class SimulatedVehicle:
    """A MAVLink vehicle simulator: MAVSDK server plugins plus point-mass kinematics.

    Waypoints are flown in straight lines at ``speed_m_s`` horizontally (DO_CHANGE_SPEED items
    change it) and at most ``climb_rate_m_s`` vertically; a waypoint counts as reached within
    its acceptance radius (param2), then held for its hold time (param1) while the vehicle settles
    onto the waypoint itself, and only then do the following action items (gimbal, photo) run.
    Simulated time runs ``speedup`` times faster than the wall clock, stepped at ``rate_hz``.
    """

    def __init__(
        self,
        port: int,
        home: tuple[float, float, float] = (52.0787, 4.2889, 0.0),
        speed_m_s: float = 10.0,
        speedup: float = 1.0,
        *,
        host: str = "127.0.0.1",
        climb_rate_m_s: float = 3.0,
        takeoff_altitude_m: float = 10.0,
        rate_hz: float = 20.0,
        firmware: str = "px4",
        other_ports: tuple[int, ...] = (),
        capture_log: str | Path | None = None,
    ):
        if speed_m_s <= 0 or speedup <= 0 or climb_rate_m_s <= 0 or rate_hz <= 0:
            raise ValueError("speed, speedup, climb rate and rate must be positive")
        if firmware not in FIRMWARES:
            raise ValueError(f"unknown firmware {firmware!r}; expected one of {', '.join(FIRMWARES)}")
        self.firmware = firmware
        self.endpoint = f"udpout://{host}:{port}"
        self.other_endpoints = [f"udpout://{host}:{other}" for other in other_ports]
        """Further ground-station links, as PX4 SITL serves QGroundControl on 14550 beside
        the API port: another station can change the mission mid-flight."""
        self.home = home
        self.capture_log = Path(capture_log) if capture_log is not None else None
        self._default_speed_m_s = speed_m_s
        self._speedup = speedup
        self._climb_rate_m_s = climb_rate_m_s
        self._takeoff_altitude_m = takeoff_altitude_m
        self._tick_s = 1.0 / rate_hz
        self._ticks_per_second = max(1, round(rate_hz))

        # Callbacks arrive on MAVSDK's thread, the flight loop runs on ours: this lock guards
        # everything below.
        self._lock = threading.Lock()
        self._items: list[MissionItem] = []
        self._current = 0
        self._armed = False
        self._mission_mode = False
        self._mission_started = False
        self._takeoff_requested = False
        self._speed_m_s = speed_m_s
        """The current horizontal speed: DO_CHANGE_SPEED changes it until the next upload."""
        self._hold_left_s: float | None = None
        self._landed_after_rtl = False
        """Set by the flight loop when a return to launch touched down: disarm the server."""
        self._report_hold = False
        """Set when a HOLD was taken: the flight loop puts it in the heartbeat (see _on_flight_mode)."""
        self._gimbal_pitch_deg = 0.0
        self._gimbal_yaw_deg = 0.0
        self._gimbal_yaw_is_heading = False
        self._state = _Kinematics()
        self._sim_time_s = 0.0
        self._photos: list[dict] = []
        self._capture_file: TextIO | None = None
        self._captures_this_run = 0
        self._refusal: str | None = None
        """Why the last start was refused (the vehicle stayed on the ground), or None."""
        self._fence_items: list[MissionItem] = []
        self._fence: shapely.Polygon | None = None
        """The uploaded inclusion polygon in metres East/North of home, or None."""
        self._fence_ceiling_m = 0.0
        self._failsafe_return = False
        """A fence breach is flying the vehicle home (mission items are no longer flown)."""
        self._breaches: list[dict] = []

        self._mavsdk: Mavsdk | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Open the MAVLink endpoint and start flying (idle on the ground until commanded)."""
        if self._mavsdk is not None:
            raise RuntimeError("the simulated vehicle is already running")
        if self.capture_log is not None:
            # Append mode: each line lands at the end even if someone else appended meanwhile.
            self._capture_file = open(self.capture_log, "a", encoding="utf-8")
            self._capture_file.truncate(0)
            self._captures_this_run = 0
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
        for endpoint in [self.endpoint, *self.other_endpoints]:
            self._mavsdk.add_any_connection_with_handle(endpoint)
        component = self._mavsdk.server_component()
        self._params = ParamServer(component)
        self._telemetry = TelemetryServer(component)
        self._actions = ActionServer(component)
        self._missions = MissionRawServer(component)

        self._params.provide_param_float(TAKEOFF_ALTITUDE_PARAM, self._takeoff_altitude_m)
        self._params.provide_param_float(FENCE_CEILING_PARAMS[self.firmware], self._fence_ceiling_m)
        self._actions.set_armable(True, True)
        self._actions.set_disarmable(True, True)
        self._actions.set_allow_takeoff(True)
        self._actions.set_allowable_flight_modes(
            AllowableFlightModes(can_auto_mode=True, can_guided_mode=True, can_stabilize_mode=True))
        self._actions.subscribe_arm_disarm(self._on_arm_disarm)
        self._actions.subscribe_takeoff(self._on_takeoff)
        self._actions.subscribe_flight_mode_change(self._on_flight_mode)
        self._missions.subscribe_incoming_mission(self._on_incoming_mission)
        self._missions.subscribe_clear_all(self._on_clear_all)
        self._params.subscribe_changed_param_float(self._on_param_changed)

        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="simulated-vehicle", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop flying and close the endpoint: to a ground station the vehicle vanishes."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        if self._capture_file is not None:
            self._capture_file.close()
            self._capture_file = None

    def __enter__(self) -> SimulatedVehicle:
        self.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop()

    # --- what tests look at -----------------------------------------------------------------

    @property
    def photo_log(self) -> list[dict]:
        """One entry per MAV_CMD_IMAGE_START_CAPTURE reached, in the order they fired.

        ``gimbal_yaw_deg`` is the camera heading (clockwise from North, [0, 360)), i.e. the
        vehicle heading plus a relative gimbal yaw; ``time_s`` is simulated seconds.
        """
        with self._lock:
            return [dict(photo) for photo in self._photos]

    @property
    def mission_items(self) -> list[MissionItem]:
        """The mission as uploaded, raw MISSION_ITEM_INT contents."""
        with self._lock:
            return list(self._items)

    @property
    def fence_items(self) -> list[MissionItem]:
        """The geofence as uploaded (MISSION_TYPE_FENCE items)."""
        with self._lock:
            return list(self._fence_items)

    @property
    def fence_ceiling_m(self) -> float:
        """The fence ceiling above home the ground station set (0 = none)."""
        with self._lock:
            return self._fence_ceiling_m

    @property
    def fence_breaches(self) -> list[dict]:
        """One entry per breach: simulated time, position (m East/North/Up of home), reason."""
        with self._lock:
            return [dict(breach) for breach in self._breaches]

    @property
    def refusal(self) -> str | None:
        """Why the vehicle refused to start the mission (it stays on the ground), or None."""
        with self._lock:
            return self._refusal

    @property
    def is_finished(self) -> bool:
        """True once a started mission has had all its items completed."""
        with self._lock:
            return self._mission_started and bool(self._items) and self._current >= len(self._items)

    # --- MAVSDK callbacks (MAVSDK's thread; never call back into MAVSDK from here) -----------

    def _on_arm_disarm(self, result, arm_disarm, _user_data) -> None:
        # The action server already reports the new state in its heartbeat. Calling
        # set_armed_state() here would trigger this callback again, forever.
        if result == ActionServerResult.SUCCESS:
            with self._lock:
                self._armed = arm_disarm.arm

    def _on_takeoff(self, result, _takeoff, _user_data) -> None:
        if result == ActionServerResult.SUCCESS:
            with self._lock:
                self._takeoff_requested = True

    def _on_flight_mode(self, result, flight_mode, _user_data) -> None:
        if result == ActionServerResult.COMMAND_DENIED and flight_mode == FlightMode.HOLD:
            # MAVSDK's action server (v4) denies every HOLD request whatever the allowed modes;
            # the vehicle holds anyway, as PX4 and ArduPilot do, and shows HOLD in its heartbeat,
            # which is what a ground station that got the refusal reads (MissionClient.hold).
            with self._lock:
                self._mission_mode = False
                self._report_hold = True
            return
        if result != ActionServerResult.SUCCESS:
            return
        with self._lock:
            mission_mode = flight_mode == FlightMode.MISSION
            refusal = self._start_refusal() if mission_mode else None
            if refusal is not None:
                self._refusal = refusal
                print(f"simulated vehicle: start refused: {refusal}", file=sys.stderr, flush=True)
                mission_mode = False
            self._mission_mode = mission_mode
            self._mission_started |= self._mission_mode

    def _start_refusal(self) -> str | None:
        """What this firmware would refuse about starting the uploaded mission now, or None."""
        for item in self._items:
            if item.command not in SUPPORTED_COMMANDS or item.frame not in SUPPORTED_FRAMES:
                return (f"Mission item {item.seq}: command {item.command} in frame {item.frame} "
                        "not supported")
        first = 1 if self.firmware == "ardupilot" else 0
        on_ground = self._state.up < IN_AIR_ABOVE_M
        if (self.firmware == "ardupilot" and on_ground and self._current <= first
                and (len(self._items) <= first or self._items[first].command != MAV_CMD_NAV_TAKEOFF)):
            return "Missing Takeoff Cmd"
        return None

    def _on_incoming_mission(self, result, plan, _user_data) -> None:
        if result != MissionRawServerResult.SUCCESS:
            return
        if plan.mission_items and plan.mission_items[0].mission_type == MISSION_TYPE_FENCE:
            with self._lock:
                self._set_fence(list(plan.mission_items))
            return
        with self._lock:
            self._items = list(plan.mission_items)
            self._current = 0
            self._refusal = None
            self._hold_left_s = None
            self._speed_m_s = self._default_speed_m_s
            self._mission_started = self._mission_mode

    def _on_clear_all(self, mission_type, _user_data) -> None:
        with self._lock:
            if mission_type in (MISSION_TYPE_FENCE, MISSION_TYPE_ALL):
                self._set_fence([])
            if mission_type != MISSION_TYPE_FENCE:
                self._items = []
                self._current = 0
                self._hold_left_s = None

    def _on_param_changed(self, param, _user_data) -> None:
        with self._lock:
            if param.name == TAKEOFF_ALTITUDE_PARAM:
                self._takeoff_altitude_m = param.value
            elif param.name == FENCE_CEILING_PARAMS[self.firmware]:
                self._fence_ceiling_m = max(float(param.value), 0.0)

    def _set_fence(self, items: list[MissionItem]) -> None:
        """Keep an inclusion polygon (its vertices in upload order); other fence items, such
        as exclusion zones or circles, are outside what this simulator enforces: refused."""
        vertices = [item for item in items if item.command == MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION]
        if len(vertices) != len(items) or 0 < len(vertices) < 3:
            print("simulated vehicle: fence refused (only one inclusion polygon of 3+ vertices "
                  "is supported)", file=sys.stderr, flush=True)
            self._fence_items, self._fence = [], None
            return
        self._fence_items = items
        corners = [pymap3d.geodetic2enu(v.x * 1e-7, v.y * 1e-7, self.home[2], *self.home)[:2]
                   for v in vertices]
        self._fence = shapely.Polygon(corners) if corners else None

    # --- flight loop ------------------------------------------------------------------------

    def _run(self) -> None:
        next_tick = time.monotonic()
        ticks = 0
        while not self._stop.is_set():
            dt_s = self._tick_s * self._speedup
            with self._lock:
                self._sim_time_s += dt_s
                completed = self._step(dt_s)
                snapshot = _Kinematics(**vars(self._state))
                disarm, self._landed_after_rtl = self._landed_after_rtl, False
                report_hold, self._report_hold = self._report_hold, False
            # MAVSDK calls go outside the lock: the server queues callbacks that take it.
            for _ in range(completed):
                self._missions.set_current_item_complete()
            if report_hold:
                self._actions.set_flight_mode_internal(FlightMode.HOLD)
            if disarm:
                self._actions.set_armed_state(False)
            self._publish(snapshot, publish_home=ticks % self._ticks_per_second == 0)
            ticks += 1
            next_tick += self._tick_s
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def _step(self, dt_s: float) -> int:
        """Advance the simulation by dt_s; return how many mission items were completed."""
        if not self._armed:
            self._state.velocity_enu = (0.0, 0.0, 0.0)
            return 0
        if self._failsafe_return:
            if self._return_and_land(dt_s) is not None:
                self._failsafe_return = False
            return 0
        breach = self._fence_breach()
        if breach is not None:
            self._breaches.append({"time_s": self._sim_time_s, "reason": breach,
                                   "position_enu": [self._state.east, self._state.north, self._state.up]})
            print(f"simulated vehicle: fence breach ({breach}): returning to launch",
                  file=sys.stderr, flush=True)
            self._failsafe_return = True
            return 0
        if self._mission_mode and self._current < len(self._items):
            return self._fly_mission(dt_s)
        if self._takeoff_requested:
            target = (self._state.east, self._state.north, self._takeoff_altitude_m)
            if self._move_towards(target, 0.0, dt_s) is not None:
                self._takeoff_requested = False
            return 0
        self._state.velocity_enu = (0.0, 0.0, 0.0)
        return 0

    def _fence_breach(self) -> str | None:
        """Why the vehicle is outside its fence now, or None (on the ground, nothing counts)."""
        if self._state.up < IN_AIR_ABOVE_M:
            return None
        if self._fence_ceiling_m > 0 and self._state.up > self._fence_ceiling_m:
            return f"{self._state.up:.1f} m above home, over the {self._fence_ceiling_m:g} m ceiling"
        if self._fence is not None and not shapely.contains_xy(self._fence, self._state.east,
                                                               self._state.north):
            return "outside the geofence polygon"
        return None

    def _fly_mission(self, dt_s: float) -> int:
        """Work through mission items until dt_s of simulated time is used up."""
        completed = 0
        time_left_s = dt_s
        if self.firmware == "ardupilot" and self._current == 0:
            self._current, completed = 1, 1  # seq 0 is home: never flown
        while time_left_s > 0 and self._current < len(self._items):
            item = self._items[self._current]
            target = self._nav_target(item)
            if item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
                remaining = self._return_and_land(time_left_s)
                if remaining is None:
                    return completed
                time_left_s = remaining
            elif target is not None:
                if self._hold_left_s is None:
                    if math.isfinite(item.param4):
                        self._state.heading_deg = item.param4 % 360.0
                    remaining = self._move_towards(target, max(item.param2, 0.0), time_left_s)
                    if remaining is None:
                        return completed
                    time_left_s = remaining
                    self._hold_left_s = max(item.param1, 0.0) if item.command == MAV_CMD_NAV_WAYPOINT else 0.0
                held_s = min(self._hold_left_s, time_left_s)
                # Like PX4's position hold, settle onto the waypoint itself while holding.
                self._move_towards(target, 0.0, held_s)
                self._hold_left_s -= held_s
                time_left_s -= held_s
                if self._hold_left_s > 0:
                    return completed
                self._hold_left_s = None
            else:
                # _sim_time_s is already the end of this step.
                self._apply_action(item, time_s=self._sim_time_s - time_left_s)
            self._current += 1
            completed += 1
        return completed

    def _return_and_land(self, time_left_s: float) -> float | None:
        """Fly home at the current altitude, descend, land and disarm (like PX4's RTL with
        the return altitude at or below the current one); the time left over once landed, or
        None while on the way."""
        if math.hypot(self._state.east, self._state.north) > 0.0:
            remaining = self._move_towards((0.0, 0.0, self._state.up), 0.0, time_left_s)
            if remaining is None:
                return None
            time_left_s = remaining
        remaining = self._move_towards((0.0, 0.0, 0.0), 0.0, time_left_s)
        if remaining is None:
            return None
        self._armed = False
        self._mission_mode = False
        self._landed_after_rtl = True
        return remaining

    def _nav_target(self, item: MissionItem) -> tuple[float, float, float] | None:
        """The ENU point a navigation item flies to, or None for an action item."""
        if item.command == MAV_CMD_NAV_TAKEOFF:
            return self._state.east, self._state.north, item.z
        if item.command != MAV_CMD_NAV_WAYPOINT:
            return None
        altitude = item.z if item.frame in ABSOLUTE_ALTITUDE_FRAMES else self.home[2] + item.z
        east, north, up = pymap3d.geodetic2enu(item.x * 1e-7, item.y * 1e-7, altitude, *self.home)
        return float(east), float(north), float(up)

    def _move_towards(self, target, acceptance_m: float, time_left_s: float) -> float | None:
        """Fly straight at the target; return the time left over once within acceptance_m of
        it, or None if time_left_s ran out on the way."""
        state = self._state
        delta = (target[0] - state.east, target[1] - state.north, target[2] - state.up)
        distance = math.sqrt(sum(d * d for d in delta))
        to_go = max(distance - acceptance_m, 0.0)
        if to_go == 0.0:
            state.velocity_enu = (0.0, 0.0, 0.0)
            return time_left_s
        # Both limits hold on a straight line: the slower axis sets the pace.
        horizontal = math.hypot(delta[0], delta[1]) / distance
        vertical = abs(delta[2]) / distance
        speed = min(self._speed_m_s / horizontal if horizontal else math.inf,
                    self._climb_rate_m_s / vertical if vertical else math.inf)
        step = min(to_go, speed * time_left_s)
        unit = tuple(d / distance for d in delta)
        state.east += unit[0] * step
        state.north += unit[1] * step
        state.up += unit[2] * step
        state.velocity_enu = tuple(u * speed for u in unit)
        if horizontal > 1e-6 and not self._heading_commanded():
            state.heading_deg = math.degrees(math.atan2(delta[0], delta[1])) % 360.0
        if step < to_go:
            return None
        state.velocity_enu = (0.0, 0.0, 0.0)
        return time_left_s - step / speed

    def _heading_commanded(self) -> bool:
        item = self._items[self._current] if self._current < len(self._items) else None
        return item is not None and item.command == MAV_CMD_NAV_WAYPOINT and math.isfinite(item.param4)

    def _apply_action(self, item: MissionItem, time_s: float) -> None:
        if item.command == MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
            self._speed_m_s = item.param2
        elif item.command == MAV_CMD_DO_MOUNT_CONTROL:
            self._set_gimbal(item.param1, item.param3, yaw_is_heading=False)
        elif item.command == MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            self._set_gimbal(item.param1, item.param2,
                             yaw_is_heading=bool(int(item.x) & GIMBAL_MANAGER_FLAGS_YAW_LOCK))
        elif item.command == MAV_CMD_IMAGE_START_CAPTURE:
            self._record_photo(time_s)

    def _set_gimbal(self, pitch_deg: float, yaw_deg: float, yaw_is_heading: bool) -> None:
        """NaN leaves an angle unchanged, as in the MAVLink commands."""
        if math.isfinite(pitch_deg):
            self._gimbal_pitch_deg = pitch_deg
        if math.isfinite(yaw_deg):
            self._gimbal_yaw_deg = yaw_deg
            self._gimbal_yaw_is_heading = yaw_is_heading

    def _record_photo(self, time_s: float) -> None:
        latitude, longitude, altitude = self._geodetic(self._state)
        yaw = self._gimbal_yaw_deg if self._gimbal_yaw_is_heading else (
            self._state.heading_deg + self._gimbal_yaw_deg)
        photo = {
            "item_index": self._current,
            "latitude_deg": latitude,
            "longitude_deg": longitude,
            "relative_altitude_m": altitude - self.home[2],
            "absolute_altitude_m": altitude,
            "gimbal_pitch_deg": self._gimbal_pitch_deg,
            "gimbal_yaw_deg": yaw % 360.0,
            "time_s": time_s,
        }
        self._photos.append(photo)
        if self._capture_file is not None:
            self._capture_file.write(json.dumps({**photo, "photo_index": self._captures_this_run}) + "\n")
            self._capture_file.flush()
            self._captures_this_run += 1

    def _geodetic(self, state: _Kinematics) -> tuple[float, float, float]:
        latitude, longitude, altitude = pymap3d.enu2geodetic(state.east, state.north, state.up, *self.home)
        return float(latitude), float(longitude), float(altitude)

    def _publish(self, state: _Kinematics, publish_home: bool) -> None:
        latitude, longitude, altitude = self._geodetic(state)
        relative = altitude - self.home[2]
        east, north, up = state.velocity_enu
        self._telemetry.publish_position(
            Position(latitude_deg=latitude, longitude_deg=longitude, absolute_altitude_m=altitude,
                     relative_altitude_m=relative),
            VelocityNed(north_m_s=north, east_m_s=east, down_m_s=-up),
            Heading(heading_deg=state.heading_deg))
        # A point mass flies level: roll and pitch 0, the nose on its heading (MAVLink ATTITUDE).
        self._telemetry.publish_attitude(EulerAngle(roll_deg=0.0, pitch_deg=0.0, yaw_deg=state.heading_deg,
                                                    timestamp_us=0),
                                         AngularVelocityBody(roll_rad_s=0.0, pitch_rad_s=0.0, yaw_rad_s=0.0))
        if publish_home:
            self._telemetry.publish_home(Position(
                latitude_deg=self.home[0], longitude_deg=self.home[1],
                absolute_altitude_m=self.home[2], relative_altitude_m=0.0))
            landed = LandedState.IN_AIR if relative > IN_AIR_ABOVE_M else LandedState.ON_GROUND
            self._telemetry.publish_extended_sys_state(VtolState.UNDEFINED, landed)


def _parse_home(text: str) -> tuple[float, float, float]:
    try:
        latitude, longitude, altitude = (float(part) for part in text.split(","))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from error
    return latitude, longitude, altitude


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run a simulated vehicle until SIGINT/SIGTERM, then write its photo log."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=14540,
                        help="UDP port the ground station listens on (udpin://0.0.0.0:PORT)")
    parser.add_argument("--host", default="127.0.0.1", help="host the ground station runs on")
    parser.add_argument("--home", type=_parse_home, default=(52.0787, 4.2889, 0.0),
                        help="home position LAT,LON,ALT (degrees, degrees, metres AMSL)")
    parser.add_argument("--speed", type=float, default=10.0, help="horizontal speed, m/s")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per second")
    parser.add_argument("--photo-log", help="write the photo triggers here as JSON on exit")
    parser.add_argument("--capture-log",
                        help="append each photo trigger here as a JSON line as it fires (for tailing)")
    parser.add_argument("--firmware", choices=FIRMWARES, default="px4",
                        help="mission rules to enforce where PX4 and ArduPilot differ")
    args = parser.parse_args(argv)

    stop_requested = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop_requested.set())

    vehicle = SimulatedVehicle(args.port, home=args.home, speed_m_s=args.speed,
                               speedup=args.speedup, host=args.host, firmware=args.firmware,
                               capture_log=args.capture_log)
    vehicle.start()
    print(f"simulated vehicle ready on {vehicle.endpoint}", flush=True)
    try:
        while not stop_requested.wait(0.2):
            pass
    finally:
        vehicle.stop()
    if args.photo_log:
        with open(args.photo_log, "w", encoding="utf-8") as handle:
            json.dump(vehicle.photo_log, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
