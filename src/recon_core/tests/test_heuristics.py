import math

import numpy as np
import pytest
from helpers import ground_plane, views_on_arc

from recon_core.geometry.visibility import RayCaster, Visibility, compute_visibility
from recon_core.prediction.heuristics import SmithConfig, smith_reconstructability, visible_view_count

UP = np.array([[0.0, 0.0, 1.0]])
POINT = np.zeros((1, 3))


DEFAULTS = SmithConfig()


def smith_pair(alpha, d1, d2, cos1, cos2, c=DEFAULTS):
    """Smith et al. 2018 written out for one pair with the math module (independent of heuristics.py)."""
    w1 = 1 / (1 + math.exp(-c.k1 * (alpha - c.alpha1)))
    w2 = 1 - min(max(d1, d2) / c.dmax, 1)
    w3 = 1 - 1 / (1 + math.exp(-c.k3 * (alpha - c.alpha3)))
    return max(w1 * w2 * w3 * min(cos1, cos2), 0.0)


def predict(views):
    vis = compute_visibility(POINT, UP, views, RayCaster(ground_plane()))
    return smith_reconstructability(POINT, UP, views.positions, vis)[0], vis


def test_two_views_at_known_angles():
    views = views_on_arc([0, 0, 0], 30.0, [-15.0, 15.0])  # 30 deg triangulation angle
    value, vis = predict(views)
    assert vis.counts()[0] == 2
    cos15 = math.cos(math.radians(15))
    assert value == pytest.approx(smith_pair(math.radians(30), 30, 30, cos15, cos15), rel=1e-9)


def test_three_views_sum_over_pairs():
    views = views_on_arc([0, 0, 0], 40.0, [0.0, 20.0, 50.0])
    value, _ = predict(views)
    c = [math.cos(math.radians(a)) for a in (0, 20, 50)]
    expected = (smith_pair(math.radians(20), 40, 40, c[0], c[1])
                + smith_pair(math.radians(50), 40, 40, c[0], c[2])
                + smith_pair(math.radians(30), 40, 40, c[1], c[2]))
    assert value == pytest.approx(expected, rel=1e-9)


def test_far_views_and_single_view_give_zero():
    assert predict(views_on_arc([0, 0, 0], 30.0, [10.0]))[0] == 0.0
    views = views_on_arc([0, 0, 0], 119.0, [-15.0, 15.0])
    assert 0 < predict(views)[0] < 0.01  # w2 = 1 - 119/120


def test_vectorised_matches_loop_reference():
    rng = np.random.default_rng(11)
    num_points, num_views = 40, 25
    points = rng.uniform(-10, 10, (num_points, 3))
    normals = rng.normal(size=(num_points, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    views = rng.uniform(-80, 80, (num_views, 3))
    visible = rng.random((num_points, num_views)) < 0.4
    pi, vi = np.nonzero(visible)
    vis = Visibility.from_pairs(pi, vi, num_points, num_views)
    got = smith_reconstructability(points, normals, views, vis, SmithConfig(pair_batch=50))
    for i in range(num_points):
        seen = np.nonzero(visible[i])[0]
        total = 0.0
        for a in range(len(seen)):
            for b in range(a + 1, len(seen)):
                ua, ub = views[seen[a]] - points[i], views[seen[b]] - points[i]
                da, db = np.linalg.norm(ua), np.linalg.norm(ub)
                alpha = math.acos(np.clip(ua @ ub / (da * db), -1, 1))
                total += smith_pair(alpha, da, db, normals[i] @ ua / da, normals[i] @ ub / db)
        assert got[i] == pytest.approx(total, rel=1e-9, abs=1e-12)
    np.testing.assert_array_equal(visible_view_count(vis), visible.sum(axis=1))
