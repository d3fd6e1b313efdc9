"""Ground-truth labels on geometry whose answers are known by construction."""

import numpy as np
import pytest
import trimesh
from helpers import touching_houses_on_terrain

from recon_core.geometry.visibility import RayCaster
from recon_core.sim.labels import (
    ACCURACY_FLOOR_M,
    accuracy_target,
    completeness_target,
    evaluate,
    sky_exposed,
)


def test_accuracy_is_the_exact_distance_to_the_true_surface():
    box = trimesh.creation.box(extents=(10.0, 10.0, 10.0))  # faces at +-5
    rng = np.random.default_rng(0)
    grid = np.arange(-4.0, 4.5, 1.0)  # samples 1 m apart, further than any offset
    on_top = np.array([[x, y, 5.0] for x in grid for y in grid])
    n = len(on_top)
    offsets = rng.uniform(-0.3, 0.3, n)
    near_top = on_top + np.outer(offsets, [0.0, 0.0, 1.0])
    corner = np.array([[6.0, 6.0, 6.0]])  # nearest surface point is the corner (5, 5, 5)
    truth = evaluate(np.vstack([near_top, corner]), box, on_top, threshold=0.1)
    assert np.allclose(truth.accuracy_m[:n], np.abs(offsets), atol=1e-9)
    assert np.isclose(truth.accuracy_m[n], np.sqrt(3.0))
    # completeness: each true sample's distance to the nearest reconstructed point
    assert np.allclose(truth.completeness_m, np.abs(offsets), atol=1e-9)
    assert np.isclose(truth.quality.recall, np.mean(np.abs(offsets) <= 0.1))
    far = evaluate(near_top, box, np.array([[0.0, 0.0, -5.0]]), max_completeness_m=1.0)
    assert np.isinf(far.completeness_m).all(), "no reconstructed point within the search radius"


def test_labels_rank_accurate_and_complete_regions_higher():
    proxy_points = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    reconstructed = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [10.1, 0.0, 0.0]])
    accuracy = np.array([0.01, 0.03, 0.2])
    target = accuracy_target(proxy_points, reconstructed, accuracy)
    assert np.isclose(target[0], 2 / 0.04) and np.isclose(target[1], 1 / 0.2)
    assert np.isnan(target[2]), "no reconstructed point within tau"
    assert np.isclose(accuracy_target(proxy_points[:1], proxy_points[:1], np.zeros(1))[0],
                      1 / ACCURACY_FLOOR_M)

    truth_samples = np.array([[0.0, 0.5, 0.0], [0.0, -0.5, 0.0], [10.0, 0.5, 0.0], [10.0, -0.5, 0.0]])
    completeness = np.array([0.01, 0.02, 0.01, 0.5])
    covered = completeness_target(proxy_points, truth_samples, completeness, radius=1.0, threshold=0.05)
    assert np.allclose(covered, [1.0, 0.5, 0.0])


def test_surfaces_no_flight_can_see_are_not_truth_samples():
    """The shared wall and the terrain under the houses are hidden; roofs, outer walls, the
    alley and open ground are not."""
    points = np.array([
        [-5.0, 0.0, 10.0],   # west roof
        [-10.0, 0.0, 5.0],   # west outer wall
        [0.0, 0.0, 5.0],     # the shared wall (west house's side)
        [-5.0, 0.0, 0.0],    # terrain under the west house
        [-5.0, 6.0, 0.0],    # terrain in the alley
        [20.0, 20.0, 0.0],   # open terrain
    ])
    normals = np.array([[0, 0, 1], [-1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1.0]])
    exposed = sky_exposed(RayCaster(touching_houses_on_terrain()), points, normals)
    assert exposed.tolist() == [True, True, False, False, True, True]


def test_surfaces_facing_down_count_where_a_drone_level_with_them_sees_them():
    """A cantilevered upper floor (soffit 6 m up, 4 m out) is seen from a drone beside and
    below it; a slab 1 m over the ground hides its underside; walls and roofs still count."""
    ground = trimesh.creation.box(extents=(80.0, 80.0, 0.2))
    ground.apply_translation([0.0, 0.0, -0.1])
    lower = trimesh.creation.box(extents=(10.0, 10.0, 6.0))
    lower.apply_translation([0.0, 0.0, 3.0])
    upper = trimesh.creation.box(extents=(18.0, 10.0, 4.0))  # 4 m overhang east and west
    upper.apply_translation([0.0, 0.0, 8.0])
    slab = trimesh.creation.box(extents=(6.0, 6.0, 0.2))
    slab.apply_translation([25.0, 25.0, 1.1])  # underside at 1 m
    caster = RayCaster(trimesh.util.concatenate([ground, lower, upper, slab]))
    points = np.array([[7.0, 0.0, 6.0],     # soffit of the overhang
                       [25.0, 25.0, 1.0],   # underside of the low slab
                       [9.0, 0.0, 8.0],     # end wall of the overhang
                       [0.0, 0.0, 10.0]])   # roof
    normals = np.array([[0, 0, -1], [0, 0, -1], [1, 0, 0], [0, 0, 1.0]])
    assert sky_exposed(caster, points, normals).tolist() == [True, False, True, True]


def test_alignment_recovers_a_georeferencing_error_despite_outliers():
    """Samples of a box-and-ground scene moved by a known similarity (what GNSS centres do to
    a flight), plus 5 % blunders: the fit undoes the move and reports it."""
    from recon_core.sim.labels import align_to_truth

    ground = trimesh.creation.box(extents=(60.0, 60.0, 0.2))
    ground.apply_translation([0.0, 0.0, -0.1])
    house = trimesh.creation.box(extents=(12.0, 8.0, 9.0))
    house.apply_translation([5.0, -3.0, 4.5])
    gable = trimesh.creation.box(extents=(6.0, 6.0, 14.0))
    gable.apply_translation([-12.0, 10.0, 7.0])
    truth = trimesh.util.concatenate([ground, house, gable])
    rng = np.random.default_rng(1)
    points, _ = trimesh.sample.sample_surface(truth, 20000, seed=2)
    points = points + rng.normal(0.0, 0.02, points.shape)  # stereo noise
    angle = np.radians(0.3)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = 1.002 * points @ rotation.T + np.array([0.12, -0.08, -0.18])
    blunders = rng.uniform([-30, -30, 0], [30, 30, 15], (1000, 3))
    cloud = np.vstack([moved, blunders])
    alignment = align_to_truth(cloud, truth)
    residual = np.linalg.norm(alignment.apply(moved) - points, axis=1)
    assert np.median(residual) < 0.01, np.median(residual)
    assert abs(alignment.scale * 1.002 - 1.0) < 5e-4
    assert abs(alignment.rotation_deg - 0.3) < 0.05
    assert alignment.rms_after_m < 0.5 * alignment.rms_before_m
    assert alignment.model == "similarity"
    before = evaluate(cloud, truth, points[::5], threshold=0.05).quality.precision
    after = evaluate(alignment.apply(cloud), truth, points[::5], threshold=0.05).quality.precision
    assert before < 0.5 < 0.9 < after, (before, after)


def test_a_few_hundred_roof_points_are_aligned_by_a_translation_not_collapsed():
    """A sparse plan's cloud (126 points near one roof level) fixes neither its scale nor its
    rotation: the similarity fit drifts (it once shrank the cloud to a point, which lies on
    the surface everywhere), so a translation is fitted instead, and it recovers a known
    vertical shift exactly."""
    from pathlib import Path

    from recon_core.sim.dataset import SceneSpec, load_sim_scene
    from recon_core.sim.labels import align_to_truth

    cloud = np.loadtxt(Path(__file__).parent / "data" / "sparse_roof_cloud.xyz")
    scene = load_sim_scene(SceneSpec("residential_0", "residential", seed=0, size_m=60.0))
    alignment = align_to_truth(cloud, scene.mesh)
    assert alignment.model == "translation" and alignment.iterations > 0, alignment
    assert alignment.rms_after_m < 0.75 * alignment.rms_before_m, alignment
    aligned = alignment.apply(cloud)
    assert np.ptp(aligned, axis=0) == pytest.approx(np.ptp(cloud, axis=0))
    # The roof fixes the height: the same cloud 0.3 m higher lands in the same place.
    raised = align_to_truth(cloud + [0.0, 0.0, 0.3], scene.mesh).apply(cloud + [0.0, 0.0, 0.3])
    assert np.abs(raised - aligned)[:, 2].max() < 0.01
    too_few = align_to_truth(cloud[:40], scene.mesh)  # under 50 points nothing is fitted
    assert too_few.model == "none" and np.array_equal(too_few.apply(cloud[:40]), cloud[:40])


def test_a_mostly_flat_dense_cloud_whose_similarity_drifts_is_aligned_by_a_translation():
    """2,000 points of the dense cloud of a 20-view nadir plan (320 x 240 images, 40 m up) over
    the 60 m residential_0 scene: ground and two roof levels, 4 cm from the truth (median) as
    reconstructed. The similarity fit slides and shrinks it (scale 0.91, 2 m along the ground
    in the planner evaluation's flight), past any georeferencing error: the translation that
    replaces it moves it by centimetres."""
    from pathlib import Path

    from recon_core.sim.dataset import SceneSpec, load_sim_scene
    from recon_core.sim.labels import ALIGN_MAX_SCALE_ERROR, _point_to_plane_icp, align_to_truth

    cloud = np.loadtxt(Path(__file__).parent / "data" / "flat_nadir_dense_cloud.xyz")
    scene = load_sim_scene(SceneSpec("residential_0", "residential", seed=0, size_m=60.0))
    drifted = _point_to_plane_icp(cloud, scene.mesh, 30, 2.5, 2, "similarity")
    assert abs(drifted.scale - 1.0) > ALIGN_MAX_SCALE_ERROR, drifted  # what the guard is for
    alignment = align_to_truth(cloud, scene.mesh)
    assert alignment.model == "translation" and alignment.scale == 1.0
    assert np.linalg.norm(alignment.offset_m) < 0.1, alignment
