import json
import subprocess
import sys

import numpy as np
import trimesh
from helpers import views_on_arc

from recon_core.views_io import save_views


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
