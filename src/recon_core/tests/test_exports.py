"""Plan exports: views file, QGC .plan, KML, COLMAP text model, CSV and the PNG overview."""

import csv
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh

from recon_core.flight.exports import export_plan
from recon_core.flight.mission import mission_item_count
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import enu_to_geodetic, gimbal_to_optical, look_at
from recon_core.geometry.views_io import load_views

ORIGIN = (48.1351, 11.5820, 519.0)  # Munich
CAMERA = CameraModel(1200, 800, fx=1000.0, fy=1010.0, cx=601.5, cy=398.25)
KML = "{http://www.opengis.net/kml/2.2}"


def sample_views():
    rng = np.random.default_rng(4)
    gimbal_positions = np.column_stack([rng.uniform(-80, 80, (6, 2)), rng.uniform(30, 90, 6)])
    headings, pitches = rng.uniform(0, 360, 6), rng.uniform(-90, -10, 6)
    pitches[0] = -90.0
    gimbal = gimbal_to_optical(headings, pitches)
    aimed_positions = np.array([[40.0, -30.0, 45.0], [-25.0, 35.0, 60.0], [5.0, 5.0, 70.0]])
    aimed = np.stack([look_at(p, [0.0, 0.0, 10.0]) for p in aimed_positions])
    return ViewSet(np.vstack([gimbal_positions, aimed_positions]), np.concatenate([gimbal, aimed]),
                   CAMERA)


@pytest.fixture(scope="module")
def mesh():
    ground = trimesh.creation.box((200.0, 200.0, 1.0)).apply_translation([0, 0, -0.5])
    building = trimesh.creation.box((20.0, 30.0, 25.0)).apply_translation([0, 0, 12.5])
    return trimesh.util.concatenate([ground, building])


@pytest.fixture(scope="module")
def exported(tmp_path_factory, mesh):
    views = sample_views()
    home = np.array([-90.0, -90.0, 1.5])
    path = np.vstack([home, views.positions, home])
    directory = tmp_path_factory.mktemp("plan")
    written = export_plan(directory, views, path, ORIGIN, speed_m_s=7.5, mesh=mesh,
                          title="test <plan> & co", planner="oblique", stats={"views": len(views)})
    return directory, written, views, path


def quat_wxyz_to_matrix(q):
    """Hamilton unit quaternion (w, x, y, z) -> rotation matrix (COLMAP's convention)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def gimbal_angles(rotations):
    """Compass heading of the optical axis (of the image top's opposite at nadir: image x is
    East when heading North), and its pitch above the horizon."""
    right, forward = rotations[:, :, 0], rotations[:, :, 2]
    from_axis = np.degrees(np.arctan2(forward[:, 0], forward[:, 1]))
    from_right = np.degrees(np.arctan2(right[:, 0], right[:, 1])) - 90.0
    steep = np.abs(forward[:, 2]) > 0.999
    heading = np.where(steep, from_right, from_axis) % 360.0
    return heading, np.degrees(np.arcsin(forward[:, 2]))


def test_export_writes_every_file(exported):
    directory, written, _, _ = exported
    assert set(written) == {"plan", "qgc", "kml", "colmap", "csv", "png", "dji"}
    names = {"plan": "plan.json", "qgc": "mission.plan", "kml": "path.kml", "colmap": "colmap",
             "csv": "viewpoints.csv", "png": "plan.png", "dji": "mission.kmz"}
    for key, name in names.items():
        assert written[key] == directory / name and written[key].exists()


def test_plan_json_loads_back(exported):
    _, written, views, path = exported
    loaded = load_views(written["plan"])
    assert loaded.camera == CAMERA
    np.testing.assert_allclose(loaded.positions, views.positions, atol=1e-6)
    np.testing.assert_allclose(loaded.rotations, views.rotations, atol=1e-7)
    data = json.loads(written["plan"].read_text())
    # The documented layout itself, read without views_io (a swapped quaternion order or an
    # inverted rotation would round-trip through it): x, y, z, w of camera-to-map.
    for view, rotation in zip(data["views"], views.rotations, strict=True):
        x, y, z, w = view["orientation_xyzw"]
        np.testing.assert_allclose(quat_wxyz_to_matrix([w, x, y, z]), rotation, atol=1e-7)
    assert data["origin"] == list(ORIGIN)
    assert data["home"] == path[0].tolist()
    assert data["planner"] == "oblique" and data["stats"] == {"views": len(views)}


def strict_json(text):
    def refuse(name):
        raise ValueError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)


def test_qgc_plan_structure_and_params(exported):
    _, written, views, path = exported
    plan = strict_json(written["qgc"].read_text())  # no NaN / Infinity: QGC would reject it
    assert plan["fileType"] == "Plan" and plan["version"] == 1
    mission = plan["mission"]
    assert mission["version"] == 2 and mission["firmwareType"] == 12  # PX4
    assert mission["cruiseSpeed"] == 7.5
    home_lla = enu_to_geodetic(path[0], ORIGIN)
    np.testing.assert_allclose(mission["plannedHomePosition"], home_lla, atol=1e-9)
    assert home_lla[2] == pytest.approx(ORIGIN[2] + 1.5, abs=0.01)
    items = mission["items"]
    assert len(items) == mission_item_count(len(views))
    for k, item in enumerate(items):
        assert item["type"] == "SimpleItem" and item["doJumpId"] == k + 1
        assert len(item["params"]) == 7 and item["autoContinue"] is True
    waypoints = [i for i in items if i["command"] == 16]
    assert len(waypoints) == len(views)
    lla = enu_to_geodetic(views.positions, ORIGIN)
    for wp, geo, position in zip(waypoints, lla, views.positions):
        assert wp["frame"] == 3
        lat, lon, alt = wp["params"][4:7]
        # degrees, at the 1e-7 resolution of MISSION_ITEM_INT
        assert lat == pytest.approx(geo[0], abs=0.6e-7) and lon == pytest.approx(geo[1], abs=0.6e-7)
        assert alt == pytest.approx(position[2] - path[0][2])
    heading, pitch = gimbal_angles(views.rotations)
    gimbals = [i for i in items if i["command"] == 1000]
    assert len(gimbals) == len(views)
    for g, h, p in zip(gimbals, heading, pitch):
        assert g["frame"] == 2
        assert g["params"][0] == pytest.approx(p, abs=1e-6)
        assert (g["params"][1] - h + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
        assert g["params"][4] == 16  # raw YAW_LOCK flag, not divided by 1e7
    for wp, h in zip(waypoints, heading):
        assert (wp["params"][3] - h + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
    assert sum(i["command"] == 2000 for i in items) == len(views)
    assert items[0]["command"] == 22 and items[0]["params"][3] is None  # take-off, heading kept
    assert items[1]["command"] == 178 and items[1]["params"][1] == 7.5


@pytest.mark.parametrize("firmware, qgc_type", [("px4", 12), ("ardupilot", 3)])
def test_qgc_plan_reads_back_as_the_uploaded_items(tmp_path, firmware, qgc_type):
    """MAVSDK's own importer, plus ArduPilot's home from plannedHomePosition, gives back
    exactly the items the bridge uploads for that firmware."""
    from recon_core.flight.mavlink_client import MissionClient
    from recon_core.flight.mission import mission_differences, viewpoints_to_waypoints, waypoints_to_raw_items

    views = sample_views()
    home = np.array([3.0, -2.0, 1.5])
    path = np.vstack([home, views.positions, home])
    export_plan(tmp_path, views, path, ORIGIN, speed_m_s=5.0, firmware=firmware)
    mission = json.loads((tmp_path / "mission.plan").read_text())["mission"]
    assert mission["firmwareType"] == qgc_type
    assert not (tmp_path / "plan.png").exists()  # no mesh, no picture
    home_lla = tuple(enu_to_geodetic(home, ORIGIN))
    uploaded = waypoints_to_raw_items(viewpoints_to_waypoints(views, ORIGIN, home_altitude=home[2],
                                                              speed_m_s=5.0),
                                      firmware=firmware, home_lla=home_lla)
    # QGC keeps ArduPilot's home out of the items: in the file they start at the take-off.
    assert len(mission["items"]) == len(uploaded) - (firmware == "ardupilot")
    assert mission["items"][0]["command"] == 22
    np.testing.assert_allclose(mission["plannedHomePosition"], home_lla, atol=1e-7)
    read_back = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(tmp_path / "mission.plan")
    assert mission_differences(uploaded, read_back) == []


def kml_coordinates(text):
    return np.array([[float(v) for v in c.split(",")] for c in text.split()])


def test_kml_path_and_photos(exported):
    _, written, views, path = exported
    root = ET.parse(written["kml"]).getroot()
    assert root.tag == f"{KML}kml"
    document = root.find(f"{KML}Document")
    assert document.find(f"{KML}name").text == "test <plan> & co"
    line = document.find(f".//{KML}LineString/{KML}coordinates")
    coords = kml_coordinates(line.text)
    assert coords.shape == (len(path), 3)
    geo = enu_to_geodetic(path, ORIGIN)
    np.testing.assert_allclose(coords[:, 0], geo[:, 1], atol=1e-8)  # KML is lon, lat, alt
    np.testing.assert_allclose(coords[:, 1], geo[:, 0], atol=1e-8)
    np.testing.assert_allclose(coords[:, 2], ORIGIN[2] + path[:, 2], atol=0.01)
    photos = document.find(f"{KML}Folder").findall(f"{KML}Placemark")
    assert len(photos) == len(views)
    heading, pitch = gimbal_angles(views.rotations)
    for k, (mark, g) in enumerate(zip(photos, enu_to_geodetic(views.positions, ORIGIN))):
        assert mark.find(f"{KML}name").text == str(k)
        (point,) = kml_coordinates(mark.find(f".//{KML}Point/{KML}coordinates").text)
        np.testing.assert_allclose(point[:2], [g[1], g[0]], atol=1e-8)
        assert point[2] == pytest.approx(g[2], abs=0.006)
        assert f"pitch {pitch[k]:.1f} deg" in mark.find(f"{KML}description").text


def test_colmap_model_recovers_the_camera_centres(exported):
    _, written, views, _ = exported
    directory = written["colmap"]
    (camera_line,) = [line for line in (directory / "cameras.txt").read_text().splitlines()
                      if line and not line.startswith("#")]
    fields = camera_line.split()
    assert fields[:4] == ["1", "PINHOLE", "1200", "800"]
    np.testing.assert_allclose([float(v) for v in fields[4:]], [1000.0, 1010.0, 601.5, 398.25])

    lines = (directory / "images.txt").read_text().splitlines()
    body = [line for line in lines if not line.startswith("#")]
    # COLMAP reads two lines per image: the pose, then the (here empty) 2D points.
    assert len(body) == 2 * len(views) and all(line == "" for line in body[1::2])
    for k, line in enumerate(body[0::2]):
        values = line.split()
        assert values[0] == str(k + 1) and values[8] == "1" and values[9] == f"view_{k:05d}.jpg"
        qvec, tvec = np.array(values[1:5], float), np.array(values[5:8], float)
        world_to_cam = quat_wxyz_to_matrix(qvec)
        centre = -world_to_cam.T @ tvec
        np.testing.assert_allclose(centre, views.positions[k], atol=1e-5)
        np.testing.assert_allclose(world_to_cam, views.rotations[k].T, atol=1e-8)
    assert (directory / "points3D.txt").exists()


def test_colmap_pose_of_a_nadir_view_projects_the_ground_where_a_map_would(tmp_path, mesh):
    """Hand-worked: 50 m over the origin, looking down with the image's top to the North, a
    ground point 2 m East lies 2 fx / 50 px right of the principal point and one 3 m North
    3 fy / 50 px above it."""
    views = ViewSet(np.array([[0.0, 0.0, 50.0]]), gimbal_to_optical(0.0, -90.0)[None], CAMERA)
    path = np.vstack([[-90.0, -90.0, 1.5], views.positions, [-90.0, -90.0, 1.5]])
    written = export_plan(tmp_path, views, path, ORIGIN, speed_m_s=7.5, mesh=mesh)
    (pose,) = [line for line in (written["colmap"] / "images.txt").read_text().splitlines()
               if line and not line.startswith("#")]
    values = np.array(pose.split()[1:8], float)
    world_to_cam, tvec = quat_wxyz_to_matrix(values[:4]), values[4:]
    for point, pixel in (([2.0, 0.0, 0.0], [CAMERA.cx + 2.0 * CAMERA.fx / 50.0, CAMERA.cy]),
                         ([0.0, 3.0, 0.0], [CAMERA.cx, CAMERA.cy - 3.0 * CAMERA.fy / 50.0])):
        x, y, z = world_to_cam @ np.asarray(point) + tvec
        np.testing.assert_allclose([CAMERA.fx * x / z + CAMERA.cx, CAMERA.fy * y / z + CAMERA.cy],
                                   pixel, atol=1e-6)


def test_colmap_model_reads_back_through_pycolmap_in_both_formats(exported, tmp_path):
    import shutil

    import pycolmap

    _, written, views, _ = exported
    for suffix in (".txt", ".bin"):
        only = tmp_path / suffix.strip(".")
        only.mkdir()
        for path in written["colmap"].glob(f"*{suffix}"):
            shutil.copy(path, only / path.name)
        model = pycolmap.Reconstruction(str(only))
        assert model.num_images() == len(views) and model.num_reg_images() == len(views)
        for image_id, image in model.images.items():
            k = int(image.name[5:10])
            assert image_id == k + 1
            np.testing.assert_allclose(image.projection_center(), views.positions[k], atol=1e-6)
            np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), views.rotations[k].T,
                                       atol=1e-9)
        (camera,) = model.cameras.values()
        assert camera.model.name == "PINHOLE"
        np.testing.assert_allclose(camera.params, [CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy])


@pytest.mark.parametrize("distortion, model_name", [((-0.1, 0.02, 1e-3, -2e-3), "OPENCV"),
                                                     ((-0.1, 0.02, 1e-3, -2e-3, 5e-3), "FULL_OPENCV")])
def test_colmap_model_carries_brown_conrady_distortion(tmp_path, distortion, model_name):
    import pycolmap

    from recon_core.flight.exports import write_colmap_model

    camera = CameraModel(CAMERA.width, CAMERA.height, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy,
                         distortion)
    views = ViewSet(np.array([[0.0, 0.0, 50.0]]), np.array([np.diag([1.0, -1.0, -1.0])]), camera)
    write_colmap_model(tmp_path, views)
    (back,) = pycolmap.Reconstruction(str(tmp_path)).cameras.values()
    assert back.model.name == model_name
    # COLMAP projects with its own implementation of the model: same pixels as ours.
    point = np.array([4.0, -3.0, 20.0])
    np.testing.assert_allclose(back.img_from_cam(point[None])[0], camera.project(point)[0], atol=1e-6)

def test_viewpoints_csv(exported):
    _, written, views, _ = exported
    with open(written["csv"], newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(views)
    geo = enu_to_geodetic(views.positions, ORIGIN)
    heading, pitch = gimbal_angles(views.rotations)
    for k, row in enumerate(rows):
        assert int(row["index"]) == k
        np.testing.assert_allclose([float(row[c]) for c in ("x_m", "y_m", "z_m")], views.positions[k],
                                   atol=5e-4)
        assert float(row["latitude_deg"]) == pytest.approx(geo[k, 0], abs=1e-8)
        assert float(row["longitude_deg"]) == pytest.approx(geo[k, 1], abs=1e-8)
        assert float(row["altitude_m"]) == pytest.approx(geo[k, 2], abs=0.006)
        assert math.isclose((float(row["heading_deg"]) - heading[k] + 180) % 360 - 180, 0.0,
                            abs_tol=0.006)
        assert float(row["gimbal_pitch_deg"]) == pytest.approx(pitch[k], abs=0.006)


def test_plan_png(exported):
    _, written, _, _ = exported
    import matplotlib.image

    assert written["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(written["png"])[..., :3]
    assert image.shape[0] > 200 and image.shape[1] > 200
    orange = np.all(np.abs(image - [1.0, 0.498, 0.055]) < 0.08, axis=-1)  # the flight path
    red = np.all(np.abs(image - [0.839, 0.153, 0.157]) < 0.08, axis=-1)   # the photo stations
    # The 25 m roof, the top of the Greys map at alpha 0.8 on white: 0.2 (text and frames
    # are other greys: the plot without the building has about 200 such pixels, with it 7,000).
    roof = (np.ptp(image, axis=-1) < 0.02) & (np.abs(image[..., 0] - 0.2) < 0.03)
    assert orange.sum() > 50 and red.sum() > 10 and roof.sum() > 3000


WPML = "{http://www.dji.com/wpmz/1.0.2}"


def test_dji_kmz_holds_template_and_waylines_that_read_back_as_the_plan(exported):
    import zipfile

    from recon_core.flight.mission import viewpoints_to_waypoints

    _, written, views, path = exported
    waypoints = viewpoints_to_waypoints(views, ORIGIN, home_altitude=float(path[0][2]), speed_m_s=7.5)
    with zipfile.ZipFile(written["dji"]) as archive:
        assert sorted(archive.namelist()) == ["wpmz/template.kml", "wpmz/waylines.wpml"]
        documents = {name: ET.fromstring(archive.read(name)) for name in archive.namelist()}
    for name, root in documents.items():
        assert root.tag == f"{KML}kml"
        document = root.find(f"{KML}Document")
        config = document.find(f"{WPML}missionConfig")
        assert config.find(f"{WPML}flyToWaylineMode").text == "safely"
        assert config.find(f"{WPML}finishAction").text == "goHome"
        assert config.find(f"{WPML}droneInfo/{WPML}droneEnumValue").text == "77"  # Mavic 3E
        folder = document.find(f"{KML}Folder")
        template = name.endswith("template.kml")
        height_mode = folder.find(f"{WPML}waylineCoordinateSysParam/{WPML}heightMode" if template
                                  else f"{WPML}executeHeightMode").text
        assert height_mode == "relativeToStartPoint"
        placemarks = folder.findall(f"{KML}Placemark")
        assert len(placemarks) == len(waypoints)
        for k, (mark, wp) in enumerate(zip(placemarks, waypoints, strict=True)):
            assert mark.find(f"{WPML}index").text == str(k)
            lon, lat = (float(v) for v in mark.find(f"{KML}Point/{KML}coordinates").text.split(","))
            assert lat == pytest.approx(wp.latitude_deg, abs=1e-9)
            assert lon == pytest.approx(wp.longitude_deg, abs=1e-9)
            height = float(mark.find(f"{WPML}{'height' if template else 'executeHeight'}").text)
            assert height == pytest.approx(views.positions[k, 2] - path[0][2], abs=1e-6)
            angle = float(mark.find(f"{WPML}waypointHeadingParam/{WPML}waypointHeadingAngle").text)
            assert -180.0 <= angle <= 180.0
            assert (angle - wp.gimbal_yaw_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-3)
            actions = mark.findall(f"{WPML}actionGroup/{WPML}action")
            functions = [a.find(f"{WPML}actionActuatorFunc").text for a in actions]
            assert functions == ["gimbalRotate", "takePhoto"]
            pitch = float(actions[0].find(f"{WPML}actionActuatorFuncParam/{WPML}gimbalPitchRotateAngle").text)
            assert pitch == pytest.approx(wp.gimbal_pitch_deg, abs=1e-3)
            trigger = mark.find(f"{WPML}actionGroup/{WPML}actionTrigger/{WPML}actionTriggerType").text
            assert trigger == "reachPoint"
