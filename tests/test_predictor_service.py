"""recon_predictor as a separate process, called over real DDS from this one."""

import math

import numpy as np
import pytest
from ros_helpers import DEN_HAAG, NodeProcess, wait_for

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.msgconv import fill_camera, float32_field

CAMERA = CameraModel.from_hfov(800, 600, 70.0)


@pytest.fixture(scope="module")
def predictor(ros_context, tmp_path_factory):
    import rclpy

    from recon_interfaces.srv import PredictReconstructability

    log = tmp_path_factory.mktemp("predictor") / "recon_predictor.log"
    server = NodeProcess("recon_predictor_node.node", log, {
        "proxy_path": str(DEN_HAAG), "crop_size": 120.0, "sample_spacing": 4.0,
        "max_points": 5000, "max_views": 200})
    node = rclpy.create_node("predictor_test_client")
    client = node.create_client(PredictReconstructability, "/recon_predictor/predict")
    wait_for(lambda: client.wait_for_service(timeout_sec=0.2), 60.0, "the predict service",
             server)
    wait_for(lambda: "sample points" in server.output(), 60.0, "the proxy to load", server)

    def call(**fields):
        request = PredictReconstructability.Request()
        request.predictor = fields.pop("predictor", "smith")
        fill_camera(request.camera, fields.pop("camera", CAMERA))
        for name, value in fields.items():
            scalar = name in ("use_images", "max_range")
            setattr(request, name, value if scalar else float32_field(value))
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=60.0)
        assert future.done(), "no answer within 60 s"
        return future.result()

    yield call, PredictReconstructability.Response, server
    node.destroy_node()
    assert server.stop() == 0 or server.process.returncode in (-15,), server.output()


def oblique_views():
    positions, rotations = [], []
    for x in (-40.0, 0.0, 40.0):
        for y in (-40.0, 0.0, 40.0):
            for heading, pitch in ((0, -90), (0, -45), (90, -45), (180, -45), (270, -45)):
                positions.append([x, y, 70.0])
                rotations.append(gimbal_to_optical(heading, pitch))
    views = ViewSet(np.array(positions), np.array(rotations), CAMERA)
    return views.positions, views.quaternions


def test_proxy_samples_smith_and_visible_count(predictor):
    call, Response, _ = predictor
    positions, quats = oblique_views()
    smith = call(predictor="smith", view_positions=positions, view_orientations=quats)
    assert smith.error_code == Response.OK, smith.message
    count = call(predictor="visible_count", view_positions=positions, view_orientations=quats)
    assert count.error_code == Response.OK, count.message
    values = np.asarray(smith.reconstructability)
    views_seen = np.asarray(count.visible_views)
    assert len(values) == len(views_seen) == len(smith.points) // 3 > 100
    np.testing.assert_array_equal(np.asarray(count.reconstructability), views_seen)
    assert (views_seen > 0).mean() > 0.5 and values.max() > 0
    assert np.all(values[views_seen < 2] == 0)  # no pair, no reconstructability
    assert smith.compute_time_s > 0


def test_explicit_points_and_max_range(predictor):
    call, Response, _ = predictor
    positions, quats = oblique_views()
    # Three nadir views 350 m above the points, beyond the server's default range (120 m).
    high = ViewSet(np.array([[0.0, 0.0, 400.0], [30.0, 0.0, 400.0], [0.0, 30.0, 400.0]]),
                   np.array([gimbal_to_optical(0, -90)] * 3), CAMERA)
    positions = np.concatenate([positions, high.positions])
    quats = np.concatenate([quats, high.quaternions])
    # Above the roofs and below the grid: its nearest view is 20-25 m away, the farthest ~80 m.
    points = [[0.0, 0.0, 50.0], [5.0, 5.0, 45.0]]
    normals = [[0, 0, 1], [0, 0, 1]]

    def seen(max_range):
        result = call(predictor="visible_count", points=points, normals=normals,
                      view_positions=positions, view_orientations=quats, max_range=max_range)
        assert result.error_code == Response.OK, result.message
        assert len(result.reconstructability) == 2
        return np.asarray(result.visible_views)

    far, default, middle, near = seen(1000.0), seen(0.0), seen(40.0), seen(10.0)
    assert list(far - default) == [3, 3]  # only a range past the default reaches the high views
    assert np.all(default > middle) and np.all(middle > 0)
    assert list(near) == [0, 0]


def test_each_answer_is_published_as_a_point_cloud(predictor):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    call, Response, _ = predictor
    positions, quats = oblique_views()
    answer = call(predictor="smith", view_positions=positions, view_orientations=quats)
    assert answer.error_code == Response.OK, answer.message
    node = rclpy.create_node("cloud_listener")
    clouds = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(PointCloud2, "/recon_predictor/cloud", clouds.append, latched)
    # Its own executor: the global one may still hold nodes of earlier test modules.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        wait_for(lambda: executor.spin_once(timeout_sec=0.1) or clouds, 20.0, "the cloud")
    finally:
        executor.shutdown()
        node.destroy_node()
    cloud = clouds[-1]
    assert cloud.header.frame_id == "map"
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "reconstructability"]
    data = np.frombuffer(bytes(cloud.data), np.float32).reshape(cloud.width, 4)
    np.testing.assert_allclose(data[:, 3], np.asarray(answer.reconstructability), rtol=1e-6)
    np.testing.assert_allclose(data[:, :3].ravel(), np.asarray(answer.points), rtol=1e-6)


@pytest.mark.parametrize("fields, code_name", [
    (dict(predictor="nope"), "UNKNOWN_PREDICTOR"),
    (dict(points=[1.0, 2.0]), "INVALID_REQUEST"),
    (dict(points=[[0, 0, 0]], normals=[[0, 0, 0]]), "INVALID_REQUEST"),
    (dict(points=[[0, 0, math.nan]], normals=[[0, 0, 1]]), "INVALID_REQUEST"),
    (dict(view_positions=[], view_orientations=[]), "INVALID_REQUEST"),
    (dict(max_range=-5.0), "INVALID_REQUEST"),
    (dict(camera="zero focal"), "INVALID_REQUEST"),
    (dict(points=np.zeros((6000, 3)), normals=np.tile([0, 0, 1.0], (6000, 1))), "TOO_LARGE"),
    (dict(view_positions=np.zeros((201, 3)), view_orientations=np.tile([0, 0, 0, 1.0], (201, 1))),
     "TOO_LARGE"),  # over max_views
    (dict(use_images=True), "INVALID_REQUEST"),  # smith takes no images
    (dict(predictor="learned", use_images=True), "MODEL_UNAVAILABLE"),  # no pre-flight here
])
def test_bad_requests_answered_with_codes(predictor, fields, code_name):
    call, Response, server = predictor
    positions, quats = oblique_views()
    request = dict(view_positions=positions, view_orientations=quats) | fields
    if request.get("camera") == "zero focal":
        request["camera"] = type("Cam", (), dict(width=800, height=600, fx=0.0, fy=0.0,
                                                 cx=400.0, cy=300.0, distortion=()))()
    result = call(**request)
    assert result.error_code == getattr(Response, code_name), result.message
    assert result.message
    assert server.process.poll() is None  # still serving


def test_error_codes_match_the_core():
    from recon_core.errors import PredictionErrorCode
    from recon_interfaces.srv import PredictReconstructability
    for code in PredictionErrorCode:
        assert getattr(PredictReconstructability.Response, code.name) == code.value



def test_unusable_proxies_are_refused_and_the_server_stays_up(isolated_ros, tmp_path):
    """An empty proxy, and one too large to sample, replace the proxy the server held:
    requests get NO_PROXY with the reason (answering on the old one would predict for a stale
    scene); the process keeps serving and takes a usable proxy afterwards. (On a DDS domain of
    its own: the module's server must not receive these proxies.)"""
    import rclpy
    import trimesh
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from recon_core.msgconv import fill_mesh
    from recon_interfaces.msg import ProxyMesh
    from recon_interfaces.srv import PredictReconstructability

    server = NodeProcess("recon_predictor_node.node", tmp_path / "recon_predictor.log",
                         {"sample_spacing": 1.0})
    node = rclpy.create_node("predictor_refusal_client", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    publisher = node.create_publisher(ProxyMesh, "/proxy/mesh", latched)
    client = node.create_client(PredictReconstructability, "/recon_predictor/predict")
    try:
        wait_for(lambda: client.wait_for_service(timeout_sec=0.2), 60.0, "the predict service",
                 server)
        positions, quats = oblique_views()

        def call():
            request = PredictReconstructability.Request(predictor="visible_count")
            fill_camera(request.camera, CAMERA)
            request.view_positions = float32_field(positions)
            request.view_orientations = float32_field(quats)
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=60.0)
            assert future.done(), "no answer within 60 s"
            return future.result()

        usable = fill_mesh(ProxyMesh(), trimesh.creation.box((60, 60, 1)))
        huge = fill_mesh(ProxyMesh(), trimesh.creation.box((1500, 1500, 1)))  # ~4.5 M points at 1 m
        for k, (unusable, words) in enumerate(((ProxyMesh(), "whole triangles"),
                                               (huge, "over the limit"))):
            publisher.publish(usable)
            wait_for(lambda k=k: server.output().count("sample points") == k + 1, 30.0,  # taken in
                     "the usable proxy", server)
            assert call().error_code == PredictReconstructability.Response.OK
            publisher.publish(unusable)
            wait_for(lambda k=k: server.output().count("refusing the proxy") == k + 1, 60.0,
                     "the refusal", server)
            answer = call()
            assert answer.error_code == PredictReconstructability.Response.NO_PROXY, answer.message
            assert words in answer.message
            assert server.process.poll() is None  # still serving
    finally:
        executor.shutdown()
        node.destroy_node()
        assert server.stop() == 0 or server.process.returncode in (-15,), server.output()


@pytest.mark.parametrize("damage, words", [("missing", "does not exist"), ("truncated", "truncated"),
                                           ("feature_version", "feature version")])
def test_unusable_weights_are_answered_with_a_code_and_the_server_stays_up(isolated_ros, tmp_path,
                                                                           damage, words):
    """A weights file that is missing, cut short or of another feature version: `learned` is
    answered MODEL_UNAVAILABLE with the reason, and the heuristics keep being served."""
    import rclpy
    import torch
    import trimesh
    from rclpy.executors import SingleThreadedExecutor

    from recon_core.prediction.models import SHIPPED_WEIGHTS
    from recon_interfaces.srv import PredictReconstructability

    weights = tmp_path / "learned.pt"
    if damage == "truncated":
        weights.write_bytes(SHIPPED_WEIGHTS.read_bytes()[:4096])
    elif damage == "feature_version":
        torch.save(torch.load(SHIPPED_WEIGHTS, weights_only=True) | {"feature_version": 1}, weights)
    trimesh.creation.box((60, 60, 10)).export(tmp_path / "proxy.ply")
    server = NodeProcess("recon_predictor_node.node", tmp_path / "recon_predictor.log",
                         {"proxy_path": str(tmp_path / "proxy.ply"), "sample_spacing": 4.0,
                          "weights": str(weights)})
    node = rclpy.create_node("predictor_weights_client", context=isolated_ros)
    executor = SingleThreadedExecutor(context=isolated_ros)
    executor.add_node(node)
    client = node.create_client(PredictReconstructability, "/recon_predictor/predict")
    try:
        wait_for(lambda: client.wait_for_service(timeout_sec=0.2), 60.0, "the predict service",
                 server)
        wait_for(lambda: "sample points" in server.output(), 60.0, "the proxy to load", server)
        positions, quats = oblique_views()

        def call(predictor):
            request = PredictReconstructability.Request(predictor=predictor)
            fill_camera(request.camera, CAMERA)
            request.view_positions = float32_field(positions)
            request.view_orientations = float32_field(quats)
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=60.0)
            assert future.done(), "no answer within 60 s"
            return future.result()

        # Said at start, before any request: the default predictor's weights are read then.
        assert "default_predictor learned:" in server.output() and words in server.output()
        for name in ("learned", "learned", ""):  # again: the same answer, not a crash on a
            answer = call(name)                 # half-made predictor; "": the default, learned
            assert answer.error_code == PredictReconstructability.Response.MODEL_UNAVAILABLE, answer.message
            assert words in answer.message and str(weights) in answer.message
        assert call("smith").error_code == PredictReconstructability.Response.OK
        assert server.process.poll() is None  # still serving
    finally:
        executor.shutdown()
        node.destroy_node()
        assert server.stop() == 0 or server.process.returncode in (-15,), server.output()
