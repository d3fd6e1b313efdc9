import numpy as np
import trimesh
from helpers import ground_plane, views_looking_at, views_on_arc

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.geometry.visibility import (
    PointGrid,
    RayCaster,
    Visibility,
    VisibilityConfig,
    candidate_pairs,
    compute_visibility,
)

UP = np.array([[0.0, 0.0, 1.0]])


def test_box_occludes_view():
    scene = trimesh.util.concatenate([ground_plane(),
                                      trimesh.creation.box((10, 10, 20)).apply_translation([20, 0, 10])])
    point = np.array([[0.0, 0.0, 0.0]])
    views = views_looking_at([[40, 0, 10],     # behind the box: occluded
                              [-40, 0, 10],    # open side
                              [0, 40, 10]], point[0])
    vis = compute_visibility(point, UP, views, RayCaster(scene))
    assert vis.views_of(0).tolist() == [1, 2]


def test_range_image_and_facing_rules():
    caster = RayCaster(ground_plane())
    point = np.array([[0.0, 0.0, 0.0]])
    cam = CameraModel.from_hfov(800, 600, 60.0)
    views = ViewSet(
        np.array([[0, 0, 50], [0, 0, 150], [0, 0, 50], [0, 0, -30]], float),
        np.stack([gimbal_to_optical(0, -90), gimbal_to_optical(0, -90),
                  gimbal_to_optical(0, 0),      # looks at the horizon: point not in image
                  gimbal_to_optical(0, 90)]),   # below the surface, looking up at its back
        cam)
    vis = compute_visibility(point, UP, views, caster, VisibilityConfig(max_range=120.0))
    assert vis.views_of(0).tolist() == [0]
    both_sides = VisibilityConfig(max_range=200.0, front_facing_only=False)
    # From below, the plane itself is in the way once the offset lifts the ray origin above it.
    assert compute_visibility(point, UP, views, caster, both_sides).views_of(0).tolist() == [0, 1]


def test_matches_brute_force_trimesh_on_random_city():
    rng = np.random.default_rng(3)
    boxes = [trimesh.creation.box((rng.uniform(5, 15), rng.uniform(5, 15), h)).apply_translation(
        [x, y, h / 2]) for x, y, h in zip(rng.uniform(-60, 60, 12), rng.uniform(-60, 60, 12),
                                          rng.uniform(5, 30, 12))]
    scene = trimesh.util.concatenate([ground_plane()] + boxes)
    points, faces = trimesh.sample.sample_surface(scene, 300, seed=5)
    normals = scene.face_normals[faces]
    views = views_on_arc([0, 0, 0], 80.0, [0, 20, 40, 55], azimuth_deg=30.0)
    config = VisibilityConfig(max_range=500.0)
    vis = compute_visibility(points, normals, views, RayCaster(scene), config)

    # Reference: trimesh's own ray API, one pair at a time logic, no shared code path.
    expected = np.zeros((len(points), len(views)), bool)
    for j, (position, rotation) in enumerate(zip(views.positions, views.rotations)):
        cam_pts = (points - position) @ rotation
        _, inside = views.camera.project(cam_pts)
        facing = np.einsum("ij,ij->i", position - points, normals) > 0
        origins = points + config.occlusion_offset * normals
        to_view = position - origins
        dist = np.linalg.norm(to_view, axis=1)
        locations, ray_idx, _ = scene.ray.intersects_location(origins, to_view / dist[:, None])
        hit_dist = np.linalg.norm(locations - origins[ray_idx], axis=1)
        blocked = np.zeros(len(points), bool)
        blocked[ray_idx[hit_dist < dist[ray_idx]]] = True
        expected[:, j] = inside & facing & ~blocked
    got = np.zeros_like(expected)
    got[vis.point_index(), vis.view_index] = True
    assert expected.sum() > 100
    assert (got != expected).mean() < 0.01  # float32 vs float64 at grazing hits


def test_csr_from_pairs_and_counts():
    vis = Visibility.from_pairs([2, 0, 2, 2], [5, 1, 0, 3], num_points=4, num_views=6)
    assert vis.counts().tolist() == [1, 0, 3, 0]
    assert vis.views_of(2).tolist() == [0, 3, 5]
    assert vis.point_index().tolist() == [0, 2, 2, 2]


def test_csr_from_view_major_pairs_matches_any_order():
    rng = np.random.default_rng(7)
    point, view = rng.integers(0, 40, 500), rng.integers(0, 25, 500)  # with repeated pairs
    by_view = np.argsort(view, kind="stable")
    shuffled = Visibility.from_pairs(point, view, num_points=42, num_views=26)
    view_major = Visibility.from_pairs(point[by_view], view[by_view], num_points=42, num_views=26)
    assert np.array_equal(view_major.indptr, shuffled.indptr)
    assert np.array_equal(view_major.view_index, shuffled.view_index)
    assert view_major.indptr.dtype == np.int64 and view_major.view_index.dtype == np.int32
    empty = Visibility.from_pairs([], [], num_points=3, num_views=2)
    assert empty.counts().tolist() == [0, 0, 0] and len(empty.view_index) == 0


def test_the_point_grid_culls_no_pair_the_exact_tests_keep():
    rng = np.random.default_rng(11)
    points = rng.uniform([-150, -150, 0], [150, 150, 40], (4000, 3))
    normals = rng.normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    camera = CameraModel.from_hfov(640, 480, 70.0)
    positions = rng.uniform([-150, -150, 20], [150, 150, 90], (40, 3))
    rotations = np.stack([gimbal_to_optical(h, p) for h, p in zip(rng.uniform(0, 360, 40),
                                                                  rng.uniform(-90, 0, 40))])
    views = ViewSet(positions, rotations, camera)
    config = VisibilityConfig(max_range=80.0)
    # Reference: project every point into every view, no grid.
    expected = set()
    for j, (position, rotation) in enumerate(zip(positions, rotations)):
        _, inside = camera.project((points - position) @ rotation)
        near = np.linalg.norm(points - position, axis=1) <= config.max_range
        facing = np.einsum("ij,ij->i", position - points, normals) > 0
        expected |= {(int(i), j) for i in np.flatnonzero(inside & near & facing)}
    assert 500 < len(expected) < 40 * 4000 / 4   # the range and the frustum reject most pairs
    for cell_m in (0.5, 8.0, 1000.0):
        grid = PointGrid.build(points, cell_m)
        assert len(grid.points_of(np.arange(len(grid.centres)))) == len(points)
        point_idx, view_idx, *_ = candidate_pairs(points, normals, views, slice(0, len(views)),
                                                  config, grid)
        got = set(zip(point_idx.tolist(), view_idx.tolist()))
        assert len(got) == len(point_idx)                 # no pair twice
        assert len(got ^ expected) <= 0.002 * len(expected), cell_m  # float32 at the image edge
