import math

import numpy as np
import pytest
from helpers import views_looking_at

from recon_core.prediction.features import FEATURE_NAMES, point_view_features, tangent_frame


def test_features_on_hand_computed_case():
    point, normal = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    # View 30 m away, 60 deg from the normal, towards North; it looks at the point.
    position = [0.0, 30 * math.sin(math.radians(60)), 30 * math.cos(math.radians(60))]
    views = views_looking_at([position], point[0])
    f = point_view_features(point, normal, views, np.array([0]), np.array([0]), max_distance=60.0)
    assert len(FEATURE_NAMES) == f.shape[1] == 5
    azimuth, elevation, distance, normal_angle, axis_angle = f[0]
    assert azimuth == pytest.approx(0.5)            # North = +90 deg from the East tangent
    assert elevation == pytest.approx(30 / 90)
    assert distance == pytest.approx(0.5)
    assert normal_angle == pytest.approx(60 / 90)
    assert axis_angle == pytest.approx(0.0, abs=1e-6)  # the point is on the optical axis


def test_axis_angle_for_off_centre_point_and_wall_frame():
    views = views_looking_at([[0.0, 0.0, 10.0]], [0.0, 0.0, 0.0])
    point = np.array([[10.0, 0.0, 0.0]])  # 45 deg off the optical axis
    f = point_view_features(point, np.array([[0.0, 0.0, 1.0]]), views, np.array([0]),
                            np.array([0]))
    assert f[0, 4] == pytest.approx(math.radians(45) / views.camera.half_diagonal_fov)
    t1, t2 = tangent_frame(np.array([[1.0, 0.0, 0.0]]))  # an East-facing wall
    np.testing.assert_allclose(t1, [[0, 1, 0]], atol=1e-12)  # horizontal tangent
    np.testing.assert_allclose(t2, [[0, 0, 1]], atol=1e-12)  # up the wall
