"""Simulated acquisitions: grids, orbits, perturbed plans and plan files, all safe."""

import numpy as np
import pytest

from recon_core.geometry.camera import CameraModel
from recon_core.geometry.views_io import save_views
from recon_core.sim.scenes import generate_scene
from recon_core.sim.trajectories import TRAJECTORIES, TrajectorySpec, make_trajectory

CAMERA = CameraModel.from_hfov(400, 300, 70.0)


@pytest.fixture(scope="module")
def scene():
    return generate_scene("campus", 1, 100.0)


def test_oblique_grid_has_nadirs_and_obliques_at_the_pitch_and_nadir_grid_only_nadirs(scene):
    oblique = make_trajectory(scene, CAMERA, TrajectorySpec("o", "oblique", altitude=50.0, pitch_deg=40.0))
    pitch = np.degrees(np.arcsin(-oblique.optical_axes[:, 2]))
    assert np.isclose(pitch, 90.0, atol=1e-6).sum() > 0
    assert np.isclose(pitch, 40.0, atol=1e-6).sum() == 4 * np.isclose(pitch, 90.0, atol=1e-6).sum()
    nadir = make_trajectory(scene, CAMERA, TrajectorySpec("n", "nadir", altitude=50.0))
    assert np.allclose(nadir.optical_axes, [0.0, 0.0, -1.0])
    assert 0 < len(nadir) < len(oblique) / 4
    assert np.allclose(oblique.positions[:, 2], 50.0) and np.allclose(nadir.positions[:, 2], 50.0)


def test_orbit_views_look_at_the_scene_centre(scene):
    spec = TrajectorySpec("orbit", "orbit", altitude=60.0, orbit_views=24, orbit_rings=2)
    views = make_trajectory(scene, CAMERA, spec)
    assert len(views) <= 48 and len(views) > 40  # a few may be unsafe
    xmin, ymin, xmax, ymax = scene.extent
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2, scene.ground_z])
    to_centre = centre - views.positions
    to_centre /= np.linalg.norm(to_centre, axis=1, keepdims=True)
    assert np.allclose(np.einsum("ij,ij->i", to_centre, views.optical_axes), 1.0)
    assert set(np.round(views.positions[:, 2], 6)) == {60.0, 36.0}


def test_perturbed_plan_moves_views_by_the_requested_amount(scene):
    base = make_trajectory(scene, CAMERA, TrajectorySpec("b", "oblique", altitude=60.0, margin_m=10.0))
    moved = make_trajectory(scene, CAMERA, TrajectorySpec("p", "perturbed", altitude=60.0, margin_m=10.0,
                                                          perturb_position_m=2.0, seed=3))
    assert abs(len(moved) - len(base)) <= 0.05 * len(base)
    # View by view against the grid it perturbs (before the safety filter, which drops some).
    spec = TrajectorySpec("p", "perturbed", altitude=60.0, margin_m=10.0, perturb_position_m=2.0,
                          perturb_angle_deg=5.0, seed=3)
    grid = TRAJECTORIES["oblique"](scene, CAMERA, spec)
    jittered = TRAJECTORIES["perturbed"](scene, CAMERA, spec)
    assert len(grid) == len(jittered) > 100
    np.testing.assert_allclose(np.std(jittered.positions - grid.positions, axis=0), 2.0, rtol=0.15)

    def heading_and_pitch(views):
        axes = views.optical_axes
        return np.degrees(np.arctan2(axes[:, 0], axes[:, 1])), np.degrees(np.arcsin(axes[:, 2]))

    oblique = grid.optical_axes[:, 2] > -0.99  # a nadir view has no heading
    (h0, p0), (h1, p1) = heading_and_pitch(grid), heading_and_pitch(jittered)
    heading_offset = (h1 - h0 + 180.0) % 360.0 - 180.0
    assert np.std(heading_offset[oblique]) == pytest.approx(5.0, rel=0.15)
    assert np.std((p1 - p0)[oblique]) == pytest.approx(5.0, rel=0.15)


@pytest.mark.parametrize("kind", ["oblique", "orbit", "perturbed"])
def test_every_view_is_safe_against_the_true_scene(scene, kind):
    """At 20 m over the campus (roofs up to 19 m) some of the plan's views are too near a
    building: exactly those go (clearance measured here with libigl, not the checker's
    trimesh query)."""
    import igl

    spec = TrajectorySpec(kind, kind, altitude=20.0, margin_m=10.0)
    planned = TRAJECTORIES[kind](scene, CAMERA, spec)
    views = make_trajectory(scene, CAMERA, spec, min_clearance_m=5.0)
    squared, _, _ = igl.point_mesh_squared_distance(planned.positions, scene.mesh.vertices,
                                                   scene.mesh.faces.astype(np.int64))
    too_near = (np.sqrt(squared) < 5.0) | (planned.positions[:, 2] < scene.ground_z + 5.0)
    assert too_near.any() and not too_near.all()  # the filter has something to do
    kept = {tuple(p) for p in np.round(views.positions, 6)}
    assert not kept & {tuple(p) for p in np.round(planned.positions[too_near], 6)}
    assert len(views) == (~too_near).sum()


def test_plan_files_and_bad_kinds(scene, tmp_path):
    plan = make_trajectory(scene, CAMERA, TrajectorySpec("n", "nadir", altitude=50.0))
    save_views(tmp_path / "plan.json", plan)
    loaded = make_trajectory(scene, CAMERA, TrajectorySpec("plan", "file", path=str(tmp_path / "plan.json")))
    assert np.allclose(loaded.positions, plan.positions, atol=1e-5)
    with pytest.raises(ValueError, match="needs a path"):
        make_trajectory(scene, CAMERA, TrajectorySpec("plan", "file"))
    with pytest.raises(ValueError, match="unknown trajectory kind 'spiral'"):
        make_trajectory(scene, CAMERA, TrajectorySpec("s", "spiral"))
