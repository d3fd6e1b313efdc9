"""mission_bridge: lifecycle node that validates, uploads and flies missions through MAVSDK.

configure: connect to the vehicle at the ``mavlink_endpoint`` parameter (retries with
backoff); activate: publish telemetry and accept ~/execute goals; deactivate: stop both;
cleanup: release the link. A goal's viewpoints are validated (altitude band, geofence,
distance to the latched /proxy/mesh, item and leg limits) before anything is uploaded, and the
mission starts only when the goal says ``start``. With ``replan_every`` N, every N photos the
vehicle holds, the ``replan_action`` server (view_planner's ReplanMission) plans the rest, and
the rest is uploaded as a continuation (no take-off), validated like any mission from where
the vehicle holds; whatever fails on the way leaves the old mission running. With the
mission, the vehicle gets the geofence as a MAVLink fence and the altitude band's top as its
fence ceiling (PX4 GF_MAX_VER_DIST, ArduPilot FENCE_ALT_MAX), both read back; turning the
fence on (ArduPilot's FENCE_ENABLE, PX4's GF_ACTION) stays part of the vehicle's own
configuration.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import NavSatFix, NavSatStatus

from mission_bridge_node.action_client import RecordedRequestActionClient
from recon_core.flight.exports import export_plan
from recon_core.flight.mavlink_client import LinkError, MavlinkClientError, MissionClient
from recon_core.flight.mission import (
    FENCE_CEILING_PARAMS,
    LIVE_LIMITS,
    bridge_limits,
    check_firmware,
    fence_ceiling_m,
    fence_items,
    goal_limits,
    mission_differences,
    validate_mission,
    viewpoints_done,
    viewpoints_to_waypoints,
    waypoints_to_raw_items,
)
from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import attitude_ned_to_enu, enu_to_geodetic, geodetic_to_enu
from recon_core.geometry.geoid import GRID_NAME, Geoid, GeoidUnavailable
from recon_core.msgconv import fill_viewpoints, mesh_from_msg, viewpoints_from_msg
from recon_core.node_signals import GoalTracker, spin_until_signalled
from recon_core.planning.constraints import SafetyChecker
from recon_interfaces.action import ExecuteMission, ReplanMission
from recon_interfaces.msg import ProxyMesh

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
Result = ExecuteMission.Result
LANDED_GRACE_S = 2.0
"""How long a vehicle seen disarmed keeps its chance to report the mission's last item done
(the report and the disarm travel separately) before the goal ends as landed early."""
PROGRESS_SWITCH_TIMEOUT_S = 5.0
"""How long the bridge waits, after uploading a re-planned rest, for the vehicle to report
that mission's progress (item 0 of its items) before it resumes."""
MIN_PHOTOS_TO_REPLAN = 2
"""A re-plan happens only while at least this many photos of the mission are left."""


def _joined(parts: list[ViewSet], camera) -> ViewSet:
    parts = [part for part in parts if len(part)]
    if not parts:
        return ViewSet(np.zeros((0, 3)), np.zeros((0, 3, 3)), camera)
    return ViewSet(np.concatenate([part.positions for part in parts]),
                   np.concatenate([part.rotations for part in parts]), camera)


@dataclass
class _Segment:
    """One uploaded mission of a flight: the first, or a re-planned rest (a continuation)."""

    views: ViewSet
    items: list
    takeoff: bool
    photos_before: int
    """Photos of this flight taken before this segment."""


@dataclass
class _ReplanStats:
    replans: int = 0
    kept_old: int = 0
    hold_s: float = 0.0


class MissionBridgeNode(LifecycleNode):
    def __init__(self):
        super().__init__("mission_bridge")

        def p(name, default, description, live=False, low=None, high=None):
            """Declare with a descriptor: ``live`` ones (flight.mission.LIVE_LIMITS) change
            between missions through the validating callback below; the rest need a restart
            and are read-only, so a change is refused with a reason instead of ignored."""
            descriptor = ParameterDescriptor(description=description, read_only=not live)
            if low is not None:
                kind = "floating_point_range" if isinstance(default, float) else "integer_range"
                bounds = (FloatingPointRange if kind == "floating_point_range" else IntegerRange)(
                    from_value=low, to_value=high, step=0 if kind == "floating_point_range" else 1)
                setattr(descriptor, kind, [bounds])
            return self.declare_parameter(name, default, descriptor)

        self.endpoint = p("mavlink_endpoint", "udpin://0.0.0.0:14540",
                          "MAVSDK connection URL of the vehicle").value
        self.connect_timeout_s = p("connect_timeout_s", 10.0, "seconds to wait for a vehicle",
                                   low=0.1, high=600.0).value
        self.link_retries = p("link_retries", 3, "connection attempts on configure", low=1, high=100).value
        self.retry_backoff_s = p("retry_backoff_s", 1.0, "seconds between attempts, doubling",
                                 low=0.0, high=60.0).value
        self.origin_param = (
            p("origin_latitude", 0.0, "map origin (WGS84 deg) when no proxy gives one").value,
            p("origin_longitude", 0.0, "map origin (WGS84 deg) when no proxy gives one").value,
            p("origin_altitude", 0.0, "map origin (m above the ellipsoid)").value)
        live = {
            "home": p("home", [0.0, 0.0, 0.0], "take-off point [x, y, z] in map metres", live=True),
            "speed": p("speed", 8.0, "cruise speed (m/s)", live=True, low=0.5, high=30.0),
            "min_altitude": p("min_altitude", 20.0, "altitude band floor (m, map z)", live=True),
            "max_altitude": p("max_altitude", 120.0, "altitude band top (m, map z); also the fence "
                              "ceiling above home", live=True),
            "altitude_above_ground": p("altitude_above_ground", False, "the altitude band counts "
                                       "height above the proxy's ground, not map z", live=True),
            "min_distance_to_proxy": p("min_distance_to_proxy", 8.0, "clearance from the proxy (m)",
                                       live=True, low=0.5, high=200.0),
            "geofence": p("geofence", [0.0], "fence polygon x0, y0, x1, y1, ... in map metres; "
                          "fewer than 3 points = none", live=True),
            "max_items": p("max_items", 2000, "most mission items", live=True, low=10, high=100000),
            "max_leg_m": p("max_leg_m", 500.0, "longest leg (m)", live=True, low=1.0, high=100000.0),
        }
        # A wrong limit (an empty band, a band top below home) stops the start.
        self.limits, self.home, self.speed = bridge_limits({k: v.value for k, v in live.items()})
        self.export_dir = p("export_dir", "", "where each validated mission is exported").value
        self.firmware = check_firmware(p("firmware", "px4", "px4, ardupilot or generic").value)
        self.telemetry_period_s = 1.0 / p("telemetry_rate_hz", 2.0, "navsat/pose rate (Hz)",
                                          low=0.1, high=50.0).value
        self.mission_timeout_s = p("mission_timeout_s", 3600.0, "a flight not landed by then fails",
                                   low=1.0, high=86400.0).value
        self.link_loss_timeout_s = p("link_loss_timeout_s", 60.0, "in flight, how long a lost "
                                     "link is waited for (s)", low=1.0, high=3600.0).value
        grid = p("geoid_grid", GRID_NAME, "geoid grid file or name (~/navsat altitudes are above "
                 "the ellipsoid; the vehicle reports them above mean sea level)").value
        try:
            self.geoid = Geoid(grid)
        except GeoidUnavailable as error:
            raise SystemExit(f"mission_bridge: {error}") from error
        self.autostart = p("autostart", False, "configure and activate on start-up").value
        replan_action = p("replan_action", "/view_planner/replan", "ReplanMission server asked "
                          "for the rest of a mission in flight (goal.replan_every)").value
        self.replan_time_limit_s = p("replan_time_limit_s", 20.0, "time a re-plan is given "
                                     "(s, its tour included; the vehicle holds meanwhile)",
                                     low=0.5, high=600.0).value
        self.replan_timeout_s = p("replan_timeout_s", 120.0, "a re-plan not answered by then is "
                                  "abandoned and the old mission resumed (s)", low=1.0, high=3600.0).value
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.group = ReentrantCallbackGroup()
        self.client: MissionClient | None = None
        self.client_lock = threading.Lock()
        self.safety: SafetyChecker | None = None
        self.proxy_origin: tuple[float, float, float] | None = None
        self.proxy_refusal: str | None = None  # why the last /proxy/mesh could not be used
        self.active = False
        self.busy = False
        self.navsat_pub = None
        self.pose_pub = None
        self.telemetry_timer = None
        self.create_subscription(ProxyMesh, "/proxy/mesh", self._on_proxy, LATCHED,
                                 callback_group=self.group)
        self.goals = GoalTracker()
        """The running mission; main() ends its monitoring before the context goes."""
        self.server = ActionServer(self, ExecuteMission, "~/execute", self.goals.counted(self._execute),
                                   goal_callback=self._on_goal,
                                   cancel_callback=lambda _: CancelResponse.ACCEPT,
                                   callback_group=self.group)
        self.replanner = RecordedRequestActionClient(self, ReplanMission, replan_action,
                                                     callback_group=self.group)
        if self.autostart:
            self.create_timer(0.1, self._autostart_once, callback_group=self.group)
        self.get_logger().info(f"unconfigured; MAVLink endpoint {self.endpoint}")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Apply a change of the safety limits whole, or refuse it with the reason; never
        during a flight (the uploaded mission was validated against the old ones)."""
        changed = {param.name: param.value for param in parameters if param.name in LIVE_LIMITS}
        if not changed:
            return SetParametersResult(successful=True)  # read-only ones are refused by rclpy
        if self.busy:
            return SetParametersResult(successful=False, reason="a mission is in progress: change "
                                       "the limits between missions")
        values = {name: self.get_parameter(name).value for name in LIVE_LIMITS} | changed
        try:
            limits, home, speed = bridge_limits(values)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        self.limits, self.home, self.speed = limits, home, speed
        self.get_logger().info(f"limits changed: {changed}")
        return SetParametersResult(successful=True)

    # --- lifecycle -----------------------------------------------------------------------
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._connect_with_retries()
        except LinkError as error:
            self.get_logger().error(f"configure failed: {error}")
            return TransitionCallbackReturn.FAILURE
        self.navsat_pub = self.create_lifecycle_publisher(NavSatFix, "~/navsat", 10)
        self.pose_pub = self.create_lifecycle_publisher(PoseStamped, "~/pose", 10)
        self.get_logger().info(f"configured: vehicle found on {self.endpoint}")
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        self.telemetry_timer = self.create_timer(self.telemetry_period_s, self._publish_telemetry,
                                                 callback_group=self.group)
        self.active = True
        self.get_logger().info("active: accepting ~/execute goals")
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self.active = False
        if self.telemetry_timer is not None:
            self.destroy_timer(self.telemetry_timer)
            self.telemetry_timer = None
        self.get_logger().info("inactive")
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("cleaned up: link released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self.active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self):
        with self.client_lock:
            if self.client is not None:
                self.client.close()
                self.client = None
        for publisher in (self.navsat_pub, self.pose_pub):
            if publisher is not None:
                self.destroy_lifecycle_publisher(publisher)
        self.navsat_pub = self.pose_pub = None

    def _autostart_once(self):
        if getattr(self, "_autostarted", False):
            return
        self._autostarted = True
        if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # --- link ----------------------------------------------------------------------------
    def _connect_with_retries(self) -> None:
        """Connect, retrying with exponential backoff; raise LinkError after the last try."""
        delay = self.retry_backoff_s
        last_error = None
        for attempt in range(1, self.link_retries + 2):
            client = MissionClient(self.endpoint, system_timeout_s=self.connect_timeout_s)
            try:
                client.connect(self.connect_timeout_s)
            except LinkError as error:
                client.close()
                last_error = error
                self.get_logger().warn(f"link attempt {attempt} failed: {error}")
                time.sleep(delay)
                delay *= 2.0
                continue
            with self.client_lock:
                if self.client is not None:
                    self.client.close()
                self.client = client
            return
        raise LinkError(f"no vehicle on {self.endpoint} after {self.link_retries + 1} attempts: "
                        f"{last_error}")

    def _connected_client(self) -> MissionClient:
        """The client, reconnected first if the vehicle went away and came back."""
        with self.client_lock:
            client = self.client
        if client is not None and client.is_connected():
            return client
        self.get_logger().warn("vehicle link lost; reconnecting")
        self._connect_with_retries()
        return self.client

    # --- proxy and telemetry --------------------------------------------------------------
    def _on_proxy(self, msg: ProxyMesh):
        try:
            mesh = mesh_from_msg(msg)
        except ValueError as error:
            # Keeping the previous proxy would check missions against another scene: drop it,
            # and refuse every mission until a usable one arrives (as view_planner does). The
            # origin stays: a flight under way keeps its telemetry in map coordinates.
            self.safety, self.proxy_refusal = None, str(error)
            self.get_logger().error(f"refusing /proxy/mesh: {error}; missions are refused until "
                                    "a usable proxy arrives")
            return
        self.safety = SafetyChecker(mesh)
        self.proxy_origin = (msg.origin_latitude, msg.origin_longitude, msg.origin_altitude)
        self.proxy_refusal = None
        self.get_logger().info(f"proxy received for validation: {len(mesh.faces)} faces")

    @property
    def origin(self) -> tuple[float, float, float] | None:
        """The map origin: the parameter when set, else the proxy's."""
        if any(self.origin_param):
            return self.origin_param
        return self.proxy_origin

    def _publish_telemetry(self):
        with self.client_lock:
            client = self.client
        if client is None or self.navsat_pub is None or not client.is_connected():
            return
        fix = client.position()
        if fix is None:
            return
        lat, lon, _, amsl = fix
        stamp = self.get_clock().now().to_msg()
        # NavSatFix altitude is above the WGS84 ellipsoid (geometry/geoid.py).
        navsat = NavSatFix(latitude=lat, longitude=lon,
                           altitude=float(self.geoid.msl_to_ellipsoid(lat, lon, amsl)))
        navsat.header.frame_id, navsat.header.stamp = "gps", stamp
        navsat.status.status = NavSatStatus.STATUS_FIX
        navsat.position_covariance_type = NavSatFix.COVARIANCE_TYPE_UNKNOWN
        self.navsat_pub.publish(navsat)
        if self.origin is not None:
            x, y, z = geodetic_to_enu(np.array([lat, lon, amsl]), self.origin)
            pose = PoseStamped()
            pose.header.frame_id, pose.header.stamp = "map", stamp
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (
                float(x), float(y), float(z))
            attitude = client.attitude()
            if attitude is None:  # no ATTITUDE yet: an identity pose would claim a heading
                return
            (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
             pose.pose.orientation.w) = (float(v) for v in attitude_ned_to_enu(*attitude))
            self.pose_pub.publish(pose)

    # --- mission ---------------------------------------------------------------------------
    def _on_goal(self, goal):
        if self.goals.stopping.is_set():
            self.get_logger().warn("rejecting mission: mission_bridge is shutting down")
            return GoalResponse.REJECT
        if not self.active:
            self.get_logger().warn("rejecting mission: bridge is not active")
            return GoalResponse.REJECT
        if self.busy:
            self.get_logger().warn("rejecting mission: another mission is running")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _execute(self, goal_handle):
        self.busy = True
        try:
            return self._run_mission(goal_handle)
        except Exception as error:  # answer the goal whatever went wrong inside
            self.get_logger().error(f"mission crashed: {traceback.format_exc()}")
            goal_handle.abort()
            return Result(error_code=Result.INTERNAL_ERROR, message=f"internal error: {error}")
        finally:
            self.busy = False

    def _fail(self, goal_handle, code: int, message: str):
        """Abort a goal before its flight."""
        self.get_logger().error(message)
        goal_handle.abort()
        return Result(error_code=code, message=message)

    def _run_mission(self, goal_handle):
        started = time.monotonic()
        try:
            views = viewpoints_from_msg(goal_handle.request.viewpoints)
        except ValueError as error:
            return self._fail(goal_handle, Result.INVALID_REQUEST, f"bad viewpoints: {error}")
        first = int(goal_handle.request.first_viewpoint)
        if first >= len(views):
            return self._fail(goal_handle, Result.INVALID_REQUEST,
                              f"first_viewpoint {first} is past the last of {len(views)} viewpoints")
        planned = len(views)
        earlier = views.subset(np.arange(first))  # taken by an earlier sortie
        views = views.subset(np.arange(first, planned))  # a resumed sortie flies the rest
        safety, refusal = self.safety, self.proxy_refusal  # one proxy for the whole check
        if safety is None and refusal is not None:
            return self._fail(goal_handle, Result.VALIDATION_FAILED,
                              f"the last /proxy/mesh was refused ({refusal}): cannot check the "
                              "distance to buildings")
        if self.origin is None:
            return self._fail(goal_handle, Result.VALIDATION_FAILED,
                              "no map origin: set origin_* parameters or publish /proxy/mesh")
        try:
            limits = goal_limits(self.limits, goal_handle.request.geofence,
                                 goal_handle.request.altitude_above_ground)
        except ValueError as error:
            return self._fail(goal_handle, Result.INVALID_REQUEST, f"bad goal limits: {error}")
        constraints = limits.constraints
        problems = validate_mission(views, limits, safety, home=self.home, firmware=self.firmware)
        if problems:
            return self._fail(goal_handle, Result.VALIDATION_FAILED,
                              "mission rejected before upload: " + " | ".join(problems))
        waypoints = viewpoints_to_waypoints(views, self.origin, home_altitude=self.home[2],
                                            speed_m_s=self.speed)
        home_lla = tuple(float(v) for v in enu_to_geodetic(self.home, self.origin))
        items = waypoints_to_raw_items(waypoints, firmware=self.firmware, home_lla=home_lla)
        if self.export_dir:
            export_plan(Path(self.export_dir), views,
                        np.vstack([self.home, views.positions, self.home]),
                        self.origin, self.speed, self.firmware, geofence=constraints.geofence)
        fence = fence_items(constraints.geofence, self.origin) if constraints.geofence else []
        try:
            client = self._connected_client()
        except LinkError as error:
            return self._fail(goal_handle, Result.NOT_CONNECTED, f"no vehicle to upload to: {error}")
        if self.goals.stopping.is_set():
            return self._fail(goal_handle, Result.CANCELED,
                              "mission_bridge is shutting down: mission not uploaded")
        try:
            # An armed vehicle still in mission mode would fly a new mission on upload: hold it
            # first, so that only goal.start ever starts one.
            if client.is_armed() and not client.hold():
                return self._fail(goal_handle, Result.UPLOAD_FAILED,
                                  "the vehicle is armed and did not confirm HOLD: not replacing "
                                  "its mission")
            ground_top = float(safety.terrain.heights.max()) \
                if constraints.above_ground else None  # the terrain only where it counts
            client.install_fence(fence, FENCE_CEILING_PARAMS.get(self.firmware),
                                 fence_ceiling_m(constraints, self.home[2], ground_top))
            client.upload(items)
        except MavlinkClientError as error:
            return self._fail(goal_handle, Result.UPLOAD_FAILED, f"upload failed: {error}")
        self.get_logger().info(f"uploaded {len(views)} viewpoints ({len(items)} items)")
        if not goal_handle.request.start:
            goal_handle.succeed()
            return Result(error_code=Result.OK, message=f"uploaded {len(views)} viewpoints; "
                          "not started (goal.start is false)")
        if self.goals.stopping.is_set():  # nothing would follow the flight
            return self._fail(goal_handle, Result.CANCELED,
                              "mission_bridge is shutting down: mission uploaded, not started")
        try:
            client.start()
        except MavlinkClientError as error:
            return self._fail(goal_handle, Result.START_FAILED, f"start failed: {error}")
        return self._monitor(goal_handle, client, _Segment(views, items, True, 0), started, first,
                             planned, limits, earlier)

    def _differences(self, items, held) -> list[str]:
        """How the vehicle's mission differs from ours; ArduPilot rewrites item 0 with the
        home it actually uses, so that item is not compared there."""
        skip = 1 if self.firmware == "ardupilot" and len(items) == len(held) else 0
        return mission_differences(list(items)[skip:], list(held)[skip:])

    def _read_back(self, client: MissionClient, when: str):
        """The mission the vehicle holds now, or None (logged) when it cannot be read."""
        try:
            return client.download()
        except MavlinkClientError as error:
            self.get_logger().warn(f"cannot read back the mission {when}: {error}")
            return None

    def _replacement(self, client: MissionClient, items, held=None) -> str:
        """What happened to the uploaded mission, from what the vehicle now holds (``held``,
        read here when not given)."""
        if held is None:
            try:
                held = client.download()
            except MavlinkClientError as error:
                return f"the vehicle's mission progress went back and it cannot be read ({error})"
        if not held:
            return "the vehicle's mission was cleared by another ground station"
        if self._differences(items, held):
            return f"the vehicle's mission was replaced ({len(held)} other items)"
        return "the mission was restarted from an earlier item by another ground station"

    def _vehicle_position(self, client: MissionClient) -> np.ndarray | None:
        """The vehicle's position in map metres, or None before a fix or an origin."""
        fix = client.position()
        if fix is None or self.origin is None:
            return None
        return geodetic_to_enu(np.array([fix[0], fix[1], fix[3]]), self.origin).reshape(3)

    def _monitor(self, goal_handle, client: MissionClient, segment: _Segment, started: float,
                 first: int, planned: int, limits, earlier: ViewSet):
        """Follow the flight; feedback counts photos in the goal's whole list (``planned``
        viewpoints, of which this flight starts at ``first``; ``earlier`` are those before
        it, taken by an earlier sortie). Every ``replan_every`` photos the rest is re-planned
        (:meth:`_replan`), which starts a new segment."""
        feedback = ExecuteMission.Feedback(total_items=planned)
        replan_every = int(goal_handle.request.replan_every)
        next_replan = replan_every
        stats = _ReplanStats()
        flown_segments: list[ViewSet] = []
        """The views flown in the segments before the current one."""
        lost_since = None
        deadline = time.monotonic() + self.mission_timeout_s
        photos_taken = 0
        in_segment = 0
        last_item = 0
        verified = False
        was_armed = False
        landed_at = None

        def flown(done: int) -> ViewSet:
            return _joined(flown_segments + [segment.views.subset(np.arange(done))], segment.views.camera)

        def answer(code: int, message: str, photos: int, done: int, **fields):
            """The Result with this flight's re-plans and its ``done`` views of the segment."""
            result = Result(error_code=code, message=message, photos_taken=photos,
                            replans=stats.replans, replans_kept_old=stats.kept_old,
                            replan_hold_s=stats.hold_s, **fields)
            fill_viewpoints(result.flown_viewpoints, flown(done))
            return result

        def fail(code: int, message: str):
            self.get_logger().error(message)
            goal_handle.abort()
            return answer(code, message, photos_taken, in_segment)

        while True:
            num_views = segment.photos_before + len(segment.views)
            if goal_handle.is_cancel_requested:
                held = client.hold()
                goal_handle.canceled()
                state = "vehicle holding position" if held else "the vehicle did not confirm HOLD"
                return answer(Result.CANCELED, f"mission canceled by the client; {state}",
                              photos_taken, in_segment)
            if self.goals.stopping.is_set():  # Ctrl-C: the autopilot holds the mission, not us
                return fail(Result.CANCELED, f"mission_bridge is shutting down after {photos_taken} "
                            f"of {num_views} photos; the vehicle flies its uploaded mission on (its "
                            "link-loss failsafe may decide otherwise)")
            if time.monotonic() > deadline:
                return fail(Result.INTERNAL_ERROR, f"mission not finished within {self.mission_timeout_s} s")
            if not client.is_connected():
                # The vehicle flies on (its own link-loss failsafe decides otherwise); MAVSDK
                # takes the system back when its heartbeats return.
                if lost_since is None:
                    lost_since = time.monotonic()
                    self.get_logger().warn(f"vehicle link lost after {photos_taken} photos; "
                                           f"waiting up to {self.link_loss_timeout_s:g} s")
                feedback.link_lost_s = float(time.monotonic() - lost_since)
                if feedback.link_lost_s > self.link_loss_timeout_s:
                    return fail(Result.LINK_LOST, f"vehicle link lost for {self.link_loss_timeout_s:g} s "
                                f"during the mission after {photos_taken} of {num_views} photos")
                goal_handle.publish_feedback(feedback)
                time.sleep(0.2)
                continue
            if lost_since is not None:
                self.get_logger().info(f"vehicle link back after {time.monotonic() - lost_since:.1f} s")
            lost_since = None
            feedback.link_lost_s = 0.0
            current, _total = client.progress()
            finished = client.is_finished()
            replaced = current < last_item and not finished  # MISSION_CURRENT went back mid-flight
            held = None
            if finished and not verified:
                # A short replacement can be flown between two polls, so the dip is never seen:
                # once finished, the mission the vehicle holds must still be ours.
                verified = True
                held = self._read_back(client, "once finished")
                replaced = held is not None and bool(self._differences(segment.items, held))
            armed = client.is_armed()
            was_armed |= armed
            landed_at = (landed_at or time.monotonic()) if was_armed and not armed and not finished else None
            if landed_at is not None and time.monotonic() - landed_at > LANDED_GRACE_S:
                # Landed without our last item: a short replacement flown between two polls
                # (it never reports our mission finished), or a failsafe.
                if not replaced:
                    held = self._read_back(client, "after landing")
                    replaced = held is not None and bool(self._differences(segment.items, held))
                if not replaced:
                    return fail(Result.LANDED_EARLY, f"the vehicle landed and disarmed after "
                                f"{photos_taken} of {num_views} photos, before the mission's last item")
            if replaced:
                return fail(Result.MISSION_REPLACED, self._replacement(client, segment.items, held)
                            + f" after {photos_taken} of {num_views} photos; the vehicle flies what "
                            "it now holds")
            last_item = max(last_item, current)
            in_segment = len(segment.views) if finished else viewpoints_done(
                current, len(segment.views), self.firmware, segment.takeoff)
            photos_taken = segment.photos_before + in_segment
            feedback.current_item = first + photos_taken
            position = self._vehicle_position(client)
            if position is not None:
                feedback.position.x, feedback.position.y, feedback.position.z = (float(v) for v in position)
            goal_handle.publish_feedback(feedback)
            # The last item is a return to launch: the mission is over once the vehicle has
            # landed and disarmed.
            if finished and not armed:
                goal_handle.succeed()
                elapsed = time.monotonic() - started
                self.get_logger().info(f"mission finished: {num_views} photos in {elapsed:.0f} s")
                return answer(Result.OK, "mission finished; vehicle landed", num_views,
                              len(segment.views), flight_time_s=elapsed)
            if (replan_every and not finished and armed and photos_taken >= next_replan
                    and len(segment.views) - in_segment >= MIN_PHOTOS_TO_REPLAN):
                next_replan = photos_taken + replan_every
                outcome = self._replan(goal_handle, client, segment, _joined(
                    [earlier, *flown_segments], segment.views.camera), limits, feedback, stats)
                if isinstance(outcome, Result):
                    return fail(outcome.error_code, outcome.message)
                if outcome is not None:
                    done = outcome.photos_before - segment.photos_before
                    flown_segments.append(segment.views.subset(np.arange(done)))
                    segment, last_item, verified, in_segment = outcome, 0, False, 0
                    feedback.total_items = first + segment.photos_before + len(segment.views)
                continue
            time.sleep(0.2)

    def _replan(self, goal_handle, client: MissionClient, segment: _Segment, flown_before: ViewSet,
                limits, feedback, stats: _ReplanStats) -> _Segment | Result | None:
        """Hold, have the rest of ``segment`` re-planned, validate and upload it, and resume.
        Returns the new segment; None when the old mission goes on (the re-plan failed, was
        refused, or the vehicle did not hold); a Result (its code and message) when the vehicle
        could not be made to fly again and holds."""
        held_at = time.monotonic()
        if not client.hold():
            note = "the vehicle did not confirm HOLD: no re-plan, the mission goes on"
            stats.kept_old += 1
            self._report_replan(goal_handle, feedback, stats, note)
            return None
        current, _ = client.progress()  # the photos taken by the time it holds
        done = viewpoints_done(current, len(segment.views), self.firmware, segment.takeoff)
        rest = segment.views.subset(np.arange(done, len(segment.views)))
        flown = _joined([flown_before, segment.views.subset(np.arange(done))], segment.views.camera)
        position = self._vehicle_position(client)
        new_rest, note = (None, "no vehicle position") if position is None else \
            self._ask_replanner(goal_handle, flown, rest, position)
        if goal_handle.is_cancel_requested:
            return None  # the monitor answers the cancel; the vehicle holds
        new_segment = None
        if new_rest is not None and len(new_rest) == len(rest) and np.allclose(
                new_rest.positions, rest.positions, atol=0.01) and np.allclose(
                new_rest.rotations, rest.rotations, atol=1e-4):
            new_rest, note = None, f"{note}: the rest stays as it was, nothing uploaded"
        if new_rest is not None:
            safety, refusal = self.safety, self.proxy_refusal
            problems = validate_mission(new_rest, limits, safety, home=self.home,
                                        firmware=self.firmware, start=position)
            if safety is None and refusal is not None:
                note = (f"the re-plan cannot be checked: the last /proxy/mesh was refused "
                        f"({refusal})")
            elif problems:
                note = "the re-plan failed validation: " + " | ".join(problems[:3])
            else:
                items = waypoints_to_raw_items(
                    viewpoints_to_waypoints(new_rest, self.origin, home_altitude=self.home[2],
                                            speed_m_s=self.speed),
                    firmware=self.firmware, takeoff=False,
                    home_lla=tuple(float(v) for v in enu_to_geodetic(self.home, self.origin)))
                try:
                    client.upload(items)
                    new_segment = _Segment(new_rest, items, False, segment.photos_before + done)
                except MavlinkClientError as error:
                    held = self._read_back(client, "after a failed re-plan upload")
                    if held is None or self._differences(segment.items, held):
                        return Result(error_code=Result.UPLOAD_FAILED, message=(
                            f"the re-planned rest did not upload ({error}) and the vehicle no "
                            "longer holds the old mission: it holds position"))
                    note = f"the re-planned rest did not upload ({error})"
        if new_segment is not None:
            # Until the vehicle reports the new mission's progress, the old one's (a later item
            # of a longer mission) would read as photos taken, or as a mission gone back.
            deadline = time.monotonic() + PROGRESS_SWITCH_TIMEOUT_S
            while client.progress() != (0, len(new_segment.items)) and time.monotonic() < deadline:
                time.sleep(0.05)
        try:
            client.start()  # the new rest from its first item, or the old one where it stopped
        except MavlinkClientError as error:
            return Result(error_code=Result.START_FAILED,
                          message=f"the vehicle holds and did not resume after a re-plan: {error}")
        hold_s = time.monotonic() - held_at
        stats.hold_s += hold_s
        if new_segment is None:
            stats.kept_old += 1
            note += "; the old mission goes on"
        else:
            stats.replans += 1
        self._report_replan(goal_handle, feedback, stats, f"{note} (held {hold_s:.1f} s)")
        return new_segment

    def _report_replan(self, goal_handle, feedback, stats: _ReplanStats, note: str) -> None:
        self.get_logger().info(f"re-plan {stats.replans + stats.kept_old}: {note}")
        feedback.replans = stats.replans
        feedback.last_replan = note
        goal_handle.publish_feedback(feedback)

    def _ask_replanner(self, goal_handle, flown: ViewSet, rest: ViewSet, position: np.ndarray
                       ) -> tuple[ViewSet | None, str]:
        """The re-planned rest from the ReplanMission server and its message, or None and why
        not."""
        name = self.replanner._action_name
        if not self.replanner.wait_for_server(timeout_sec=2.0):
            return None, f"no re-planner on {name}"
        goal = ReplanMission.Goal(time_limit_s=float(self.replan_time_limit_s))
        fill_viewpoints(goal.flown, flown)
        fill_viewpoints(goal.remaining, rest)
        goal.start.x, goal.start.y, goal.start.z = (float(v) for v in position)
        deadline = time.monotonic() + self.replan_timeout_s
        sent = self.replanner.send_goal_async(goal)
        while not sent.done() and time.monotonic() < deadline and not self.goals.stopping.is_set():
            time.sleep(0.05)
        handle = sent.result() if sent.done() else None
        if handle is None or not handle.accepted:
            return None, f"{name} did not accept the re-plan"
        answer = handle.get_result_async()
        while not answer.done():
            if self.goals.stopping.is_set():
                handle.cancel_goal_async()
                return None, "re-plan abandoned: mission_bridge is shutting down"
            if time.monotonic() > deadline or goal_handle.is_cancel_requested:
                handle.cancel_goal_async()
                return None, f"{name} gave no re-plan within {self.replan_timeout_s:g} s"
            time.sleep(0.05)
        result = answer.result().result
        if result.error_code != ReplanMission.Result.OK:
            return None, f"the re-plan failed ({result.error_code}): {result.message}"
        try:
            return viewpoints_from_msg(result.viewpoints), result.message
        except ValueError as error:
            return None, f"the re-plan's viewpoints are malformed: {error}"


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)  # recon_core.node_signals
    node = MissionBridgeNode()
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(node)
    try:
        spin_until_signalled(executor)
    except ExternalShutdownException:
        pass
    finally:
        try:
            if not node.goals.stop(executor):
                node.get_logger().warn("a goal was still running when the node stopped")
        finally:
            rclpy.try_shutdown()
            executor.shutdown()
            node.destroy_node()


if __name__ == "__main__":
    main()
