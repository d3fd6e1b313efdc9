"""proxy_builder: publishes the scene proxy and its sample points, latched.

Topics: /proxy/mesh (ProxyMesh), /proxy/samples (SamplePoints), /proxy/markers (MarkerArray
for RViz), all RELIABLE + TRANSIENT_LOCAL so late joiners get the current proxy.

``source: file`` loads ``source_path``; service ~/reload (std_srvs/Trigger) loads it again.
``source: stream`` takes the pre-flight as it flies: sensor_msgs/Image on ``image_topic``
(rgb8, bgr8, mono8; rectified), sensor_msgs/CameraInfo on ``camera_info_topic`` and the optical
frame's geometry_msgs/PoseStamped in ``map`` on ``pose_topic``, paired by stamp in the core
(photogrammetry.stream_proxy); ~/build (Trigger) reconstructs what has come so far and publishes
the proxy, with per-vertex confidence; ~/progress (std_msgs/String, JSON) counts frames received,
paired and skipped by reason.
"""

from __future__ import annotations

import json
import math
import tempfile
import threading
from pathlib import Path

import rclpy
from geometry_msgs.msg import Point, PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import ColorRGBA, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from recon_core.geometry.meshes import SceneLoadError
from recon_core.geometry.proxy import LEVELS, Proxy, proxy_from_file
from recon_core.geometry.sampling import sample_surface
from recon_core.msgconv import camera_from_camera_info, fill_mesh, float32_field, pose_from_msg
from recon_core.node_signals import spin_until_signalled
from recon_core.photogrammetry.stream_proxy import StreamProxyBuilder, StreamProxyConfig
from recon_interfaces.msg import ProxyMesh, SamplePoints

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


PARAMETER_DESCRIPTIONS = {
    "camera_info_topic": "sensor_msgs/CameraInfo topic",
    "cell_m": "height-field cell (m)",
    "crop": "crop box xmin, ymin, xmax, ymax",
    "crop_size": "crop of the proxy file (m); 0 = whole",
    "area_of_interest": "stream proxy: xmin, ymin, xmax, ymax in map (m) it covers; all 0 = the cameras' box",
    "extent_margin_m": "stream proxy: margin around the pre-flight cameras (m); negative = no limit",
    "frame_id": "frame of the published proxy",
    "ground_z": "ground height (m); NaN = estimated",
    "image_topic": "sensor_msgs/Image topic",
    "level": "proxy level; empty = guess",
    "max_images": "most images kept",
    "max_lag_s": "how long an image waits for its pose (s)",
    "max_marker_points": "most sample points in the RViz marker",
    "min_images": "paired images a build needs",
    "origin_altitude": "map origin altitude (m)",
    "origin_latitude": "map origin latitude (deg)",
    "origin_longitude": "map origin longitude (deg)",
    "pose_topic": "camera optical frame PoseStamped topic",
    "sample_seed": "seed of the sample points",
    "sample_spacing": "spacing of the proxy sample points (m)",
    "source": "file or stream",
    "source_path": "the scene file",
    "stream_queue_depth": "frames each stream subscription holds while the builder is busy",
    "stream_reliability": "best_effort (a camera driver's sensor-data QoS) or reliable (a bag)",
    "stamp_tolerance_s": "largest stamp gap between an image and its pose (s)",
    "work_dir": "where frames and reconstructions go",
}
"""What each parameter means (its descriptor); config/*.yaml says more."""

class ProxyBuilderNode(Node):
    def __init__(self):
        super().__init__("proxy_builder")
        def p(name, default):
            """Declared read-only with its description: the node reads it once at start, so a
            change at run time is refused with a reason instead of being ignored."""
            return self.declare_parameter(name, default, ParameterDescriptor(
                description=PARAMETER_DESCRIPTIONS[name], read_only=True))
        self.source = p("source", "file").value
        self.source_path = p("source_path", "").value
        self.crop_size = p("crop_size", 0.0).value
        self.crop = list(p("crop", [0.0, 0.0, 0.0, 0.0]).value)
        self.level = p("level", "").value
        self.sample_spacing = p("sample_spacing", 2.0).value
        self.sample_seed = p("sample_seed", 0).value
        self.frame_id = p("frame_id", "map").value
        self.max_marker_points = p("max_marker_points", 20000).value
        self.origin = (p("origin_latitude", 0.0).value, p("origin_longitude", 0.0).value,
                       p("origin_altitude", 0.0).value)
        if self.source not in ("file", "stream"):
            raise SystemExit(f"proxy_builder: source must be file or stream, not {self.source!r}")

        self.mesh_pub = self.create_publisher(ProxyMesh, "/proxy/mesh", LATCHED)
        self.samples_pub = self.create_publisher(SamplePoints, "/proxy/samples", LATCHED)
        self.markers_pub = self.create_publisher(MarkerArray, "/proxy/markers", LATCHED)
        if self.source == "stream":
            self._start_stream(p)
            return
        self.create_service(Trigger, "~/reload", self._on_reload)
        ok, message = self.build()
        (self.get_logger().info if ok else self.get_logger().error)(message)

    @staticmethod
    def _area_of_interest(p) -> tuple[float, float, float, float] | None:
        area = [float(v) for v in p("area_of_interest", [0.0, 0.0, 0.0, 0.0]).value]
        if not any(area):
            return None
        finite = all(math.isfinite(v) for v in area)
        if len(area) != 4 or not finite or area[0] >= area[2] or area[1] >= area[3]:
            raise SystemExit(f"proxy_builder: area_of_interest must be xmin, ymin, xmax, ymax with "
                             f"min < max, not {area}")
        return tuple(area)

    def _start_stream(self, p) -> None:
        config = StreamProxyConfig(stamp_tolerance_s=p("stamp_tolerance_s", 0.05).value,
                                   max_lag_s=p("max_lag_s", 5.0).value,
                                   min_images=p("min_images", 8).value,
                                   max_images=p("max_images", 1000).value,
                                   cell_m=p("cell_m", 2.0).value,
                                   extent_margin_m=p("extent_margin_m", 20.0).value,
                                   area_of_interest=self._area_of_interest(p))
        self.ground_z = p("ground_z", float("nan")).value
        workdir = p("work_dir", "").value or tempfile.mkdtemp(prefix="proxy_stream_")
        self.stream = StreamProxyBuilder(Path(workdir), config)
        self.stream_lock = threading.Lock()
        self.progress_pub = self.create_publisher(String, "~/progress", LATCHED)
        reliability = p("stream_reliability", "best_effort").value
        if reliability not in ("best_effort", "reliable"):
            raise SystemExit(f"proxy_builder: stream_reliability must be best_effort or reliable, "
                             f"not {reliability!r}")
        # Sensor-data QoS, with a deeper history than its 5: the builder writes each frame to
        # disk, and a burst of frames must wait for it, not be dropped.
        depth = p("stream_queue_depth", 50).value
        if depth < 1:
            raise SystemExit(f"proxy_builder: stream_queue_depth must be at least 1, not {depth}")
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT
                         if reliability == "best_effort" else ReliabilityPolicy.RELIABLE)
        frames = MutuallyExclusiveCallbackGroup()  # the stream's callbacks, in order
        # Camera info and poses first: when a frame's three messages wait together, the
        # executor takes them in this order, and the image finds its camera.
        self.create_subscription(CameraInfo, p("camera_info_topic", "/camera/camera_info").value,
                                 self._on_camera_info, qos, callback_group=frames)
        self.create_subscription(PoseStamped, p("pose_topic", "/camera/pose").value,
                                 self._on_pose, qos, callback_group=frames)
        self.create_subscription(Image, p("image_topic", "/camera/image_raw").value,
                                 self._on_image, qos, callback_group=frames)
        self.create_service(Trigger, "~/build", self._on_build,
                            callback_group=MutuallyExclusiveCallbackGroup())
        # Besides every 10th frame and every skip, once a second while the counts change: a
        # stream whose length is no multiple of 10 still shows its last frames.
        self._published_progress = None
        self.create_timer(1.0, self._publish_progress_if_changed, callback_group=frames)
        self.get_logger().info(f"collecting the pre-flight stream in {workdir}; call ~/build")

    @staticmethod
    def _stamp(header) -> float:
        return header.stamp.sec + header.stamp.nanosec * 1e-9

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            camera = camera_from_camera_info(msg)
        except ValueError as error:
            self.get_logger().error(f"ignoring camera info: {error}", throttle_duration_sec=10.0)
            return
        with self.stream_lock:
            self.stream.set_camera(camera)

    def _on_pose(self, msg: PoseStamped) -> None:
        position, rotation = pose_from_msg(msg.pose)
        with self.stream_lock:
            self.stream.add_pose(self._stamp(msg.header), position, rotation)

    def _on_image(self, msg: Image) -> None:
        with self.stream_lock:
            skipped = self.stream.add_image(self._stamp(msg.header), msg.data, msg.width,
                                            msg.height, msg.encoding)
            progress = self.stream.progress()
        if skipped:
            self.get_logger().warn(f"skipped an image: {skipped}", throttle_duration_sec=5.0)
        if skipped or progress["received"] % 10 == 0:
            self._publish_progress(progress)

    def _publish_progress(self, progress: dict) -> None:
        self._published_progress = progress
        self.progress_pub.publish(String(data=json.dumps(progress)))

    def _publish_progress_if_changed(self) -> None:
        with self.stream_lock:
            progress = self.stream.progress()
        if progress != self._published_progress:
            self._publish_progress(progress)

    def _on_build(self, request, response):
        with self.stream_lock:
            progress = self.stream.progress()
        self._publish_progress(progress)
        try:
            ground = None if self.ground_z != self.ground_z else self.ground_z  # NaN: estimate it
            built = self.stream.build(ground_z=ground)
        except ValueError as error:
            response.success, response.message = False, f"cannot build the proxy: {error}"
            self.get_logger().error(response.message)
            return response
        samples = sample_surface(built.mesh, self.sample_spacing, seed=self.sample_seed)
        self.publish(Proxy(built.mesh, samples, "inter", "preflight stream", self.origin),
                     built.vertex_confidence)
        response.success = True
        response.message = (f"published a proxy from {built.images_used} images "
                            f"({built.images_registered} registered, {built.points} points): "
                            f"{len(built.mesh.faces)} faces; stream {json.dumps(progress)}")
        self.get_logger().info(response.message)
        return response

    def build(self) -> tuple[bool, str]:
        if not self.source_path:
            return False, "no source_path set: nothing to publish"
        crop = self.crop if any(self.crop) else None
        try:
            proxy = proxy_from_file(self.source_path, self.sample_spacing, self.sample_seed,
                                    crop=crop, crop_size=self.crop_size or None,
                                    level=self.level)
        except (SceneLoadError, ValueError) as error:
            return False, f"cannot build the proxy: {error}"
        self.publish(proxy)
        return True, (f"published proxy {proxy.source} ({proxy.level}): "
                      f"{len(proxy.mesh.faces)} faces, {len(proxy.samples)} sample points")

    def publish(self, proxy: Proxy, vertex_confidence=None) -> None:
        stamp = self.get_clock().now().to_msg()
        mesh_msg = fill_mesh(ProxyMesh(), proxy.mesh)
        if vertex_confidence is not None:
            mesh_msg.vertex_confidence = float32_field(vertex_confidence)
        mesh_msg.header.frame_id, mesh_msg.header.stamp = self.frame_id, stamp
        mesh_msg.source, mesh_msg.level = proxy.source, LEVELS[proxy.level]
        mesh_msg.origin_latitude, mesh_msg.origin_longitude, mesh_msg.origin_altitude = (
            float(v) for v in proxy.origin)
        samples_msg = SamplePoints()
        samples_msg.header = mesh_msg.header
        samples_msg.positions = float32_field(proxy.samples.positions)
        samples_msg.normals = float32_field(proxy.samples.normals)
        self.mesh_pub.publish(mesh_msg)
        self.samples_pub.publish(samples_msg)
        self.markers_pub.publish(self.markers(proxy, mesh_msg.header))

    def markers(self, proxy: Proxy, header) -> MarkerArray:
        """The proxy as a grey triangle list and its samples as blue points."""
        surface = Marker(header=header, ns="proxy", id=0, type=Marker.TRIANGLE_LIST,
                         action=Marker.ADD)
        surface.pose.orientation.w = 1.0
        surface.scale.x = surface.scale.y = surface.scale.z = 1.0
        surface.color = ColorRGBA(r=0.7, g=0.7, b=0.7, a=1.0)
        surface.points = [Point(x=float(x), y=float(y), z=float(z))
                          for x, y, z in proxy.mesh.triangles.reshape(-1, 3)]
        samples = Marker(header=header, ns="proxy_samples", id=1, type=Marker.POINTS,
                         action=Marker.ADD)
        samples.pose.orientation.w = 1.0
        samples.scale.x = samples.scale.y = 0.5
        samples.color = ColorRGBA(r=0.1, g=0.4, b=0.9, a=1.0)
        step = max(1, len(proxy.samples) // max(1, self.max_marker_points))
        samples.points = [Point(x=float(x), y=float(y), z=float(z))
                          for x, y, z in proxy.samples.positions[::step]]
        return MarkerArray(markers=[surface, samples])

    def _on_reload(self, request, response):
        response.success, response.message = self.build()
        return response


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)  # recon_core.node_signals
    node = ProxyBuilderNode()
    executor = MultiThreadedExecutor(num_threads=2)  # the stream goes on during a ~/build
    executor.add_node(node)
    try:
        spin_until_signalled(executor)
    except ExternalShutdownException:
        pass
    finally:
        rclpy.try_shutdown()  # first, as rclpy's own handler does
        executor.shutdown()
        node.destroy_node()


if __name__ == "__main__":
    main()
