"""recon_predictor: serves ~/predict (PredictReconstructability) on the current proxy.

The proxy comes from the latched /proxy/mesh topic (and its samples from /proxy/samples), or
from the ``proxy_path`` parameter at start-up. Every request is validated by the core and
answered with an error code; the node never dies on a request. Each answered prediction is
also published, latched, as ~/reconstructability (ReconstructabilityMap) and ~/cloud
(sensor_msgs/PointCloud2 with fields x, y, z, reconstructability in frame map, for RViz).
"""

from __future__ import annotations

import time
import traceback

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2, PointField

from recon_core.errors import PredictionError
from recon_core.geometry.meshes import SceneLoadError, load_scene
from recon_core.geometry.sampling import SamplePoints as CoreSamples
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.visibility import VisibilityConfig
from recon_core.msgconv import camera_to_dict, float32_field, mesh_from_msg, read_flat, uint32_field
from recon_core.node_signals import spin_until_signalled
from recon_core.prediction.predictors import (
    PREDICTOR_OPTION_PARAMETERS,
    PREDICTORS,
    PredictionEngine,
    RequestLimits,
    default_predictor,
    options_from_parameters,
    parse_request,
)
from recon_interfaces.msg import ProxyMesh, ReconstructabilityMap, SamplePoints
from recon_interfaces.srv import PredictReconstructability

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


PARAMETER_DESCRIPTIONS = {
    "crop_size": "crop of the proxy file (m); 0 = whole",
    "default_predictor": "predictor for requests that leave theirs empty",
    "max_point_views": "most point-view pairs in one request",
    "max_points": "most points in one request",
    "max_range": "visibility range (m)",
    "max_range_limit": "largest max_range a request may ask (m)",
    "max_views": "most views in one request",
    "occlusion_offset": "occlusion ray offset from the surface (m)",
    "preflight_dir": "pre-flight folder (recorded.json + images/) for use_images; empty = none",
    "proxy_path": "proxy file to load when no /proxy/mesh arrives",
    "sample_seed": "seed of the sample points",
    "sample_spacing": "spacing of the proxy sample points (m)",
    **PREDICTOR_OPTION_PARAMETERS,
}
"""What each parameter means (its descriptor); config/*.yaml says more."""

class ReconPredictorNode(Node):
    def __init__(self):
        super().__init__("recon_predictor")
        def p(name, default):
            """Declared read-only with its description: the node reads it once at start, so a
            change at run time is refused with a reason instead of being ignored."""
            return self.declare_parameter(name, default, ParameterDescriptor(
                description=PARAMETER_DESCRIPTIONS[name], read_only=True))
        self.proxy_path = p("proxy_path", "").value
        self.crop_size = p("crop_size", 0.0).value
        self.sample_spacing = p("sample_spacing", 2.0).value
        self.sample_seed = p("sample_seed", 0).value
        limits = RequestLimits(
            max_points=p("max_points", RequestLimits.max_points).value,
            max_views=p("max_views", RequestLimits.max_views).value,
            max_point_views=p("max_point_views", RequestLimits.max_point_views).value,
            max_range_limit=p("max_range_limit", RequestLimits.max_range_limit).value)
        visibility = VisibilityConfig(max_range=p("max_range", 120.0).value,
                                      occlusion_offset=p("occlusion_offset", 0.05).value)
        try:
            options = options_from_parameters(lambda name, default: p(name, default).value)
        except ValueError as error:
            raise SystemExit(f"recon_predictor: {error}") from None
        self.default_predictor = p("default_predictor", "").value or default_predictor()
        if self.default_predictor not in PREDICTORS:
            raise SystemExit(f"recon_predictor: default_predictor {self.default_predictor!r} is "
                             f"not registered; registered: {sorted(PREDICTORS)}")
        self.engine = PredictionEngine(visibility=visibility, limits=limits, options=options)
        try:  # its weights read now: a bad file is said at start, not at the first request
            self.engine.predictor(self.default_predictor)
        except PredictionError as error:
            self.get_logger().error(f"default_predictor {self.default_predictor}: {error.message}; "
                                    f"requests for it are answered {error.code.name} (code "
                                    f"{int(error.code)}) until the file is fixed")
        preflight_dir = p("preflight_dir", "").value
        self.preflight = None
        if preflight_dir:
            from recon_core.prediction.image_branch import PreflightWatcher  # imports torch

            self.preflight = PreflightWatcher(preflight_dir)
            self._refresh_preflight()

        self.map_publisher = self.create_publisher(ReconstructabilityMap, "~/reconstructability",
                                                   LATCHED)
        self.cloud_publisher = self.create_publisher(PointCloud2, "~/cloud", LATCHED)
        self.create_subscription(ProxyMesh, "/proxy/mesh", self._on_proxy, LATCHED)
        self.create_subscription(SamplePoints, "/proxy/samples", self._on_samples, LATCHED)
        self.create_service(PredictReconstructability, "~/predict", self._on_predict)
        if self.proxy_path:
            self._load_proxy_file()
        self.get_logger().info(f"serving ~/predict with predictors {sorted(PREDICTORS)}")

    def _refresh_preflight(self) -> None:
        """Load preflight_dir when it appeared or was rewritten (checked at start and with each
        proxy: the stream builder rewrites its folder before it publishes a proxy)."""
        if self.preflight is None:
            return
        try:
            images = self.preflight.poll()
        except ValueError as error:
            self.get_logger().error(f"preflight_dir: {error}; keeping the images held before")
            return
        if images is None:
            if self.engine.preflight is None:
                self.get_logger().info(f"preflight_dir {self.preflight.directory} holds no "
                                       "pre-flight yet; looking again with each proxy")
            return
        self.engine.set_preflight(images)
        self.get_logger().info(f"{len(images.images)} pre-flight images from "
                               f"{self.preflight.directory} for use_images")

    def _load_proxy_file(self):
        try:
            scene = load_scene(self.proxy_path, crop_size=self.crop_size or None)
        except SceneLoadError as error:
            self.get_logger().error(f"proxy_path: {error}; waiting for /proxy/mesh instead")
            return
        self._set_proxy(scene.mesh, f"file {self.proxy_path}")

    def _set_proxy(self, mesh, source: str):
        try:
            samples = sample_surface(mesh, self.sample_spacing, seed=self.sample_seed)
        except ValueError as error:  # e.g. too large to sample at sample_spacing
            self._refuse_proxy(source, str(error))
            return
        self._refresh_preflight()
        self.engine.set_proxy(mesh, samples)
        self.get_logger().info(f"proxy from {source}: {len(mesh.faces)} faces, "
                               f"{len(samples)} sample points")

    def _refuse_proxy(self, source: str, reason: str):
        self.engine.refuse_proxy(f"{source}: {reason}")
        self.get_logger().error(f"refusing the proxy from {source}: {reason}; requests get "
                                "NO_PROXY until a usable proxy arrives")

    def _on_proxy(self, msg: ProxyMesh):
        source = f"/proxy/mesh ({msg.source or 'unnamed'})"
        try:
            mesh = mesh_from_msg(msg)
        except ValueError as error:  # empty or malformed
            self._refuse_proxy(source, str(error))
            return
        self._set_proxy(mesh, source)

    def _on_samples(self, msg: SamplePoints):
        positions, normals = read_flat(msg.positions, 3), read_flat(msg.normals, 3)
        if self.engine.mesh is None or positions.shape != normals.shape:
            self.get_logger().warn("ignoring /proxy/samples: no proxy yet or size mismatch")
            return
        self.engine.samples = CoreSamples(positions, normals, face_index=None)
        self.get_logger().info(f"{len(positions)} sample points from /proxy/samples")

    def _on_predict(self, request, response):
        started = time.perf_counter()
        try:
            points, normals, views, max_range = parse_request(
                request.points, request.normals, request.view_positions,
                request.view_orientations, camera_to_dict(request.camera), request.max_range,
                self.engine.limits)
            result = self.engine.predict(request.predictor or self.default_predictor, points,
                                         normals, views, max_range, use_images=request.use_images)
        except PredictionError as error:
            response.error_code, response.message = int(error.code), error.message
            self.get_logger().warn(f"rejected request: {error.message}")
            return response
        except Exception as error:  # the node must answer, whatever went wrong inside
            self.get_logger().error(f"prediction failed: {traceback.format_exc()}")
            response.error_code = PredictReconstructability.Response.INTERNAL_ERROR
            response.message = f"internal error: {error}"
            return response
        response.error_code = PredictReconstructability.Response.OK
        response.message = f"{len(result.values)} points, {len(views)} views, {result.predictor}" \
            + (f"; note: {result.note}" if result.note else "")
        response.points = float32_field(result.points)
        response.reconstructability = float32_field(result.values)
        response.visible_views = uint32_field(result.visible_views)
        response.compute_time_s = time.perf_counter() - started
        if self.context.ok():  # a request answered while the node shuts down publishes nothing
            self._publish_map(result, result.predictor)
        return response

    def _publish_map(self, result, predictor: str):
        msg = ReconstructabilityMap()
        msg.header.frame_id = "map"
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.points = float32_field(result.points)
        msg.values = float32_field(result.values)
        msg.predictor = predictor
        self.map_publisher.publish(msg)
        self.cloud_publisher.publish(point_cloud(msg.header, result.points, result.values))


def point_cloud(header, points, values) -> PointCloud2:
    """An unorganised PointCloud2 of float32 x, y, z, reconstructability."""
    names = ("x", "y", "z", "reconstructability")
    data = np.column_stack([np.asarray(points, np.float32), np.asarray(values, np.float32)])
    msg = PointCloud2(header=header, height=1, width=len(data), is_bigendian=False,
                      point_step=16, row_step=16 * len(data), is_dense=True)
    msg.fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, name in enumerate(names)]
    msg.data = np.ascontiguousarray(data).tobytes()
    return msg


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)  # recon_core.node_signals
    node = ReconPredictorNode()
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


if __name__ == "__main__":
    main()
