"""The proxy from a pre-flight stream: rendered images and their poses, fed one message at a
time (shuffled, with faults), reconstructed by the real chain and meshed."""

import dataclasses

import numpy as np
import pytest
import trimesh

from recon_core.geometry.camera import CameraModel
from recon_core.photogrammetry.stream_proxy import StreamProxyBuilder, StreamProxyConfig
from recon_core.sim.render import Renderer
from recon_core.sim.scenes import generate_scene
from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

CAMERA = CameraModel.from_hfov(400, 300, 70.0)
PREFLIGHT = TrajectorySpec("preflight", "oblique", altitude=60.0, front_overlap=0.5,
                           side_overlap=0.5, margin_m=5.0)
PERIOD_S = 0.5
"""The simulated camera takes a picture every half second."""


@pytest.fixture(scope="module")
def preflight():
    """A 60 m residential scene and its rendered pre-flight, as raw rgb8 frames."""
    scene = generate_scene("residential", 0, size_m=60.0)
    views = make_trajectory(scene, CAMERA, PREFLIGHT)
    renderer = Renderer(scene)
    frames = [renderer.render(p, r, CAMERA).image for p, r in zip(views.positions, views.rotations)]
    return scene, views, frames


def test_stream_faults_are_counted_and_skipped(tmp_path, preflight):
    _, views, frames = preflight
    builder = StreamProxyBuilder(tmp_path, StreamProxyConfig(stamp_tolerance_s=0.02, max_lag_s=2.0))
    raw = frames[0].tobytes()
    assert builder.add_image(0.0, raw, 400, 300, "rgb8") is None  # held for the camera info
    assert builder.add_image(0.5, raw, 640, 480, "rgb8") is None
    assert builder.progress()["waiting_for_camera_info"] == 2 and builder.progress()["waiting_for_pose"] == 0
    builder.set_camera(CAMERA)  # the held images are taken now: one waits for its pose
    assert builder.progress()["waiting_for_camera_info"] == 0 and builder.progress()["waiting_for_pose"] == 1
    assert builder.add_image(1.0, raw, 400, 300, "16UC1") == "unsupported encoding"
    assert builder.add_image(1.0, raw[:-3], 400, 300, "rgb8") == "malformed image"
    assert builder.add_image(1.0, raw, 640, 480, "rgb8") == "image size differs from the camera info"
    builder.add_pose(1.0, [0.0, 0.0, np.nan], np.eye(3))  # NaN
    builder.add_pose(1.0, [0.0, 0.0, 60.0], 2 * np.eye(3))  # not a rotation
    assert builder.add_image(1.0, raw, 400, 300, "rgb8") is None
    assert builder.add_image(1.0, raw, 400, 300, "rgb8") == "duplicate stamp"
    builder.add_pose(1.01, views.positions[0], views.rotations[0])  # within 0.02 s
    assert builder.frames == 1
    assert builder.add_image(2.0, raw, 400, 300, "rgb8") is None  # its pose is 0.3 s away:
    builder.add_pose(2.3, views.positions[1], views.rotations[1])
    assert builder.add_image(5.0, raw, 400, 300, "rgb8") is None
    # Images 3 s on do not end the wait (poses may trail images); the pose stream does: at
    # 4.5 s it is over 2 s past the image at 2.0 s, and that one is given up.
    assert builder.progress()["waiting_for_pose"] == 2
    builder.add_pose(4.5, views.positions[2], views.rotations[2])
    assert builder.add_image(-2.0, raw, 400, 300, "bgr8") == "out of order"
    assert builder.frames == 1
    assert builder.skipped == {"unsupported encoding": 1, "malformed image": 1,
                               "image size differs from the camera info": 2, "malformed pose": 2,
                               "duplicate stamp": 1, "no pose within the tolerance": 2,
                               "out of order": 1}
    assert builder.progress()["waiting_for_pose"] == 1  # the image at 5 s
    with pytest.raises(ValueError, match="needs at least"):
        builder.build()


def test_a_distorted_camera_stream_is_undistorted_as_it_arrives(tmp_path, preflight):
    import cv2

    _, _, frames = preflight
    sharp = cv2.GaussianBlur(frames[0], (0, 0), 1.5)   # smooth: resampling twice stays close
    camera = CameraModel(CAMERA.width, CAMERA.height, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy,
                         (-0.25, 0.08, 1e-3, -1e-3))
    # What the lens makes of the pinhole image: pixel (u, v) of the raw image shows the
    # undistorted pixel OpenCV's undistortPoints gives for it.
    matrix = np.array([[camera.fx, 0, camera.cx - 0.5], [0, camera.fy, camera.cy - 0.5], [0, 0, 1]])
    grid = np.stack(np.meshgrid(np.arange(camera.width), np.arange(camera.height)), -1).astype(np.float32)
    source = cv2.undistortPoints(grid.reshape(-1, 1, 2), matrix, np.array(camera.distortion), P=matrix)
    source = source.reshape(camera.height, camera.width, 2)
    raw = cv2.remap(sharp, source[..., 0], source[..., 1], cv2.INTER_LINEAR)

    builder = StreamProxyBuilder(tmp_path)
    builder.set_camera(camera)
    assert builder.add_image(1.0, raw.tobytes(), camera.width, camera.height, "rgb8") is None
    (written,) = (tmp_path / "images").glob("*.png")
    back = cv2.imread(str(written))[..., ::-1].astype(float)
    inner = (slice(40, -40), slice(40, -40))     # the corners have no source pixels
    error = np.abs(back[inner] - sharp[inner]).mean()
    assert error < 2.0, error
    assert np.abs(raw[inner].astype(float) - sharp[inner]).mean() > 3 * error  # the lens showed


@pytest.mark.slow
def test_a_shuffled_stream_builds_a_proxy_close_to_the_true_scene(tmp_path, preflight):
    scene, views, frames = preflight
    builder = StreamProxyBuilder(tmp_path)
    builder.set_camera(CAMERA)
    rng = np.random.default_rng(0)
    messages = [("image", k * PERIOD_S, k) for k in range(len(frames))]
    messages += [("pose", k * PERIOD_S + 0.01, k) for k in range(len(frames))]  # 10 ms later
    order = np.argsort(np.array([m[1] for m in messages]) + rng.uniform(0, 1.0, len(messages)))
    for kind, stamp, k in (messages[i] for i in order):  # up to a second out of order
        if kind == "image":
            assert builder.add_image(stamp, frames[k].tobytes(), 400, 300, "rgb8") is None
            if k == 3:  # a camera driver hiccup: the same frame again
                assert builder.add_image(stamp, frames[k].tobytes(), 400, 300, "rgb8") == "duplicate stamp"
        else:
            builder.add_pose(stamp, views.positions[k], views.rotations[k])
    assert builder.frames == len(frames) and builder.skipped == {"duplicate stamp": 1}

    proxy = builder.build(ground_z=scene.ground_z)
    assert proxy.images_registered >= 0.9 * len(frames)
    # The frames it used, as a pre-flight folder the image branch reads: in stamp order, each
    # image with the pose streamed for it.
    from recon_core.prediction.image_branch import load_preflight_dir

    preflight = load_preflight_dir(proxy.preflight_dir)
    assert len(preflight.images) == proxy.images_used == len(frames)
    np.testing.assert_array_equal(preflight.images[5], frames[5])
    np.testing.assert_allclose(preflight.views.positions, views.positions, atol=1e-6)
    assert len(proxy.vertex_confidence) == len(proxy.mesh.vertices)
    assert 0 <= proxy.vertex_confidence.min() and proxy.vertex_confidence.max() == 1.0
    # The proxy's roofs lie on the true (pitched) roofs: distance from points on the proxy's
    # raised tops to the true scene, and from the true roofs back to the proxy.
    raised = scene.ground_z + 3.0
    tops = (proxy.mesh.face_normals[:, 2] > 0.9) & (proxy.mesh.triangles_center[:, 2] > raised)
    roof = trimesh.Trimesh(proxy.mesh.vertices, proxy.mesh.faces[tops])
    proxy_points = roof.sample(3000, seed=0)
    _, to_truth, _ = trimesh.proximity.closest_point(scene.mesh, proxy_points)
    true_tops = (scene.mesh.face_normals[:, 2] > 0.5) & (scene.mesh.triangles_center[:, 2] > raised)
    true_points = trimesh.Trimesh(scene.mesh.vertices, scene.mesh.faces[true_tops]).sample(3000, seed=0)
    _, to_proxy, _ = trimesh.proximity.closest_point(proxy.mesh, true_points)
    assert np.median(to_truth) < 1.0 and np.median(to_proxy) < 1.0, (np.median(to_truth),
                                                                      np.median(to_proxy))
    # It covers the cameras' box grown by extent_margin_m (and a height-field cell), not the
    # whole footprint of the images, which reaches farther.
    margin = builder.config.extent_margin_m + builder.config.cell_m
    low, high = views.positions[:, :2].min(axis=0) - margin, views.positions[:, :2].max(axis=0) + margin
    assert np.all(proxy.mesh.bounds[0, :2] >= low) and np.all(proxy.mesh.bounds[1, :2] <= high)

    # Given the area to map, it covers that area.
    area = (-20.0, -15.0, 20.0, 25.0)
    sparse = dataclasses.replace(builder.config.reconstruction, dense=False)  # faster, enough here
    builder.config = dataclasses.replace(builder.config, area_of_interest=area, reconstruction=sparse)
    bounds = builder.build(ground_z=scene.ground_z).mesh.bounds
    low, high, cell = np.array(area[:2]), np.array(area[2:]), builder.config.cell_m
    assert np.all(bounds[0, :2] >= low - cell) and np.all(bounds[1, :2] <= high + cell)
    assert np.all(bounds[0, :2] <= low + 2 * cell) and np.all(bounds[1, :2] >= high - 2 * cell)
