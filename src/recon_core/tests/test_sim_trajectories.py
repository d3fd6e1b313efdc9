"""Simulated acquisitions: grids, orbits, perturbed plans and plan files, all safe."""

import numpy as np
import pytest
import trimesh

from recon_core.geometry.camera import CameraModel
from recon_core.geometry.views_io import save_views
from recon_core.sim.scenes import generate_scene
from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

CAMERA = CameraModel.from_hfov(400, 300, 70.0)


@pytest.fixture(scope="module")
def scene():
    return generate_scene("campus", 1, 100.0)


def clearance(scene, positions):
    return trimesh.proximity.ProximityQuery(scene.mesh).on_surface(positions)[1]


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
    offsets = moved.positions[:, 2] - 60.0
    assert np.std(offsets) == pytest.approx(2.0, rel=0.15)


@pytest.mark.parametrize("kind", ["oblique", "orbit", "perturbed"])
def test_every_view_is_safe_against_the_true_scene(scene, kind):
    views = make_trajectory(scene, CAMERA, TrajectorySpec(kind, kind, altitude=30.0, margin_m=10.0),
                            min_clearance_m=5.0)
    assert len(views) > 0
    assert clearance(scene, views.positions).min() >= 5.0
    assert (views.positions[:, 2] >= scene.ground_z + 5.0).all()


def test_plan_files_and_bad_kinds(scene, tmp_path):
    plan = make_trajectory(scene, CAMERA, TrajectorySpec("n", "nadir", altitude=50.0))
    save_views(tmp_path / "plan.json", plan)
    loaded = make_trajectory(scene, CAMERA, TrajectorySpec("plan", "file", path=str(tmp_path / "plan.json")))
    assert np.allclose(loaded.positions, plan.positions, atol=1e-5)
    with pytest.raises(ValueError, match="needs a path"):
        make_trajectory(scene, CAMERA, TrajectorySpec("plan", "file"))
    with pytest.raises(ValueError, match="unknown trajectory kind 'spiral'"):
        make_trajectory(scene, CAMERA, TrajectorySpec("s", "spiral"))
