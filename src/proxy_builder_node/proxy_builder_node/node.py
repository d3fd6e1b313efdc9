"""proxy_builder: publishes the scene proxy and its sample points, latched.

Topics: /proxy/mesh (ProxyMesh), /proxy/samples (SamplePoints), /proxy/markers (MarkerArray
for RViz), all RELIABLE + TRANSIENT_LOCAL so late joiners get the current proxy.
Service ~/reload (std_srvs/Trigger) rebuilds from the configured source.
"""

from __future__ import annotations

import rclpy
from geometry_msgs.msg import Point
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from recon_core.geometry.meshes import SceneLoadError
from recon_core.geometry.proxy import LEVELS, Proxy, proxy_from_file
from recon_core.msgconv import fill_mesh, float32_field
from recon_interfaces.msg import ProxyMesh, SamplePoints

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ProxyBuilderNode(Node):
    def __init__(self):
        super().__init__("proxy_builder")
        p = self.declare_parameter
        self.source = p("source", "file").value
        self.source_path = p("source_path", "").value
        self.crop_size = p("crop_size", 0.0).value
        self.crop = list(p("crop", [0.0, 0.0, 0.0, 0.0]).value)
        self.level = p("level", "").value
        self.sample_spacing = p("sample_spacing", 2.0).value
        self.sample_seed = p("sample_seed", 0).value
        self.frame_id = p("frame_id", "map").value
        self.max_marker_points = p("max_marker_points", 20000).value

        self.mesh_pub = self.create_publisher(ProxyMesh, "/proxy/mesh", LATCHED)
        self.samples_pub = self.create_publisher(SamplePoints, "/proxy/samples", LATCHED)
        self.markers_pub = self.create_publisher(MarkerArray, "/proxy/markers", LATCHED)
        self.create_service(Trigger, "~/reload", self._on_reload)
        ok, message = self.build()
        (self.get_logger().info if ok else self.get_logger().error)(message)

    def build(self) -> tuple[bool, str]:
        if self.source != "file":
            return False, (f"source {self.source!r} is not available yet; use source:=file "
                           "(pre-flight image streams are planned)")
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

    def publish(self, proxy: Proxy) -> None:
        stamp = self.get_clock().now().to_msg()
        mesh_msg = fill_mesh(ProxyMesh(), proxy.mesh)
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
    rclpy.init(args=args)
    node = ProxyBuilderNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
