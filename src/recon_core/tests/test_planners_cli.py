"""`recon plan` with the optimising planners: parameters, budget, per-point outputs, errors."""

import json
import subprocess
import sys

import numpy as np
import trimesh

from recon_core.geometry.views_io import load_views


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "recon_core.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def write_scene(path):
    trimesh.util.concatenate([
        trimesh.creation.box((80, 80, 1)).apply_translation([0, 0, 0.5]),
        trimesh.creation.box((14, 14, 24)).apply_translation([-12, 0, 13]),
        trimesh.creation.box((10, 16, 16)).apply_translation([14, 6, 9])]).export(path)


def test_plan_iterative_within_the_image_budget_writes_per_point_values(tmp_path):
    write_scene(tmp_path / "proxy.ply")
    (tmp_path / "params.yaml").write_text("max_iterations: 3\npoints_per_iteration: 15\n")
    out = tmp_path / "plan"
    done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "iterative",
                   "--predictor", "smith", "--max-images", 18, "--min-altitude", 5,
                   "--spacing", 5, "--tour-time", 0.2, "--params-file", tmp_path / "params.yaml",
                   "--param", "adjust_evaluations=4", "--out", out)
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parameters"] == {"max_iterations": 3, "points_per_iteration": 15,
                                     "adjust_evaluations": 4}
    assert 0 < summary["views"] <= 18 and summary["flight_time_s"] > 0
    assert summary["path_length_m"] > 0
    assert len(load_views(out / "plan.json")) == summary["views"]
    values = np.load(out / "reconstructability.npz")
    assert values["values"].shape == (len(values["points"]),) and values["values"].max() > 0
    assert np.mean(values["values"]) == np.float64(summary["mean_reconstructability"])
    assert (out / "plan.png").stat().st_size > 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging left
    again = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "oblique",
                    "--spacing", 6, "--tour-time", 0.2, "--out", out)  # an earlier plan is replaced
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "summary.json").read_text())["planner"] == "oblique"


def test_plan_with_a_missing_weights_file_names_it_and_writes_nothing(tmp_path):
    """--weights reaches the learned predictor: the shipped file would plan."""
    write_scene(tmp_path / "proxy.ply")
    missing = tmp_path / "not_trained.pt"
    done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--predictor", "learned",
                   "--weights", missing, "--min-altitude", 5, "--spacing", 6, "--tour-time", 0.2,
                   "--out", tmp_path / "plan")
    # Status 2 and the CLI's one-line error (an uncaught crash would exit 1 with a traceback).
    assert done.returncode == 2 and "recon plan: error" in done.stderr, done.stderr
    assert str(missing) in done.stderr, done.stderr
    assert not (tmp_path / "plan").exists()


def test_plan_bad_parameters_fail_cleanly_and_write_nothing(tmp_path):
    write_scene(tmp_path / "proxy.ply")
    out = tmp_path / "plan"
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\n"
                                        "property list uchar int vertex_indices\nend_header\n")
    # The codes a PlanAcquisition goal would get, named as the action's result names them.
    for extra, code, words in ((["--param", "nope=1"], "INVALID_REQUEST", "unknown parameter 'nope'"),
                               (["--param", "max_sweeps=lots"], "INVALID_REQUEST", "must be an integer"),
                               (["--param", "oops"], "INVALID_REQUEST", "name=value"),
                               (["--param", "max_sweeps=[1"], "INVALID_REQUEST", "not valid YAML"),
                               (["--predictor", "nope"], "UNKNOWN_PREDICTOR", "'nope'"),
                               (["--planner", "nope"], "UNKNOWN_PLANNER", "'nope'"),
                               (["--proxy", tmp_path / "empty.ply"], "NO_PROXY", "empty.ply")):
        done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "smith2018",
                       "--spacing", 6, *extra, "--out", out)
        assert done.returncode == 2, (extra, done.stderr)
        assert f"recon plan: error {code}: " in done.stderr and words in done.stderr, (extra, done.stderr)
        assert not out.exists()
    done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "smith2018",
                   "--spacing", 6, "--max-flight-time", 3, "--param", "max_sweeps=0",
                   "--out", out)
    assert done.returncode == 2 and "error NO_FEASIBLE_PLAN" in done.stderr and "flight time" in done.stderr
    assert not out.exists() and sorted(tmp_path.iterdir()) == [tmp_path / "empty.ply",
                                                               tmp_path / "proxy.ply"]
    kept = tmp_path / "notes"  # a folder that is not a plan is never replaced, even with a
    kept.mkdir()                # summary.json of another tool's (the demo writes one)
    (kept / "mine.txt").write_text("keep")
    (kept / "summary.json").write_text('{"scene": "demo"}')
    for folder in (kept, tmp_path / "proxy.ply"):
        done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "oblique",
                       "--spacing", 6, "--out", folder)
        assert done.returncode == 2 and "not a plan" in done.stderr, done.stderr
    assert (kept / "mine.txt").read_text() == "keep" and (tmp_path / "proxy.ply").stat().st_size > 0


def test_plan_that_fails_while_writing_leaves_nothing_that_looks_complete(tmp_path):
    """The sorties are cut after the plan's own exports are written: a battery too short for
    any viewpoint fails there, and the half-written folder must go."""
    write_scene(tmp_path / "proxy.ply")
    out = tmp_path / "plan"
    done = run_cli("plan", "--proxy", tmp_path / "proxy.ply", "--planner", "oblique",
                   "--spacing", 6, "--tour-time", 0.2, "--battery-minutes", 0.05, "--out", out)
    assert done.returncode == 2 and "alone needs" in done.stderr, done.stderr
    assert list(tmp_path.iterdir()) == [tmp_path / "proxy.ply"]  # no plan, no staging folder
