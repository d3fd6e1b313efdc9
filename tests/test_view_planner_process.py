"""view_planner in its own process: stopped by SIGINT (as `ros2 launch` and `recon graph` stop
it) while it is planning, it answers the goal (aborted, shutting down) and exits at once and
cleanly, instead of finishing the plan first; and its learned predictor loads the weights
file it is given."""

from __future__ import annotations

import signal
import time

import pytest
import trimesh
from ros_helpers import NodeProcess

from recon_core.msgconv import fill_mesh


def _publish_wall_proxy(node) -> None:
    """The tests' proxy on /proxy/mesh, latched: 80 m of ground and a 24 m wall by the origin."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from recon_interfaces.msg import ProxyMesh

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    mesh = trimesh.util.concatenate([
        trimesh.creation.box((80, 80, 1)).apply_translation([0, 0, 0.5]),
        trimesh.creation.box((14, 14, 24)).apply_translation([-12, 0, 13])])
    node.create_publisher(ProxyMesh, "/proxy/mesh", latched).publish(fill_mesh(ProxyMesh(), mesh))


@pytest.mark.timeout(120)
def test_sigint_during_a_plan_stops_the_process_within_seconds(isolated_ros, tmp_path):
    import rclpy
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor

    from recon_interfaces.action import PlanAcquisition

    planner = NodeProcess("view_planner_node.node", tmp_path / "view_planner.log",
                          {"sample_spacing": 5.0, "tour_time_limit_s": 0.2})
    node = rclpy.create_node("view_planner_stop_test", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    try:
        _publish_wall_proxy(node)
        action = ActionClient(node, PlanAcquisition, "/view_planner/plan")
        assert action.wait_for_server(timeout_sec=60.0), planner.output()
        # A search far longer than the test's patience: the node stops only if it gives up.
        goal = PlanAcquisition.Goal(planner="smith2018", predictor="smith", min_altitude=5.0,
                                    max_altitude=80.0, max_images=40,
                                    parameters_yaml="{evaluations_per_view: 100000, max_sweeps: 1000}")
        goal.home.x, goal.home.y, goal.home.z = 25.0, 25.0, 1.0  # open ground: the origin is by a wall
        feedback = []
        deadline = time.monotonic() + 60.0
        sent = None
        while not feedback and time.monotonic() < deadline:  # the planner may still lack the proxy
            # A goal not yet answered is waited for, not sent again: on a loaded machine the
            # first one's feedback could arrive while a second was pending.
            sent = sent or action.send_goal_async(goal, feedback_callback=feedback.append)
            executor.spin_until_future_complete(sent, timeout_sec=10.0)
            if not sent.done():
                continue
            handle, sent = sent.result(), None
            if not handle.accepted:
                time.sleep(0.5)
                continue
            answer = handle.get_result_async()
            while not feedback and not answer.done() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
        assert feedback, f"no planning feedback: {planner.output()}"
        signalled = time.monotonic()
        code = planner.stop(timeout=10.0, sig=signal.SIGINT)
        stopped_after = time.monotonic() - signalled
        executor.spin_until_future_complete(answer, timeout_sec=5.0)  # sent before it exited
    finally:
        executor.shutdown()
        node.destroy_node()
        planner.stop()
    assert code == 0, planner.output()
    # Within seconds (the search would run for minutes); the slack is for a loaded machine.
    assert stopped_after < 8.0, planner.output()
    assert answer.done(), "the goal was not answered before the process exited"
    assert answer.result().status == GoalStatus.STATUS_ABORTED
    assert answer.result().result.error_code == PlanAcquisition.Result.CANCELED
    assert "shutting down" in answer.result().result.message


def _plan_once(isolated_ros, tmp_path, parameters: dict, params_file=None, **goal_fields):
    """One PlanAcquisition goal, on the wall-and-ground proxy, to a view_planner process started
    with ``parameters`` (and ``params_file``): its result."""
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor

    from recon_interfaces.action import PlanAcquisition

    planner = NodeProcess("view_planner_node.node", tmp_path / "view_planner.log",
                          {"sample_spacing": 5.0, "tour_time_limit_s": 0.2, **parameters}, params_file)
    node = rclpy.create_node("view_planner_parameters_test", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    answer = None
    try:
        _publish_wall_proxy(node)
        action = ActionClient(node, PlanAcquisition, "/view_planner/plan")
        assert action.wait_for_server(timeout_sec=60.0), planner.output()
        goal = PlanAcquisition.Goal(min_altitude=5.0, max_altitude=80.0, **goal_fields)
        goal.home.x, goal.home.y, goal.home.z = 25.0, 25.0, 1.0
        deadline = time.monotonic() + 60.0
        while answer is None and time.monotonic() < deadline:
            sent = action.send_goal_async(goal)
            executor.spin_until_future_complete(sent, timeout_sec=10.0)
            handle = sent.result()
            if handle is None or not handle.accepted:
                time.sleep(0.5)
                continue
            result = handle.get_result_async()
            executor.spin_until_future_complete(result, timeout_sec=60.0)
            answer = result.result().result
            if answer.error_code == PlanAcquisition.Result.NO_PROXY:  # before the proxy arrived
                answer = None
    finally:
        executor.shutdown()
        node.destroy_node()
        planner.stop()
    assert answer is not None, planner.output()
    return answer


@pytest.mark.timeout(120)
def test_the_learned_predictor_plans_with_the_weights_file_it_is_given(isolated_ros, tmp_path):
    """view_planner loads `weights` as recon_predictor does: a missing file makes a plan with
    the learned predictor fail with PREDICTOR_FAILED naming it (the shipped file would plan)."""
    from recon_interfaces.action import PlanAcquisition

    missing = tmp_path / "not_trained.pt"
    # No mission ceiling: the grid would be refused for its size before the predictor loads.
    answer = _plan_once(isolated_ros, tmp_path, {"weights": str(missing), "max_mission_items": 0},
                        planner="oblique", predictor="learned")
    assert answer.error_code == PlanAcquisition.Result.PREDICTOR_FAILED, answer.message
    assert str(missing) in answer.message, answer.message


@pytest.mark.timeout(120)
def test_planner_parameters_from_the_parameters_file_reach_the_planner(isolated_ros, tmp_path):
    """`planner_parameters` (config/view_planner.yaml) set a planner's defaults: the grid's
    altitude there is the altitude of the plan a goal gets (the node's default is 60 m)."""
    from recon_interfaces.action import PlanAcquisition

    params = tmp_path / "view_planner.yaml"
    params.write_text("/view_planner:\n  ros__parameters:\n    planner_parameters: |\n"
                      "      oblique: {flight_altitude: 35.0}\n")
    # No mission ceiling: the 35 m grid has more views than one mission of the bridge's.
    answer = _plan_once(isolated_ros, tmp_path, {"max_mission_items": 0}, params, planner="oblique",
                        predictor="smith")
    assert answer.error_code == PlanAcquisition.Result.OK, answer.message
    heights = [pose.pose.position.z for pose in answer.path.poses]
    assert 34.0 < max(heights) < 36.0, max(heights)


@pytest.mark.parametrize("text, words", [("smith2018: {max_sweeps: -1}", "max_sweeps"),
                                         ("smith2018: {sweeps: 1}", "unknown parameter 'sweeps'"),
                                         ("smith2019: {max_sweeps: 1}", "names planner 'smith2019'")])
def test_bad_planner_parameters_stop_the_node_at_start_with_the_reason(isolated_ros, tmp_path, text,
                                                                       words):
    """A bad value, a misspelt name or an unknown planner in `planner_parameters` is refused
    when the node starts, not by the first goal that meets it (or silently ignored)."""
    params = tmp_path / "view_planner.yaml"
    params.write_text(f"/view_planner:\n  ros__parameters:\n    planner_parameters: |\n      {text}\n")
    node = NodeProcess("view_planner_node.node", tmp_path / "node.log", params_file=params)
    try:
        node.process.wait(60)
    finally:
        node.stop()
    assert node.process.returncode != 0
    assert "view_planner: planner_parameters: " in node.output() and words in node.output(), node.output()


@pytest.mark.parametrize("module", ["view_planner_node.node", "recon_predictor_node.node"])
@pytest.mark.parametrize("parameters, words", [
    ({"target": "beauty"}, "target must be one of ('completeness', 'accuracy'), got 'beauty'"),
    ({"default_predictor": "oracle"}, "default_predictor 'oracle' is not"),
])
def test_a_bad_predictor_setting_stops_the_node_at_start_with_the_reason(isolated_ros, tmp_path, module,
                                                                          parameters, words):
    """Both predicting nodes check the learned predictor's options and their default
    predictor when they start, instead of answering every request with an error about a
    server setting."""
    node = NodeProcess(module, tmp_path / "node.log", parameters)
    try:
        node.process.wait(60)
    finally:
        node.stop()
    assert node.process.returncode != 0
    assert words in node.output(), node.output()
