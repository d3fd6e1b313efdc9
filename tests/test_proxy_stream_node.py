"""proxy_builder with ``source: stream``, in its own process: a rendered pre-flight published as
sensor_msgs/Image + CameraInfo + PoseStamped over real DDS, with faults in the stream, becomes
a proxy on /proxy/mesh when ~/build is called."""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest
from ros_helpers import NodeProcess, wait_for

from recon_core.geometry.camera import CameraModel
from recon_core.geometry.frames import matrix_to_quat_xyzw
from recon_core.sim.render import Renderer
from recon_core.sim.scenes import generate_scene
from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

CAMERA = CameraModel.from_hfov(400, 300, 70.0)
PREFLIGHT = TrajectorySpec("preflight", "oblique", altitude=60.0, front_overlap=0.5,
                           side_overlap=0.5, margin_m=5.0)


def _stamp(msg, seconds: float) -> None:
    msg.header.stamp.sec = int(seconds)
    msg.header.stamp.nanosec = int(round((seconds % 1.0) * 1e9))
    msg.header.frame_id = "map"


def test_a_published_preflight_becomes_a_proxy(ros_context, tmp_path):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from recon_interfaces.msg import ProxyMesh

    scene = generate_scene("residential", 0, size_m=60.0)
    views = make_trajectory(scene, CAMERA, PREFLIGHT)
    renderer = Renderer(scene)
    builder = NodeProcess("proxy_builder_node.node", tmp_path / "proxy_builder.log", {
        # Reliable: best-effort 360 KB frames lose UDP fragments on a loaded 2-core machine,
        # and the test needs every frame's count; the bag test covers the same QoS.
        "source": "stream", "stream_reliability": "reliable", "work_dir": str(tmp_path / "stream"),
        "ground_z": 0.0,
        "sample_spacing": 4.0})
    node = rclpy.create_node("stream_test_publisher")
    # Its own executor: the global one may still hold nodes of earlier test modules, whose
    # callbacks a global spin_once would serve instead of this node's.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        STREAM = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        images = node.create_publisher(Image, "/camera/image_raw", STREAM)
        infos = node.create_publisher(CameraInfo, "/camera/camera_info", STREAM)
        poses = node.create_publisher(PoseStamped, "/camera/pose", STREAM)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        meshes, progress = [], []
        node.create_subscription(ProxyMesh, "/proxy/mesh", meshes.append, latched)
        node.create_subscription(String, "/proxy_builder/progress",
                                 lambda m: progress.append(json.loads(m.data)), latched)
        build = node.create_client(Trigger, "/proxy_builder/build")
        wait_for(lambda: build.wait_for_service(timeout_sec=0.2), 60.0, "the ~/build service", builder)
        wait_for(lambda: min(publisher.get_subscription_count() for publisher in (images, infos, poses)) > 0,
                 30.0, "the builder's stream subscribers", builder)

        info = CameraInfo(width=CAMERA.width, height=CAMERA.height, distortion_model="plumb_bob")
        info.k = [CAMERA.fx, 0.0, CAMERA.cx - 0.5, 0.0, CAMERA.fy, CAMERA.cy - 0.5, 0.0, 0.0, 1.0]
        info.d = [0.0] * 5
        for k, (position, rotation) in enumerate(zip(views.positions, views.rotations)):
            stamp = 100.0 + 0.5 * k
            _stamp(info, stamp)
            infos.publish(info)
            image = Image(height=CAMERA.height, width=CAMERA.width, encoding="rgb8",
                          step=3 * CAMERA.width)
            image.data = renderer.render(position, rotation, CAMERA).image.tobytes()
            _stamp(image, stamp)
            images.publish(image)
            if k == 5:  # faults: the same frame again, and a depth image on the camera topic
                images.publish(image)
                depth = Image(height=2, width=2, encoding="32FC1", step=8, data=bytes(16))
                _stamp(depth, stamp + 0.1)
                images.publish(depth)
            pose = PoseStamped()
            _stamp(pose, stamp + 0.01)
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in position)
            (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
             pose.pose.orientation.w) = (float(v) for v in matrix_to_quat_xyzw(rotation))
            poses.publish(pose)
            executor.spin_once(timeout_sec=0.05)
        # The builder may still be working through its queue: build once it has 90 % of them
        # and its count has stopped growing for 2 s.
        wait_for(lambda: (executor.spin_once(timeout_sec=0.1),
                          bool(progress) and progress[-1]["received"] >= 0.9 * len(views))[1], 60.0,
                 lambda: f"the builder to receive 90 % of the {len(views)} images ({progress[-1:]})",
                 builder)
        settled = time.monotonic() + 2.0
        while time.monotonic() < settled:
            before = progress[-1]["received"]
            executor.spin_once(timeout_sec=0.1)
            if progress[-1]["received"] != before:
                settled = time.monotonic() + 2.0

        future = build.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=180.0)
        assert future.done(), "~/build did not answer within 180 s\n" + builder.output()
        answer = future.result()
        assert answer.success, answer.message + "\n" + builder.output()
        wait_for(lambda: (executor.spin_once(timeout_sec=0.1), bool(meshes))[1], 20.0,
                 "the proxy on /proxy/mesh", builder)
    finally:
        executor.shutdown()
        node.destroy_node()
        assert builder.stop() in (0, -15), builder.output()

    mesh = meshes[-1]
    vertices = np.asarray(mesh.vertices).reshape(-1, 3)
    confidence = np.asarray(mesh.vertex_confidence)
    assert mesh.source == "preflight stream" and mesh.level == ProxyMesh.LEVEL_INTER
    assert len(confidence) == len(vertices) > 0 and confidence.max() == pytest.approx(1.0)
    # Roofs stand 6-10 m up here: the proxy holds them, and its ground lies at the given height.
    assert 5.0 < vertices[:, 2].max() < 12.0 and vertices[:, 2].min() == pytest.approx(0.0, abs=1e-3)
    seen = progress[-1]
    # Nearly every frame arrives (a loaded builder may let its queue of 50 overflow), and each
    # that does is paired with its pose: the only frames skipped are the two faults.
    assert seen["paired"] >= 0.9 * len(views), seen
    assert seen["skipped"] == {"duplicate stamp": 1, "unsupported encoding": 1}, seen
    assert "images" in answer.message and "registered" in answer.message
    # The frames the proxy came from, left as a pre-flight folder for the image branch.
    from recon_core.prediction.image_branch import load_preflight_dir

    preflight = load_preflight_dir(tmp_path / "stream" / "preflight")
    used = int(re.search(r"from (\d+) images", answer.message).group(1))  # paired at ~/build
    assert len(preflight.images) == used >= 0.9 * len(views), answer.message
