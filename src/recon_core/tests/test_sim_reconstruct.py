"""The photogrammetry chain on a small rendered scene, checked against the true mesh.

Errors are measured independently of the chain (distance to the true triangles), and the
assertions are directional where absolute numbers would depend on the machine's COLMAP build:
pose noise must show up in the cloud, nadir-only flights must miss facades.
"""

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from shapely.geometry import box

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical, look_at
from recon_core.photogrammetry.reconstruct import (
    Reconstruction,
    ReconstructionConfig,
    detect_sky,
    disparity_search,
    fuse_points,
    inside_extent,
    left_right_check,
    reconstruct,
    refine_disparity,
    robust_similarity,
    select_pairs,
    similarity_from_points,
    stereo_pair,
    tie_point_height_range,
)
from recon_core.sim import scenes
from recon_core.sim.render import POSE_NOISE_PRESETS, SKY, Renderer, perturb_poses

CAMERA = CameraModel.from_hfov(480, 360, 70.0)
NADIR = 6
OBLIQUES = 16
GNSS_SEED = 2
"""A GNSS draw whose georeferencing error is well above the reconstruction's own (checked)."""
"""The first NADIR views look straight down; then come obliques, then one lost view."""


def two_box_scene() -> scenes.SimScene:
    """60 m x 60 m of ground with a 20 m and a 15 m block: walls FACADE, tops ROOF."""
    buildings = [(box(-18, -10, -4, 6), 20.0), (box(6, -4, 18, 12), 15.0)]
    ground = scenes.ground_plane((-30, -30, 30, 30), max_edge=4.0, holes=[b for b, _ in buildings])
    meshes, materials = [ground], [np.full(len(ground.faces), scenes.GROUND)]
    for footprint, height in buildings:
        block = scenes.extrude(footprint, 0.0, height)
        meshes.append(block)
        materials.append(np.where(block.face_normals[:, 2] > 0.5, scenes.ROOF, scenes.FACADE))
    return scenes.SimScene("two_boxes", "test", 0, trimesh.util.concatenate(meshes),
                           np.concatenate(materials).astype(np.int8), buildings, scenes.DEFAULT_ORIGIN,
                           (-30.0, -30.0, 30.0, 30.0))


def flight() -> ViewSet:
    """6 nadir views at 45 m, 16 obliques on a 38 m ring at 40 m, and one view of the empty
    horizon that cannot register."""
    positions, rotations = [], []
    for x in (-15.0, 0.0, 15.0):
        for y in (-12.0, 8.0):
            positions.append([x, y, 45.0])
            rotations.append(gimbal_to_optical(0.0, -90.0))
    for azimuth in np.radians(np.linspace(20.0, 380.0, OBLIQUES, endpoint=False)):
        p = np.array([38 * np.sin(azimuth), 38 * np.cos(azimuth), 40.0])
        positions.append(p)
        rotations.append(look_at(p, [0.0, 0.0, 5.0]))
    positions.append([0.0, -45.0, 30.0])
    rotations.append(gimbal_to_optical(180.0, -5.0))  # looks away from the scene
    return ViewSet(np.array(positions), np.stack(rotations), CAMERA)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Renders the flight once (with camera degradations) and caches reconstructions."""
    folder = tmp_path_factory.mktemp("reconstruct")
    scene = two_box_scene()
    true = flight()
    renderer = Renderer(scene)
    rng = np.random.default_rng(0)
    paths, sky = [], []
    for i in range(len(true)):
        rendered = renderer.render(true.positions[i], true.rotations[i], CAMERA, rng)
        path = folder / f"view_{i:02d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(rendered.image, cv2.COLOR_RGB2BGR))
        paths.append(path)
        sky.append(rendered.face == SKY)
    cache = {}

    def run(noise: str, dense: bool = True, subset=None, seed: int = 1, masks: bool = False,
            dense_extent=None, **settings):
        key = (noise, dense, None if subset is None else tuple(subset), seed, masks, dense_extent,
               tuple(sorted(settings.items())))
        if key not in cache:
            recorded = perturb_poses(true, POSE_NOISE_PRESETS[noise], np.random.default_rng(seed))
            index = np.arange(len(true)) if subset is None else np.asarray(subset)
            result = reconstruct([paths[i] for i in index], recorded.subset(index),
                                 folder / f"work_{len(cache)}", ReconstructionConfig(dense=dense, **settings),
                                 sky_masks=[sky[i] for i in index] if masks else None,
                                 progress=noise == "rtk", dense_extent=dense_extent)
            cache[key] = result, recorded.subset(index)
        return cache[key]

    return {"scene": scene, "true": true, "paths": paths, "sky": sky, "run": run,
            "query": trimesh.proximity.ProximityQuery(scene.mesh)}


def surface_error(lab, points: np.ndarray, query=None, limit: int = 15000) -> np.ndarray:
    """Distance of (a random subset of) the points over the scene to the true triangles.

    The renderer continues the ground past the scene's edge, where there is no mesh to
    compare with: those points are left out."""
    points = np.asarray(points).reshape(-1, 3)
    xmin, ymin, xmax, ymax = lab["scene"].extent
    points = points[(points[:, 0] > xmin) & (points[:, 0] < xmax) & (points[:, 1] > ymin)
                    & (points[:, 1] < ymax)]
    if len(points) == 0:
        return np.array([np.inf])  # the cloud missed the scene altogether
    if len(points) > limit:
        points = points[np.random.default_rng(0).choice(len(points), limit, replace=False)]
    return np.abs((query or lab["query"]).signed_distance(points))


def facade_coverage(lab, points: np.ndarray, radius: float = 0.25) -> float:
    """Share of samples on the true walls with a reconstructed point within ``radius``."""
    scene = lab["scene"]
    walls = scene.mesh.submesh([scene.faces_of(scenes.FACADE)], append=True)
    samples, _ = trimesh.sample.sample_surface_even(walls, 3000, seed=0)
    if len(points) == 0:
        return 0.0
    distance, _ = cKDTree(points).query(samples)
    return float(np.mean(distance < radius))


# ------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------
def test_similarity_recovers_a_known_transform():
    rng = np.random.default_rng(3)
    src = rng.uniform(-50, 50, (20, 3))
    rotation = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    tgt = 1.7 * src @ rotation.T + [10.0, -4.0, 2.5]
    scale, r, t = similarity_from_points(src, tgt)
    assert scale == pytest.approx(1.7, rel=1e-9)
    assert np.allclose(r, rotation, atol=1e-9) and np.allclose(t, [10.0, -4.0, 2.5], atol=1e-7)
    # A reflection fits mirrored points better, but is not a rotation.
    _, r_mirror, _ = similarity_from_points(src, src * [1, 1, -1])
    assert np.linalg.det(r_mirror) == pytest.approx(1.0)
    # One GNSS outlier: the plain fit is pulled away, the robust one is not.
    bad = tgt.copy()
    bad[4] += [30.0, 0.0, 0.0]
    plain_scale = similarity_from_points(src, bad)[0]
    scale, r, t, inliers = robust_similarity(src, bad + rng.normal(0, 0.01, bad.shape))
    assert not inliers[4] and inliers.sum() == 19
    assert abs(scale - 1.7) < 1e-3 < abs(plain_scale - 1.7)
    with pytest.raises(ValueError):
        similarity_from_points(src[:2], tgt[:2])
    with pytest.raises(ValueError):
        similarity_from_points(np.outer(np.arange(5.0), [1, 2, 3]), tgt[:5])


def test_pairs_come_from_overlapping_frusta():
    positions = np.array([[0, 0, 50], [10, 0, 50], [200, 0, 50], [0, 0, 50]], float)
    rotations = np.stack([gimbal_to_optical(0, -90)] * 3 + [gimbal_to_optical(0, 0)])
    views = ViewSet(positions, rotations, CAMERA)
    # 0-1 overlap; 2 is too far; 3 looks at the horizon (axis 90 deg off).
    assert select_pairs(views) == [(0, 1)]
    crowded = ViewSet(np.array([[x, 0, 50] for x in range(8)], float),
                      np.stack([gimbal_to_optical(0, -90)] * 8), CAMERA)
    pairs = select_pairs(crowded, ReconstructionConfig(pair_max_partners=2, pair_wide_partners=0))
    assert (0, 1) in pairs and (0, 2) in pairs and (0, 7) not in pairs


def test_wide_angle_partners_link_facade_views_to_nadir_ones():
    # A nadir view and a view pitched 20 deg down (70 deg off its axis) whose ground points
    # are 10 m apart (0.2 footprint radii), and a second such view whose ground point lies
    # 1.7 radii from the nadir view's and 1.4 from the first facade view's: too far for a
    # wide partner, and, with the same axis as that view, for a close one.
    facade = gimbal_to_optical(90, -20)
    reach = 20 / np.tan(np.radians(20))  # horizontal distance to its ground point
    positions = np.array([[0, 0, 50], [10 - reach, 0, 20], [80 - reach, 0, 20]], float)
    views = ViewSet(positions, np.stack([gimbal_to_optical(0, -90), facade, facade]), CAMERA)
    assert select_pairs(views, ReconstructionConfig(pair_wide_partners=0)) == []
    assert select_pairs(views) == [(0, 1)]
    assert select_pairs(views, ReconstructionConfig(pair_wide_max_centre_distance=0.1)) == []


def test_each_image_takes_its_nearest_wide_partners_up_to_the_cap():
    # Ground points along x: nadir views at 0 and 35 m, facade views at 5 and -25 m. Each
    # view's nearest wide partner is the nadir view at 0 or the facade view at 5; only with
    # two partners each does the facade view at -25 m reach the nadir view at 35 m (60 m
    # apart, 1.3 radii).
    reach = 20 / np.tan(np.radians(20))
    positions = np.array([[0, 0, 50], [35, 0, 50], [5 - reach, 0, 20], [-25 - reach, 0, 20]], float)
    rotations = np.stack([gimbal_to_optical(0, -90)] * 2 + [gimbal_to_optical(90, -20)] * 2)
    views = ViewSet(positions, rotations, CAMERA)
    close = {(0, 1), (2, 3)}
    one = set(select_pairs(views, ReconstructionConfig(pair_wide_partners=1))) - close
    assert one == {(0, 2), (0, 3), (1, 2)}
    two = set(select_pairs(views, ReconstructionConfig(pair_wide_partners=2))) - close
    assert two == one | {(1, 3)}


def test_left_right_check_drops_inconsistent_pixels():
    left = np.full((4, 20), 5.0, np.float32)
    right = np.full((4, 20), 5.0, np.float32)
    right[1, 5] = 9.0  # pixel (1, 10) of the left image lands here: disagreement
    checked = left_right_check(left, right, 1.0, invalid=-1.0)
    assert checked[1, 10] == -1.0 and checked[2, 2] == -1.0  # x = 2 lands at -3: outside
    assert checked[0, 10] == 5.0 and np.count_nonzero(checked == 5.0) == 4 * 15 - 1


def test_disparity_refinement_recovers_a_fractional_shift():
    """A texture seen shifted by 10.3 px: from SGBM-like whole-pixel values the refinement
    finds the fraction (left x matches right x - d)."""
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0:120, 0:160].astype(float)
    waves = [(rng.uniform(-1.2, 1.2, 2), rng.uniform(0, 2 * np.pi)) for _ in range(40)]

    def texture(x):  # sinusoids: exact at any sub-pixel shift (no resampling of an image)
        return 128.0 + sum(8.0 * np.sin(k[0] * x + k[1] * ys + phase) for k, phase in waves)

    left = texture(xs)
    right = 0.9 * texture(xs + 10.3) + rng.normal(0, 1.0, xs.shape)  # exposure and sensor noise
    start = np.full(left.shape, 10.0, np.float32)
    start[60:, 80:] += 1.0  # a whole-pixel error the refinement must also absorb
    valid = np.ones(left.shape, bool)
    valid[:, :12] = False  # no match in the right image
    refined = refine_disparity(start, left.astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8), valid)
    inner = refined[15:-15, 25:-15]
    assert abs(np.median(inner) - 10.3) < 0.02 and np.percentile(np.abs(inner - 10.3), 90) < 0.1
    assert np.all(refined[:, :12] == start[:, :12])  # invalid pixels are left alone
    with pytest.raises(ValueError, match="odd"):
        refine_disparity(start, left, right, valid, window=8)


def _nadir_plane_pair(baseline: tuple[float, float]):
    """Two nadir views of textured ground 40 m below, ``baseline`` (x, y) apart, 400 x 300."""
    camera = CameraModel.from_hfov(400, 300, 70.0)
    ground = scenes.ground_plane((-80, -60, 80, 60), max_edge=8.0)
    materials = np.full(len(ground.faces), scenes.GROUND, np.int8)
    scene = scenes.SimScene("plane", "test", 0, ground, materials, [], scenes.DEFAULT_ORIGIN,
                            (-80.0, -60.0, 80.0, 60.0))
    renderer = Renderer(scene)
    views = ViewSet(np.array([[0.0, 0.0, 40.0], [baseline[0], baseline[1], 40.0]]),
                    np.stack([gimbal_to_optical(0.0, -90.0)] * 2), camera)
    images = []
    for k in range(2):
        rgb = renderer.render(views.positions[k], views.rotations[k], camera, np.random.default_rng(k)).image
        images.append((cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), np.zeros(rgb.shape[:2], bool)))
    return views, images


@pytest.mark.parametrize("baseline", [(17.0, 0.0), (0.0, 17.0)], ids=["along-rows", "along-columns"])
def test_dense_depth_of_a_fronto_parallel_plane_is_unbiased(baseline):
    """Two nadir views of textured ground 40 m below, 17 m apart: the true disparity is
    121.39 px everywhere, and SGBM alone puts every pixel at 121 (pixel locking), ~6 cm too
    deep. A half-pixel slip between the renderer's and OpenCV's pixel centres would show
    up here as well."""
    views, images = _nadir_plane_pair(baseline)
    camera = views.camera
    shared = np.column_stack([np.random.default_rng(0).uniform(-10, 10, (100, 2)), np.zeros(100)])
    errors = {}
    for window in (0, ReconstructionConfig().subpixel_window):
        points = stereo_pair(views, 0, 1, shared, *images, ReconstructionConfig(subpixel_window=window))
        assert len(points) > 0.5 * camera.width * camera.height
        errors[window] = points[:, 2]  # the plane is z = 0
    locked, refined = errors[0], errors[ReconstructionConfig().subpixel_window]
    print(f"plane depth error: SGBM mean {np.mean(locked):+.4f} m, refined mean {np.mean(refined):+.4f} "
          f"median |e| {np.median(np.abs(refined)):.4f} m")
    assert abs(np.mean(locked)) > 0.04  # the locking this test exists to catch
    assert abs(np.mean(refined)) < 0.01 and abs(np.median(refined)) < 0.01
    assert np.median(np.abs(refined)) < 0.03


def test_a_pair_whose_disparities_exceed_most_of_the_row_is_matched_where_it_overlaps():
    """42 m apart at 40 m: every disparity is ~300 px of a 400 px row, so the images overlap
    in a quarter of it. SGBM leaves the first minDisparity + numDisparities columns of a row
    unmatched, so this pair was skipped; searched from 0 on the right image moved by the
    range's start, its overlap is reconstructed, at the true depth."""
    views, images = _nadir_plane_pair((42.0, 0.0))
    camera = views.camera
    true_disparity = camera.fx * 42.0 / 40.0
    assert true_disparity > 0.7 * camera.width
    shared = np.column_stack([np.random.default_rng(0).uniform(17, 25, (100, 1)),
                              np.random.default_rng(1).uniform(-10, 10, (100, 1)), np.zeros(100)])
    points = stereo_pair(views, 0, 1, shared, *images, ReconstructionConfig())
    overlap = (camera.width - true_disparity) / camera.width
    print(f"overlap {overlap:.2f} of the image, matched {len(points) / (camera.width * camera.height):.2f}")
    assert len(points) > 0.6 * overlap * camera.width * camera.height
    assert np.median(np.abs(points[:, 2])) < 0.03  # the plane is z = 0
    assert (points[:, 0] > 42.0 - 30.0).all() and (points[:, 0] < 30.0).all()  # seen by both views


def test_a_disparity_search_wider_than_the_cap_keeps_the_tie_points_range():
    config = ReconstructionConfig()
    margin = config.disparity_margin_px
    tie = np.linspace(100.0, 200.0, 50)
    # within the cap: tie points and moved heights together, widened by the margin and 15 %
    low, num = disparity_search(tie, np.array([60.0, 240.0]), config)
    assert low == int(np.floor(np.percentile(np.r_[tie, 60, 240], 2) - margin - 0.15 * (
        np.percentile(np.r_[tie, 60, 240], 98) - np.percentile(np.r_[tie, 60, 240], 2))))
    assert num <= config.max_num_disparities and low + num >= 200
    # moved heights reaching 1000 px: the tie range is kept whole, the rest of the cap goes
    # mostly to the side that lacks more (here the high one)
    lifted = np.r_[np.full(20, 90.0), np.full(40, 1000.0)]
    low, num = disparity_search(tie, lifted, config)
    assert num == config.max_num_disparities
    tie_low = np.percentile(tie, 2) - margin - 0.15 * (np.percentile(tie, 98) - np.percentile(tie, 2))
    tie_high = np.percentile(tie, 98) + margin + 0.15 * (np.percentile(tie, 98) - np.percentile(tie, 2))
    assert low <= tie_low and low + num >= tie_high
    assert (tie_low - low) < (low + num - tie_high)
    # no tie points in range to keep: the union's start, capped
    assert disparity_search(np.zeros(0), np.array([0.0, 900.0]), config)[1] == config.max_num_disparities


def test_two_view_strays_do_not_set_the_dense_height_range():
    # Ground tie points, a few roof points 15 m up, and two-view strays far below the ground
    # (as near-parallel rays triangulate them on Den Haag flights).
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-50, 50, (2000, 2)), rng.uniform(0.0, 0.5, 2000)]
    roofs = np.c_[rng.uniform(-50, 50, (6, 2)), np.full(6, 15.0)]
    strays = np.c_[rng.uniform(-50, 50, (8, 2)), rng.uniform(-500, -60, 8)]
    points = np.concatenate([ground, roofs, strays])
    track = np.concatenate([rng.integers(2, 7, 2000), np.full(6, 3), np.full(8, 2)])
    low, high = tie_point_height_range(points, 3, track, min_track=3)
    assert 0.0 <= low < 0.5 and high == 15.0  # the roofs still count, the strays do not
    assert tie_point_height_range(points, 3)[0] < -60  # what every point alone gives
    few = np.full(len(points), 2)
    few[:5] = 3  # fewer long tracks than 2 x rank: every point counts again
    assert tie_point_height_range(points, 3, few, min_track=3) == tie_point_height_range(points, 3)


def test_fusion_keeps_points_two_pairs_agree_on():
    rng = np.random.default_rng(0)
    surface = rng.uniform(0, 1, (500, 3)) * [2.0, 2.0, 0.0]
    stray = np.array([[5.0, 5.0, 5.0]])
    points = np.concatenate([surface, surface + 0.01, stray])
    pairs = np.concatenate([np.zeros(500), np.ones(500), [1]]).astype(int)
    fused = fuse_points(points, pairs, ReconstructionConfig(voxel_size_m=0.05))
    assert len(fused) > 100 and np.all(fused[:, 2] < 0.02)  # stray point dropped
    single = fuse_points(points, pairs, ReconstructionConfig(min_pairs_per_point=1))
    assert np.any(single[:, 2] > 4.0)


def test_bad_input_is_rejected(tmp_path, lab):
    paths, true = lab["paths"], lab["true"]
    with pytest.raises(ValueError, match="at least 2"):
        reconstruct(paths[:1], true.subset([0]), tmp_path)
    with pytest.raises(ValueError, match="recorded poses"):
        reconstruct(paths[:3], true.subset([0, 1]), tmp_path)
    with pytest.raises(ValueError, match="missing"):
        reconstruct([paths[0], tmp_path / "nope.png"], true.subset([0, 1]), tmp_path)
    with pytest.raises(ValueError, match="sky masks"):
        reconstruct(paths[:2], true.subset([0, 1]), tmp_path, sky_masks=[np.zeros((2, 2), bool)] * 2)
    wrong_camera = ViewSet(true.positions[:2], true.rotations[:2], CameraModel.from_hfov(640, 480, 70.0))
    with pytest.raises(ValueError, match="camera model"):
        reconstruct(paths[:2], wrong_camera, tmp_path, ReconstructionConfig(dense=False))


def test_sky_detection_matches_rendered_sky(lab):
    sky = lab["sky"][-1]  # the view towards the horizon
    assert 0.05 < sky.mean() < 0.95
    image = cv2.imread(str(lab["paths"][-1]))
    found = detect_sky(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    iou = np.count_nonzero(found & sky) / np.count_nonzero(found | sky)
    print(f"sky IoU {iou:.3f}")
    assert iou > 0.8


# ------------------------------------------------------------------------------------------------
# The chain end to end
# ------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_rtk_flight_gives_accurate_sparse_and_dense_clouds(lab):
    result, recorded = lab["run"]("rtk")
    true = lab["true"]
    assert result.num_registered >= len(true) - 2
    assert not result.registered[-1], "the view of the empty horizon cannot register"
    assert np.allclose(result.views.positions[-1], recorded.positions[-1])
    assert set(result.timings) == {"features", "matching", "mapping", "triangulation", "bundle_adjustment",
                                   "dense"}
    sparse_error = surface_error(lab, result.sparse_points)
    dense_error = surface_error(lab, result.dense_points)
    print(f"rtk: {result.num_registered}/{len(true)} registered, sparse {len(result.sparse_points)} "
          f"median {np.median(sparse_error):.4f} m, dense {len(result.dense_points)} median "
          f"{np.median(dense_error):.4f} p90 {np.percentile(dense_error, 90):.4f} "
          f"p99 {np.percentile(dense_error, 99):.4f} m, timings "
          + ", ".join(f"{k} {v:.2f}s" for k, v in result.timings.items()))
    assert len(result.sparse_points) > 500
    n = len(result.sparse_points)
    assert len(result.sparse_track_length) == len(result.sparse_reprojection_error) == n
    assert result.sparse_track_length.min() >= 2 and np.median(result.sparse_reprojection_error) < 1.0
    assert np.median(sparse_error) < 0.05
    assert len(result.dense_points) > 20 * len(result.sparse_points)
    # Without sub-pixel refinement SGBM's pixel locking made it 0.06 m (0.03 m now)
    assert np.median(dense_error) < 0.045 and np.percentile(dense_error, 90) < 0.2
    assert np.percentile(dense_error, 99) < 0.6  # without the left-right check and the vote: ~3 m
    centre_error = np.linalg.norm(result.views.positions - true.positions, axis=1)[result.registered]
    assert np.median(centre_error) < 0.05


def test_a_model_under_the_share_is_mapped_again_with_the_next_seed(lab):
    enough, _ = lab["run"]("rtk")
    assert enough.stats["mapper_attempts"] >= 1 and "mapper_failed" not in enough.stats
    # The horizon view never registers, so no run can hold every image.
    never_enough, _ = lab["run"]("rtk", dense=False, mapper_min_model_share=1.0, mapper_attempts=2)
    assert never_enough.stats["mapper_attempts"] == 2 and never_enough.stats["mapper_failed"]
    assert never_enough.num_registered == 0 and len(never_enough.sparse_points) == 0


def test_dense_extent_crops_the_cloud_before_fusion(lab):
    full, _ = lab["run"]("rtk")
    extent = tuple(0.5 * np.asarray(lab["scene"].extent))  # the central quarter
    cropped, _ = lab["run"]("rtk", dense_extent=extent)
    inside = full.dense_points[inside_extent(full.dense_points, extent)]
    assert len(inside) < 0.9 * len(full.dense_points)  # the crop leaves out something
    assert inside_extent(cropped.dense_points, extent).all()
    # Fusion is local, so only the voxels on the border can differ (and COLMAP's threads
    # make two runs differ by ~0.01 %)
    assert abs(len(cropped.dense_points) - len(inside)) < 0.01 * len(inside)


@pytest.mark.slow
def test_pose_noise_shows_in_the_cloud_and_adjustment_reduces_it(lab):
    """With GNSS-grade poses the cloud is as good internally, but georeferenced only as well as
    the similarity fit to noisy centres: the cloud sits where that fit puts the true scene."""
    true = lab["true"]
    exact, _ = lab["run"]("none", dense=False)
    gnss, recorded = lab["run"]("gnss", dense=False, seed=GNSS_SEED)
    # Independent prediction: the similarity that takes the true centres to the recorded ones.
    scale, rotation, translation = similarity_from_points(true.positions[:-1], recorded.positions[:-1])
    moved = lab["scene"].mesh.copy()
    moved.vertices = scale * moved.vertices @ rotation.T + translation
    predicted_shift = np.linalg.norm(moved.vertices - lab["scene"].mesh.vertices, axis=1)
    assert np.median(predicted_shift) > 0.15, "this noise draw must move the model visibly"
    exact_error = np.median(surface_error(lab, exact.sparse_points))
    gnss_error = np.median(surface_error(lab, gnss.sparse_points))
    explained = np.median(surface_error(lab, gnss.sparse_points, trimesh.proximity.ProximityQuery(moved)))
    print(f"sparse median error: none {exact_error:.4f} m, gnss {gnss_error:.4f} m, "
          f"gnss against the predicted georeferencing {explained:.4f} m")
    assert exact_error < 0.04
    assert gnss_error > 2.5 * exact_error
    assert explained < 0.5 * gnss_error
    assert gnss.dense_points.shape == (0, 3) and gnss.timings["dense"] == 0.0
    # Bundle adjustment + georeferencing recover the poses better than the log had them.
    true = lab["true"]
    keep = gnss.registered
    recorded_error = np.linalg.norm(recorded.positions - true.positions, axis=1)[keep]
    refined_error = np.linalg.norm(gnss.views.positions - true.positions, axis=1)[keep]
    assert np.mean(refined_error) < 0.7 * np.mean(recorded_error)


@pytest.mark.slow
def test_position_priors_hold_exact_poses(lab):
    """A free adjustment moves exact cameras along the block's weak modes; priors with the
    log's (here zero) sigma keep them, and the cloud is no worse for it."""
    true = lab["true"]
    free, _ = lab["run"]("none", dense=False)
    held, _ = lab["run"]("none", dense=False, position_prior_sigma_m=(0.0, 0.0))
    keep = held.registered
    free_shift = np.linalg.norm(free.views.positions - true.positions, axis=1)[keep]
    held_shift = np.linalg.norm(held.views.positions - true.positions, axis=1)[keep]
    free_error = np.median(surface_error(lab, free.sparse_points))
    held_error = np.median(surface_error(lab, held.sparse_points))
    print(f"exact poses: centres moved {np.median(free_shift):.4f} m free, {np.median(held_shift):.4f} m "
          f"with priors; sparse median error {free_error:.4f} / {held_error:.4f} m")
    assert held.num_registered == free.num_registered
    assert np.median(held_shift) < 0.003 < np.median(free_shift)
    assert held_error < free_error + 0.002


@pytest.mark.slow
def test_single_strip_is_georeferenced_with_the_recorded_attitude(lab):
    """Three nadir views on one line: centres alone leave the roll about it to GNSS noise.

    (The remaining ~0.1 m is the flat-scene doming of a three-image strip, a real effect.)"""
    strip, _ = lab["run"]("rtk", dense=False, subset=[0, 2, 4])
    centres_only, _ = lab["run"]("rtk", dense=False, subset=[0, 2, 4], alignment_min_spread_ratio=0.0)
    assert strip.stats["alignment_used_attitude"] and not centres_only.stats["alignment_used_attitude"]
    assert strip.num_registered == 3
    strip_error = np.median(surface_error(lab, strip.sparse_points))
    print(f"strip: with attitude {strip_error:.3f} m, "
          f"centres only {np.median(surface_error(lab, centres_only.sparse_points)):.3f} m")
    assert strip_error < 0.25
    assert np.median(surface_error(lab, centres_only.sparse_points)) > 4 * strip_error


@pytest.mark.slow
def test_nadir_only_flight_misses_the_facades(lab):
    full, _ = lab["run"]("rtk")
    nadir, _ = lab["run"]("rtk", subset=range(NADIR), masks=True)  # the rendered sky, not detected
    full_coverage = facade_coverage(lab, full.dense_points)
    nadir_coverage = facade_coverage(lab, nadir.dense_points)
    print(f"facade coverage: full {full_coverage:.3f}, nadir only {nadir_coverage:.3f}")
    assert full_coverage > 0.35
    assert nadir_coverage < 0.25 * full_coverage


@pytest.mark.slow
def test_dense_search_reaches_roofs_the_tie_points_miss(lab):
    """A nadir pair whose shared tie points all lie on the ground (what a nadir flight gave:
    99 % of its tie points): searched only at their disparities, the 20 m roof is lost; with
    the heights the scene holds, it is reconstructed."""
    views, paths, sky = lab["true"], lab["paths"], lab["sky"]
    grid = np.array([[x, y, 0.0] for x in np.arange(-28.0, 28.0, 2.0) for y in np.arange(-28.0, 28.0, 2.0)])
    ground = grid[~(((grid[:, 0] > -20) & (grid[:, 0] < -2) & (grid[:, 1] > -12) & (grid[:, 1] < 8))
                    | ((grid[:, 0] > 4) & (grid[:, 0] < 20) & (grid[:, 1] > -6) & (grid[:, 1] < 14)))]
    pair = (0, 2)  # 15 m apart across the heading: the roof's disparity (~206 px) fits the image
    images = [(cv2.cvtColor(cv2.imread(str(paths[i])), cv2.COLOR_BGR2GRAY), sky[i]) for i in pair]
    config = ReconstructionConfig()

    def roof_points(height_range):
        points = stereo_pair(views, *pair, ground, *images, config, height_range)
        on_roof = (points[:, 0] > -17) & (points[:, 0] < -5) & (points[:, 1] > -9) & (points[:, 1] < 5)
        return int(np.sum(on_roof & (np.abs(points[:, 2] - 20.0) < 0.5)))

    ground_only, with_heights = roof_points(None), roof_points((0.0, 20.0))
    print(f"roof points: ground tie points only {ground_only}, with the scene's heights {with_heights}")
    assert with_heights > 2000 and ground_only < 0.05 * with_heights


@pytest.mark.slow
def test_aligned_precision_of_a_noisy_pose_flight_comes_close_to_exact_poses(lab):
    """GNSS-grade centres shift the whole cloud; aligned to the truth, the flight scores about
    what the same images score with exact poses, while unaligned it scores far less."""
    from recon_core.sim.labels import align_to_truth, evaluate

    scene = lab["scene"]
    truth = trimesh.sample.sample_surface_even(scene.mesh, 4000, seed=0)[0]

    def precision(points):
        points = points[inside_extent(points, scene.extent)]
        return evaluate(points, scene.mesh, truth, threshold=0.05).quality.precision, points

    exact, _ = precision(lab["run"]("none")[0].dense_points)
    noisy, cloud = precision(lab["run"]("gnss", seed=GNSS_SEED)[0].dense_points)
    alignment = align_to_truth(cloud, scene.mesh)
    aligned, _ = precision(alignment.apply(cloud))
    print(f"precision at 5 cm: exact poses {exact:.3f}, GNSS {noisy:.3f}, GNSS aligned {aligned:.3f}; "
          f"{alignment.as_dict()}")
    assert noisy < exact - 0.1
    assert aligned > exact - 0.05
    assert np.linalg.norm(alignment.offset_m) > 0.05


def test_a_reconstruction_is_judged_by_its_dense_cloud_only_when_that_is_the_denser():
    """A dense stage that fused fewer points than the tie points failed: the tie points are
    what the labels, the Inter proxy and the planner scores then use. Counted inside the
    scene's extent, where the dense stage searched: tie points reach far beyond it."""
    camera = CameraModel.from_hfov(320, 240, 60.0)
    views = ViewSet(np.zeros((1, 3)), np.eye(3)[None], camera)
    rng = np.random.default_rng(0)
    extent = (-50.0, -50.0, 50.0, 50.0)

    def cloud(inside: int, outside: int = 0) -> np.ndarray:
        near = rng.uniform(-50.0, 50.0, (inside, 3))
        far = rng.uniform(100.0, 400.0, (outside, 3)) * rng.choice([-1.0, 1.0], (outside, 3))
        return np.vstack([near, far])

    def made(sparse: np.ndarray, dense: np.ndarray) -> Reconstruction:
        return Reconstruction(sparse, np.full(len(sparse), 2), np.zeros(len(sparse)), dense, views,
                              np.ones(1, bool))

    for sparse, dense, judged in ((1975, 10, "sparse"), (1975, 0, "sparse"), (1975, 1975, "sparse"),
                                  (1975, 44588, "dense")):
        reconstruction = made(cloud(sparse), cloud(dense))
        expected = reconstruction.sparse_points if judged == "sparse" else reconstruction.dense_points
        assert reconstruction.evaluated_points() is expected, (sparse, dense)
        np.testing.assert_array_equal(reconstruction.evaluated_points(extent), expected)
    # downtown_1's pre-flight: 9,441 dense points, 16,236 tie points of which 1,114 inside.
    reconstruction = made(cloud(1114, 16236 - 1114), cloud(9441))
    assert reconstruction.evaluated_points() is reconstruction.sparse_points  # the whole clouds
    np.testing.assert_array_equal(reconstruction.evaluated_points(extent), reconstruction.dense_points)
