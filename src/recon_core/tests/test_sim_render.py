"""Rendering of simulated flights: geometry and pixel conventions, textures, degradations."""

import numpy as np
import pytest
import trimesh

from recon_core.geometry.camera import CameraModel
from recon_core.geometry.frames import gimbal_to_optical, look_at
from recon_core.sim.render import (
    POSE_NOISE_PRESETS,
    ImageDegradation,
    Lighting,
    PoseNoise,
    RenderConfig,
    Renderer,
    perturb_poses,
    pixel_rays,
)
from recon_core.sim.scenes import FACADE, FACADE_REPETITIVE, GROUND, ROOF, WEAK_TEXTURE, SimScene
from recon_core.sim.textures import albedo, value_noise

CAMERA = CameraModel(160, 120, 100.0, 110.0, 81.0, 58.0)  # deliberately off-centre and non-square


def box_scene(box_center=(10.0, 5.0, 4.0), box_size=8.0) -> SimScene:
    ground = trimesh.creation.box((200.0, 200.0, 1.0)).apply_translation([0, 0, -0.5])
    box = trimesh.creation.box((box_size,) * 3).apply_translation(box_center)
    mesh = trimesh.util.concatenate([ground, box])
    materials = np.r_[np.full(len(ground.faces), GROUND), np.full(len(box.faces), FACADE)]
    return SimScene(name="box", family="test", seed=0, mesh=mesh, face_material=materials.astype(np.int8),
                    footprints=[], origin=(52.0, 4.3, 0.0), extent=(-100.0, -100.0, 100.0, 100.0))


def test_pixel_rays_go_through_the_principal_point_convention():
    rays = pixel_rays(CAMERA).reshape(CAMERA.height, CAMERA.width, 3)
    # pixel (row 0, col 0) is centred at (0.5, 0.5) in COLMAP's convention
    expected = np.array([(0.5 - CAMERA.cx) / CAMERA.fx, (0.5 - CAMERA.cy) / CAMERA.fy, 1.0])
    assert rays[0, 0] == pytest.approx(expected / np.linalg.norm(expected))
    assert np.linalg.norm(rays, axis=2) == pytest.approx(np.ones((CAMERA.height, CAMERA.width)))


def test_nadir_depth_of_the_ground_and_the_box_top():
    scene = box_scene()
    renderer = Renderer(scene)
    altitude = 40.0
    image = renderer.render(np.array([0.0, 0.0, altitude]), gimbal_to_optical(0.0, -90.0), CAMERA)
    assert image.image.shape == (CAMERA.height, CAMERA.width, 3) and image.image.dtype == np.uint8
    ground = image.face >= 0
    ground &= np.isin(image.face, np.nonzero(scene.face_material == GROUND)[0])
    assert np.allclose(image.depth[ground], altitude, atol=1e-3)  # z-depth of a plane facing us
    roof_faces = np.nonzero((scene.face_material == FACADE) & (scene.mesh.face_normals[:, 2] > 0.9))[0]
    top = np.isin(image.face, roof_faces)
    assert top.sum() > 20
    assert np.allclose(image.depth[top], altitude - 8.0, atol=1e-3)


def test_a_box_corner_appears_where_the_camera_projects_it():
    scene = box_scene()
    position = np.array([-30.0, -20.0, 25.0])
    rotation = look_at(position, [10.0, 5.0, 4.0])
    image = Renderer(scene).render(position, rotation, CAMERA)
    box_faces = np.nonzero(scene.face_material == FACADE)[0]
    mask = np.isin(image.face, box_faces)
    rows, cols = np.nonzero(mask)
    # the box's bounding corners, projected with the camera model, bound the rendered pixels
    corners = trimesh.creation.box((8.0,) * 3).apply_translation([10, 5, 4]).vertices
    cam = (corners - position) @ rotation
    pixels, inside = CAMERA.project(cam)
    assert inside.all()
    u, v = pixels.T
    assert cols.min() + 0.5 == pytest.approx(u.min(), abs=1.0)
    assert cols.max() + 0.5 == pytest.approx(u.max(), abs=1.0)
    assert rows.min() + 0.5 == pytest.approx(v.min(), abs=1.0)
    assert rows.max() + 0.5 == pytest.approx(v.max(), abs=1.0)


def test_sky_above_the_horizon_and_shadows_behind_the_box():
    scene = box_scene(box_center=(0.0, 0.0, 10.0), box_size=20.0)
    renderer = Renderer(scene, RenderConfig(lighting=Lighting(sun_azimuth_deg=90.0, sun_elevation_deg=30.0)))
    up = renderer.render(np.array([0.0, -60.0, 5.0]), gimbal_to_optical(0.0, 30.0), CAMERA)
    assert (up.face[: CAMERA.height // 4] < 0).all()  # the top rows see only sky
    top = renderer.render(np.array([0.0, 0.0, 80.0]), gimbal_to_optical(0.0, -90.0), CAMERA)
    grey = top.image.astype(float).mean(axis=2)
    ground = np.isin(top.face, np.nonzero(scene.face_material == GROUND)[0])
    # Sun in the East at 30 deg: the 20 m box shadows the ground from x = -10 to -44.6 m. In a
    # North-up nadir image East is to the right.
    x = (np.arange(CAMERA.width) + 0.5 - CAMERA.cx) / CAMERA.fx * (80.0 - 0.0)
    rows = slice(CAMERA.height // 2 - 5, CAMERA.height // 2 + 5)
    west = ground[rows] & ((x > -40) & (x < -12))[None, :]
    east = ground[rows] & ((x > 12) & (x < 40))[None, :]
    assert west.sum() > 50 and east.sum() > 50
    assert grey[rows][west].mean() < 0.75 * grey[rows][east].mean()


def test_textures_are_deterministic_and_differ_by_material():
    rng = np.random.default_rng(1)
    points = np.c_[rng.uniform(0, 50, (4000, 2)), rng.uniform(0, 20, 4000)]
    normals = np.tile([1.0, 0.0, 0.0], (4000, 1))
    groups = np.zeros(4000, dtype=int)
    values = {}
    for material in (FACADE, FACADE_REPETITIVE, WEAK_TEXTURE, ROOF):
        a = albedo(np.full(4000, material), points, normals, groups, seed=3)
        assert np.array_equal(a, albedo(np.full(4000, material), points, normals, groups, seed=3))
        assert a.min() >= 0.0 and a.max() <= 1.0
        values[material] = a.mean(axis=1)
    assert values[WEAK_TEXTURE].std() < 0.2 * values[FACADE].std()  # weakly textured
    shifted = points + [0.0, 1.5, 0.0]  # one curtain-wall bay along a wall facing +x
    repetitive = albedo(np.full(4000, FACADE_REPETITIVE), shifted, normals, groups, seed=3).mean(axis=1)
    assert np.allclose(repetitive, values[FACADE_REPETITIVE])  # identical panels
    facade = albedo(np.full(4000, FACADE), shifted, normals, groups, seed=3).mean(axis=1)
    assert not np.allclose(facade, values[FACADE])  # ordinary facades are not periodic


def test_value_noise_is_smooth_and_in_range():
    x = np.c_[np.linspace(0, 10, 2001), np.zeros(2001), np.zeros(2001)]
    noise = value_noise(x, 2.0, seed=0)
    assert noise.min() >= 0.0 and noise.max() < 1.0
    assert np.abs(np.diff(noise)).max() < 0.02  # 5 mm steps at a 2 m feature size
    assert noise.std() > 0.05
    flat = value_noise(x[:, :2], 2.0, seed=0)
    assert flat.std() > 0.05 and not np.allclose(flat, noise)


def test_degradations_change_the_image_and_none_keeps_it_clean():
    scene = box_scene()
    pose = (np.array([0.0, 0.0, 40.0]), gimbal_to_optical(0.0, -90.0))
    clean = Renderer(scene).render(*pose, CAMERA).image.astype(float)
    none = Renderer(scene, RenderConfig(degradation=ImageDegradation(0, 0, 0, 0)))
    assert np.array_equal(none.render(*pose, CAMERA, np.random.default_rng(0)).image, clean)
    noisy = Renderer(scene).render(*pose, CAMERA, np.random.default_rng(0)).image.astype(float)
    other = Renderer(scene).render(*pose, CAMERA, np.random.default_rng(1)).image.astype(float)
    assert 1.0 < np.abs(noisy - clean).mean() < 40.0
    assert not np.array_equal(noisy, other)


def test_recorded_poses_have_the_preset_noise():
    from recon_core.geometry.camera import ViewSet

    n = 4000
    views = ViewSet(np.zeros((n, 3)), np.tile(gimbal_to_optical(0.0, -90.0), (n, 1, 1)), CAMERA)
    noise = PoseNoise(0.5, 1.0, 2.0)
    recorded = perturb_poses(views, noise, np.random.default_rng(0))
    assert recorded.positions.std(axis=0) == pytest.approx([0.5, 0.5, 1.0], rel=0.06)
    axis_error = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", recorded.optical_axes,
                                                        views.optical_axes), -1, 1)))
    # the optical axis moves by the two rotation components orthogonal to it: Rayleigh(sigma)
    assert np.median(axis_error) == pytest.approx(2.0 * np.sqrt(2 * np.log(2)), rel=0.08)
    exact = perturb_poses(views, POSE_NOISE_PRESETS["none"], np.random.default_rng(0))
    assert np.array_equal(exact.positions, views.positions)


def test_the_ground_continues_beyond_the_scene_edge():
    from recon_core.sim.render import BEYOND_SCENE

    scene = box_scene()  # ground square of 200 m
    position = np.array([95.0, 0.0, 30.0])
    image = Renderer(scene).render(position, gimbal_to_optical(90.0, -30.0), CAMERA)
    beyond = image.face == BEYOND_SCENE
    assert beyond.sum() > 100
    rays = pixel_rays(CAMERA).reshape(CAMERA.height, CAMERA.width, 3)
    world = rays @ gimbal_to_optical(90.0, -30.0).T
    distance = image.depth / rays[..., 2]
    hit = position + world * distance[..., None]
    # The plane beyond continues the ground slab's top, built at z = 0 (not read back from
    # the scene the renderer used).
    assert np.allclose(hit[beyond][:, 2], 0.0, atol=1e-3)
    assert (hit[beyond][:, 0] > 99.0).all()
