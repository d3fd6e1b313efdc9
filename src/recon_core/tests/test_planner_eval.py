"""`recon eval planner`: plans flown in the simulation lab and scored against the true scene."""

import dataclasses
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh

from recon_core.errors import PlanningError
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.geometry.views_io import load_views
from recon_core.planning.constraints import FlightConstraints, SafetyChecker
from recon_core.sim import planner_eval
from recon_core.sim.dataset import SceneSpec


def test_views_and_legs_the_true_scene_blocks_are_counted():
    """A building the proxy missed: the view 2 m from its wall and the leg through it are
    unsafe; the views and legs in the open are not."""
    true_scene = trimesh.creation.box((10, 10, 20)).apply_translation([0, 0, 10])
    positions = np.array([[-30.0, 0, 15], [-7.0, 0, 15], [30.0, 0, 15], [30.0, 30, 15]])
    views = ViewSet(positions, np.stack([gimbal_to_optical(0.0, -45.0)] * 4),
                    CameraModel.from_hfov(320, 240, 70.0))
    constraints = FlightConstraints(-np.inf, np.inf, 5.0)
    checker = SafetyChecker(true_scene)
    unsafe_views, unsafe_legs = planner_eval._unsafe(checker, views, np.array([-30.0, -30, 0]),
                                                     constraints)
    assert unsafe_views.tolist() == [False, True, False, False]
    # Legs flown, view 1 left out: the climb from 5.5 m above home on the ground and home -> 0
    # in the open; 0 -> 2, the leg that replaces 0 -> 1 -> 2, crosses the box; 2 -> 3 in the
    # open; 3 -> home runs diagonally through the box. The take-off from the ground itself is
    # not a leg into it.
    assert unsafe_legs == 2
    # A home inside the building: the climb out of it is unsafe too.
    assert planner_eval._unsafe(checker, views, np.array([0.0, 0, 0]), constraints)[1] == 4
    # Views 0 and 2 alone, with view 1 safe in the open north of the box: no leg crosses it.
    detour = ViewSet(np.array([[-30.0, 0, 15], [0.0, 20, 15], [30.0, 0, 15]]),
                     views.rotations[:3], views.camera)
    assert planner_eval._unsafe(checker, detour, np.array([-30.0, 30, 0]), constraints)[1] == 0


def test_the_climb_is_checked_from_the_true_ground_under_home():
    """The planner's home sits on the proxy's flat ground (z 0); the true ground is a slab
    whose top is 3 m higher. The vehicle takes off from that top, so its climb, checked from
    5.5 m above it, is safe; checked from 5.5 m above the proxy's ground it would pass 2.5 m
    over the true ground. A home beside a block of the true scene makes the climb unsafe."""
    ground = trimesh.creation.box((200, 200, 1)).apply_translation([0, 0, 2.5])
    wall = trimesh.creation.box((10, 10, 20)).apply_translation([0, 0, 13])
    true_scene = trimesh.util.concatenate([ground, wall])
    positions = np.array([[-30.0, 0, 20], [30.0, 0, 20]])
    views = ViewSet(positions, np.stack([gimbal_to_optical(0.0, -45.0)] * 2),
                    CameraModel.from_hfov(320, 240, 70.0))
    constraints = FlightConstraints(-np.inf, np.inf, 5.0)
    checker = SafetyChecker(true_scene)
    # Home -> view 0 -> view 1 passes north of the wall (y 30); only the return runs past it.
    detour = ViewSet(np.array([[-30.0, 30, 20], [30.0, 30, 20]]), views.rotations, views.camera)
    unsafe_views, unsafe_legs = planner_eval._unsafe(checker, detour, np.array([-30.0, 60, 0]),
                                                     constraints)
    assert unsafe_views.tolist() == [False, False] and unsafe_legs == 0
    # Home 2 m from the west face (x -5) of a block 9 m tall: the climb beside it is unsafe,
    # and it alone (the legs at 20 m pass 8 m over the block).
    low_block = trimesh.creation.box((10, 10, 9)).apply_translation([0, 0, 7.5])
    checker = SafetyChecker(trimesh.util.concatenate([ground, low_block]))
    assert planner_eval._unsafe(checker, detour, np.array([-7.0, 0, 0]), constraints)[1] == 1
    assert planner_eval._unsafe(checker, detour, np.array([-12.0, 0, 0]), constraints)[1] == 0


def test_the_flown_tour_leaves_out_the_unsafe_views():
    """Three views at 10 m in a square's corners, home on the ground in the fourth: without
    the middle view the tour cuts the corner, and one photo stop fewer is counted. The climb
    from the ground and the descent to it are flown (and counted) straight up and down."""
    views = np.array([[0.0, 10, 10], [10, 10, 10], [10, 0, 10]])
    home = np.zeros(3)
    length, time_s = planner_eval.flown_tour(views, home, np.array([False, True, False]),
                                             speed_m_s=2.0, photo_time_s=3.0)
    assert length == pytest.approx(10.0 + 10.0 + np.hypot(10.0, 10.0) + 10.0 + 10.0)
    assert time_s == pytest.approx(length / 2.0 + 2 * 3.0)
    assert planner_eval.flown_tour(views, home, np.zeros(3, bool), 2.0, 3.0) == pytest.approx(
        (60.0, 39.0))


def test_bad_requests_are_refused_before_any_work(tmp_path):
    for fields, code in ((dict(planners=("nope",)), "UNKNOWN_PLANNER"),
                         (dict(predictors=("nope",)), "UNKNOWN_PREDICTOR"),
                         (dict(max_images=-1), "INVALID_REQUEST"),
                         (dict(planners=("smith2018",), planner_parameters={"smith2018": {"nope": 1}}),
                          "INVALID_REQUEST")):
        with pytest.raises(PlanningError) as refused:  # the codes a planning goal would get
            planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), **fields)
        assert refused.value.code.name == code, (fields, refused.value.message)
    with pytest.raises(ValueError, match="planning time limit"):
        planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), planning_time_s=-1.0)
    with pytest.raises(ValueError, match="grid overlap"):
        planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), grid_overlap=1.0)
    with pytest.raises(ValueError, match="repeat_flights"):
        planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), repeat_flights=-1)
    with pytest.raises(ValueError, match="neither a CityJSON file"):
        planner_eval.scene_spec("volcano_1")
    with pytest.raises(PlanningError, match="does not run"):
        planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), planners=("smith2018",),
                                       planner_parameters={"iterative": {"seed": 1}})
    config = planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), planners=("smith2018",),
                                            planning_time_s=30.0,
                                            planner_parameters={"smith2018": {"max_sweeps": 0}})
    assert planner_eval.plan_request(config, "smith2018", "smith").parameters == {
        "time_limit_s": 30.0, "max_sweeps": 0}
    out = tmp_path / "eval"
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "eval", "planner", "--scene",
                           "residential_0", "--planners", "nope", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "error UNKNOWN_PLANNER: unknown planner" in done.stderr
    assert not out.exists()
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "eval", "planner", "--scene",
                           "residential_0", "--planners", "smith2018", "--param",
                           "smith2018.max_sweeps=-1", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "error INVALID_REQUEST: " in done.stderr and "max_sweeps" in done.stderr
    assert not out.exists()


def test_the_learned_runs_plan_with_the_weights_named(tmp_path):
    """--weights reaches the planner's learned predictor: a file that is not weights fails
    the run with the planner's code and the file's name (the shipped ones would plan)."""
    with pytest.raises(ValueError, match="is not a file"):
        planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), weights=str(tmp_path / "none.pt"))
    broken = tmp_path / "candidate.pt"
    broken.write_bytes(b"not torch")
    config = planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), planners=("smith2018",),
                                            predictors=("learned",), sample_spacing=4.0,
                                            weights=str(broken))
    proxy = trimesh.util.concatenate([trimesh.creation.box((40, 40, 1)),
                                      trimesh.creation.box((8, 8, 12)).apply_translation([0, 0, 6])])
    run = planner_eval.run_one(tmp_path, config, None, proxy, None, "smith2018", "learned")
    assert run["error"]["code"] == "PREDICTOR_FAILED" and str(broken) in run["error"]["message"]


def test_a_run_the_planner_finds_no_plan_for_is_reported_with_its_code(tmp_path):
    """One image cannot see a point from two views: that run is NO_FEASIBLE_PLAN, reported
    in the table, with no run folder that a rerun would take as done; the other runs go on."""
    config = planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), planners=("smith2018",),
                                            max_images=1, sample_spacing=4.0)
    proxy = trimesh.util.concatenate([trimesh.creation.box((40, 40, 1)),
                                      trimesh.creation.box((8, 8, 12)).apply_translation([0, 0, 6])])
    run = planner_eval.run_one(tmp_path, config, None, proxy, None, "smith2018", "smith")
    assert run["error"]["code"] == "NO_FEASIBLE_PLAN" and "two views" in run["error"]["message"]
    assert not (tmp_path / "runs").exists()
    table = planner_eval.report_markdown({"scene": "x", "proxy": "box", "threshold_m": 0.4,
                                          "runs": [run]})
    assert f"| smith2018 | smith | no plan: NO_FEASIBLE_PLAN, {run['error']['message']} |" in table


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_planners_flown_scored_and_resumed(tmp_path):
    config = planner_eval.PlannerEvalConfig(
        planner_eval.scene_spec("residential_0", size_m=60.0), proxy="box",
        planners=("smith2018", "iterative"), max_images=20, altitude=40.0)
    config.sim = dataclasses.replace(config.sim, image_width=320, image_height=240)
    report = planner_eval.evaluate_planners(config, tmp_path)
    assert [(r["planner"], r["predictor"]) for r in report["runs"]] == [("smith2018", "smith"),
                                                                       ("iterative", "smith")]
    for run in report["runs"]:
        assert 0 < run["images"] <= 20 and run["images"] == run["planned_images"] - run["unsafe_views"]
        assert set(run["accuracy_m"]) == set(run["completeness_m"]) == {"70", "80", "90", "95"}
        # The scores are the truth file's distances at the threshold, recomputed here.
        with np.load(tmp_path / "runs" / f"{run['planner']}__smith" / "truth.npz") as truth:
            precision = np.mean(truth["accuracy"] <= report["threshold_m"])
            recall = np.mean(truth["completeness"] <= report["threshold_m"])
        assert np.isclose(run["precision"], precision) and np.isclose(run["recall"], recall)
        # The similarity fit ran and was kept, or it ran off and a translation replaced it
        # (the 20-view nadir plan's mostly flat dense cloud: labels.ALIGN_MAX_SCALE_ERROR).
        georeferencing = run["georeferencing"]
        assert georeferencing["model"] in ("similarity", "translation") and georeferencing["iterations"] > 0
        assert georeferencing["rms_after_m"] < georeferencing["rms_before_m"], georeferencing
        assert abs(georeferencing["scale_error"]) < 0.05, georeferencing
    assert report["runs"][0]["f_score"] > 0.1  # the Smith plan reconstructs the scene
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved == json.loads(json.dumps(report))
    table = (tmp_path / "report.md").read_text()
    assert table.count("| smith2018 | smith |") == 1 and table.count("| iterative | smith |") == 1
    for run in report["runs"]:
        assert f"| {run['planner']} | smith | {run['images']} ({run['registered_images']}) |" in table
    assert (tmp_path / "completeness_maps.png").stat().st_size > 10_000
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("result.json")}
    assert planner_eval.evaluate_planners(config, tmp_path) == report  # resumed: nothing re-flown
    assert stamps == {p: p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("result.json")}
    # A run recorded before the flown tour was: its flight time was the planned tour's (here a
    # longer one, as with views dropped). Resumed, the table gets the flown tour's again.
    old_path = tmp_path / "runs" / "smith2018__smith" / "result.json"
    old = json.loads(old_path.read_text())
    flown_time, flown_length = old["flight_time_s"], old["path_length_m"]
    del old["planned_flight_time_s"], old["planned_path_length_m"]
    old.update(flight_time_s=flown_time + 100.0, path_length_m=flown_length + 500.0)
    old_path.write_text(json.dumps(old))
    resumed = planner_eval.evaluate_planners(config, tmp_path)["runs"][0]
    assert resumed["flight_time_s"] == pytest.approx(flown_time)
    assert resumed["path_length_m"] == pytest.approx(flown_length)
    assert resumed["planned_flight_time_s"] == flown_time + 100.0


def test_a_finished_table_flies_its_plans_again_with_fresh_noise(tmp_path):
    """repeat_flights: the same views flown again, with other pose and image noise, scored for
    real, their spread in eval.json and report.md; given to a finished table, not refused."""
    config = planner_eval.PlannerEvalConfig(
        planner_eval.scene_spec("residential_0", size_m=60.0), proxy="box",
        planners=("smith2018",), max_images=12, altitude=40.0)
    config.sim = dataclasses.replace(config.sim, image_width=320, image_height=240)
    assert "repeats" not in planner_eval.evaluate_planners(config, tmp_path)["runs"][0]
    config.repeat_flights = 1
    report = planner_eval.evaluate_planners(config, tmp_path)
    run = report["runs"][0]
    (repeat,) = run["repeats"]
    first, again = tmp_path / "runs" / "smith2018__smith", tmp_path / "repeats" / "smith2018__smith__repeat1"
    np.testing.assert_array_equal(load_views(again / "views.json").positions,
                                  load_views(first / "views.json").positions)
    assert not np.allclose(load_views(again / "recorded.json").positions,
                           load_views(first / "recorded.json").positions)
    assert not np.array_equal(cv2.imread(str(again / "images" / "00000.png")),
                              cv2.imread(str(first / "images" / "00000.png")))
    with np.load(again / "truth.npz") as truth:
        recall = np.mean(truth["completeness"] <= report["threshold_m"])
    assert np.isclose(repeat["recall"], recall) and repeat["f_score"] > 0.1
    assert repeat["images"] == run["images"]
    assert run["f_score_spread"]["flights"] == 2
    assert run["f_score_spread"]["mean"] == pytest.approx((run["f_score"] + repeat["f_score"]) / 2)
    assert run["f_score_spread"]["std"] == pytest.approx(abs(run["f_score"] - repeat["f_score"]) / 2 ** 0.5)
    table = (tmp_path / "report.md").read_text()
    assert f"| smith2018 | smith | {run['f_score']:.3f}, {repeat['f_score']:.3f} |" in table
    stamp = (again / "result.json").stat().st_mtime_ns
    assert planner_eval.evaluate_planners(config, tmp_path) == report  # resumed: nothing re-flown
    assert (again / "result.json").stat().st_mtime_ns == stamp


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_learned_images_plans_with_the_scenes_preflight(tmp_path):
    """`learned_images` needs pre-flight images: the evaluation flies the scene's pre-flight
    in the lab (once, on the Box proxy too) and the planner reads its images and logged poses.
    Without them the same plan is refused."""
    config = planner_eval.PlannerEvalConfig(
        planner_eval.scene_spec("residential_0", size_m=60.0), proxy="box",
        planners=("smith2018",), predictors=("learned_images",), max_images=16, altitude=40.0,
        planning_work_points=20_000)
    config.sim = dataclasses.replace(config.sim, image_width=320, image_height=240)
    report = planner_eval.evaluate_planners(config, tmp_path)
    run = report["runs"][0]
    assert "error" not in run, run
    assert 0 < run["images"] <= 16 and np.isfinite(run["predicted_mean"])
    preflight = tmp_path / "flights" / "residential_0" / config.sim.preflight.name
    logged = json.loads((preflight / "recorded.json").read_text())
    assert len(list((preflight / "images").glob("*.png"))) == len(logged["views"]) > 4
    proxy = trimesh.load(tmp_path / "scenes" / "residential_0" / "proxy_box.ply", force="mesh")
    with pytest.raises(PlanningError, match="needs pre-flight images"):
        planner_eval._plan(config, proxy, "smith2018", "learned_images")


def test_percentiles_are_nearest_rank_and_none_beyond_the_search():
    values = np.concatenate([np.arange(1.0, 86.0), np.full(15, np.inf)])  # 85 found, 15 not
    assert planner_eval._percentiles(values) == {"70": 70.0, "80": 80.0, "90": None, "95": None}


def test_each_run_asks_for_the_budget_and_the_limits_its_planner_takes():
    from recon_core.planning.pipeline import planner_config

    config = planner_eval.PlannerEvalConfig(SceneSpec("x", "residential"), max_images=80,
                                            planning_time_s=90.0, planning_work_points=5000,
                                            grid_overlap=0.6)
    for planner in ("smith2018", "zhou2020", "iterative"):
        request = planner_eval.plan_request(config, planner, "smith")
        assert request.constraints.max_images == 80
        assert planner_config(request).time_limit_s == 90.0
        assert planner_config(request).work_limit_points == 5000
    grid = planner_eval.plan_request(config, "oblique", "smith")
    assert grid.constraints.max_images == 0   # a fixed pattern is not trimmed to the budget
    assert planner_config(grid).front_overlap == planner_config(grid).side_overlap == 0.6


def test_a_rerun_with_other_settings_or_weights_is_refused(tmp_path, monkeypatch):
    """Runs are resumed by folder, so a table rerun with another work limit, or after the
    learned weights changed, must not keep the old runs as if they were new ones; a rerun
    that only adds planners or predictors, or follows an attempt that planned nothing, goes on."""
    from recon_core.prediction import models

    weights = tmp_path / "learned.pt"
    weights.write_bytes(b"first weights")
    monkeypatch.setattr(models, "SHIPPED_WEIGHTS", weights)
    monkeypatch.setattr(models, "SHIPPED_IMAGE_WEIGHTS", tmp_path / "absent.pt")
    out = tmp_path / "table"
    config = planner_eval.PlannerEvalConfig(
        SceneSpec("x", "residential"), planners=("smith2018", "zhou2020"), predictors=("smith",),
        planning_work_points=1000, planner_parameters={"zhou2020": {"init_spacing": 8.0}})
    planner_eval.check_settings(out, config)
    # nothing planned yet (say the scene failed to build): other settings replace these
    planner_eval.check_settings(out, dataclasses.replace(config, planning_work_points=3000))
    planner_eval.check_settings(out, config)
    (out / "runs" / "smith2018__smith").mkdir(parents=True)
    (out / "runs" / "smith2018__smith" / "views.json").write_text("{}")
    planner_eval.check_settings(out, config)  # the same settings resume
    only_smith = dataclasses.replace(config, planners=("smith2018",), planner_parameters={})
    planner_eval.check_settings(out, only_smith)  # zhou2020's parameters are not this run's
    with_learned = dataclasses.replace(config, predictors=("smith", "learned"))
    planner_eval.check_settings(out, with_learned)
    assert "learned.pt" in json.loads((out / "settings.json").read_text())["weights_sha256"]
    with pytest.raises(ValueError, match="planning_work_points"):
        planner_eval.check_settings(out, dataclasses.replace(config, planning_work_points=2000))
    with pytest.raises(ValueError, match="planner_parameters"):
        planner_eval.check_settings(out, dataclasses.replace(
            config, planner_parameters={"zhou2020": {"init_spacing": 4.0}}))
    candidate = tmp_path / "candidate" / "learned.pt"  # a retrained candidate, not shipped
    candidate.parent.mkdir()
    candidate.write_bytes(b"candidate weights")
    with pytest.raises(ValueError, match="weights"):
        planner_eval.check_settings(out, dataclasses.replace(with_learned, weights=str(candidate)))
    weights.write_bytes(b"retrained weights")
    with pytest.raises(ValueError, match="weights_sha256"):
        planner_eval.check_settings(out, with_learned)
    planner_eval.check_settings(out, config)  # a smith-only rerun does not load them
    old = tmp_path / "old" / "runs" / "oblique__smith"
    old.mkdir(parents=True)
    (old / "views.json").write_text("{}")
    with pytest.raises(ValueError, match="no settings.json"):
        planner_eval.check_settings(tmp_path / "old", config)
