"""mission_bridge's action client over real DDS: an answer that arrives while its request is
still being recorded (the executor's other thread takes it first) still completes the request.
CI saw rclpy's own ActionClient drop such an answer; the sleep after each send below makes the
same interleaving happen every time."""

from __future__ import annotations

import threading
import time

import pytest

pytestmark = pytest.mark.usefixtures("ros_context")

SEND_DELAY_S = 0.3
"""Time between a request leaving and the client recording it: much longer than the server
takes to answer on this machine, so the answer is always taken first."""


class DelayedSends:
    """The client's rcl handle, sleeping after each request it sends."""

    def __init__(self, handle):
        self._handle = handle

    def __getattr__(self, name):
        attribute = getattr(self._handle, name)
        if not name.startswith("send_"):
            return attribute

        def send_then_sleep(*args):
            sequence_number = attribute(*args)
            time.sleep(SEND_DELAY_S)
            return sequence_number
        return send_then_sleep


def wait_done(future, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert future.done(), f"no answer within {timeout_s} s"
    return future.result()


def test_an_answer_taken_before_its_request_is_recorded_still_arrives():
    import rclpy
    from mission_bridge_node.action_client import RecordedRequestActionClient
    from rclpy.action import ActionServer
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.executors import MultiThreadedExecutor

    from recon_interfaces.action import ReplanMission

    def refuse(goal_handle):
        goal_handle.abort()
        return ReplanMission.Result(error_code=ReplanMission.Result.NO_PLAN, message="not mine")

    server_node = rclpy.create_node("replan_server_under_test")
    client_node = rclpy.create_node("replan_client_under_test")
    group = ReentrantCallbackGroup()
    server = ActionServer(server_node, ReplanMission, "/race_test/replan", refuse)
    client = RecordedRequestActionClient(client_node, ReplanMission, "/race_test/replan",
                                         callback_group=group)
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(server_node)
    executor.add_node(client_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        assert client.wait_for_server(timeout_sec=20.0)
        client._client_handle = DelayedSends(client._client_handle)
        for attempt in range(3):
            handle = wait_done(client.send_goal_async(ReplanMission.Goal()), 10.0)
            assert handle.accepted, attempt
            answer = wait_done(handle.get_result_async(), 10.0)
            assert answer.result.error_code == ReplanMission.Result.NO_PLAN, attempt
            assert answer.result.message == "not mine"
    finally:
        executor.shutdown()
        server.destroy()
        client.destroy()
        server_node.destroy_node()
        client_node.destroy_node()
