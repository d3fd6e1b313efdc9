"""mission_bridge in its own process with a real simulated vehicle: an unusable /proxy/mesh is
not ignored. Validating against the previous proxy would check the next mission against
another scene, so the bridge drops it and refuses missions, with the reason, until a usable
proxy arrives; then it uploads again."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from ros_helpers import bridge_and_vehicle, wait_for

from recon_core.flight.mission import MAV_CMD_NAV_WAYPOINT
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.msgconv import fill_mesh, fill_viewpoints

HOME = (52.0787, 4.2889, 0.0)


@pytest.mark.timeout(180)
def test_an_unusable_proxy_refuses_missions_until_a_usable_one_arrives(isolated_ros, tmp_path):
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from recon_interfaces.action import ExecuteMission
    from recon_interfaces.msg import ProxyMesh, ViewpointArray

    bridge, vehicle = bridge_and_vehicle(tmp_path / "mission_bridge.log", HOME, speedup=5.0)
    node = rclpy.create_node("mission_bridge_proxy_test", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    try:
        vehicle.start()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        proxy = node.create_publisher(ProxyMesh, "/proxy/mesh", latched)
        ground = trimesh.creation.box((400.0, 400.0, 1.0)).apply_translation([75.0, 75.0, -0.5])
        positions = np.array([[0.0, 150.0, 40.0], [150.0, 150.0, 40.0], [150.0, 0.0, 40.0]])
        views = ViewSet(positions, np.repeat(gimbal_to_optical(0.0, -90.0)[None], 3, axis=0),
                        CameraModel.from_hfov(800, 600, 70.0))
        action = ActionClient(node, ExecuteMission, "/mission_bridge/execute")

        def waypoints_held():
            return sum(item.command == MAV_CMD_NAV_WAYPOINT for item in vehicle.mission_items)

        assert action.wait_for_server(timeout_sec=60.0), bridge.output()

        def upload_only(views):
            sent = action.send_goal_async(
                ExecuteMission.Goal(viewpoints=fill_viewpoints(ViewpointArray(), views), start=False))
            executor.spin_until_future_complete(sent, timeout_sec=10.0)
            handle = sent.result()
            assert handle is not None and handle.accepted, bridge.output()
            answer = handle.get_result_async()
            executor.spin_until_future_complete(answer, timeout_sec=60.0)
            assert answer.done(), bridge.output()
            return answer.result().result

        proxy.publish(fill_mesh(ProxyMesh(), ground))
        wait_for(lambda: bridge.output().count("proxy received") == 1 and "active:" in bridge.output(),
                 60.0, "the bridge active, with the proxy", bridge)
        first = upload_only(views)
        # OK is also the field's default: the vehicle's mission is what says it was uploaded.
        assert first.error_code == ExecuteMission.Result.OK, bridge.output()
        assert first.message.startswith("uploaded 3 viewpoints"), first.message
        # The simulated vehicle takes its copy in MAVSDK's incoming-mission callback, which a
        # loaded machine can run after the upload's acknowledgement reached the bridge.
        wait_for(lambda: waypoints_held() == 3, 5.0, "the three-view mission on the vehicle", bridge)

        broken = fill_mesh(ProxyMesh(), ground)
        broken.vertices[0] = float("nan")
        proxy.publish(broken)
        wait_for(lambda: "refusing /proxy/mesh" in bridge.output(), 30.0, "the refusal", bridge)
        refused = upload_only(views.subset([0, 1]))
        assert refused.error_code == ExecuteMission.Result.VALIDATION_FAILED, refused.message
        assert "refused" in refused.message and "NaN" in refused.message
        assert waypoints_held() == 3  # nothing reached the vehicle

        proxy.publish(fill_mesh(ProxyMesh(), ground))
        wait_for(lambda: bridge.output().count("proxy received") == 2, 30.0, "the new proxy", bridge)
        again = upload_only(views.subset([0, 1]))
        assert again.error_code == ExecuteMission.Result.OK, again.message
        wait_for(lambda: waypoints_held() == 2, 5.0, "the two-view mission on the vehicle", bridge)
    finally:
        executor.shutdown()
        node.destroy_node()
        bridge.stop()
        vehicle.stop()
