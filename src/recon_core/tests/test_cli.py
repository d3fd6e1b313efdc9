import json
import subprocess
import sys

import numpy as np
import trimesh
from helpers import views_on_arc

from recon_core.geometry.views_io import save_views


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "recon_core.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_predict_with_points_file(tmp_path):
    scene = trimesh.util.concatenate([
        trimesh.creation.box((100, 100, 1)).apply_translation([0, 0, -0.5]),
        trimesh.creation.box((10, 10, 20)).apply_translation([25, 0, 10])])
    scene.export(tmp_path / "proxy.ply")
    save_views(tmp_path / "views.json", views_on_arc([0, 0, 0], 40.0, [-30, 0, 30], azimuth_deg=0))
    points = np.array([[0, 0, 0, 0, 0, 1], [25, 0, 20, 0, 0, 1], [-30, 40, 0, 0, 0, 1]], float)
    np.save(tmp_path / "pts.npy", points)
    out = tmp_path / "out.json"
    done = run_cli("predict", "--proxy", tmp_path / "proxy.ply", "--views", tmp_path / "views.json",
                   "--points", tmp_path / "pts.npy", "--predictor", "visible_count",
                   "--out", out)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert result["predictor"] == "visible_count"
    assert result["visible_views"][0] == 3 and result["visible_views"][2] == 0
    assert len(result["reconstructability"]) == 3
    smith = run_cli("predict", "--proxy", tmp_path / "proxy.ply", "--views",
                    tmp_path / "views.json", "--spacing", 5, "--out", tmp_path / "s.json")
    assert smith.returncode == 0, smith.stderr
    assert max(json.loads((tmp_path / "s.json").read_text())["reconstructability"]) > 0


def test_predict_reports_bad_input(tmp_path):
    trimesh.creation.box((10, 10, 10)).export(tmp_path / "box.ply")
    (tmp_path / "views.json").write_text(json.dumps({"camera": {"width": 10}, "views": []}))
    done = run_cli("predict", "--proxy", tmp_path / "box.ply", "--views", tmp_path / "views.json",
                   "--out", tmp_path / "o.json")
    assert done.returncode == 2 and "camera is missing field" in done.stderr
    np.save(tmp_path / "bad.npy", np.zeros((4, 3)))
    save_views(tmp_path / "v.json", views_on_arc([0, 0, 0], 40.0, [0]))
    done = run_cli("predict", "--proxy", tmp_path / "box.ply", "--views", tmp_path / "v.json",
                   "--points", tmp_path / "bad.npy", "--out", tmp_path / "o.json")
    assert done.returncode == 2 and "N x 6" in done.stderr


def test_plan_writes_every_export_of_a_safe_plan(tmp_path):
    from recon_core.flight.mavlink_client import MissionClient
    from recon_core.flight.mission import mission_item_count
    from recon_core.geometry.views_io import load_views

    scene = trimesh.util.concatenate([
        trimesh.creation.box((120, 120, 1)).apply_translation([0, 0, -0.5]),
        trimesh.creation.box((20, 20, 45)).apply_translation([0, 0, 22.5])])
    scene.export(tmp_path / "proxy.ply")
    out = tmp_path / "plan"
    done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "oblique",
                   "--altitude", 50, "--front-overlap", 0.6, "--side-overlap", 0.5,
                   "--min-distance", 10, "--spacing", 4, "--tour-time", 0.2, "--out", out)
    assert done.returncode == 0, done.stderr
    for name in ("plan.json", "mission.plan", "path.kml", "colmap/images.txt", "viewpoints.csv",
                 "plan.png", "summary.json"):
        assert (out / name).is_file(), name
    views = load_views(out / "plan.json")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["views"] == len(views) > 0
    assert summary["mean_reconstructability"] > 0
    # Nothing within 10 m of the 45 m tower: the grid at 50 m passes over it.
    tower = trimesh.creation.box((20, 20, 45)).apply_translation([0, 0, 22.5])
    assert trimesh.proximity.ProximityQuery(tower).on_surface(views.positions)[1].min() >= 10.0
    assert summary["dropped_unsafe"] > 0
    items = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(out / "mission.plan")
    assert len(items) == mission_item_count(len(views))


def test_plan_reports_bad_input(tmp_path):
    trimesh.creation.box((10, 10, 10)).export(tmp_path / "box.ply")
    done = run_cli("plan", "--proxy", tmp_path / "box.ply", "--planner", "nope", "--out", tmp_path / "o")
    assert done.returncode == 2 and "error UNKNOWN_PLANNER: unknown planner 'nope'" in done.stderr
    done = run_cli("plan", "--proxy", tmp_path / "missing.ply", "--out", tmp_path / "o")
    assert done.returncode == 2 and "error NO_PROXY: " in done.stderr and "missing.ply" in done.stderr
    done = run_cli("plan", "--proxy", tmp_path / "box.ply", "--min-altitude", 100, "--max-altitude", 50,
                   "--out", tmp_path / "o")
    assert done.returncode == 2 and "altitude band" in done.stderr


def test_plan_stays_inside_a_geojson_geofence_and_exports_it(tmp_path):
    from recon_core.geometry.frames import enu_to_geodetic
    from recon_core.geometry.views_io import load_views

    scene = trimesh.util.concatenate([
        trimesh.creation.box((160, 160, 1)).apply_translation([0, 0, -0.5]),
        trimesh.creation.box((20, 20, 25)).apply_translation([0, 0, 12.5])])
    scene.export(tmp_path / "proxy.ply")  # a PLY's map origin is (0, 0, 0) lat/lon/alt
    corners = np.array([[-70.0, -70.0, 0.0], [10.0, -70.0, 0.0], [10.0, 70.0, 0.0], [-70.0, 70.0, 0.0]])
    lla = enu_to_geodetic(corners, (0.0, 0.0, 0.0))
    ring = [[float(lon), float(lat)] for lat, lon, _ in lla]
    fence = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
             "geometry": {"type": "Polygon", "coordinates": [ring + [ring[0]]]}}]}
    (tmp_path / "fence.geojson").write_text(json.dumps(fence))
    args = ["plan", "--proxy", tmp_path / "proxy.ply", "--planner", "oblique", "--altitude", 40,
            "--front-overlap", 0.6, "--side-overlap", 0.5, "--spacing", 4, "--tour-time", 0.2]
    done = run_cli(*args, "--out", tmp_path / "free")
    assert done.returncode == 0, done.stderr
    free = load_views(tmp_path / "free" / "plan.json")
    assert free.positions[:, 0].max() > 10.0  # without the fence the grid covers the east half

    done = run_cli(*args, "--geofence", tmp_path / "fence.geojson", "--out", tmp_path / "fenced")
    assert done.returncode == 0, done.stderr
    views = load_views(tmp_path / "fenced" / "plan.json")
    assert len(views) > 0 and views.positions[:, 0].max() <= 10.0
    assert np.abs(views.positions[:, 1]).max() <= 70.0
    polygons = json.loads((tmp_path / "fenced" / "mission.plan").read_text())["geoFence"]["polygons"]
    assert len(polygons) == 1 and polygons[0]["inclusion"]
    assert np.allclose(polygons[0]["polygon"], [[lat, lon] for lon, lat in ring], atol=1e-7)

    (tmp_path / "line.geojson").write_text(json.dumps({"type": "LineString", "coordinates": ring}))
    done = run_cli(*args, "--geofence", tmp_path / "line.geojson", "--out", tmp_path / "bad")
    assert done.returncode == 2 and "must be a GeoJSON Polygon" in done.stderr
    assert not (tmp_path / "bad").exists()


def test_plan_above_ground_flies_the_grid_at_its_height_over_a_hillside(tmp_path):
    from helpers import SLOPE, sloped_scene

    from recon_core.geometry.views_io import load_views

    sloped_scene().export(tmp_path / "hill.ply")
    done = run_cli("plan", "--proxy", tmp_path / "hill.ply", "--planner", "oblique", "--agl",
                   "--altitude", 40, "--min-altitude", 30, "--max-altitude", 50,
                   "--front-overlap", 0.6, "--side-overlap", 0.5, "--spacing", 5, "--tour-time", 0.2,
                   "--out", tmp_path / "plan")
    assert done.returncode == 0, done.stderr
    views = load_views(tmp_path / "plan" / "plan.json")
    x, y, z = views.positions.T
    on_hill = (np.maximum(np.abs(x), np.abs(y)) <= 100.0) & ~(
        ((np.abs(x + 40.0) <= 10.0) | (np.abs(x - 50.0) <= 10.0)) & (np.abs(y) <= 10.0))
    height = z - SLOPE * x  # above the true ground
    assert on_hill.sum() > 50 and np.abs(height[on_hill] - 40.0).max() < 0.1
    assert z.max() - z.min() > 25.0  # the grid climbs with the hill


def test_plan_with_a_drone_camera_flies_the_height_of_the_asked_gsd(tmp_path):
    from recon_core.geometry.views_io import load_views

    trimesh.creation.box((100, 100, 1)).apply_translation([0, 0, -0.5]).export(tmp_path / "flat.ply")
    args = ["plan", "--proxy", tmp_path / "flat.ply", "--planner", "oblique", "--front-overlap", 0.5,
            "--side-overlap", 0.4, "--spacing", 5, "--tour-time", 0.2, "--max-altitude", 150]
    done = run_cli(*args, "--camera", "phantom4rtk", "--gsd", 2.74, "--agl", "--out", tmp_path / "p")
    assert done.returncode == 0, done.stderr
    views = load_views(tmp_path / "p" / "plan.json")
    assert (views.camera.width, views.camera.height) == (5472, 3648)
    assert np.allclose(views.positions[:, 2], 100.0, atol=0.5)  # DJI: GSD = H / 36.5 cm
    done = run_cli(*args, "--gsd", 2.0, "--out", tmp_path / "q")
    assert done.returncode == 2 and "--gsd needs --camera" in done.stderr
