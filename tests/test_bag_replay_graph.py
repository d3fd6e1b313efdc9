"""A recorded pre-flight replayed through the graph, every part in its own process: `recon sim
preflight-bag` writes the bag, `recon bag play` publishes it, proxy_builder (source: stream)
makes the proxy, and view_planner plans on it."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from ros_helpers import NodeProcess, wait_for

from recon_core.msgconv import mesh_from_msg, viewpoints_from_msg
from recon_core.planning.constraints import FlightConstraints, SafetyChecker, safe_takeoff_point
from recon_core.sim.dataset import load_sim_scene
from recon_core.sim.planner_eval import scene_spec

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


def test_a_preflight_bag_replayed_through_the_graph_yields_a_proxy_and_a_safe_plan(ros_context,
                                                                                     tmp_path):
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from recon_interfaces.action import PlanAcquisition
    from recon_interfaces.msg import ProxyMesh

    bag = tmp_path / "preflight"
    made = subprocess.run([sys.executable, "-m", "recon_core.cli", "sim", "preflight-bag",
                           "--scene", "residential_0", "--out", str(bag)],
                          capture_output=True, text=True, timeout=180)
    assert made.returncode == 0, made.stderr
    true_scene = load_sim_scene(scene_spec("residential_0", size_m=60.0))
    origin = true_scene.origin
    builder = NodeProcess("proxy_builder_node.node", tmp_path / "proxy_builder.log", {
        "source": "stream", "stream_reliability": "reliable", "work_dir": str(tmp_path / "stream"),
        "ground_z": true_scene.ground_z,
        "sample_spacing": 3.0, "origin_latitude": origin[0], "origin_longitude": origin[1],
        "origin_altitude": origin[2]})
    # No mission ceiling: this 40 m grid has 675 views, 10 more than one mission of the
    # bridge's default 2,000 items holds (a flight would split it into sorties).
    planner = NodeProcess("view_planner_node.node", tmp_path / "view_planner.log", {
        "flight_altitude": 40.0, "front_overlap": 0.6, "side_overlap": 0.5,
        "tour_time_limit_s": 0.3, "max_mission_items": 0})
    node = rclpy.create_node("bag_replay_test")
    # Its own executor: the global one may still hold nodes of earlier test modules, whose
    # callbacks a global spin_once would serve instead of this node's.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        build = node.create_client(Trigger, "/proxy_builder/build")
        plan = ActionClient(node, PlanAcquisition, "/view_planner/plan")
        wait_for(lambda: build.wait_for_service(timeout_sec=0.2), 60.0, "~/build", builder)
        wait_for(lambda: plan.wait_for_server(timeout_sec=0.2), 60.0, "~/plan", planner)
        progress = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, "/proxy_builder/progress",
                                 lambda m: progress.append(json.loads(m.data)), latched)
        played = subprocess.run([sys.executable, "-m", "recon_core.cli", "bag", "play", str(bag),
                                 "--rate", "4", "--wait-for-subscribers", "20"],
                                capture_output=True, text=True, timeout=120)
        assert played.returncode == 0, played.stderr
        # The builder works through its queue after the player is done: build once it has all.
        wait_for(lambda: (executor.spin_once(timeout_sec=0.1),
                          bool(progress) and progress[-1]["received"] >= 60)[1], 60.0,
                 "the builder to receive the 60 images", builder)

        future = build.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=240.0)
        assert future.done() and future.result().success, (
            (future.result().message if future.done() else "no answer") + builder.output())
        meshes = []
        node.create_subscription(ProxyMesh, "/proxy/mesh", meshes.append, latched)
        wait_for(lambda: (executor.spin_once(timeout_sec=0.1), bool(meshes))[1], 20.0,
                 "/proxy/mesh", builder)

        goal = PlanAcquisition.Goal(planner="oblique", predictor="smith")
        # The origin is among the houses: take off from the open ground the proxy shows.
        home = safe_takeoff_point(SafetyChecker(mesh_from_msg(meshes[-1])), 8.0, 120.0)
        assert home is not None
        goal.home.x, goal.home.y, goal.home.z = (float(v) for v in home)
        sent = plan.send_goal_async(goal)
        executor.spin_until_future_complete(sent, timeout_sec=30.0)
        assert sent.done() and sent.result().accepted
        answer = sent.result().get_result_async()
        executor.spin_until_future_complete(answer, timeout_sec=120.0)
        assert answer.done(), planner.output()
        result = answer.result().result
    finally:
        executor.shutdown()
        node.destroy_node()
        codes = {"proxy_builder": builder.stop(20.0, signal.SIGINT),
                 "view_planner": planner.stop(20.0, signal.SIGINT)}
        assert set(codes.values()) <= {0, -15}, (codes, builder.output(), planner.output())

    used = re.search(r"from (\d+) images", future.result().message)
    assert used and int(used.group(1)) >= 59, future.result().message  # the last pose may trail
    proxy = mesh_from_msg(meshes[-1])
    assert (meshes[-1].origin_latitude, meshes[-1].origin_longitude) == pytest.approx(origin[:2])
    # The streamed proxy stands where the true houses do (the same check as the core's test).
    roofs = (true_scene.mesh.face_normals[:, 2] > 0.5) & (true_scene.mesh.triangles_center[:, 2] > 3.0)
    true_roofs = true_scene.mesh.triangles_center[roofs]
    _, distance, _ = trimesh.proximity.closest_point(proxy, true_roofs)
    assert np.median(distance) < 1.5, np.median(distance)
    # The plan on it is a real one, and safe against the *true* scene (not only the proxy).
    assert result.error_code == 0, result.message + planner.output()
    views = viewpoints_from_msg(result.viewpoints)
    assert len(views) > 10
    constraints = FlightConstraints(min_distance_to_proxy=5.0)
    assert SafetyChecker(true_scene.mesh).check(views.positions, constraints).ok.all()
