"""mission_bridge in its own process, flying a real simulated vehicle over MAVLink, stopped by
SIGINT (as `ros2 launch` and `recon graph` stop it) mid-flight: it answers the goal (aborted,
shutting down) and exits within seconds, and the vehicle flies its uploaded mission on, as
an autopilot does when its ground station goes."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import trimesh
from ros_helpers import bridge_and_vehicle, wait_for

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.msgconv import fill_mesh, fill_viewpoints

HOME = (52.0787, 4.2889, 0.0)
SPEEDUP = 5.0
"""Slow enough that the flight (four 150 m legs at 10 m/s) outlasts the test's stop."""


@pytest.mark.timeout(180)
def test_sigint_mid_flight_answers_the_goal_and_leaves_the_vehicle_flying(isolated_ros, tmp_path):
    import rclpy
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from recon_interfaces.action import ExecuteMission
    from recon_interfaces.msg import ProxyMesh, ViewpointArray

    bridge, vehicle = bridge_and_vehicle(tmp_path / "mission_bridge.log", HOME, SPEEDUP)
    node = rclpy.create_node("mission_bridge_stop_test", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    try:
        vehicle.start()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        ground = trimesh.creation.box((400.0, 400.0, 1.0)).apply_translation([75.0, 75.0, -0.5])
        node.create_publisher(ProxyMesh, "/proxy/mesh", latched).publish(fill_mesh(ProxyMesh(), ground))
        positions = np.array([[0.0, 150.0, 40.0], [150.0, 150.0, 40.0], [150.0, 0.0, 40.0],
                              [0.0, 0.0, 40.0]])
        rotation = gimbal_to_optical(0.0, -90.0)
        views = ViewSet(positions, np.repeat(rotation[None], len(positions), axis=0),
                        CameraModel.from_hfov(800, 600, 70.0))
        action = ActionClient(node, ExecuteMission, "/mission_bridge/execute")
        assert action.wait_for_server(timeout_sec=60.0), bridge.output()
        wait_for(lambda: "proxy received" in bridge.output() and "active:" in bridge.output(), 60.0,
                 "the bridge active, with the proxy", bridge)
        feedback = []
        sent = action.send_goal_async(
            ExecuteMission.Goal(viewpoints=fill_viewpoints(ViewpointArray(), views), start=True),
            feedback_callback=lambda message: feedback.append(message.feedback))
        executor.spin_until_future_complete(sent, timeout_sec=10.0)
        handle = sent.result()
        assert handle is not None and handle.accepted, bridge.output()
        deadline = time.monotonic() + 60.0
        answer = handle.get_result_async()
        while not (feedback and feedback[-1].position.z > 20.0) and not answer.done() \
                and time.monotonic() < deadline:  # airborne, on its way to the first photo
            executor.spin_once(timeout_sec=0.1)
        assert not answer.done(), f"{answer.result().result.message}\n{bridge.output()}"
        assert feedback and feedback[-1].position.z > 20.0, bridge.output()
        signalled = time.monotonic()
        code = bridge.stop(timeout=10.0, sig=signal.SIGINT)
        stopped_after = time.monotonic() - signalled
        executor.spin_until_future_complete(answer, timeout_sec=5.0)  # sent before it exited
        photos_by_stop = len(vehicle.photo_log)
        flies_on = time.monotonic() + 30.0  # a 150 m leg takes 3 s here
        while len(vehicle.photo_log) == photos_by_stop and time.monotonic() < flies_on:
            time.sleep(0.2)
        photos_later = len(vehicle.photo_log)
    finally:
        executor.shutdown()
        node.destroy_node()
        bridge.stop()
        vehicle.stop()
    assert code == 0, bridge.output()
    # Within seconds (a goal ignoring SIGINT would fly on for minutes); the slack is for a loaded
    # machine, where rclpy and MAVSDK teardown and interpreter exit take seconds of their own.
    assert stopped_after < 8.0, bridge.output()
    assert answer.done(), "the goal was not answered before the process exited"
    assert answer.result().status == GoalStatus.STATUS_ABORTED
    result = answer.result().result
    assert result.error_code == ExecuteMission.Result.CANCELED and "shutting down" in result.message
    assert photos_later > photos_by_stop  # no HOLD was sent: it flies on, taking photos
