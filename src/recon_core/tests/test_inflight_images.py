"""The in-flight photo buffer: pairing by stamp in either order, its bounds, what it skips,
and joining the pre-flight images of the image branch."""

import numpy as np

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.prediction.image_branch import PreflightImages
from recon_core.prediction.inflight_images import InflightImages

CAMERA = CameraModel.from_hfov(8, 6, 70.0)
NADIR = gimbal_to_optical(0.0, -90.0)


def image(value: int, width: int = 8, height: int = 6) -> bytes:
    return np.full((height, width, 3), value, np.uint8).tobytes()


def preflight(count: int = 2) -> PreflightImages:
    views = ViewSet(np.array([[float(k), 0.0, 50.0] for k in range(count)]),
                    np.stack([NADIR] * count), CAMERA)
    return PreflightImages(views, [np.zeros((6, 8, 3), np.uint8)] * count)


def test_photos_pair_with_their_poses_in_either_order_and_join_the_preflight():
    buffer = InflightImages()
    buffer.add_image(20, image(7), 8, 6, "rgb8")
    buffer.add_pose(10, np.array([1.0, 2.0, 60.0]), NADIR)   # pose first
    bgr = np.zeros((6, 8, 3), np.uint8) + np.array([1, 2, 3], np.uint8)  # blue 1, green 2, red 3
    buffer.add_image(10, bgr.tobytes(), 8, 6, "bgr8")
    buffer.add_pose(20, np.array([5.0, 2.0, 60.0]), NADIR)   # image first
    buffer.add_pose(30, np.array([9.0, 2.0, 60.0]), NADIR)   # its image never comes
    assert len(buffer) == 2
    joined, count = buffer.join(preflight())
    assert count == 2 and len(joined.views) == 4
    # In stamp order, after the pre-flight images, the bgr8 image turned to RGB.
    np.testing.assert_allclose(joined.views.positions[2:, 0], [1.0, 5.0])
    assert joined.images[2][0, 0].tolist() == [3, 2, 1] and joined.images[3][0, 0].tolist() == [7, 7, 7]


def test_what_cannot_be_used_is_counted_and_the_buffer_stays_bounded():
    buffer = InflightImages(max_images=3, max_unpaired=2)
    buffer.add_image(1, image(1), 8, 6, "mono16")
    buffer.add_image(2, b"short", 8, 6, "rgb8")
    buffer.add_pose(3, np.array([np.nan, 0.0, 0.0]), NADIR)
    buffer.add_pose(4, np.zeros(3), 2.0 * NADIR)   # not a rotation
    for stamp in range(10, 16):
        buffer.add_image(stamp, image(stamp), 8, 6, "rgb8")
        buffer.add_pose(stamp, np.array([float(stamp), 0.0, 50.0]), NADIR)
    for stamp in range(100, 104):  # poses whose images never come
        buffer.add_pose(stamp, np.zeros(3), NADIR)
    assert len(buffer) == 3
    assert buffer.skipped == {"unsupported encoding": 1, "malformed image": 1, "malformed pose": 2,
                              "over max_images (oldest dropped)": 3,
                              "no partner with the same stamp": 2}
    joined, count = buffer.join(preflight())
    np.testing.assert_allclose(joined.views.positions[2:, 0], [13.0, 14.0, 15.0])  # the newest


def test_photos_of_another_camera_size_do_not_join():
    buffer = InflightImages()
    buffer.add_image(1, image(1, 10, 6), 10, 6, "rgb8")
    buffer.add_pose(1, np.zeros(3), NADIR)
    original = preflight()
    joined, count = buffer.join(original)
    assert count == 0 and joined is original
    assert buffer.join(None) == (None, 0)
