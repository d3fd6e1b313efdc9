"""sim_camera in its own process, tailing a real simulated vehicle's capture log over a real
MAVLink flight: every photo comes back as an image, a camera_info and a pose on one stamp, at
the photo's true pose, rendered like the simulation lab renders the same block; faults in the
log are counted and the stream goes on."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
from ros_helpers import DEN_HAAG, NodeProcess, wait_for

from recon_core.flight.mavlink_client import MissionClient, free_udp_port
from recon_core.flight.mission import MissionWaypoint, waypoints_to_raw_items
from recon_core.flight.vehicle_sim import SimulatedVehicle
from recon_core.geometry.frames import (
    enu_to_geodetic,
    geodetic_to_enu,
    gimbal_to_optical,
    quat_xyzw_to_matrix,
)
from recon_core.msgconv import camera_from_camera_info
from recon_core.sim.dataset import load_sim_scene
from recon_core.sim.inflight_camera import CaptureLogTail
from recon_core.sim.planner_eval import PlannerEvalConfig, scene_spec
from recon_core.sim.render import RenderConfig, Renderer

CROP_SIZE = 40.0
SPEEDUP = 40.0
VIEWPOINTS = [  # east, north, altitude above home, gimbal pitch, camera heading
    (-15.0, -15.0, 45.0, -60.0, 45.0),
    (15.0, -15.0, 45.0, -60.0, 315.0),
    (15.0, 15.0, 50.0, -45.0, 225.0),
    (0.0, 0.0, 55.0, -90.0, 0.0),
]


def pixels_of(image) -> np.ndarray:
    return np.frombuffer(bytes(image.data), np.uint8).reshape(image.height, image.width, 3)


def rotation_of(pose) -> np.ndarray:
    q = pose.pose.orientation
    return quat_xyzw_to_matrix([q.x, q.y, q.z, q.w])


def true_pose(photo: dict, origin) -> tuple[np.ndarray, np.ndarray]:
    """Where the vehicle says the photo was taken, in map: its position and optical frame."""
    position = geodetic_to_enu(np.array([photo["latitude_deg"], photo["longitude_deg"],
                                         photo["absolute_altitude_m"]]), origin)
    return position, gimbal_to_optical(photo["gimbal_yaw_deg"], photo["gimbal_pitch_deg"])


def test_capture_log_tail_keeps_a_partial_line_and_counts_corrupt_ones(tmp_path):
    log = tmp_path / "captures.jsonl"
    tail = CaptureLogTail(log)
    assert tail.poll() == []  # the vehicle has not started yet
    log.write_text('{"photo_index": 0}\n{"photo_ind')
    assert tail.poll() == [{"photo_index": 0}]
    with open(log, "a") as handle:
        handle.write('ex": 1}\n{not json\n[1, 2]\n\n')
    assert tail.poll() == [{"photo_index": 1}] and tail.skipped == 2
    assert tail.poll() == []
    log.write_text('{"photo_index": 0}\n')  # a restarted vehicle truncates its log
    assert tail.poll() == [{"photo_index": 0}] and tail.skipped == 2


@pytest.mark.timeout(120)
def test_each_photo_of_a_flight_is_published_at_its_true_pose(ros_context, tmp_path):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    spec = scene_spec(str(DEN_HAAG), crop_size=CROP_SIZE)
    lab = PlannerEvalConfig(scene=spec).sim
    scene = load_sim_scene(spec)
    capture_log = tmp_path / "captures.jsonl"
    camera_node = NodeProcess("sim_camera_node.node", tmp_path / "sim_camera.log", {
        "capture_log": str(capture_log), "crop_size": CROP_SIZE, "poll_period_s": 0.1})
    node = rclpy.create_node("sim_camera_test_listener")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    home = tuple(float(v) for v in enu_to_geodetic([0.0, 0.0, scene.ground_z], scene.origin))
    port = free_udp_port()
    vehicle = SimulatedVehicle(port, home=home, speed_m_s=10.0, speedup=SPEEDUP, capture_log=capture_log)
    received = {"image": [], "info": [], "pose": [], "status": []}

    def spin_until(condition, timeout_s: float, what):
        wait_for(lambda: (executor.spin_once(timeout_sec=0.05), condition())[1], timeout_s, what,
                 camera_node)

    try:
        stream = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        subscriptions = [
            node.create_subscription(Image, "/inflight/camera/image_raw", received["image"].append, stream),
            node.create_subscription(CameraInfo, "/inflight/camera/camera_info", received["info"].append,
                                     stream),
            node.create_subscription(PoseStamped, "/inflight/camera/pose", received["pose"].append, stream)]
        node.create_subscription(String, "/sim_camera/status",
                                 lambda m: received["status"].append(json.loads(m.data)), latched)
        spin_until(lambda: received["status"] and all(s.get_publisher_count() for s in subscriptions),
                   60.0, "sim_camera's publishers")

        vehicle.start()
        waypoints = []
        for east, north, altitude, pitch, heading in VIEWPOINTS:
            latitude, longitude, _ = enu_to_geodetic([east, north, scene.ground_z + altitude], scene.origin)
            waypoints.append(MissionWaypoint(float(latitude), float(longitude), altitude, 10.0, pitch,
                                             heading))
        with MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
            client.connect()
            client.upload(waypoints_to_raw_items(waypoints))
            client.start()
            spin_until(client.is_finished, 30.0, "the mission flown")
        photos = vehicle.photo_log
        assert len(photos) == len(VIEWPOINTS)
        spin_until(lambda: min(len(received[k]) for k in ("image", "info", "pose")) >= len(photos), 30.0,
                   lambda: f"a message on each topic per photo ({received['status'][-1:]})")
        spin_until(lambda: received["status"][-1]["rendered"] == len(photos), 5.0, "the status")
        assert received["status"][-1] == {"rendered": len(photos), "failed": 0, "skipped_lines": 0}

        stamps = []
        for photo, image, info, pose in zip(photos, received["image"], received["info"], received["pose"],
                                            strict=True):
            stamp = (image.header.stamp.sec, image.header.stamp.nanosec)
            assert (info.header.stamp.sec, info.header.stamp.nanosec) == stamp
            assert (pose.header.stamp.sec, pose.header.stamp.nanosec) == stamp
            stamps.append(stamp)
            assert pose.header.frame_id == "map"
            position, rotation = true_pose(photo, scene.origin)
            at = pose.pose.position
            assert np.allclose([at.x, at.y, at.z], position, atol=1e-3, rtol=0.0)
            assert np.allclose(rotation_of(pose), rotation, atol=1e-6)
            assert (image.width, image.height, image.encoding) == (lab.camera.width, lab.camera.height,
                                                                   "rgb8")
            assert pixels_of(image).std() > 5.0  # a picture of the block, not a constant frame
            camera = camera_from_camera_info(info)
            assert (camera.fx, camera.fy, camera.cx, camera.cy) == pytest.approx(
                (lab.camera.fx, lab.camera.fy, lab.camera.cx, lab.camera.cy))
            assert list(info.d) == [0.0] * 5
        assert stamps == sorted(set(stamps))
        first, second = (pixels_of(image).astype(int) for image in received["image"][:2])
        assert np.abs(first - second).mean() > 5.0
        # The lab's render of the same block at the last photo's true pose.
        reference = Renderer(scene, RenderConfig(texture_seed=lab.seed)).render(
            *true_pose(photos[-1], scene.origin), lab.camera).image
        assert np.abs(pixels_of(received["image"][len(photos) - 1]).astype(int) - reference).mean() < 0.5

        # Faults: a corrupt line is skipped and a line without a pose fails; the next photo
        # still comes through.
        next_photo = {**photos[0], "gimbal_yaw_deg": 90.0, "photo_index": len(photos) + 1}
        with open(capture_log, "a") as handle:
            handle.write('{"latitude_deg": 52.1, "longitu\n')
            handle.write(json.dumps({"photo_index": len(photos)}) + "\n")
            handle.write(json.dumps(next_photo) + "\n")
        # The small messages may come before the large image: wait for all of them.
        spin_until(lambda: min(len(received[k]) for k in ("image", "info", "pose")) > len(photos)
                   and received["status"][-1]["rendered"] > len(photos), 20.0, "the photo after the faults")
        assert received["status"][-1] == {"rendered": len(photos) + 1, "failed": 1, "skipped_lines": 1}
        assert len(received["image"]) == len(received["pose"]) == len(photos) + 1
        assert np.allclose(rotation_of(received["pose"][-1]), true_pose(next_photo, scene.origin)[1],
                           atol=1e-6)
    finally:
        vehicle.stop()
        executor.shutdown()
        node.destroy_node()
        assert camera_node.stop(sig=signal.SIGINT) == 0, camera_node.output()
