import math

import numpy as np
import pytest
from helpers import views_looking_at

from recon_core.geometry.camera import ViewSet
from recon_core.prediction.features import (
    DISTANCE_SCALE_M,
    FEATURE_NAMES,
    point_view_features,
    tangent_frame,
)


def features_of(normal, view_positions, point=(0.0, 0.0, 0.0)):
    views = views_looking_at(view_positions, np.asarray(point, float))
    index = np.arange(len(views))
    normals = np.tile(np.asarray(normal, float) / np.linalg.norm(normal), (len(views), 1))
    return point_view_features(np.tile(point, (len(views), 1)), normals, views, index, index)


def tilted(degrees: float, towards=(1.0, 0.0)):
    t = math.radians(degrees)
    return [math.sin(t) * towards[0], math.sin(t) * towards[1], math.cos(t)]


def test_hand_computed_case_on_a_roof():
    # A view 30 m away, 60 deg from the normal, towards North, looking at the point.
    position = [0.0, 30 * math.sin(math.radians(60)), 30 * math.cos(math.radians(60))]
    f = dict(zip(FEATURE_NAMES, features_of([0, 0, 1], [position])[0], strict=True))
    assert f["tangent_x"] == pytest.approx(0.0, abs=1e-6)         # East component
    assert f["tangent_y"] == pytest.approx(math.sin(math.radians(60)))  # North component
    assert f["normal_cos"] == pytest.approx(0.5)
    assert f["up"] == pytest.approx(0.5)
    assert f["distance"] == pytest.approx(30 / DISTANCE_SCALE_M)
    assert f["image_radius"] == pytest.approx(0.0, abs=1e-6)      # on the optical axis


def test_image_radius_is_one_in_the_image_corner():
    views = views_looking_at([[0.0, 0.0, 10.0]], [0.0, 0.0, 0.0])
    camera = views.camera
    corner_in_camera = np.array([camera.width / (2 * camera.fx), camera.height / (2 * camera.fy),
                                 1.0]) * 10.0
    point = views.positions[0] + views.rotations[0] @ corner_in_camera
    f = point_view_features(point[None], np.array([[0.0, 0.0, 1.0]]), views, np.array([0]),
                            np.array([0]))
    assert f[0, FEATURE_NAMES.index("image_radius")] == pytest.approx(1.0, abs=1e-5)
    half_way = views.positions[0] + views.rotations[0] @ (corner_in_camera * [0.5, 0.5, 1.0])
    f = point_view_features(half_way[None], np.array([[0.0, 0.0, 1.0]]), views, np.array([0]),
                            np.array([0]))
    assert f[0, FEATURE_NAMES.index("image_radius")] == pytest.approx(0.5, abs=1e-5)


@pytest.mark.parametrize("towards", [(1.0, 0.0), (0.0, 1.0), (-0.6, 0.8)])
def test_features_are_continuous_across_a_near_horizontal_normal(towards):
    """The v1 frame (t1 = up x n) turned by 180 deg between a +0.5 and a -0.5 deg tilt."""
    ring = [[30 * math.cos(a), 30 * math.sin(a), 25.0] for a in np.linspace(0, 2 * math.pi, 13)]
    plus = features_of(tilted(0.5, towards), ring)
    minus = features_of(tilted(-0.5, towards), ring)
    flat = features_of([0, 0, 1], ring)
    assert np.abs(plus - minus).max() < 0.03
    assert np.abs(plus - flat).max() < 0.015


def test_features_are_continuous_on_walls_and_pitched_roofs():
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(200, 3))
    normals[:, 2] = np.abs(normals[:, 2]) - 0.3  # walls, roofs and some overhangs
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    nudged = normals + 0.005 * rng.normal(size=normals.shape)
    nudged /= np.linalg.norm(nudged, axis=1, keepdims=True)
    t1, t2 = tangent_frame(normals)
    s1, s2 = tangent_frame(nudged)
    np.testing.assert_allclose(np.cross(t1, t2), normals, atol=1e-9)  # right-handed, on n
    step = np.linalg.norm(nudged - normals, axis=1)
    jump = np.maximum(np.linalg.norm(s1 - t1, axis=1), np.linalg.norm(s2 - t2, axis=1))
    assert np.all(jump < 4 * step)


def test_no_angle_wraps_when_the_view_crosses_behind_the_azimuth_origin():
    """v1 encoded the azimuth as an angle over pi: -1 and +1 for two views 1 deg apart."""
    views = [[30 * math.cos(math.radians(a)), 30 * math.sin(math.radians(a)), 20.0]
             for a in (179.5, -179.5)]
    f = features_of([0, 0, 1], views)
    assert np.abs(f[0] - f[1]).max() < 0.02


def test_a_yaw_rotation_of_the_scene_rotates_only_the_tangent_pair():
    rng = np.random.default_rng(0)
    normal = np.array([0.6, 0.2, 0.77])
    normal /= np.linalg.norm(normal)
    positions = rng.uniform([-40, -40, 20], [40, 40, 60], size=(8, 3))
    f = features_of(normal, positions)
    psi = math.radians(70)
    yaw = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0],
                    [0, 0, 1]])
    g = features_of(yaw @ normal, positions @ yaw.T)
    np.testing.assert_allclose(g[:, 2:], f[:, 2:], atol=1e-5)
    np.testing.assert_allclose(g[:, :2], f[:, :2] @ yaw[:2, :2].T, atol=1e-5)


def test_distance_normalisation_and_downward_normals_are_finite():
    views = ViewSet(np.array([[0.0, 0.0, -120.0]]),
                    views_looking_at([[0.0, 0.0, -120.0]], [0.0, 0.0, 0.0]).rotations,
                    views_looking_at([[0.0, 0.0, 10.0]], [0, 0, 0]).camera)
    f = point_view_features(np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]), views,
                            np.array([0]), np.array([0]))
    assert np.all(np.isfinite(f))
    assert f[0, FEATURE_NAMES.index("distance")] == pytest.approx(1.0)
    assert f[0, FEATURE_NAMES.index("normal_cos")] == pytest.approx(1.0)
