"""view_planner in-process: every optimising planner through ~/plan, with feedback per
iteration, planner parameters from the goal, clear error codes and a prompt cancel."""

import contextlib
import random
import threading
import time

import numpy as np
import pytest
import rclpy
import trimesh
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from view_planner_node.node import ViewPlannerNode, fill_stage_times

from recon_core.msgconv import fill_mesh
from recon_interfaces.action import PlanAcquisition, ReplanMission
from recon_interfaces.msg import ProxyMesh, ViewpointArray

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


DOMAINS = random.sample(range(100, 200), 8)
"""Distinct DDS domains for the planners this module runs (the module's one lives on while a
test starts another)."""


@contextlib.contextmanager
def running_planner(*parameters: str):
    """view_planner and a client node spinning in this process, with ``name:=value``
    parameters, on a DDS domain of their own on this machine only (restored afterwards, so
    the node processes of later tests do not inherit it) and their own rclpy context (so
    that a context other tests hold does not clash with it). Yields (planner, client, action
    client of ~/plan)."""
    with pytest.MonkeyPatch.context() as environment:
        environment.setenv("ROS_DOMAIN_ID", str(DOMAINS.pop()))
        environment.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        context = rclpy.Context()
        rclpy.init(args=["--ros-args", "-p", "tour_time_limit_s:=0.2",
                         *[a for name in parameters for a in ("-p", name)]], context=context)
        planner = ViewPlannerNode(context=context)
        client = rclpy.create_node("view_planner_test_client", context=context)
        executor = MultiThreadedExecutor(num_threads=4, context=context)
        executor.add_node(planner)
        executor.add_node(client)
        threading.Thread(target=executor.spin, daemon=True).start()
        try:
            action = ActionClient(client, PlanAcquisition, "/view_planner/plan")
            assert action.wait_for_server(timeout_sec=10.0)
            yield planner, client, action
        finally:
            executor.shutdown()
            planner.destroy_node()
            client.destroy_node()
            rclpy.shutdown(context=context)


def wait_until(held, timeout_s: float = 20.0):
    deadline = time.monotonic() + timeout_s
    while not held() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert held()


@pytest.fixture(scope="module")
def planner_graph():
    """The module's view_planner with a proxy: (its client node, action client of ~/plan)."""
    with running_planner("sample_spacing:=5.0") as (planner, client, action):
        mesh = trimesh.util.concatenate([
            trimesh.creation.box((80, 80, 1)).apply_translation([0, 0, 0.5]),
            trimesh.creation.box((14, 14, 24)).apply_translation([-12, 0, 13])])
        publisher = client.create_publisher(ProxyMesh, "/proxy/mesh", LATCHED)
        publisher.publish(fill_mesh(ProxyMesh(), mesh))
        wait_until(lambda: planner.planning_context is not None)  # the proxy reached the planner
        yield client, action


@pytest.fixture(scope="module")
def graph(planner_graph):
    return planner_graph[1]


def send(action, goal, cancel_after_s=None, timeout_s=120.0):
    feedback = []
    handle_future = action.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback))
    deadline = time.monotonic() + 10.0
    while not handle_future.done():
        assert time.monotonic() < deadline
        time.sleep(0.01)
    handle = handle_future.result()
    result_future = handle.get_result_async()
    if cancel_after_s is not None:
        time.sleep(cancel_after_s)
        handle.cancel_goal_async()
    canceled_at = time.monotonic()
    deadline = canceled_at + timeout_s
    while not result_future.done():
        assert time.monotonic() < deadline
        time.sleep(0.01)
    waited = time.monotonic() - canceled_at
    # The last feedback travels on a topic, the result on a service: on a loaded machine it can
    # arrive after the result, so wait until no more arrives.
    count, quiet_since = len(feedback), time.monotonic()
    while time.monotonic() - quiet_since < 0.3 and time.monotonic() < canceled_at + timeout_s + 3.0:
        time.sleep(0.02)
        if len(feedback) != count:
            count, quiet_since = len(feedback), time.monotonic()
    return result_future.result().result, feedback, waited


def goal(planner, **fields):
    sent = PlanAcquisition.Goal(planner=planner, predictor="smith", min_altitude=5.0,
                                max_altitude=80.0, **fields)
    sent.home.x, sent.home.y, sent.home.z = 25.0, 25.0, 1.0  # open ground: the origin is by a wall
    return sent


@pytest.mark.parametrize("planner, parameters", [
    ("smith2018", "{evaluations_per_view: 10, max_sweeps: 1}"),
    ("zhou2020", "init_spacing: 12.0"),
    ("iterative", "{max_iterations: 3, points_per_iteration: 10, adjust_evaluations: 4}"),
])
def test_every_planner_runs_through_the_action(graph, planner, parameters):
    result, feedback, _ = send(graph, goal(planner, max_images=20, parameters_yaml=parameters))
    assert result.error_code == 0, result.message
    assert 0 < len(result.path.poses) - 4 <= 20  # home, straight up, the views, above home, home
    assert len(feedback) >= 2
    iterations = [f.iteration for f in feedback]
    assert iterations == sorted(iterations)
    assert feedback[-1].mean_reconstructability == pytest.approx(result.mean_reconstructability)
    assert feedback[-1].p10_reconstructability == pytest.approx(result.p10_reconstructability)
    assert feedback[-1].num_views == len(result.path.poses) - 4
    assert result.mean_reconstructability > 0 and result.flight_time_s > 0
    stages = (result.search_time_s, result.tour_time_s, result.trim_time_s, result.scoring_time_s)
    assert result.tour_time_s > 0 and result.scoring_time_s > 0 and min(stages) >= 0
    assert sum(stages) <= result.planning_time_s + 1e-3  # each stage's seconds, inside the total
    # The views' poses on the path are the viewpoints, with their camera orientation.
    on_path = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z, q.pose.orientation.x,
                         q.pose.orientation.y, q.pose.orientation.z, q.pose.orientation.w]
                        for q in result.path.poses[2:-2]])
    viewpoints = np.hstack([np.reshape(result.viewpoints.positions, (-1, 3)),
                            np.reshape(result.viewpoints.orientations, (-1, 4))])
    np.testing.assert_allclose(on_path, viewpoints, atol=1e-5)


@pytest.mark.parametrize("fields, code, words", [
    (dict(planner="nope"), PlanAcquisition.Result.UNKNOWN_PLANNER, "nope"),
    (dict(planner="iterative", predictor="nope"), PlanAcquisition.Result.UNKNOWN_PREDICTOR, "nope"),
    (dict(planner="iterative", parameters_yaml="bogus: 1"),
     PlanAcquisition.Result.INVALID_REQUEST, "bogus"),
    (dict(planner="iterative", parameters_yaml="[not, a, mapping]"),
     PlanAcquisition.Result.INVALID_REQUEST, "mapping"),
])
def test_bad_goals_get_error_codes(graph, fields, code, words):
    message = PlanAcquisition.Goal(min_altitude=5.0, max_altitude=80.0, **fields)
    result, _, _ = send(graph, message)
    assert result.error_code == code and words in result.message


@pytest.mark.parametrize("planner, parameters", [
    ("smith2018", "evaluations_per_view: 200"),
    # One view per point (~300), and a threshold that lets it remove nearly all: about 3 s.
    ("zhou2020", "{init_spacing: 0.0, view_distance: 12.0, target: 0.000001}"),
    ("iterative", "{max_iterations: 200, points_per_iteration: 100, adjust_evaluations: 40}"),
])
def test_cancel_within_a_second(graph, planner, parameters):
    """Runs of seconds or more, canceled after 0.7 s: each planner hears it within 1 s."""
    result, _, waited = send(graph, goal(planner, parameters_yaml=parameters), cancel_after_s=0.7)
    assert result.error_code == PlanAcquisition.Result.CANCELED, result.message
    assert waited < 1.0


def test_unusable_proxies_are_refused_and_the_node_stays_up():
    """Before any proxy a bad goal is answered at once (not after proxy_wait_s). An empty
    proxy, and one too large to sample, replace the usable one the planner held: goals get
    NO_PROXY with the reason (planning on the old proxy would fly a stale scene), and the node
    stays up; a usable proxy afterwards plans again. A goal sent before a message arrives
    meets the state before it, so each waits for the planner to take the proxy in."""
    # No mission ceiling: the 30 m grid below has more views than one mission of the bridge's.
    with running_planner("sample_spacing:=1.0", "proxy_wait_s:=30.0",
                         "max_mission_items:=0") as (planner, client, action):
        started = time.monotonic()
        result, _, _ = send(action, PlanAcquisition.Goal(planner="nope"))
        assert result.error_code == PlanAcquisition.Result.UNKNOWN_PLANNER
        assert time.monotonic() - started < 10.0  # not the 30 s proxy wait

        publisher = client.create_publisher(ProxyMesh, "/proxy/mesh", LATCHED)
        usable = trimesh.creation.box((60, 60, 1)).apply_translation([0, 0, 0.5])
        huge = trimesh.creation.box((1500, 1500, 1))  # ~4.5 M points at 1 m: over the limit
        for unusable, words in ((ProxyMesh(), "whole triangles"),
                                (fill_mesh(ProxyMesh(), huge), "over the limit")):
            publisher.publish(fill_mesh(ProxyMesh(), usable))  # held, then replaced
            wait_until(lambda: planner.planning_context is not None)
            publisher.publish(unusable)
            wait_until(lambda: planner.proxy_refused is not None)
            started = time.monotonic()
            result, _, _ = send(action, goal("oblique"))
            assert result.error_code == PlanAcquisition.Result.NO_PROXY, result.message
            assert words in result.message and time.monotonic() - started < 10.0
        publisher.publish(fill_mesh(ProxyMesh(), usable))
        wait_until(lambda: planner.planning_context is not None)
        result, _, _ = send(action, goal("oblique", parameters_yaml="{flight_altitude: 30.0}"))
        assert result.error_code == PlanAcquisition.Result.OK, result.message


def test_plans_stay_within_the_missions_the_bridge_accepts():
    """max_mission_items (the bridge's max_items) of 50: 15 viewpoints at 3 items each, with
    the take-off, the speed, ArduPilot's home and the return. An optimising planner plans
    within it even when the goal gives no budget; the oblique grid, which does not plan to a
    budget, is refused with the reason instead of being returned for the bridge to refuse."""
    with running_planner("sample_spacing:=5.0", "max_mission_items:=50") as (planner, client, action):
        assert planner.max_mission_views == 15
        mesh = trimesh.util.concatenate([
            trimesh.creation.box((80, 80, 1)).apply_translation([0, 0, 0.5]),
            trimesh.creation.box((14, 14, 24)).apply_translation([-12, 0, 13])])
        client.create_publisher(ProxyMesh, "/proxy/mesh", LATCHED).publish(fill_mesh(ProxyMesh(), mesh))
        wait_until(lambda: planner.planning_context is not None)
        result, _, _ = send(action, goal("smith2018",
                                         parameters_yaml="{evaluations_per_view: 6, max_sweeps: 1}"))
        assert result.error_code == PlanAcquisition.Result.OK, result.message
        assert 0 < len(result.viewpoints.positions) // 3 <= 15  # 30 views without the cap
        result, _, _ = send(action, goal("oblique", parameters_yaml="{flight_altitude: 30.0}"))
        assert result.error_code == PlanAcquisition.Result.NO_FEASIBLE_PLAN, result.message
        assert "over the 15 one mission may hold (the bridge's max_items)" in result.message


def test_the_bridges_limits_reach_every_request():
    """altitude_above_ground and max_leg_m, set as the bridge's, are in every goal's request:
    the plan is checked as the bridge will check it."""
    with running_planner("altitude_above_ground:=true", "max_leg_m:=300.0") as (planner, _, _):
        request = planner.request_from_goal(goal("smith2018"))
        assert request.constraints.above_ground and request.max_leg_m == 300.0
        assert request.grid.follow_terrain  # the grid flies its altitude above the ground too
    with running_planner() as (planner, _, _):
        request = planner.request_from_goal(goal("smith2018"))
        assert not request.constraints.above_ground and request.max_leg_m == 500.0
        assert not request.grid.follow_terrain


def test_a_replan_of_a_planned_mission_answers_with_its_stage_seconds(planner_graph):
    """~/replan on a mission ~/plan made, five photos taken: the new rest comes with where
    its time went, each stage inside the total."""
    client, action = planner_graph
    planned, _, _ = send(action, goal("iterative", max_images=20, parameters_yaml=(
        "{max_iterations: 2, points_per_iteration: 10, adjust_evaluations: 4}")))
    assert planned.error_code == 0, planned.message
    viewpoints = planned.viewpoints
    flown = ViewpointArray(positions=viewpoints.positions[:15], orientations=viewpoints.orientations[:20],
                           camera=viewpoints.camera)
    remaining = ViewpointArray(positions=viewpoints.positions[15:], orientations=viewpoints.orientations[20:],
                               camera=viewpoints.camera)
    sent = ReplanMission.Goal(flown=flown, remaining=remaining, time_limit_s=5.0)
    sent.start.x, sent.start.y, sent.start.z = (float(v) for v in viewpoints.positions[12:15])
    replan = ActionClient(client, ReplanMission, "/view_planner/replan")
    try:
        assert replan.wait_for_server(timeout_sec=10.0)
        result, _, _ = send(replan, sent)
    finally:
        replan.destroy()
    assert result.error_code == ReplanMission.Result.OK, result.message
    stages = (result.search_time_s, result.tour_time_s, result.trim_time_s, result.scoring_time_s)
    assert result.tour_time_s > 0 and result.scoring_time_s > 0 and min(stages) >= 0, stages
    assert sum(stages) <= result.planning_time_s + 1e-3
    assert len(result.viewpoints.positions) // 3 <= 20 - 5  # the budget less the photos taken


def test_both_planning_results_carry_the_stage_seconds():
    """PlanResult.stage_seconds go into PlanAcquisition's and ReplanMission's results, each
    stage to its own field (the re-plan's path is not run here)."""
    stages = {"planner": 1.5, "tour": 2.25, "trim": 0.5, "scoring": 0.75}
    for result in (PlanAcquisition.Result(), ReplanMission.Result()):
        fill_stage_times(result, stages)
        assert (result.search_time_s, result.tour_time_s, result.trim_time_s,
                result.scoring_time_s) == (1.5, 2.25, 0.5, 0.75)
