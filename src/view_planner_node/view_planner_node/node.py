"""view_planner: action server ~/plan (PlanAcquisition) on the latched /proxy/mesh.

Planning runs in the core (recon_core.planning), with the predictor loaded in-process: the
planners score thousands of candidate views, which no service round trip could carry. This
node converts the goal (its generic ``planner``/``predictor``/``parameters_yaml`` part too),
reports feedback per planner iteration, honours cancel, and publishes the result as latched
~/path (nav_msgs/Path) and ~/viewpoints (ViewpointArray). The sample points come from
/proxy/samples, or are drawn from the mesh until they arrive.

~/replan (ReplanMission) re-plans the rest of a mission planned here, in flight (the mission is
recognised by its viewpoints: the photos taken followed by the rest, as a plan or an earlier
re-plan of this node returned them): the photos taken count as fixed views, and the in-flight
photos received on ``<inflight_topic_prefix>/image_raw`` and ``/pose`` (paired by stamp) join
the pre-flight images of the image-aware predictor (README, "In-flight re-planning").
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import traceback
from collections import OrderedDict

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import Image

from recon_core.errors import PlanningError, PlanningErrorCode
from recon_core.flight.mission import ITEMS_PER_VIEWPOINT, MissionLimits, mission_item_count
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.sampling import SamplePoints as CoreSamples
from recon_core.geometry.sampling import sample_surface
from recon_core.msgconv import (
    camera_to_dict,
    fill_viewpoints,
    mesh_from_msg,
    pose_from_msg,
    read_flat,
    viewpoints_from_msg,
)
from recon_core.node_signals import GoalTracker, spin_until_signalled
from recon_core.planning import PlanningContext, PlanRequest, Progress, plan_acquisition
from recon_core.planning.constraints import FlightConstraints, polygon_from_flat
from recon_core.planning.oblique import ObliqueGridConfig
from recon_core.planning.parameters import parse_parameters_text
from recon_core.planning.pipeline import (
    PLANNERS,
    check_planner_defaults,
    score_views,
    validate_request,
)
from recon_core.planning.tour import TourConfig
from recon_core.prediction.inflight_images import InflightImages
from recon_core.prediction.predictors import (
    IMAGE_PREDICTORS,
    PREDICTOR_OPTION_PARAMETERS,
    PREDICTORS,
    options_from_parameters,
)
from recon_interfaces.action import PlanAcquisition, ReplanMission
from recon_interfaces.msg import ProxyMesh, SamplePoints, ViewpointArray

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
Result = PlanAcquisition.Result
ReplanResult = ReplanMission.Result
MISSIONS_KEPT = 32
"""Plans (and re-plans) remembered for ~/replan, the oldest forgotten first."""
INFLIGHT_QOS = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


STAGE_FIELDS = {"planner": "search_time_s", "tour": "tour_time_s", "trim": "trim_time_s",
                "scoring": "scoring_time_s"}
"""PlanResult.stage_seconds keys -> the action results' fields."""


def fill_stage_times(result, stage_seconds: dict[str, float]) -> None:
    """The result's per-stage seconds (PlanAcquisition and ReplanMission results)."""
    for stage, name in STAGE_FIELDS.items():
        setattr(result, name, float(stage_seconds.get(stage, 0.0)))


def _or_default(value, default):
    """Goal fields use 0 for 'the server default'."""
    return value if value else default


PARAMETER_DESCRIPTIONS = {
    "max_mission_items": "the bridge's max_items: a plan over the viewpoints it allows is cut "
                         "down to them (optimising planners) or refused (0 = no limit)",
    "max_leg_m": "the bridge's max_leg_m: a plan with a longer straight leg is refused "
                 "(0 = no limit)",
    "altitude_above_ground": "the altitude band counts above the terrain under each view, not "
                             "above the map origin (the bridge's parameter of the same name)",
    "default_predictor": "predictor for requests that leave theirs empty",
    "flight_altitude": "default oblique grid altitude (m)",
    "front_overlap": "default forward overlap (0..1)",
    "geofence": "fence polygon x0, y0, x1, y1, ... (map m)",
    "hfov_deg": "default camera horizontal FOV (deg)",
    "image_height": "default camera height (px)",
    "image_width": "default camera width (px)",
    "inflight_topic_prefix": "in-flight photos: <prefix>/image_raw and <prefix>/pose; empty = none",
    "inflight_wait_s": "how long a re-plan with an image-aware predictor waits for the photos taken (s)",
    "max_inflight_images": "most in-flight photos held for re-planning (the oldest go first)",
    "max_altitude": "default altitude band top (m)",
    "min_altitude": "default altitude band floor (m)",
    "min_distance_to_proxy": "default clearance from the proxy (m)",
    "oblique_pitch_deg": "default oblique pitch (deg)",
    "planner_parameters": "planner parameters by planner, a YAML mapping",
    "preflight_dir": "pre-flight folder (recorded.json + images/) for learned_images; empty = none",
    "proxy_wait_s": "how long a goal waits for a first proxy, or one being prepared (s)",
    "replan_time_limit_s": "time a re-plan in flight gets when the goal gives none (s, its tour included)",
    "sample_seed": "seed of the sample points",
    "sample_spacing": "spacing of the proxy sample points (m)",
    "side_overlap": "default side overlap (0..1)",
    "speed": "cruise speed for time estimates (m/s)",
    "tour_time_limit_s": "the tour's time limit (s), its solves and leg-check rounds together",
    **PREDICTOR_OPTION_PARAMETERS,
}
"""What each parameter means (its descriptor); config/*.yaml says more."""

class ViewPlannerNode(Node):
    def __init__(self, **node_options):
        """``node_options``: rclpy Node keywords (e.g. ``context`` for an in-process test)."""
        super().__init__("view_planner", **node_options)
        def p(name, default):
            """Declared read-only with its description: the node reads it once at start, so a
            change at run time is refused with a reason instead of being ignored."""
            return self.declare_parameter(name, default, ParameterDescriptor(
                description=PARAMETER_DESCRIPTIONS[name], read_only=True))
        self.sample_spacing = p("sample_spacing", 2.0).value
        self.sample_seed = p("sample_seed", 0).value
        self.default_predictor = p("default_predictor", "smith").value
        try:
            self.planner_defaults = parse_parameters_text(p("planner_parameters", "").value)
            check_planner_defaults(self.planner_defaults)
        except ValueError as error:
            raise SystemExit(f"view_planner: planner_parameters: {error}") from None
        if self.default_predictor not in PREDICTORS:
            raise SystemExit(f"view_planner: default_predictor {self.default_predictor!r} is not "
                             f"registered; registered: {sorted(PREDICTORS)}")
        self.default_camera = CameraModel.from_hfov(p("image_width", 800).value,
                                                    p("image_height", 600).value,
                                                    p("hfov_deg", 70.0).value)
        self.defaults = FlightConstraints(
            min_altitude=p("min_altitude", 20.0).value, max_altitude=p("max_altitude", 120.0).value,
            min_distance_to_proxy=p("min_distance_to_proxy", 8.0).value,
            speed=p("speed", 8.0).value, above_ground=p("altitude_above_ground", False).value)
        self.grid_defaults = ObliqueGridConfig(
            flight_altitude=p("flight_altitude", 60.0).value,
            front_overlap=p("front_overlap", 0.8).value, side_overlap=p("side_overlap", 0.7).value,
            oblique_pitch_deg=p("oblique_pitch_deg", 45.0).value,
            follow_terrain=self.defaults.above_ground)  # its altitude above the ground, as the band
        self.tour = TourConfig(time_limit_s=p("tour_time_limit_s", 0.8).value)
        self.geofence = polygon_from_flat(p("geofence", [0.0]).value)
        self.proxy_wait_s = p("proxy_wait_s", 60.0).value
        self.max_leg_m = p("max_leg_m", MissionLimits.max_leg_m).value
        if not (math.isfinite(self.max_leg_m) and self.max_leg_m >= 0):
            raise SystemExit(f"view_planner: max_leg_m {self.max_leg_m} must be >= 0 (0 = no limit)")
        max_items = p("max_mission_items", MissionLimits.max_items).value
        # ArduPilot's missions hold one item more than PX4's (its home): the cap fits both.
        self.max_mission_views = (max_items - mission_item_count(0, "ardupilot")) // ITEMS_PER_VIEWPOINT
        if max_items == 0:
            self.max_mission_views = 0  # no limit
        elif self.max_mission_views < 1:
            raise SystemExit(f"view_planner: max_mission_items {max_items} holds no viewpoint (a "
                             f"mission of one takes {mission_item_count(1, 'ardupilot')}); 0 = no limit")
        try:
            self.predictor_options = options_from_parameters(lambda name, default: p(name, default).value)
        except ValueError as error:
            raise SystemExit(f"view_planner: {error}") from None
        self.loaded_predictors = {}  # shared by every context: the weights are read once
        self.preflight, self.preflight_watcher = None, None
        preflight_dir = p("preflight_dir", "").value
        if preflight_dir:
            from recon_core.prediction.image_branch import PreflightWatcher  # imports torch

            self.preflight_watcher = PreflightWatcher(preflight_dir)
            self._refresh_preflight()

        self.replan_time_limit_s = p("replan_time_limit_s", 20.0).value
        self.inflight = InflightImages(max_images=p("max_inflight_images", 500).value)
        self.inflight_wait_s = p("inflight_wait_s", 10.0).value
        self.missions: OrderedDict[bytes, PlanRequest] = OrderedDict()
        """The requests of the plans made here, by their viewpoints: what ~/replan re-plans."""

        self.group = ReentrantCallbackGroup()
        self.planning_context: PlanningContext | None = None
        self.proxy_refused: str | None = None
        """Why the last /proxy/mesh was refused (None: it was used, or none came yet)."""
        self.planning_lock = threading.Lock()
        self.proxy_arriving = threading.Event()
        """Set while a received /proxy/mesh is being turned into a planning context."""
        self.pending_samples: CoreSamples | None = None
        """/proxy/samples that came before their mesh was ready."""
        self.create_subscription(ProxyMesh, "/proxy/mesh", self._on_proxy, LATCHED,
                                 callback_group=self.group)
        self.create_subscription(SamplePoints, "/proxy/samples", self._on_samples, LATCHED,
                                 callback_group=self.group)
        self.path_pub = self.create_publisher(Path, "~/path", LATCHED)
        self.views_pub = self.create_publisher(ViewpointArray, "~/viewpoints", LATCHED)
        self.goals = GoalTracker()
        """The running plans and re-plans; main() stops them before the context goes."""
        self.server = ActionServer(self, PlanAcquisition, "~/plan", self.goals.counted(self._execute),
                                   goal_callback=self._on_goal,
                                   cancel_callback=lambda _: CancelResponse.ACCEPT,
                                   callback_group=self.group)
        self.replan_server = ActionServer(self, ReplanMission, "~/replan",
                                          self.goals.counted(self._execute_replan),
                                          goal_callback=self._on_goal,
                                          cancel_callback=lambda _: CancelResponse.ACCEPT,
                                          callback_group=self.group)
        prefix = p("inflight_topic_prefix", "/inflight/camera").value.rstrip("/")
        if prefix:
            self.create_subscription(Image, f"{prefix}/image_raw", self._on_inflight_image,
                                     INFLIGHT_QOS, callback_group=self.group)
            self.create_subscription(PoseStamped, f"{prefix}/pose", self._on_inflight_pose,
                                     INFLIGHT_QOS, callback_group=self.group)
        self.get_logger().info("action ~/plan ready; waiting for /proxy/mesh")

    def _refresh_preflight(self) -> None:
        """Load preflight_dir when it appeared or was rewritten (at start and with each proxy,
        as recon_predictor does)."""
        if self.preflight_watcher is None:
            return
        try:
            images = self.preflight_watcher.poll()
        except ValueError as error:
            self.get_logger().error(f"preflight_dir: {error}; keeping the images held before")
            return
        if images is not None:
            self.preflight = images
            self.get_logger().info(f"{len(images.images)} pre-flight images from "
                                   f"{self.preflight_watcher.directory} for learned_images")

    def _prediction(self) -> dict:
        """The PlanningContext fields every proxy's context shares."""
        return {"preflight": self.preflight, "options": self.predictor_options,
                "loaded": self.loaded_predictors}

    def _on_proxy(self, msg: ProxyMesh):
        self.proxy_arriving.set()
        self._refresh_preflight()
        try:
            mesh = mesh_from_msg(msg)
            samples = sample_surface(mesh, self.sample_spacing, seed=self.sample_seed)
        except ValueError as error:  # empty, malformed, or too large to sample
            # The scene changed and its new proxy is unusable: planning on the previous one
            # would fly a stale world, so goals are refused until a usable proxy arrives.
            with self.planning_lock:  # samples held for the refused mesh go with it
                self.planning_context, self.proxy_refused = None, str(error)
                self.pending_samples = None
            self.get_logger().error(f"refusing /proxy/mesh: {error}; goals get NO_PROXY until "
                                    "a usable proxy arrives")
            self.proxy_arriving.clear()
            return
        context = PlanningContext(mesh, samples, **self._prediction())
        with self.planning_lock:
            pending, self.pending_samples = self.pending_samples, None
            if pending is not None:
                context = PlanningContext(mesh, pending, context.safety, **self._prediction())
            self.planning_context, self.proxy_refused = context, None
        self.proxy_arriving.clear()
        self.get_logger().info(f"proxy received: {len(mesh.faces)} faces, " + (
            f"{len(pending)} sample points from /proxy/samples" if pending is not None else
            f"{len(samples)} sample points drawn"))

    def _on_samples(self, msg: SamplePoints):
        positions, normals = read_flat(msg.positions, 3), read_flat(msg.normals, 3)
        if positions.shape != normals.shape or not len(positions):
            self.get_logger().warn("ignoring /proxy/samples: positions and normals differ in size")
            return
        samples = CoreSamples(positions, normals, np.full(len(positions), -1))
        with self.planning_lock:
            context = self.planning_context
            if context is None:  # the mesh is still on its way or being prepared
                self.pending_samples = samples
                return
            self.planning_context = PlanningContext(context.mesh, samples, context.safety,
                                                    **self._prediction())
        self.get_logger().info(f"{len(positions)} sample points from /proxy/samples")

    def _on_goal(self, goal):
        return GoalResponse.REJECT if self.goals.stopping.is_set() else GoalResponse.ACCEPT

    @staticmethod
    def _stamp_ns(header) -> int:
        return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec

    def _on_inflight_image(self, msg: Image) -> None:
        self.inflight.add_image(self._stamp_ns(msg.header), msg.data, msg.width, msg.height,
                                msg.encoding)

    def _on_inflight_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ("map", ""):
            self.inflight.skipped[f"pose in frame {msg.header.frame_id!r}, not map"] += 1
            return
        self.inflight.add_pose(self._stamp_ns(msg.header), *pose_from_msg(msg.pose))

    def _wait_for_context(self, canceled) -> PlanningContext:
        """The planning context, waiting for a first proxy (or one being prepared) while the
        goal is not canceled: the graph may have just started, or the builder be at work."""
        deadline = time.monotonic() + self.proxy_wait_s
        while (self.proxy_arriving.is_set()  # a newer proxy is being prepared: wait for it
               or self.planning_context is None and self.proxy_refused is None) \
                and time.monotonic() < deadline and not canceled():
            time.sleep(0.1)
        with self.planning_lock:
            context, refused = self.planning_context, self.proxy_refused
        if context is None:
            raise PlanningError(PlanningErrorCode.NO_PROXY,
                                f"the last /proxy/mesh was refused: {refused}" if refused
                                else "no proxy received on /proxy/mesh")
        return context

    def request_from_goal(self, goal) -> PlanRequest:
        camera = self.default_camera
        if goal.camera.width:
            try:
                camera = CameraModel.from_dict(camera_to_dict(goal.camera))
            except ValueError as error:
                raise PlanningError(PlanningErrorCode.INVALID_REQUEST, f"camera: {error}") from None
        d = self.defaults
        values = [goal.min_altitude, goal.max_altitude, goal.min_distance_to_proxy,
                  goal.max_flight_time_s, goal.speed, goal.home.x, goal.home.y, goal.home.z]
        if not np.all(np.isfinite(values)):
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, "goal contains NaN or inf")
        constraints = FlightConstraints(
            min_altitude=_or_default(goal.min_altitude, d.min_altitude),
            max_altitude=_or_default(goal.max_altitude, d.max_altitude),
            min_distance_to_proxy=_or_default(goal.min_distance_to_proxy, d.min_distance_to_proxy),
            max_images=goal.max_images, max_flight_time_s=goal.max_flight_time_s,
            speed=_or_default(goal.speed, d.speed), geofence=self.geofence,
            above_ground=d.above_ground)
        planner = goal.planner or "oblique"
        try:
            parameters = parse_parameters_text(goal.parameters_yaml)
        except ValueError as error:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None
        defaults = self.planner_defaults.get(planner) or {}
        if not isinstance(defaults, dict):
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                f"planner_parameters for {planner!r} is not a mapping")
        return PlanRequest(camera=camera, planner=planner,
                           predictor=goal.predictor or self.default_predictor,
                           constraints=constraints, grid=self.grid_defaults,
                           parameters={**defaults, **parameters},
                           home=np.array([goal.home.x, goal.home.y, goal.home.z]),
                           tour=self.tour, max_mission_views=self.max_mission_views,
                           max_leg_m=self.max_leg_m)

    def _execute(self, goal_handle):
        started = time.perf_counter()
        result = Result()
        feedback = PlanAcquisition.Feedback()

        def report(iteration, num_views, mean=0.0, p10=0.0):
            feedback.iteration, feedback.num_views = int(iteration), int(num_views)
            feedback.mean_reconstructability = float(mean)
            feedback.p10_reconstructability = float(p10)
            goal_handle.publish_feedback(feedback)

        def canceled():
            return goal_handle.is_cancel_requested or self.goals.stopping.is_set()

        try:
            request = self.request_from_goal(goal_handle.request)
            validate_request(request)  # a bad goal is answered at once, not after the proxy wait
            context = self._wait_for_context(canceled)
            plan = plan_acquisition(context, request, Progress(report, canceled))
            self._remember(plan.views, request)
        except Exception as error:  # answer the goal whatever went wrong inside
            return self._failed(goal_handle, result, error, started, "planning")

        header_stamp = self.get_clock().now().to_msg()
        fill_viewpoints(result.viewpoints, plan.views)
        result.viewpoints.header.frame_id = "map"
        result.viewpoints.header.stamp = header_stamp
        result.path = self.path_message(plan, header_stamp)
        result.error_code = Result.OK
        result.message = (f"{len(plan.views)} views ({plan.dropped_unsafe} unsafe dropped of "
                          f"{plan.proposed}), {plan.path_length_m:.0f} m"
                          + ("" if plan.covered_fraction is None else
                             f", {100 * plan.covered_fraction:.0f} % of the sample points seen "
                             "from two views"))
        result.planning_time_s = plan.planning_time_s
        fill_stage_times(result, plan.stage_seconds)
        result.path_length_m, result.flight_time_s = plan.path_length_m, plan.flight_time_s
        result.mean_reconstructability = plan.mean_reconstructability
        result.p10_reconstructability = plan.p10_reconstructability
        self.views_pub.publish(result.viewpoints)
        self.path_pub.publish(result.path)
        goal_handle.succeed()
        self.get_logger().info(f"plan: {result.message}, mean {request.predictor} "
                               f"{result.mean_reconstructability:.2f}")
        return result

    @staticmethod
    def _mission_key(positions: np.ndarray) -> bytes:
        """A mission's viewpoints as they cross the interface (float32), to the centimetre.
        Positions only, on purpose: a re-plan takes the views from its goal and only the
        request (planner, predictor, constraints) from here, so a mission flown through a
        plan's positions with its cameras turned is re-planned as that plan
        (test_replanning_in_flight_replaces_the_rest_and_the_vehicle_flies_it)."""
        return np.round(np.asarray(positions, np.float32).astype(np.float64), 2).tobytes()

    def _remember(self, views: ViewSet, request: PlanRequest) -> None:
        with self.planning_lock:
            self.missions[self._mission_key(views.positions)] = request
            while len(self.missions) > MISSIONS_KEPT:
                self.missions.popitem(last=False)

    def _failed(self, goal_handle, result, error: Exception, started: float, what: str):
        """End a goal that raised: a PlanningError's code and message (CANCELED as canceled),
        anything else as INTERNAL_ERROR with the traceback logged."""
        if isinstance(error, PlanningError):
            result.error_code, result.message = int(error.code), error.message
        else:
            self.get_logger().error(f"{what} crashed: {traceback.format_exc()}")
            result.error_code, result.message = Result.INTERNAL_ERROR, f"internal error: {error}"
        result.planning_time_s = time.perf_counter() - started
        canceled = isinstance(error, PlanningError) and error.code == PlanningErrorCode.CANCELED
        if canceled and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif isinstance(error, PlanningError) and self.goals.stopping.is_set():
            # Stopped by self.goals.stop() (also while waiting for a proxy), not by the client.
            result.error_code = int(PlanningErrorCode.CANCELED)
            result.message = f"{what} stopped: view_planner is shutting down"
            self.get_logger().warn(result.message)
            goal_handle.abort()
        else:
            if isinstance(error, PlanningError):
                self.get_logger().warn(f"{what} failed: {error.message}")
            goal_handle.abort()
        return result

    def replan_request(self, goal) -> PlanRequest:
        """The request of the plan whose viewpoints are the photos taken followed by the rest,
        with the flight so far: the photos taken, the rest, where the vehicle is, and the
        re-plan's time limit."""
        try:
            flown, rest = viewpoints_from_msg(goal.flown), viewpoints_from_msg(goal.remaining)
        except ValueError as error:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, f"bad viewpoints: {error}") from None
        if not len(rest):
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, "no remaining viewpoints to re-plan")
        with self.planning_lock:
            request = self.missions.get(self._mission_key(np.vstack([flown.positions, rest.positions])))
        if request is None:
            raise PlanningError(PlanningErrorCode.NO_PLAN, (
                f"the mission ({len(flown)} photos taken + {len(rest)} to go) was not planned on "
                f"this view_planner (or not among its last {MISSIONS_KEPT} plans): nothing to re-plan"))
        limit = float(goal.time_limit_s) or self.replan_time_limit_s
        if not (np.isfinite(limit) and limit > 0):
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, "time_limit_s must be positive")
        parameters = dict(request.parameters)
        entry = PLANNERS.get(request.planner)
        if entry is not None and "time_limit_s" in {f.name for f in dataclasses.fields(entry.config_type)}:
            parameters["time_limit_s"] = limit
        camera = request.camera
        return dataclasses.replace(
            request, parameters=parameters,
            flown=ViewSet(flown.positions, flown.rotations, camera),
            initial=ViewSet(rest.positions, rest.rotations, camera),
            start=np.array([goal.start.x, goal.start.y, goal.start.z], dtype=float))

    def _execute_replan(self, goal_handle):
        started = time.perf_counter()
        result = ReplanResult()
        feedback = ReplanMission.Feedback()

        def report(iteration, num_views, mean=0.0, p10=0.0):
            feedback.iteration, feedback.num_views = int(iteration), int(num_views)
            feedback.mean_reconstructability, feedback.p10_reconstructability = float(mean), float(p10)
            goal_handle.publish_feedback(feedback)

        def canceled():
            return goal_handle.is_cancel_requested or self.goals.stopping.is_set()

        try:
            request = self.replan_request(goal_handle.request)
            context = self._wait_for_context(canceled)
            if context.preflight is not None and request.predictor in IMAGE_PREDICTORS.values():
                # The camera driver's photos may trail the photo count: give them a moment.
                deadline = time.monotonic() + self.inflight_wait_s
                while len(self.inflight) < len(request.flown) and time.monotonic() < deadline \
                        and not canceled():
                    time.sleep(0.1)
            preflight, joined = self.inflight.join(context.preflight)
            if joined:  # a context of its own: the predictors bind the images they are given
                context = dataclasses.replace(context, preflight=preflight)
            progress = Progress(report, canceled)
            before = score_views(context, request, request.initial, progress)
            plan = plan_acquisition(context, request, progress)
            self._remember(ViewSet(np.vstack([request.flown.positions, plan.views.positions]),
                                   np.concatenate([request.flown.rotations, plan.views.rotations]),
                                   request.camera), dataclasses.replace(request, flown=None,
                                                                        initial=None, start=None))
        except Exception as error:  # answer the goal whatever went wrong inside
            return self._failed(goal_handle, result, error, started, "re-planning")
        fill_viewpoints(result.viewpoints, plan.views)
        result.viewpoints.header.frame_id = "map"
        result.viewpoints.header.stamp = self.get_clock().now().to_msg()
        result.error_code = ReplanResult.OK
        result.planning_time_s = time.perf_counter() - started
        fill_stage_times(result, plan.stage_seconds)
        result.path_length_m, result.flight_time_s = plan.path_length_m, plan.flight_time_s
        result.mean_before = float(before.mean()) if before is not None else 0.0
        result.mean_after = plan.mean_reconstructability
        result.inflight_images = joined
        result.message = (f"rest re-planned: {len(request.initial)} -> {len(plan.views)} views after "
                          f"{len(request.flown)} photos; predicted mean {result.mean_before:.3f} -> "
                          f"{result.mean_after:.3f} with {joined} in-flight images")
        goal_handle.succeed()
        self.get_logger().info(result.message)
        return result

    def path_message(self, plan, stamp) -> Path:
        path = Path()
        path.header.frame_id, path.header.stamp = "map", stamp
        quats = plan.views.quaternions
        # plan.path (constraints.flown_path): the take-off and the climb (a re-plan: the
        # vehicle's position), the views, above home and home; the views' poses carry their
        # camera orientation, the others none.
        first = len(plan.path) - len(quats) - 2
        for i, position in enumerate(plan.path):
            pose = PoseStamped()
            pose.header = path.header
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (
                float(v) for v in position)
            q = quats[i - first] if first <= i < first + len(quats) else (0.0, 0.0, 0.0, 1.0)
            (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
             pose.pose.orientation.w) = (float(v) for v in q)
            path.poses.append(pose)
        return path


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)  # recon_core.node_signals
    node = ViewPlannerNode()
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
