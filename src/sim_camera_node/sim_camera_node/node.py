"""sim_camera: a SIMULATION FAKE standing in for the drone's camera driver.

In-flight re-planning needs the pictures the drone takes, streamed into the graph as a real
camera driver would. The simulated vehicle (``recon vehicle-sim --capture-log FILE``) only
records where each photo was triggered; this node tails that capture log, renders each photo
at its true pose in the simulation lab's scene (``recon_core.sim.inflight_camera``: the scene,
crop, camera and seed of ``make demo``) and publishes, under ``topic_prefix``, with one stamp
per photo (the ROS clock at publication):

* ``image_raw`` (sensor_msgs/Image, rgb8);
* ``camera_info`` (sensor_msgs/CameraInfo, rectified: D all zero; ROS puts the top-left pixel's
  centre at (0, 0), half a pixel from this project's convention, as ``recon_core.sim.preflight_bag``);
* ``pose`` (geometry_msgs/PoseStamped of the optical frame in ``map``, ENU around the scene's
  origin);

reliable, volatile, depth 200, so that a subscriber that keeps up loses nothing. ``~/status``
(std_msgs/String JSON: rendered, failed, skipped_lines; latched) follows each photo. A photo
that cannot be rendered, or a corrupt log line, is logged and counted, and the node goes on.
Its images come from the scene model, not from a camera: never run it beside a real drone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidTopicNameException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from recon_core.data import DEN_HAAG
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.frames import matrix_to_quat_xyzw
from recon_core.node_signals import spin_until_signalled
from recon_core.sim.inflight_camera import CaptureLogTail, InflightCamera

STREAM = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
OPTICAL_FRAME = "camera_optical"

PARAMETER_DESCRIPTIONS = {
    "capture_log": "the simulated vehicle's capture log (JSON lines); required",
    "scene_path": "CityJSON scene (or procedural FAMILY_SEED) the photos are rendered in",
    "crop_size": "square crop of the CityJSON scene (m), as the lab and make demo crop it",
    "poll_period_s": "how often the capture log is read (s)",
    "topic_prefix": "namespace of image_raw, camera_info and pose",
}
"""What each parameter means (its descriptor); config/sim_camera.yaml says more."""


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or value <= 0:
        raise ValueError(f"{name} must be a positive number, not {value!r}")
    return float(value)


def _text(name: str, value) -> str:
    if value == "":
        raise ValueError(f"{name} is required ({PARAMETER_DESCRIPTIONS[name]})")
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{name} must be a non-empty string, not {value!r}")
    return value.strip()


def _topics(prefix) -> dict[str, str]:
    prefix = _text("topic_prefix", prefix).rstrip("/")
    topics = {leaf: f"{prefix}/{leaf}" for leaf in ("image_raw", "camera_info", "pose")}
    try:
        for topic in topics.values():
            validate_topic_name(topic)
    except InvalidTopicNameException as error:
        raise ValueError(f"topic_prefix {prefix!r} makes an invalid topic name: {error}") from None
    return topics


def _camera_info(camera: CameraModel) -> CameraInfo:
    cx, cy = camera.cx - 0.5, camera.cy - 0.5  # ROS: the top-left pixel's centre is (0, 0)
    info = CameraInfo(height=camera.height, width=camera.width, distortion_model="plumb_bob")
    info.header.frame_id = OPTICAL_FRAME
    info.d = [0.0] * 5
    info.k = [camera.fx, 0.0, cx, 0.0, camera.fy, cy, 0.0, 0.0, 1.0]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [camera.fx, 0.0, cx, 0.0, 0.0, camera.fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


class SimCameraNode(Node):
    def __init__(self, **node_options):
        """``node_options``: rclpy Node keywords (e.g. ``context`` for an in-process test)."""
        super().__init__("sim_camera", **node_options)

        def p(name, default):
            """Read once at start (read-only); any type is taken, then validated here, so that a
            wrong one is a clear message rather than rclpy's type error."""
            return self.declare_parameter(name, default, ParameterDescriptor(
                description=PARAMETER_DESCRIPTIONS[name], read_only=True, dynamic_typing=True)).value

        try:
            capture_log = Path(_text("capture_log", p("capture_log", "")))
            scene_path = _text("scene_path", p("scene_path", str(DEN_HAAG)))
            crop_size = _positive("crop_size", p("crop_size", 80.0))
            poll_period_s = _positive("poll_period_s", p("poll_period_s", 0.2))
            topics = _topics(p("topic_prefix", "/inflight/camera"))
        except ValueError as error:
            raise SystemExit(f"sim_camera: {error}") from None
        try:
            self.camera = InflightCamera.for_block(scene_path, crop_size)
        except Exception as error:  # whatever the scene file holds, it is a bad parameter
            raise SystemExit(f"sim_camera: scene_path {scene_path}: {error}") from None

        self.tail = CaptureLogTail(capture_log)
        self.rendered = 0
        self.failed = 0
        self.camera_info = _camera_info(self.camera.camera)
        self.image_pub = self.create_publisher(Image, topics["image_raw"], STREAM)
        self.info_pub = self.create_publisher(CameraInfo, topics["camera_info"], STREAM)
        self.pose_pub = self.create_publisher(PoseStamped, topics["pose"], STREAM)
        self.status_pub = self.create_publisher(String, "~/status", LATCHED)
        self._publish_status()
        self.create_timer(poll_period_s, self._poll)
        origin = ", ".join(f"{v:.7g}" for v in self.camera.scene.origin)
        self.get_logger().info(
            f"SIMULATION camera: tailing {capture_log}, rendering in {self.camera.scene.name} "
            f"(map origin {origin}), publishing {topics['image_raw']}")

    def _poll(self) -> None:
        skipped = self.tail.skipped
        photos = self.tail.poll()
        if self.tail.skipped != skipped:
            self.get_logger().warning(f"{self.tail.skipped - skipped} corrupt capture-log line(s) skipped")
            if not photos:
                self._publish_status()
        for photo in photos:
            self._publish_photo(photo)
            self._publish_status()

    def _publish_photo(self, photo: dict) -> None:
        try:
            pixels, position, rotation = self.camera.capture(photo)
        except Exception as error:  # a bad line or a failed render must not end the stream
            self.failed += 1
            self.get_logger().error(f"photo {photo.get('photo_index')} not rendered: {error}")
            return
        stamp = self.get_clock().now().to_msg()
        self.camera_info.header.stamp = stamp
        height, width, _ = pixels.shape
        image = Image(height=height, width=width, encoding="rgb8", is_bigendian=0, step=3 * width)
        image.header.stamp, image.header.frame_id = stamp, OPTICAL_FRAME
        image.data = pixels.tobytes()
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = stamp, "map"
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in position)
        (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
         pose.pose.orientation.w) = (float(v) for v in matrix_to_quat_xyzw(rotation))
        self.info_pub.publish(self.camera_info)
        self.image_pub.publish(image)
        self.pose_pub.publish(pose)
        self.rendered += 1
        self.get_logger().info(f"photo {photo.get('photo_index')} published at "
                               f"({position[0]:.1f}, {position[1]:.1f}, {position[2]:.1f}) m")

    def _publish_status(self) -> None:
        self.status_pub.publish(String(data=json.dumps(
            {"rendered": self.rendered, "failed": self.failed, "skipped_lines": self.tail.skipped})))


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)  # recon_core.node_signals
    try:
        node = SimCameraNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            spin_until_signalled(executor)
        except ExternalShutdownException:
            pass
        finally:
            rclpy.try_shutdown()  # first, as rclpy's own handler does
            executor.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
