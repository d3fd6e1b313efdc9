"""The node graph end to end: four node processes started by the graph launcher, real DDS
between them and this test, real MAVSDK on both ends of a UDP MAVLink link to the simulated
vehicle (which runs in this process so its photo log and mission can be inspected).

proxy_builder -> /proxy/mesh -> view_planner (-> recon_predictor) -> plan -> mission_bridge
-> MAVLink -> simulated vehicle.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mavlink_relay import MavlinkRelay
from ros_helpers import DEN_HAAG, REPO, wait_for

from recon_core.flight.mavlink_client import MissionClient, free_udp_port, from_mavsdk_item
from recon_core.flight.mission import (
    mission_differences,
    viewpoints_to_waypoints,
    waypoints_to_raw_items,
)
from recon_core.flight.vehicle_sim import FENCE_CEILING_PARAMS, SimulatedVehicle
from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import enu_to_geodetic, geodetic_to_enu, optical_to_gimbal
from recon_core.geometry.meshes import load_scene
from recon_core.graph_launcher import NodeGraph, read_graph_config
from recon_core.msgconv import fill_viewpoints, viewpoints_from_msg
from recon_core.planning.constraints import SafetyChecker, safe_takeoff_point

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

CROP_SIZE = 80.0
ALTITUDE = 45.0
SPEEDUP = 40.0
CONNECT_TIMEOUT_S = 2.0
PHOTO_TOLERANCE_M = 0.1
"""The vehicle settles onto each waypoint during its 1 s hold, before the photo fires."""


class Fleet:
    """The simulated vehicle the bridge talks to; tests kill it and bring it back."""

    def __init__(self, port: int, home: tuple[float, float, float]):
        self.port, self.home = port, home
        self.vehicle: SimulatedVehicle | None = None

    def start(self, port: int | None = None, speedup: float = SPEEDUP,
              other_ports: tuple[int, ...] = ()) -> SimulatedVehicle:
        self.stop()
        self.vehicle = SimulatedVehicle(port or self.port, home=self.home, speed_m_s=10.0,
                                        speedup=speedup, other_ports=other_ports)
        self.vehicle.start()
        return self.vehicle

    def stop(self) -> None:
        if self.vehicle is not None:
            self.vehicle.stop()
            self.vehicle = None


@pytest.fixture(scope="module")
def graph(ros_context, tmp_path_factory):
    """The launcher's graph from a copy of config/graph.yaml, sized for a 2-core machine."""
    import rclpy
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.action import ActionClient

    from recon_interfaces.action import ExecuteMission, PlanAcquisition

    out = tmp_path_factory.mktemp("graph")
    scene = load_scene(DEN_HAAG, crop_size=CROP_SIZE)
    # The map origin lies inside a building here: take off from the nearest open ground.
    home = safe_takeoff_point(SafetyChecker(scene.mesh), 8.0, ALTITUDE)
    port = free_udp_port()
    params = yaml.safe_load((REPO / "config" / "graph.yaml").read_text())
    section = {name.strip("/"): body["ros__parameters"] for name, body in params.items()}
    section["recon_graph"].update(domain_id=int(os.environ["ROS_DOMAIN_ID"]),
                                  log_dir=str(out / "logs"))
    section["proxy_builder"].update(source_path=str(DEN_HAAG), crop_size=CROP_SIZE,
                                    sample_spacing=4.0)
    section["view_planner"].update(flight_altitude=ALTITUDE, front_overlap=0.6, side_overlap=0.5,
                                   tour_time_limit_s=0.3)
    section["mission_bridge"].update(
        mavlink_endpoint=f"udpin://127.0.0.1:{port}", autostart=False,
        connect_timeout_s=CONNECT_TIMEOUT_S, link_retries=1, retry_backoff_s=0.5,
        export_dir=str(out / "mission"), speed=10.0, mission_timeout_s=240.0, home=home.tolist(),
        replan_time_limit_s=3.0,
        # several ~/pose samples on each leg, for the heading check of the flight test
        telemetry_rate_hz=10.0)
    params_file = out / "graph.yaml"
    params_file.write_text(yaml.safe_dump(params, sort_keys=False))

    nodes = NodeGraph(read_graph_config(params_file), echo=False)
    nodes.start()
    node = rclpy.create_node("graph_test_client")
    handles = {
        "node": node, "scene": scene, "out": out, "nodes": nodes,
        "fleet": Fleet(port, tuple(float(v) for v in enu_to_geodetic(home, scene.origin))),
        "port": port, "home": home,
        "plan": ActionClient(node, PlanAcquisition, "/view_planner/plan"),
        "execute": ActionClient(node, ExecuteMission, "/mission_bridge/execute"),
        "change_state": node.create_client(ChangeState, "/mission_bridge/change_state"),
        "get_state": node.create_client(GetState, "/mission_bridge/get_state"),
    }
    try:
        for name in ("plan", "execute"):
            assert handles[name].wait_for_server(timeout_sec=60), _logs(out, f"no {name} server")
        for name in ("change_state", "get_state"):
            assert handles[name].wait_for_service(timeout_sec=30), _logs(out, f"no {name}")
        _wait_for_proxy(node, out)
        yield handles
    finally:
        handles["fleet"].stop()
        node.destroy_node()
        codes = nodes.stop()
        print(f"node exit codes: {codes}")


def _wait_for_proxy(node, out: Path, timeout_s: float = 120.0) -> None:
    """Block until the builder has latched /proxy/mesh: on a loaded machine the servers are up
    long before the proxy is built, and a plan goal sent then is refused."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from recon_interfaces.msg import ProxyMesh

    received = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    subscription = node.create_subscription(ProxyMesh, "/proxy/mesh", received.append, latched)
    deadline = time.monotonic() + timeout_s
    while not received:
        assert time.monotonic() < deadline, _logs(out, f"no /proxy/mesh within {timeout_s} s")
        rclpy.spin_once(node, timeout_sec=0.2)
    node.destroy_subscription(subscription)


def _logs(out: Path, what: str) -> str:
    logs = sorted((out / "logs").glob("*.log"))
    return what + "\n" + "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in logs)


def _spin(node, future, timeout_s: float):
    import rclpy

    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout_s)
    assert future.done(), f"no answer within {timeout_s} s"
    return future.result()


def send_goal(graph, action: str, goal, timeout_s: float = 120.0):
    """(accepted, result, feedback list, status)."""
    feedback = []
    handle = _spin(graph["node"], graph[action].send_goal_async(
        goal, feedback_callback=lambda message: feedback.append(message.feedback)), 30.0)
    if not handle.accepted:
        return False, None, feedback, None
    answer = _spin(graph["node"], handle.get_result_async(), timeout_s)
    _drain(graph["node"], feedback)
    return True, answer.result, feedback, answer.status


def _drain(node, feedback: list, quiet_s: float = 0.3, limit_s: float = 3.0) -> None:
    """Take in the feedback still on its way: it travels on a topic, the result on a service,
    and on a loaded machine the last feedback can arrive after the result."""
    import rclpy

    deadline, quiet_since, count = time.monotonic() + limit_s, time.monotonic(), len(feedback)
    while time.monotonic() < deadline and time.monotonic() - quiet_since < quiet_s:
        rclpy.spin_once(node, timeout_sec=0.05)
        if len(feedback) != count:
            quiet_since, count = time.monotonic(), len(feedback)


def bridge_state(graph) -> str:
    from lifecycle_msgs.srv import GetState

    return _spin(graph["node"], graph["get_state"].call_async(GetState.Request()), 10.0).current_state.label


def transition(graph, transition_id: int) -> bool:
    from lifecycle_msgs.srv import ChangeState

    request = ChangeState.Request()
    request.transition.id = transition_id
    return _spin(graph["node"], graph["change_state"].call_async(request), 60.0).success


def ensure_active(graph) -> None:
    from lifecycle_msgs.msg import Transition

    if graph["fleet"].vehicle is None:
        graph["fleet"].start()
    if bridge_state(graph) == "unconfigured":
        assert transition(graph, Transition.TRANSITION_CONFIGURE), _logs(graph["out"], "configure")
    if bridge_state(graph) == "inactive":
        assert transition(graph, Transition.TRANSITION_ACTIVATE), _logs(graph["out"], "activate")
    assert bridge_state(graph) == "active"


def plan_goal(graph, **fields):
    from recon_interfaces.action import PlanAcquisition

    goal = PlanAcquisition.Goal(planner=fields.pop("planner", "oblique"),
                                predictor=fields.pop("predictor", "smith"), **fields)
    goal.home.x, goal.home.y, goal.home.z = (float(v) for v in graph["home"])
    return goal


def mission_goal(views_msg, start: bool, first_viewpoint: int = 0, geofence=()):
    from recon_interfaces.action import ExecuteMission

    return ExecuteMission.Goal(viewpoints=views_msg, start=start, first_viewpoint=first_viewpoint,
                               geofence=[float(v) for v in geofence])


@pytest.fixture(scope="module")
def planned(graph):
    """One oblique plan from the graph, shared by the mission tests."""
    accepted, result, feedback, _ = send_goal(graph, "plan", plan_goal(graph))
    assert accepted
    assert result.error_code == 0, result.message + _logs(graph["out"], "")
    return result, feedback


def test_bridge_lifecycle_transitions(graph):
    from lifecycle_msgs.msg import Transition

    graph["fleet"].stop()
    assert bridge_state(graph) == "unconfigured"
    empty = ViewSet(np.zeros((1, 3)) + [0, 0, 50], np.eye(3)[None], load_camera())
    views_msg = _views_msg(empty)
    assert not send_goal(graph, "execute", mission_goal(views_msg, False))[0], "unconfigured accepts"

    bridge_log = graph["out"] / "logs" / "mission_bridge.log"
    attempts_before = bridge_log.read_text().count("link attempt")
    started = time.monotonic()
    assert not transition(graph, Transition.TRANSITION_CONFIGURE), "configured without a vehicle"
    assert bridge_state(graph) == "unconfigured"
    # Two attempts of CONNECT_TIMEOUT_S and their backoffs take 5.5 s by design; the slack is for
    # a loaded machine. A default 10 s timeout would take 20 s or more.
    assert time.monotonic() - started < 2 * CONNECT_TIMEOUT_S + 1.5 + 10.0
    # link_retries 1: exactly two attempts, each logged (a third would show here).
    assert bridge_log.read_text().count("link attempt") - attempts_before == 2, bridge_log.read_text()

    graph["fleet"].start()
    assert transition(graph, Transition.TRANSITION_CONFIGURE)
    assert bridge_state(graph) == "inactive"
    assert not send_goal(graph, "execute", mission_goal(views_msg, False))[0], "inactive accepts"
    assert transition(graph, Transition.TRANSITION_ACTIVATE)
    assert bridge_state(graph) == "active"
    assert transition(graph, Transition.TRANSITION_DEACTIVATE)
    assert transition(graph, Transition.TRANSITION_CLEANUP)
    assert bridge_state(graph) == "unconfigured"
    assert transition(graph, Transition.TRANSITION_CONFIGURE)
    assert transition(graph, Transition.TRANSITION_ACTIVATE)
    assert bridge_state(graph) == "active"


def load_camera():
    from recon_core.geometry.camera import CameraModel

    return CameraModel.from_hfov(800, 600, 70.0)


def _views_msg(views: ViewSet):
    from recon_interfaces.msg import ViewpointArray

    msg = ViewpointArray()
    fill_viewpoints(msg, views)
    msg.header.frame_id = "map"
    return msg


def test_plan_predict_and_fly_every_photo_position(graph, planned):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import NavSatFix

    ensure_active(graph)
    plan, plan_feedback = planned
    views = viewpoints_from_msg(plan.viewpoints)
    assert len(views) >= 20
    assert len(plan.path.poses) == len(views) + 4  # home, straight up, views, back above home, home
    assert plan.mean_reconstructability > 0 and plan.planning_time_s > 0
    assert plan_feedback and plan_feedback[-1].num_views == len(views)
    assert plan_feedback[-1].mean_reconstructability == pytest.approx(plan.mean_reconstructability)

    fixes, poses = [], []
    subscription = graph["node"].create_subscription(NavSatFix, "/mission_bridge/navsat",
                                                     fixes.append, 10)
    pose_subscription = graph["node"].create_subscription(PoseStamped, "/mission_bridge/pose",
                                                          poses.append, 10)
    accepted, result, feedback, _ = send_goal(graph, "execute", mission_goal(plan.viewpoints, True),
                                              timeout_s=240.0)
    graph["node"].destroy_subscription(pose_subscription)
    assert accepted
    assert result.error_code == 0, result.message + _logs(graph["out"], "")
    assert result.photos_taken == len(views)
    assert feedback and feedback[-1].current_item == len(views)
    assert [f.current_item for f in feedback] == sorted(f.current_item for f in feedback)
    assert fixes, "no telemetry on /mission_bridge/navsat"
    # On a loaded machine the fixes taken in during the flight can trail the vehicle by seconds
    # (CI once saw one 16 m up the descent), so the landed fix is the first of three in a row,
    # received after the result, that agree.
    after_landing = len(fixes)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not (
            len(fixes) >= after_landing + 3 and np.ptp([f.altitude for f in fixes[-3:]]) < 0.1):
        rclpy.spin_once(graph["node"], timeout_sec=0.2)
    graph["node"].destroy_subscription(subscription)
    landed = [f.altitude for f in fixes[after_landing:]]
    assert len(landed) >= 3 and np.ptp(landed[-3:]) < 0.1, landed
    # NavSatFix altitudes are above the ellipsoid: over Den Haag, EGM96 puts mean sea level about
    # 43 m above it. Landed at home, the fix is that much above the vehicle's own (AMSL) altitude.
    home_amsl = graph["fleet"].vehicle.home[2]
    assert 40.0 < landed[-1] - home_amsl < 47.0, (landed[-1], home_amsl)
    # ~/pose carries the attitude: the simulated point mass flies level, its nose on its heading.
    from recon_core.geometry.frames import quat_xyzw_to_matrix

    assert poses, "no telemetry on /mission_bridge/pose"
    forward = np.array([quat_xyzw_to_matrix([q.x, q.y, q.z, q.w])[:, 0] for q in
                        (m.pose.orientation for m in poses)])
    assert np.abs(forward[:, 2]).max() < 1e-6  # level
    headings = np.degrees(np.arctan2(forward[:, 0], forward[:, 1])) % 360.0
    assert np.ptp(headings) > 45.0  # the vehicle turns to each photo's heading

    photos = graph["fleet"].vehicle.photo_log
    assert len(photos) == len(views)
    origin = graph["scene"].origin
    taken = geodetic_to_enu(np.array([[p["latitude_deg"], p["longitude_deg"], p["absolute_altitude_m"]]
                                      for p in photos]), origin)
    errors = np.linalg.norm(taken - views.positions, axis=1)
    assert errors.max() < PHOTO_TOLERANCE_M, f"photo {errors.argmax()} is {errors.max():.2f} m off"
    heading, pitch = optical_to_gimbal(views.rotations)
    # The nose points along the heading of the viewpoint it flies to (the waypoint's yaw, set
    # as the leg starts). Each pose message is matched to a leg by where the vehicle was, not by
    # when it arrived (on a loaded machine telemetry trails by seconds): on a leg's inside, more
    # than 1 m from either end, its heading is the leg's end's. The bridge composes a pose from
    # the latest POSITION and the latest ATTITUDE, two MAVLink streams that a loaded machine can
    # put out of step, so a sample may still carry a heading of the station the leg leaves; most
    # must carry the new one. That catches an offset yaw; not a mirrored one (ENU/NED), as the
    # legs between this grid's stations all head North (its views at one station, heading 0,
    # 90, 180 and 270, are too short-lived for the 10 Hz telemetry to order them): a mirror is
    # test_frames.py's to catch (MAVLink yaw 90 is a nose pointing East).
    def heading_error(measured, wanted):
        return np.abs((measured - wanted + 180.0) % 360.0 - 180.0)

    where = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in poses])
    checked = fresh = 0
    for leg, (start, end) in enumerate(zip(views.positions[:-1], views.positions[1:])):
        length = np.linalg.norm(end - start)
        along = (where - start) @ (end - start) / max(length, 1e-9)
        across = np.linalg.norm(where - start - along[:, None] * (end - start) / max(length, 1e-9), axis=1)
        inside = (across < 0.5) & (along > 1.0) & (along < length - 1.0)
        on_leg = heading_error(headings[inside], heading[leg + 1]) < 0.5
        left_station = heading[: leg + 1][np.linalg.norm(views.positions[: leg + 1] - start, axis=1) < 0.5]
        stale = (heading_error(headings[inside, None], left_station[None, :]) < 0.5).any(axis=1)
        assert np.all(on_leg | stale), (
            f"leg to viewpoint {leg + 1}: ~/pose headings {np.unique(headings[inside][~(on_leg | stale)])}"
            f" are neither its {heading[leg + 1]:.1f} nor one of the station it leaves")
        checked += int(inside.sum())
        fresh += int(on_leg.sum())
    assert checked >= 5, f"only {checked} ~/pose messages on the legs between viewpoints"
    assert fresh >= 0.8 * checked, f"only {fresh} of {checked} ~/pose messages carry their leg's heading"
    for photo, want_heading, want_pitch in zip(photos, heading, pitch, strict=True):
        assert photo["gimbal_pitch_deg"] == pytest.approx(want_pitch, abs=0.01)
        assert heading_error(photo["gimbal_yaw_deg"], want_heading) < 0.01


def test_a_resumed_sortie_flies_only_the_photos_not_taken(graph, planned):
    """After a battery swap: resume at viewpoint k, and only viewpoints k.. are flown, each
    photographed once, with feedback counted in the whole list."""
    ensure_active(graph)
    plan, _ = planned
    views = viewpoints_from_msg(plan.viewpoints)
    first = len(views) - 4
    before = len(graph["fleet"].vehicle.photo_log)
    accepted, result, feedback, _ = send_goal(graph, "execute", mission_goal(plan.viewpoints, True, first),
                                              timeout_s=240.0)
    assert accepted and result.error_code == 0, result.message + _logs(graph["out"], "")
    assert result.photos_taken == 4
    assert feedback[0].current_item >= first and feedback[-1].current_item == len(views)
    assert all(f.total_items == len(views) for f in feedback)
    photos = graph["fleet"].vehicle.photo_log[before:]
    taken = geodetic_to_enu(np.array([[p["latitude_deg"], p["longitude_deg"], p["absolute_altitude_m"]]
                                      for p in photos]), graph["scene"].origin)
    assert len(taken) == 4
    assert np.linalg.norm(taken - views.positions[first:], axis=1).max() < PHOTO_TOLERANCE_M
    past_the_end = send_goal(graph, "execute", mission_goal(plan.viewpoints, False, len(views)))
    assert past_the_end[0] and past_the_end[1].error_code == 1  # INVALID_REQUEST
    assert "past the last" in past_the_end[1].message


def test_exported_plan_reads_back_as_the_uploaded_mission(graph, planned):
    ensure_active(graph)
    plan, _ = planned
    accepted, result, _, _ = send_goal(graph, "execute", mission_goal(plan.viewpoints, False))
    assert accepted and result.error_code == 0, result.message
    assert "not started" in result.message
    exported = graph["out"] / "mission" / "mission.plan"
    imported = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(exported)  # MAVSDK's importer
    # The simulated vehicle takes its copy in MAVSDK's incoming-mission callback, which a
    # loaded machine can run after the upload's acknowledgement reached the bridge.
    def on_vehicle():
        return [from_mavsdk_item(item) for item in graph["fleet"].vehicle.mission_items]

    wait_for(lambda: mission_differences(on_vehicle(), imported) == [], 5.0,
             lambda: f"the vehicle's mission: {mission_differences(on_vehicle(), imported)[:3]}")
    assert len(on_vehicle()) > 3 * len(viewpoints_from_msg(plan.viewpoints))

    # The vehicle also holds the configured fence, the same polygon as the plan's geoFence,
    # and the altitude band's top above home as its ceiling.
    fence_on_vehicle = [(i.x / 1e7, i.y / 1e7) for i in graph["fleet"].vehicle.fence_items]
    polygons = json.loads(exported.read_text())["geoFence"]["polygons"]
    assert len(polygons) == 1 and polygons[0]["inclusion"]
    assert np.array(polygons[0]["polygon"]) == pytest.approx(np.array(fence_on_vehicle), abs=1e-7)
    params = yaml.safe_load((REPO / "config" / "graph.yaml").read_text())["/mission_bridge"]
    fence = np.reshape(params["ros__parameters"]["geofence"], (-1, 2))
    corners = geodetic_to_enu(np.column_stack([np.array(fence_on_vehicle),
                                               np.full(len(fence), graph["scene"].origin[2])]),
                              graph["scene"].origin)[:, :2]
    assert corners == pytest.approx(fence, abs=0.02)
    ceiling = params["ros__parameters"]["max_altitude"] - graph["home"][2]
    assert graph["fleet"].vehicle.fence_ceiling_m == pytest.approx(ceiling, abs=0.01)


def _unsafe(kind: str, views: ViewSet, scene) -> tuple[ViewSet, str]:
    positions = views.positions.copy()
    if kind == "inside a building":
        mesh = scene.mesh
        roofs = np.nonzero((mesh.face_normals[:, 2] > 0.9) & (mesh.triangles_center[:, 2] > 8.0))[0]
        roof = mesh.triangles_center[roofs[np.argmax(mesh.area_faces[roofs])]]
        positions[len(positions) // 2] = roof - [0.0, 0.0, 3.0]
        return ViewSet(positions, views.rotations, views.camera), "inside the proxy"
    if kind == "below the floor":
        positions[1, 2] = 5.0
        return ViewSet(positions, views.rotations, views.camera), "outside the altitude band"
    positions[-1, :2] = [600.0, 0.0]  # the fence is a 400 m square around the origin
    return ViewSet(positions, views.rotations, views.camera), "outside the geofence"


@pytest.mark.parametrize("kind", ["inside a building", "below the floor", "outside the fence"])
def test_unsafe_mission_is_rejected_before_upload(graph, planned, kind):
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    views = viewpoints_from_msg(planned[0].viewpoints)
    unsafe, reason = _unsafe(kind, views, graph["scene"])
    before = graph["fleet"].vehicle.mission_items
    photos_before = len(graph["fleet"].vehicle.photo_log)
    accepted, result, _, _ = send_goal(graph, "execute", mission_goal(_views_msg(unsafe), True))
    assert accepted
    assert result.error_code == ExecuteMission.Result.VALIDATION_FAILED, result.message
    assert reason in result.message and "before upload" in result.message
    time.sleep(0.3)
    after = graph["fleet"].vehicle.mission_items
    assert mission_differences([from_mavsdk_item(i) for i in before],
                               [from_mavsdk_item(i) for i in after]) == []
    assert len(graph["fleet"].vehicle.photo_log) == photos_before


def test_a_goal_narrows_the_bridge_fence_but_cannot_widen_it(graph, planned):
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    views = viewpoints_from_msg(planned[0].viewpoints)
    low, high = views.positions[:, :2].min(axis=0) - 20.0, views.positions[:, :2].max(axis=0) + 20.0
    low, high = np.minimum(low, graph["home"][:2] - 20.0), np.maximum(high, graph["home"][:2] + 20.0)

    def square(lo, hi):
        return [lo[0], lo[1], hi[0], lo[1], hi[0], hi[1], lo[0], hi[1]]

    wide = square([-500.0, -500.0], [500.0, 500.0])  # the bridge's fence is +-400 m
    _, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False, geofence=wide))
    assert result.error_code == ExecuteMission.Result.INVALID_REQUEST
    assert "leaves the bridge's geofence" in result.message
    cut = square(low, [0.5 * (low[0] + high[0]), high[1]])  # the west half of the views
    _, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False, geofence=cut))
    assert result.error_code == ExecuteMission.Result.VALIDATION_FAILED
    assert "outside the geofence" in result.message
    _, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False,
                                                               geofence=square(low, high)))
    assert result.error_code == ExecuteMission.Result.OK, result.message
    # The goal's fence, not the bridge's, went up to the vehicle.
    fence_on_vehicle = np.array([(i.x / 1e7, i.y / 1e7) for i in graph["fleet"].vehicle.fence_items])
    corners = geodetic_to_enu(np.column_stack([fence_on_vehicle, np.full(len(fence_on_vehicle),
                                                                        graph["scene"].origin[2])]),
                              graph["scene"].origin)[:, :2]
    assert corners == pytest.approx(np.reshape(square(low, high), (-1, 2)), abs=0.02)


def test_vehicle_killed_during_upload_gives_clear_error_then_bridge_recovers(graph, planned):
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    fleet = graph["fleet"]
    fleet.stop()
    # The vehicle flies behind a relay (the radio) that kills it after 20 uploaded items.
    with MavlinkRelay(graph["port"], cut_after_items=20, on_cut=fleet.stop) as relay:
        fleet.start(port=relay.listen_port)
        started = time.monotonic()
        accepted, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False))
        elapsed = time.monotonic() - started
    assert accepted and relay.cut.is_set(), "the link was never cut"
    assert result.error_code == ExecuteMission.Result.UPLOAD_FAILED
    assert "upload failed" in result.message, result.message
    assert elapsed < 30.0

    returned = fleet.start()  # the vehicle comes back on its usual port
    accepted, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False))
    assert accepted and result.error_code == 0, result.message + _logs(graph["out"], "")
    exported = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(graph["out"] / "mission" / "mission.plan")
    assert mission_differences(exported, [from_mavsdk_item(i) for i in returned.mission_items]) == []


def test_bridge_limits_change_between_missions_or_are_refused_with_a_reason(graph, planned):
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.parameter import Parameter

    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    client = graph["node"].create_client(SetParametersAtomically,
                                         "/mission_bridge/set_parameters_atomically")
    assert client.wait_for_service(timeout_sec=10.0)

    def set_parameters(**values):
        """One change of all ``values`` together (the set_parameters service sets them one
        by one, each checked against the others' old values)."""
        request = SetParametersAtomically.Request(parameters=[
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
        return _spin(graph["node"], client.call_async(request), 10.0).result

    try:
        # The band's top below the plan's 45 m: the next mission is refused before upload.
        assert set_parameters(max_altitude=30.0).successful
        _, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False))
        assert result.error_code == ExecuteMission.Result.VALIDATION_FAILED, result.message
        assert "outside the altitude band [20.0, 30.0]" in result.message
        empty = set_parameters(min_altitude=50.0)  # [50, 30]: refused whole, with the reason
        assert not empty.successful and "is empty" in empty.reason
        misspelt = set_parameters(firmware="px5")  # needs a restart: read-only
        assert not misspelt.successful and "read-only" in misspelt.reason
        # Both at once, as one change: a band that is not empty but tops out under home.
        ceiling = set_parameters(min_altitude=-10.0, max_altitude=float(graph["home"][2]) - 1.0)
        assert not ceiling.successful and "take-off point" in ceiling.reason
    finally:
        assert set_parameters(min_altitude=20.0, max_altitude=120.0).successful
    _, result, _, _ = send_goal(graph, "execute", mission_goal(planned[0].viewpoints, False))
    assert result.error_code == 0, result.message
    graph["node"].destroy_client(client)


@pytest.mark.parametrize("node, name, value", [("view_planner", "max_altitude", 300.0),
                                               ("recon_predictor", "max_points", 10),
                                               ("proxy_builder", "crop_size", 10.0)])
def test_parameters_read_at_start_refuse_a_change_with_a_reason(graph, node, name, value):
    from rcl_interfaces.srv import DescribeParameters, SetParameters
    from rclpy.parameter import Parameter

    setter = graph["node"].create_client(SetParameters, f"/{node}/set_parameters")
    describer = graph["node"].create_client(DescribeParameters, f"/{node}/describe_parameters")
    assert setter.wait_for_service(timeout_sec=10.0) and describer.wait_for_service(timeout_sec=10.0)
    result = _spin(graph["node"], setter.call_async(SetParameters.Request(
        parameters=[Parameter(name, value=value).to_parameter_msg()])), 10.0).results[0]
    assert not result.successful and "read-only" in result.reason
    described = _spin(graph["node"], describer.call_async(DescribeParameters.Request(names=[name])),
                      10.0).descriptors[0]
    assert described.read_only and described.description
    graph["node"].destroy_client(setter)
    graph["node"].destroy_client(describer)


IN_FLIGHT_SPEEDUP = 12.0
"""Slow enough that a mission of 20+ photos lasts longer than the faults the tests inject."""


def _when_photos(vehicle: SimulatedVehicle, count: int, action) -> threading.Thread:
    """Run ``action`` (in a thread) once the vehicle has taken ``count`` photos."""
    def watch():
        deadline = time.monotonic() + 60.0
        while len(vehicle.photo_log) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        action()
    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def test_link_lost_in_flight_is_waited_for_and_no_photo_is_lost_or_counted_twice(graph, planned):
    """The radio drops for 6 s (72 simulated s) after the 2nd photo: the vehicle flies on, the
    bridge reports the loss (MAVSDK declares it after ~3 s without heartbeats), takes the link
    back and finishes with every photo counted once."""
    ensure_active(graph)
    fleet = graph["fleet"]
    views = viewpoints_from_msg(planned[0].viewpoints)
    seen_in_the_dark = {}
    with MavlinkRelay(graph["port"]) as relay:
        vehicle = fleet.start(port=relay.listen_port, speedup=IN_FLIGHT_SPEEDUP)

        def blackout():
            seen_in_the_dark["before"] = len(vehicle.photo_log)
            relay.blackout(6.0)
            time.sleep(6.0)
            seen_in_the_dark["after"] = len(vehicle.photo_log)

        watcher = _when_photos(vehicle, 2, blackout)
        accepted, result, feedback, _ = send_goal(graph, "execute",
                                                  mission_goal(planned[0].viewpoints, True), 240.0)
        watcher.join(timeout=30)
        photos = vehicle.photo_log
    fleet.start()
    assert accepted and result.error_code == 0, result.message + _logs(graph["out"], "")
    assert relay.dropped > 0 and seen_in_the_dark["after"] > seen_in_the_dark["before"]
    assert result.photos_taken == len(views) == len(photos)  # none retaken, none missing
    taken = geodetic_to_enu(np.array([[p["latitude_deg"], p["longitude_deg"], p["absolute_altitude_m"]]
                                      for p in photos]), graph["scene"].origin)
    assert np.linalg.norm(taken - views.positions, axis=1).max() < PHOTO_TOLERANCE_M
    lost = [f.link_lost_s for f in feedback]
    assert max(lost) > 1.0 and lost[-1] == 0.0  # reported while lost, cleared when back
    items = [f.current_item for f in feedback]
    assert items == sorted(items) and items[-1] == len(views)


def test_a_mission_replaced_by_another_ground_station_aborts_the_goal(graph, planned):
    """A second ground station uploads a two-photo mission after the 2nd photo. The vehicle
    may fly it between two polls of the bridge (its progress never seen going back), so the
    bridge also reads the mission back once the vehicle reports it finished."""
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    fleet = graph["fleet"]
    other_port = free_udp_port()
    vehicle = fleet.start(speedup=IN_FLIGHT_SPEEDUP, other_ports=(other_port,))
    views = viewpoints_from_msg(planned[0].viewpoints)
    replacement = waypoints_to_raw_items(viewpoints_to_waypoints(
        views.subset(np.arange(2)), graph["scene"].origin, home_altitude=float(graph["home"][2])))
    try:
        with MissionClient(f"udpin://127.0.0.1:{other_port}") as other_station:
            other_station.connect()
            watcher = _when_photos(vehicle, 2, lambda: other_station.upload(replacement))
            accepted, result, _, _ = send_goal(graph, "execute",
                                               mission_goal(planned[0].viewpoints, True), 180.0)
            watcher.join(timeout=30)
    finally:
        fleet.start()
    assert accepted
    assert result.error_code == ExecuteMission.Result.MISSION_REPLACED, result.message
    assert "replaced" in result.message and f"of {len(views)} photos" in result.message


def test_a_vehicle_brought_down_by_a_failsafe_ends_the_goal_as_landed_early(graph, planned):
    """A second ground station lowers the fence ceiling under the flight after the 2nd photo:
    the vehicle breaches it, returns and lands still holding our mission, which it never
    finishes; the goal ends with LANDED_EARLY instead of waiting for the mission timeout."""
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    fleet = graph["fleet"]
    other_port = free_udp_port()
    vehicle = fleet.start(speedup=IN_FLIGHT_SPEEDUP, other_ports=(other_port,))
    views = viewpoints_from_msg(planned[0].viewpoints)
    try:
        with MissionClient(f"udpin://127.0.0.1:{other_port}") as other_station:
            other_station.connect()
            watcher = _when_photos(vehicle, 2, lambda: other_station.set_param_float(
                FENCE_CEILING_PARAMS[vehicle.firmware], 2.0))
            accepted, result, _, _ = send_goal(graph, "execute",
                                               mission_goal(planned[0].viewpoints, True), 180.0)
            watcher.join(timeout=30)
            breaches = vehicle.fence_breaches
    finally:
        fleet.start()
    assert accepted and breaches, "the lowered ceiling did not bring the vehicle down"
    assert result.error_code == ExecuteMission.Result.LANDED_EARLY, result.message
    assert 2 <= result.photos_taken < len(views)
    assert f"of {len(views)} photos" in result.message


def test_planning_cancel_takes_effect_within_one_second(graph):
    import rclpy
    from action_msgs.msg import GoalStatus

    from recon_interfaces.action import PlanAcquisition

    node = graph["node"]
    # A search that would run for minutes; the cancel is sent once its first feedback shows it
    # under way, whatever the machine's speed.
    goal = plan_goal(graph, planner="smith2018", max_images=40,
                     parameters_yaml="{evaluations_per_view: 100000, max_sweeps: 1000}")
    feedback = []
    handle = _spin(node, graph["plan"].send_goal_async(
        goal, feedback_callback=lambda message: feedback.append(message.feedback)), 30.0)
    assert handle.accepted
    result_future = handle.get_result_async()
    deadline = time.monotonic() + 120.0
    while not feedback and not result_future.done() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    assert feedback and not result_future.done(), "planning never reported, or finished at once"
    canceled_at = time.monotonic()
    _spin(node, handle.cancel_goal_async(), 5.0)
    answer = _spin(node, result_future, 10.0)
    latency = time.monotonic() - canceled_at
    assert answer.status == GoalStatus.STATUS_CANCELED
    assert answer.result.error_code == PlanAcquisition.Result.CANCELED
    # Across four processes on a loaded machine: the 1 s of the requirement is held in-process
    # (src/view_planner_node/test); ignoring the cancel would take minutes here.
    assert latency < 3.0, f"cancel took {latency:.2f} s"
    assert math.isfinite(answer.result.planning_time_s)


# --- in-flight re-planning ------------------------------------------------------------------

REPLAN_PARAMETERS = "{max_iterations: 2, points_per_iteration: 20, adjust_evaluations: 4, time_limit_s: 10}"


def _photo_positions(photos, origin) -> np.ndarray:
    return geodetic_to_enu(np.array([[p["latitude_deg"], p["longitude_deg"], p["absolute_altitude_m"]]
                                     for p in photos]), origin).reshape(-1, 3)


def _iterative_plan(graph, max_images: int):
    """An iterative plan on the graph: the mission view_planner re-plans from then on."""
    accepted, plan, _, _ = send_goal(graph, "plan", plan_goal(
        graph, planner="iterative", max_images=max_images, parameters_yaml=REPLAN_PARAMETERS))
    assert accepted and plan.error_code == 0, plan.message + _logs(graph["out"], "")
    return viewpoints_from_msg(plan.viewpoints)


def test_replanning_in_flight_replaces_the_rest_and_the_vehicle_flies_it(graph):
    """Every 4 photos the vehicle holds, view_planner re-plans the rest and the bridge uploads
    it. The mission flown is the plan's first 4 views and then a poor rest (the same
    positions, each camera turned to look level away from the block): the re-plan must replace
    it, and the vehicle must photograph the new rest, not the old."""
    from recon_core.geometry.frames import gimbal_to_optical

    ensure_active(graph)
    vehicle = graph["fleet"].start(speedup=IN_FLIGHT_SPEEDUP)
    views = _iterative_plan(graph, max_images=14)
    assert len(views) >= 10
    centre = graph["scene"].mesh.bounds.mean(axis=0)
    away = np.degrees(np.arctan2(*(views.positions[4:, :2] - centre[:2]).T))  # heading from North
    poor = ViewSet(views.positions, np.concatenate([views.rotations[:4],
                                                    gimbal_to_optical(away, np.zeros(len(away)))]),
                   views.camera)
    from recon_interfaces.action import ExecuteMission

    goal = ExecuteMission.Goal(viewpoints=_views_msg(poor), start=True, replan_every=4)
    accepted, result, feedback, _ = send_goal(graph, "execute", goal, timeout_s=240.0)
    assert accepted and result.error_code == 0, result.message + _logs(graph["out"], "")
    assert result.replans >= 1, str([f.last_replan for f in feedback]) + _logs(graph["out"], "")
    assert any("re-planned" in f.last_replan for f in feedback)
    assert result.replan_hold_s > 0
    flown = viewpoints_from_msg(result.flown_viewpoints)
    photos = vehicle.photo_log
    assert result.photos_taken == len(flown) == len(photos) <= 14
    taken = _photo_positions(photos, graph["scene"].origin)
    # Every photo where the flown list says, the first four where the plan put them ...
    assert np.linalg.norm(taken - flown.positions, axis=1).max() < PHOTO_TOLERANCE_M
    np.testing.assert_allclose(flown.positions[:4], views.positions[:4], atol=1e-3)
    # ... and, from the re-plan on, the rest no longer the poor one: other poses, facing the
    # block. The vehicle holds a photo or two after the 4th on a loaded machine, so the re-plan
    # point is where the flown list first leaves the poor one.
    common = min(len(flown), len(poor))
    same = np.all(np.isclose(flown.rotations[:common], poor.rotations[:common], atol=1e-4),
                  axis=(1, 2)) & np.all(np.isclose(flown.positions[:common], poor.positions[:common],
                                                   atol=1e-3), axis=1)
    replanned_from = next((k for k in range(4, common) if not same[k]), common)
    assert replanned_from <= len(flown) - 2, (replanned_from, len(flown))
    heading, pitch = optical_to_gimbal(flown.rotations[replanned_from:])
    assert np.mean(np.atleast_1d(pitch) < -10.0) > 0.5, pitch
    for photo, want in zip(photos, np.atleast_1d(optical_to_gimbal(flown.rotations)[1])):
        assert photo["gimbal_pitch_deg"] == pytest.approx(want, abs=0.01)


def test_a_failed_replan_leaves_the_old_mission_running(graph, planned):
    """A mission view_planner did not plan (stations of the oblique plan): at each re-plan it
    answers NO_PLAN, and the vehicle flies the old mission on, every photo where it was
    planned. Fifteen stations give two chances to re-plan: on a loaded machine the bridge may
    see a photo count late and let one pass."""
    from recon_interfaces.action import ExecuteMission

    ensure_active(graph)
    vehicle = graph["fleet"].start(speedup=IN_FLIGHT_SPEEDUP)
    views = viewpoints_from_msg(planned[0].viewpoints).subset(np.arange(0, 75, 5))  # 15 stations
    goal = ExecuteMission.Goal(viewpoints=_views_msg(views), start=True, replan_every=5)
    accepted, result, feedback, _ = send_goal(graph, "execute", goal, timeout_s=240.0)
    assert accepted and result.error_code == 0, result.message + _logs(graph["out"], "")
    assert result.replans == 0 and result.replans_kept_old >= 1, result
    notes = [f.last_replan for f in feedback if f.last_replan]
    assert notes and all("not planned on this view_planner" in note and "old mission goes on" in note
                         for note in notes), notes
    taken = _photo_positions(vehicle.photo_log, graph["scene"].origin)
    assert len(taken) == result.photos_taken == 15
    assert np.linalg.norm(taken - views.positions, axis=1).max() < PHOTO_TOLERANCE_M
