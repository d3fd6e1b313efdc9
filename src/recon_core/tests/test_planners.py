"""The optimising planners (smith2018, zhou2020, iterative), the incremental evaluator they
share, planner parameters, and safe tours, on tiny synthetic scenes."""

import dataclasses
import math
import time

import numpy as np
import pytest
import trimesh

from recon_core.errors import PlanningError, PlanningErrorCode
from recon_core.flight.mission import MissionLimits, validate_mission
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.frames import look_at, optical_to_gimbal
from recon_core.geometry.sampling import sample_surface
from recon_core.planning import PLANNERS, PlanningContext, PlanRequest, Progress, plan_acquisition
from recon_core.planning.constraints import FlightConstraints, SafetyChecker, safe_takeoff_point
from recon_core.planning.evaluation import IncrementalEvaluator, Pose
from recon_core.planning.oblique import ObliqueGridConfig, plan_oblique_grid
from recon_core.planning.parameters import build_config, parse_assignments, parse_parameters_text
from recon_core.planning.tour import TourConfig, order_viewpoints
from recon_core.prediction.predictors import make_predictor

CAMERA = CameraModel.from_hfov(800, 600, 70.0)


def boxes_mesh(boxes):
    return trimesh.util.concatenate([trimesh.creation.box(size).apply_translation(centre)
                                     for centre, size in boxes])


# A ground slab and two buildings of different heights.
SMALL = [((0, 0, 0.5), (80, 80, 1)), ((-12, 0, 13), (14, 14, 24)), ((14, 6, 9), (10, 16, 16))]


@pytest.fixture(scope="module")
def small():
    mesh = boxes_mesh(SMALL)
    return PlanningContext(mesh, sample_surface(mesh, 4.0))


def random_pose(rng, context):
    target = context.samples.positions[rng.integers(len(context.samples))]
    position = target + rng.uniform([-30, -30, 15], [30, 30, 45])
    return Pose(position, look_at(position, target))


# --- incremental evaluation ---------------------------------------------------------------

@pytest.mark.parametrize("predictor", ["smith", "visible_count"])
def test_incremental_values_equal_a_prediction_from_scratch(small, predictor):
    rng = np.random.default_rng(4)
    evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                     small.caster, make_predictor(predictor))
    slots = evaluator.add([random_pose(rng, small) for _ in range(12)])
    np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), rtol=1e-9, atol=1e-9)
    assert evaluator.values.max() > 0
    for step in range(30):
        kind = step % 3
        if kind == 0:
            slots += evaluator.add([random_pose(rng, small)])
        elif kind == 1:
            evaluator.remove([slots.pop(int(rng.integers(len(slots))))])
        else:
            index = int(rng.integers(len(slots)))
            slots[index] = evaluator.move(slots[index], random_pose(rng, small))
        before = evaluator.values.copy()
        tried = evaluator.try_edit(remove=(slots[0],), add=(random_pose(rng, small),))
        np.testing.assert_array_equal(evaluator.values, before)  # trying changes nothing
        assert len(tried.points) > 0
        np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), rtol=1e-9,
                                   atol=1e-9)
    assert len(evaluator) == len(slots) == 12
    # An edit re-predicts only the points its views see: far fewer than all of them.
    work = evaluator.points_predicted
    evaluator.move(slots[0], random_pose(rng, small))
    assert 0 < evaluator.points_predicted - work < len(evaluator.points) / 2


def test_smith_edits_are_updated_by_the_edited_views_pairs_alone(small):
    """Smith's value is a sum over a point's pairs of views, so an edit of a few views changes
    it by their pairs: the predictor is not run again, and the values stay those a prediction
    from scratch gives (also where a point is left with one view, exactly 0)."""
    rng = np.random.default_rng(9)
    predictor = make_predictor("smith")
    evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                     small.caster, predictor)
    slots = evaluator.add([random_pose(rng, small) for _ in range(10)])
    runs = []
    original = predictor.predict
    predictor.predict = lambda *args: runs.append(1) or original(*args)
    for step in range(24):
        if step % 4 == 0:
            slots += evaluator.add([random_pose(rng, small), random_pose(rng, small)])
        elif step % 4 == 1:
            evaluator.remove([slots.pop(int(rng.integers(len(slots)))) for _ in range(2)])
        else:
            index = int(rng.integers(len(slots)))
            slots[index] = evaluator.move(slots[index], random_pose(rng, small))
    assert runs == []
    single = evaluator.views_per_point() == 1
    assert single.any() and np.all(evaluator.values[single] == 0.0)
    np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), rtol=1e-9, atol=1e-9)
    assert runs == [1]  # from_scratch ran it


# --- the planners -------------------------------------------------------------------------

FAST = {
    "smith2018": {"evaluations_per_view": 12, "max_sweeps": 2},
    "zhou2020": {"init_spacing": 10.0},
    "iterative": {"points_per_iteration": 20, "max_iterations": 4, "adjust_evaluations": 6},
}


def plan(context, planner, constraints, **parameters):
    reports = []
    request = PlanRequest(camera=CAMERA, planner=planner, predictor="smith",
                          constraints=constraints, parameters={**FAST[planner], **parameters},
                          home=np.array([50.0, -50.0, 1.0]), tour=TourConfig(time_limit_s=0.2))
    result = plan_acquisition(context, request,
                              Progress(lambda *values: reports.append(values)))
    return result, reports


@pytest.mark.parametrize("planner", ["smith2018", "zhou2020", "iterative"])
def test_planner_improves_on_its_start_within_budget_and_safely(small, planner):
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=25)
    result, reports = plan(small, planner, constraints)
    assert 0 < len(result.views) <= 25
    checker = SafetyChecker(small.mesh)
    assert checker.check(result.views.positions, constraints).ok.all()
    assert validate_mission(result.views, MissionLimits(constraints), checker) == []
    iterations = [r[0] for r in reports]
    assert iterations == sorted(iterations) and len(reports) >= 2
    # Feedback carries the predicted reconstructability; the last report is the final score.
    assert reports[-1][1:] == (len(result.views), result.mean_reconstructability,
                               result.p10_reconstructability)
    start_mean = reports[0][2]
    if planner == "zhou2020":  # it starts dense and removes views: fewer, not better
        assert reports[0][1] > 25
        assert result.p10_reconstructability > 0
    else:
        assert result.mean_reconstructability > 1.2 * start_mean
    # The scores are the predictor's, recomputed from scratch on the final views.
    engine_values = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                         small.caster, make_predictor("smith"))
    engine_values.add([Pose(p, r) for p, r in zip(result.views.positions, result.views.rotations)])
    np.testing.assert_allclose(result.values, engine_values.from_scratch(), rtol=1e-9)
    covered = np.mean(engine_values.views_per_point() >= 2)
    assert 0.0 < covered < 1.0 and result.covered_fraction == pytest.approx(covered)


def test_the_mission_ceiling_cuts_a_plan_down_and_is_not_a_budget_to_fill(small):
    """max_mission_views (the bridge's item limit) is a ceiling: far above the plan it changes
    nothing (max_images would be filled), below it the plan is cut to it, and a grid over it
    is refused."""
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0)

    def views(planner, cap):
        request = PlanRequest(camera=CAMERA, planner=planner, predictor="smith", constraints=constraints,
                              parameters=FAST.get(planner, {}), home=np.array([50.0, -50.0, 1.0]),
                              tour=TourConfig(time_limit_s=0.2), max_mission_views=cap)
        return len(plan_acquisition(small, request).views)

    free = views("smith2018", 0)
    assert views("smith2018", 1000) == free > 12
    assert views("smith2018", 12) == 12
    with pytest.raises(PlanningError) as caught:
        views("oblique", 12)
    assert caught.value.code == PlanningErrorCode.NO_FEASIBLE_PLAN
    assert "over the 12 one mission may hold" in caught.value.message


@pytest.mark.parametrize("planner", ["smith2018", "zhou2020", "iterative"])
def test_feedback_comes_from_inside_the_long_steps(small, planner, monkeypatch):
    """With no least period between reports, zhou2020's elimination reports as its view count
    falls, and smith2018 and iterative report between the views they adjust: a client is not
    left waiting for the end of a step that takes minutes on a large scene."""
    from recon_core.planning import pipeline

    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=25)
    _, quiet = plan(small, planner, constraints)
    monkeypatch.setattr(pipeline, "FEEDBACK_PERIOD_S", 0.0)
    result, reports = plan(small, planner, constraints)
    assert len(reports) > len(quiet) + 5, (len(quiet), len(reports))
    assert [r[0] for r in reports] == sorted(r[0] for r in reports)
    if planner == "zhou2020":
        counts = [r[1] for r in reports if r[0] == 2]
        assert counts == sorted(counts, reverse=True) and len(set(counts)) > 5
        assert counts[0] > counts[-1] == len(result.views)


def test_iterative_beats_smith_at_equal_budget(small):
    """The paper's claim on a toy scene: at the same image budget, the iterative planner
    lifts the worst-covered points (the 10th percentile) above Smith's."""
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=40)
    smith, _ = plan(small, "smith2018", constraints, initial_overlap=0.7)
    iterative, _ = plan(small, "iterative", constraints)
    assert 30 <= len(smith.views) <= 40 and len(iterative.views) <= 40
    assert iterative.p10_reconstructability > smith.p10_reconstructability


@pytest.mark.parametrize("altitude", [45.0, 70.0])
def test_iterative_starts_its_lawn_mower_at_the_initial_grid_altitude(small, altitude):
    """Without adjustments the start's nadir views stay where the lawn-mower put them (the
    request's grid altitude is the default 60 m)."""
    result, _ = plan(small, "iterative", FlightConstraints(min_altitude=5.0, max_altitude=80.0,
                                                           max_images=20),
                     initial_grid_altitude=altitude, adjust_evaluations=0, max_iterations=1)
    _, pitch = optical_to_gimbal(result.views.rotations)
    nadir = result.views.positions[np.isclose(pitch, -90.0, atol=0.01)]
    assert len(nadir) >= 5
    np.testing.assert_allclose(nadir[:, 2], altitude, atol=0.01)


def test_iterative_meets_the_image_budget_within_its_time_limit(small, monkeypatch):
    """Cutting an iteration back to the image budget takes the planner's deadline, so that
    once the time is up the excess goes in one step (as zhou2020's): without it, one
    iteration of industrial_0's Inter plan with the learned predictor ran 100 s past a 150 s
    limit, recomputing the redundancy of every view."""
    from recon_core.planning import iterative_planner

    calls = []

    def spy(evaluator, threshold, max_views, check_canceled, budget=None, **kwargs):
        calls.append((max_views, budget))
        return eliminate(evaluator, threshold, max_views, check_canceled, budget, **kwargs)

    eliminate = iterative_planner.eliminate_redundant
    monkeypatch.setattr(iterative_planner, "eliminate_redundant", spy)
    result, _ = plan(small, "iterative", FlightConstraints(min_altitude=5.0, max_altitude=80.0,
                                                           max_images=25), time_limit_s=600.0)
    assert len(result.views) <= 25
    to_budget = [budget for max_views, budget in calls if max_views]
    assert to_budget, "no iteration went over the image budget: the test does not test it"
    assert all(budget is not None and budget.deadline < float("inf") for budget in to_budget)


def test_the_time_limit_bounds_the_whole_plan_tour_and_final_scoring_included(small):
    """time_limit_s counts from the request and the search stops in time to leave the tour
    (here a 2 s solve) and the final scoring inside it. With the limit on the search alone,
    the 300 m goal plan took 610 s for 600 s (README, "Benchmarks"), and this plan would take
    the limit plus the tour's 2 s (6.1 s measured with the old budget). The search here would
    run far past the limit on its own: its target keeps growing for 10,000 iterations. The
    margin is for a loaded machine: the step running at the deadline finishes."""
    limit = 4.0
    request = PlanRequest(camera=CAMERA, planner="iterative", predictor="smith",
                          constraints=FlightConstraints(min_altitude=5.0, max_altitude=80.0,
                                                        max_images=25),
                          parameters={**FAST["iterative"], "max_iterations": 10_000,
                                      "time_limit_s": limit},
                          home=np.array([50.0, -50.0, 1.0]), tour=TourConfig(time_limit_s=2.0))
    started = time.perf_counter()
    result = plan_acquisition(small, request, Progress())
    seconds = time.perf_counter() - started
    assert limit - 1.5 < seconds < limit + 1.5, seconds  # stopped by the limit, and within it
    assert 0 < len(result.views) <= 25
    stages = result.stage_seconds  # where the time went
    assert stages["tour"] >= 2.0 and stages["planner"] < limit - 2.0 and stages["scoring"] > 0
    assert sum(stages.values()) <= result.planning_time_s <= seconds


@pytest.mark.parametrize("planner", ["smith2018", "zhou2020", "iterative"])
def test_a_work_limit_stops_the_search_early_and_at_the_same_plan_every_time(small, planner,
                                                                             monkeypatch):
    """work_limit_points counts the points the predictor scores, not seconds, so a limited
    search is cut short (less work than unlimited, a different plan) and repeats exactly,
    which a time limit on a loaded machine does not. The result reports the work."""
    made = []

    def recording(predictor, camera, check=None):
        made.append(make(predictor, camera, check))
        return made[-1]

    make = small.evaluator
    monkeypatch.setattr(small, "evaluator", recording)
    # iterative without an image budget: no grid start, its work is all in the iterations
    budget = 0 if planner == "iterative" else 25
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=budget)
    def planned(**parameters):
        first = len(made)  # the planner's evaluator is the first one its run makes
        result, _ = plan(small, planner, constraints, **parameters)
        assert result.points_scored == made[first].points_predicted > 0  # even if cut mid-sweep
        return result, np.unique(result.views.positions, axis=0)  # the views, not their tour

    full, full_views = planned()
    limit = full.points_scored // 4
    (limited, views), (_, again) = planned(work_limit_points=limit), planned(work_limit_points=limit)
    assert limited.points_scored < full.points_scored / 2, (limited.points_scored, full.points_scored)
    assert views.shape != full_views.shape or not np.array_equal(views, full_views)
    np.testing.assert_array_equal(views, again)


def test_smith_fills_its_image_budget_with_a_denser_initial_grid(small):
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=40)
    filled, _ = plan(small, "smith2018", constraints, max_sweeps=0)
    fixed, _ = plan(small, "smith2018", constraints, max_sweeps=0, fill_budget=False)
    assert len(fixed.views) < len(filled.views) <= 40, (len(fixed.views), len(filled.views))
    assert len(filled.views) >= 0.8 * 40 > len(fixed.views)  # a step denser would exceed 40


@pytest.mark.parametrize("planner", ["smith2018", "zhou2020", "iterative"])
def test_flight_time_budget_is_planned_within(small, planner):
    unlimited, _ = plan(small, planner, FlightConstraints(min_altitude=5.0, max_altitude=80.0))
    limit = 0.6 * unlimited.flight_time_s
    limited, _ = plan(small, planner, FlightConstraints(min_altitude=5.0, max_altitude=80.0,
                                                        max_flight_time_s=limit))
    assert limited.flight_time_s <= limit
    assert len(limited.views) < len(unlimited.views)
    length = np.linalg.norm(np.diff(limited.path, axis=0), axis=1).sum()
    assert limited.path_length_m == pytest.approx(length)
    assert limited.flight_time_s == pytest.approx(length / 8.0 + 2.0 * len(limited.views))


def test_planner_cancel_is_prompt(small):
    polls = []

    def canceled():
        polls.append(1)
        return len(polls) > 40

    request = PlanRequest(camera=CAMERA, planner="smith2018",
                          constraints=FlightConstraints(min_altitude=5.0, max_altitude=80.0))
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(small, request, Progress(canceled=canceled))
    assert caught.value.code == PlanningErrorCode.CANCELED
    assert len(polls) == 41


def test_a_large_edit_checks_between_its_parts_and_a_raise_abandons_it(small, monkeypatch):
    """A cancel must be heard inside one large step (zhou2020's dense start adds hundreds of
    views at once): the evaluator calls ``check`` between parts of an edit, its values are the
    same as in one part, and a ``check`` that raises leaves the evaluator as it was."""
    from recon_core.planning import evaluation

    rng = np.random.default_rng(3)
    poses = [random_pose(rng, small) for _ in range(40)]
    whole = small.evaluator("smith", CAMERA)
    whole.add(poses)
    monkeypatch.setattr(evaluation, "PREDICT_CHUNK_POINTS", 50)
    checks = []
    parted = small.evaluator("smith", CAMERA, check=lambda: checks.append(1))
    parted.add(poses)
    affected = int(np.count_nonzero(whole.views_per_point()))
    assert affected > 150
    assert len(checks) == 40 // evaluation.CHECK_EVERY_VIEWS + -(-affected // 50)
    np.testing.assert_allclose(parted.values, whole.values, atol=1e-12)

    class Stop(Exception):
        pass

    def stop_at_the_fourth():
        checks.append(1)
        if len(checks) > 3:
            raise Stop

    checks.clear()
    abandoned = small.evaluator("smith", CAMERA, check=stop_at_the_fourth)
    with pytest.raises(Stop):
        abandoned.add(poses)
    assert len(abandoned) == 0 and not abandoned.values.any()


# --- safe legs ----------------------------------------------------------------------------

# Downtown: nine 50 m towers on a 36 m grid, streets 20 m wide.
TOWERS = [((x, y, 26.0), (16.0, 16.0, 50.0)) for x in (-36, 0, 36) for y in (-36, 0, 36)]
DOWNTOWN = [((0, 0, 0.5), (150, 150, 1))] + TOWERS


@pytest.fixture(scope="module")
def downtown():
    mesh = boxes_mesh(DOWNTOWN)
    return PlanningContext(mesh, sample_surface(mesh, 8.0))


def test_plain_tour_of_a_grid_below_tower_height_crosses_towers(downtown):
    """The setup of the next test: without the leg check, the tour passes through towers."""
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=45.0, min_distance_to_proxy=5.0)
    views = plan_oblique_grid(downtown.mesh, CAMERA, ObliqueGridConfig(40.0, 0.5, 0.5))
    views = views.subset(np.nonzero(downtown.safety.check(views.positions, constraints).ok)[0])
    order = order_viewpoints(views.positions, np.zeros(3), TourConfig(time_limit_s=0.2))
    assert len(downtown.safety.unsafe_legs(views.positions[order], constraints)) > 0


@pytest.mark.parametrize("planner", ["oblique", "smith2018", "zhou2020", "iterative"])
def test_every_planner_below_tower_height_passes_the_bridge(downtown, planner):
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=45.0, min_distance_to_proxy=5.0,
                                    max_images=0 if planner == "oblique" else 40)
    home = safe_takeoff_point(downtown.safety, 5.0, 45.0, near=(-70.0, -70.0))  # open ground
    request = PlanRequest(camera=CAMERA, planner=planner, constraints=constraints,
                          grid=ObliqueGridConfig(40.0, 0.5, 0.5),
                          parameters=FAST.get(planner, {}), home=home,
                          tour=TourConfig(time_limit_s=0.2))
    result = plan_acquisition(downtown, request)
    assert result.climb_views == 0  # no climb fits under 45 m: the order itself is safe
    assert np.all(result.views.positions[:, 2] <= 45.0)
    # As the bridge checks it: the take-off climb, the leg to the first view and the return too.
    problems = validate_mission(result.views, MissionLimits(constraints), SafetyChecker(downtown.mesh),
                                home=home)
    assert problems == []
    # And as the bridge sends it: MAVSDK uploads it to the simulated vehicle, item for item.
    from recon_core.flight.mavlink_client import MissionClient, free_udp_port
    from recon_core.flight.mission import mission_item_count, viewpoints_to_waypoints, waypoints_to_raw_items
    from recon_core.flight.vehicle_sim import SimulatedVehicle
    from recon_core.geometry.frames import enu_to_geodetic

    origin = (52.0787, 4.2889, 3.0)
    port = free_udp_port()
    items = waypoints_to_raw_items(viewpoints_to_waypoints(result.views, origin, home_altitude=home[2]))
    with SimulatedVehicle(port, home=tuple(float(v) for v in enu_to_geodetic(home, origin))) as vehicle, \
            MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
        client.connect()
        client.upload(items)
        assert client.progress() == (0, mission_item_count(len(result.views)))
        assert not vehicle.is_finished


def test_an_unset_home_is_the_open_ground_nearest_the_origin_and_its_legs_are_checked(downtown):
    """The map origin lies under the centre tower: the plan takes off from the nearest open
    ground instead, and the whole path from there passes the bridge."""
    assert downtown.safety.inside(np.array([[0.0, 0.0, 10.0]]))[0]
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=100.0, min_distance_to_proxy=5.0)
    result = plan_acquisition(downtown, PlanRequest(camera=CAMERA, constraints=constraints,
                                                    grid=ObliqueGridConfig(60.0, 0.5, 0.5),
                                                    tour=TourConfig(time_limit_s=0.2)))
    home = result.path[0]
    np.testing.assert_allclose(home, safe_takeoff_point(downtown.safety, 5.0, 100.0))
    assert np.hypot(*home[:2]) > 8.0  # off the tower's roof
    assert validate_mission(result.views, MissionLimits(constraints), SafetyChecker(downtown.mesh),
                            home=home) == []


def test_a_home_in_a_tower_or_outside_the_geofence_is_refused(downtown):
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=100.0, min_distance_to_proxy=5.0)
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(downtown, PlanRequest(camera=CAMERA, constraints=constraints, home=np.zeros(3)))
    assert caught.value.code == PlanningErrorCode.INVALID_REQUEST
    assert "take-off climb" in caught.value.message
    fenced = dataclasses.replace(constraints, geofence=[(20.0, -60.0), (60.0, -60.0), (60.0, 60.0),
                                                        (20.0, 60.0)])
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(downtown, PlanRequest(camera=CAMERA, constraints=fenced,
                                               home=np.array([-60.0, 18.0, 1.0])))
    assert caught.value.code == PlanningErrorCode.INVALID_REQUEST
    assert "outside the geofence" in caught.value.message


def test_a_home_leg_through_a_tower_gets_a_climb_over(downtown):
    """One view north of the centre tower and home south of it: the legs from above home to
    the view and back both cross the tower, so each gets a climb over it."""
    position = np.array([[0.0, 20.0, 30.0]])
    from recon_core.geometry.camera import ViewSet
    from recon_core.planning.pipeline import safe_tour

    constraints = FlightConstraints(min_altitude=5.0, max_altitude=100.0, min_distance_to_proxy=5.0)
    home = np.array([0.0, -18.0, 1.0])
    assert not downtown.safety.legs_ok(np.array([[0.0, -18.0, 30.0]]), position, constraints)[0]
    request = PlanRequest(camera=CAMERA, constraints=constraints, home=home)
    ordered, climbs = safe_tour(ViewSet(position, look_at(position[0], [0.0, 40.0, 20.0])[None], CAMERA),
                                downtown, request, Progress())
    assert climbs.tolist() == [0, 1, 3, 4] and len(ordered) == 5
    assert np.all(np.delete(ordered.positions, 2, axis=0)[:, 2] >= 51.0 + 5.0)  # all but the view
    assert validate_mission(ordered, MissionLimits(constraints), SafetyChecker(downtown.mesh),
                            home=home) == []


def test_a_leg_no_order_avoids_gets_a_climb_over(downtown):
    """Two views on opposite sides of a tower: the only tour crosses it, so the pipeline adds
    two nadir views above the tower's height."""
    positions = np.array([[0.0, -20.0, 30.0], [0.0, 20.0, 30.0]])
    views_rot = np.stack([look_at(p, [0.0, 0.0, 30.0]) for p in positions])
    entry = PLANNERS["oblique"]
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=100.0, min_distance_to_proxy=5.0)
    home = np.array([0.0, -20.0, 1.0])  # under the first view: only the way back crosses again
    request = PlanRequest(camera=CAMERA, constraints=constraints, home=home)
    from recon_core.geometry.camera import ViewSet
    from recon_core.planning.pipeline import safe_tour
    ordered, climbs = safe_tour(ViewSet(positions, views_rot, CAMERA), downtown, request,
                                Progress())
    assert entry.name == "oblique" and climbs.tolist() == [1, 2, 4, 5] and len(ordered) == 6
    np.testing.assert_allclose(ordered.positions[[0, 3]], positions)
    assert np.all(ordered.positions[[1, 2, 4, 5], 2] >= 51.0 + 5.0)
    assert validate_mission(ordered, MissionLimits(constraints), SafetyChecker(downtown.mesh),
                            home=home) == []


def test_positions_above_a_roofs_edges_are_not_inside_and_those_in_a_tower_are(downtown):
    """Rays straight down along a roof's edges and corners may slip between its triangles; the
    enclosure test must not call those positions inside the tower (on an AMD EPYC CPU one
    ray above the edge at y = 8 met the tower's floor from behind, and the climb over it was
    refused)."""
    edge = np.linspace(-8.0, 8.0, 17)
    above = np.array([[x, y, 57.0] for x in edge for y in (-8.0, 8.0)]
                     + [[x, y, 57.0] for y in edge for x in (-8.0, 8.0)])
    assert not downtown.safety.inside(above).any()
    within = np.array([[x, y, z] for x in (-7.5, 0.0, 7.9) for y in (-7.9, 0.0, 7.5)
                       for z in (2.0, 30.0, 50.9)])
    assert downtown.safety.inside(within).all()


# A courtyard closed by four 50 m walls: a view inside it at 20 m has no way out under a 45 m
# ceiling.
COURTYARD = [((0, 0, 0.5), (200, 200, 1))] + [
    ((x, y, 26.0), size) for x, y, size in ((0, 25, (60, 10, 50)), (0, -25, (60, 10, 50)),
                                            (25, 0, (10, 40, 50)), (-25, 0, (10, 40, 50)))]


def test_a_view_no_safe_leg_reaches_is_dropped_and_the_rest_is_toured():
    from recon_core.geometry.camera import ViewSet
    from recon_core.planning.pipeline import UnreachableView, reachable_tour, safe_tour

    mesh = boxes_mesh(COURTYARD)
    context = PlanningContext(mesh, sample_surface(mesh, 8.0))
    outside = [[x, y, 30.0] for x in (-70.0, -45.0, 45.0, 70.0) for y in (-70.0, -45.0, 45.0, 70.0)]
    positions = np.array(outside[:8] + [[0.0, 0.0, 20.0]] + outside[8:])
    views = ViewSet(positions, np.stack([look_at(p, [0.0, 0.0, 0.0]) for p in positions]), CAMERA)
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=45.0, min_distance_to_proxy=5.0)
    request = PlanRequest(camera=CAMERA, constraints=constraints, home=np.array([-90.0, -90.0, 1.0]),
                          tour=TourConfig(time_limit_s=0.2))
    with pytest.raises(UnreachableView) as caught:
        safe_tour(views, context, request, Progress())
    assert caught.value.view == 8  # the courtyard view, not its partner outside
    ordered, climbs, dropped = reachable_tour(views, context, request, Progress())
    assert dropped == 1 and len(climbs) == 0 and len(ordered) == len(views) - 1
    assert not np.any(np.all(np.isclose(ordered.positions, [0.0, 0.0, 20.0]), axis=1))
    assert validate_mission(ordered, MissionLimits(constraints), SafetyChecker(mesh)) == []
    # More unreachable views than a tenth of the plan: the plan fails with the reason.
    with pytest.raises(UnreachableView, match="no safe route"):
        reachable_tour(views.subset(np.arange(6, 11)), context, request, Progress())


# --- parameters and bad input -------------------------------------------------------------

def test_parameters_are_typed_documented_and_validated():
    config_type = PLANNERS["iterative"].config_type
    config = build_config(config_type, {"points_per_iteration": 5, "target": 2}, planner="iterative")
    assert config.points_per_iteration == 5 and config.target == 2.0
    assert parse_parameters_text("max_iterations: 3\nseed: 7") == {"max_iterations": 3, "seed": 7}
    assert parse_assignments(["step_m=2.5", "max_sweeps=1"]) == {"step_m": 2.5, "max_sweeps": 1}
    for name, entry in PLANNERS.items():
        from recon_core.planning.parameters import describe
        lines = describe(entry.config_type)
        assert lines and all(line.split(": ", 1)[1] for line in lines), name  # every field documented
    with pytest.raises(ValueError, match="unknown parameter 'nope'.*points_per_iteration"):
        build_config(config_type, {"nope": 1}, planner="iterative")
    for not_an_integer in ("many", math.inf, -math.inf, math.nan, 2.5):
        with pytest.raises(ValueError, match="must be an integer"):
            build_config(config_type, {"max_iterations": not_an_integer})
    assert parse_assignments(["max_iterations=.inf"]) == {"max_iterations": math.inf}
    with pytest.raises(ValueError, match="must be an integer"):  # as the CLI would pass it
        build_config(config_type, parse_assignments(["max_iterations=.inf"]))
    with pytest.raises(ValueError, match="must be a number"):
        build_config(config_type, {"target": True})
    with pytest.raises(ValueError, match="views_per_point"):
        build_config(config_type, {"views_per_point": 50})
    with pytest.raises(ValueError, match="candidate views per iteration"):  # not a memory error
        build_config(config_type, {"points_per_iteration": 100_000, "candidates_per_point": 100})
    build_config(config_type, {"points_per_iteration": 10_000, "candidates_per_point": 100})
    with pytest.raises(ValueError, match="pushes"):  # not hours of pushing 1 mm at a time
        build_config(PLANNERS["zhou2020"].config_type, {"push_step_m": 0.001})
    with pytest.raises(ValueError, match="mapping"):
        parse_parameters_text("[1, 2]")
    with pytest.raises(ValueError, match="name=value"):
        parse_assignments(["oops"])


@pytest.mark.parametrize("change, code, words", [
    (dict(parameters={"max_sweeps": -1}), PlanningErrorCode.INVALID_REQUEST, "max_sweeps"),
    (dict(parameters={"bogus": 1}), PlanningErrorCode.INVALID_REQUEST, "bogus"),
    (dict(predictor="no_such_predictor"), PlanningErrorCode.UNKNOWN_PREDICTOR, "no_such_predictor"),
    (dict(geofence=[(200.0, 200.0), (210.0, 200.0), (210.0, 210.0)]),
     PlanningErrorCode.NO_FEASIBLE_PLAN, "no viewpoints"),
    (dict(max_flight_time_s=5.0), PlanningErrorCode.NO_FEASIBLE_PLAN, "flight time"),
    (dict(max_images=1), PlanningErrorCode.NO_FEASIBLE_PLAN, "reconstructed only from two views"),
    (dict(max_leg_m=10.0), PlanningErrorCode.NO_FEASIBLE_PLAN, "over max_leg_m 10 m"),
    (dict(max_leg_m=float("nan")), PlanningErrorCode.INVALID_REQUEST, "max_leg_m"),
])
@pytest.mark.parametrize("planner", ["smith2018", "zhou2020", "iterative"])
def test_bad_requests_get_clear_codes(small, planner, change, code, words):
    change = dict(change)
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0,
                                    geofence=change.pop("geofence", []),
                                    max_flight_time_s=change.pop("max_flight_time_s", 0.0),
                                    max_images=change.pop("max_images", 0))
    parameters = change.pop("parameters", {})
    if "max_sweeps" in parameters and planner != "smith2018":  # the same fault in its own terms
        parameters = {"zhou2020": {"init_spacing": -1.0}, "iterative": {"max_iterations": -1}}[planner]
        words = next(iter(parameters))
    if planner == "zhou2020" and "flight time" in words:
        # Cut to the time, its few views may see no point twice (the budget is still named).
        words = ("flight time", "from two views")
    request = PlanRequest(camera=CAMERA, planner=planner, constraints=constraints,
                          parameters={**FAST[planner], **parameters}, **change)
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(small, request)
    assert caught.value.code == code
    assert any(w in caught.value.message for w in ((words,) if isinstance(words, str) else words)), \
        caught.value.message


def test_an_empty_proxy_is_refused():
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(trimesh.Trimesh()), PlanRequest(camera=CAMERA,
                                                                          planner="iterative"))
    assert caught.value.code == PlanningErrorCode.NO_PROXY


# --- re-planning in flight ----------------------------------------------------------------

def test_replan_keeps_the_photos_taken_and_improves_the_rest_from_the_vehicle(small):
    """Half a plan flown: the re-plan returns a new rest that, with the photos taken, the
    predictor scores higher than the old rest; it never returns a photo taken, stays in the
    budget they leave, starts its tour at the vehicle and passes the bridge's continuation
    check."""
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=30)
    first, _ = plan(small, "iterative", constraints, max_iterations=1)
    flown = first.views.subset(np.arange(10))
    # A poor rest: the remaining views pulled away from the buildings, looking level.
    rest = first.views.subset(np.arange(10, len(first.views)))
    poor = rest.positions + [60.0, 60.0, 0.0]
    rest = type(rest)(poor, np.repeat(look_at(poor[0], poor[0] + [1.0, 0, 0])[None], len(poor), 0),
                      rest.camera)
    vehicle = flown.positions[-1] + [0.0, 0.0, 2.0]
    request = PlanRequest(camera=CAMERA, planner="iterative", predictor="smith",
                          constraints=constraints, parameters=FAST["iterative"],
                          home=np.array([50.0, -50.0, 1.0]), tour=TourConfig(time_limit_s=0.2),
                          flown=flown, initial=rest, start=vehicle)
    result = plan_acquisition(small, request)
    assert 0 < len(result.views) <= 30 - len(flown)
    taken = {tuple(np.round(p, 3)) for p in flown.positions}
    assert not taken & {tuple(np.round(p, 3)) for p in result.views.positions}
    np.testing.assert_allclose(result.path[0], vehicle)
    np.testing.assert_allclose(result.path[-1], request.home)
    before = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                  small.caster, make_predictor("smith"))
    before.add([Pose(p, r) for p, r in zip(flown.positions, flown.rotations)]
               + [Pose(p, r) for p, r in zip(rest.positions, rest.rotations)])
    assert result.mean_reconstructability > before.values.mean() + 0.05
    # The scores count the photos taken: recomputed from scratch with them.
    after = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                 small.caster, make_predictor("smith"))
    after.add([Pose(p, r) for p, r in zip(flown.positions, flown.rotations)]
              + [Pose(p, r) for p, r in zip(result.views.positions, result.views.rotations)])
    np.testing.assert_allclose(result.values, after.from_scratch(), rtol=1e-9)
    checker = SafetyChecker(small.mesh)
    assert validate_mission(result.views, MissionLimits(constraints), checker,
                            home=request.home, start=vehicle) == []


def test_replan_refusals(small):
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, max_images=12)
    first, _ = plan(small, "iterative", constraints, max_iterations=1)
    base = dict(camera=CAMERA, predictor="smith", constraints=constraints, home=np.zeros(3))
    cases = {
        "oblique": (dict(planner="oblique", flown=first.views, initial=first.views,
                         start=np.zeros(3)), PlanningErrorCode.INVALID_REQUEST, "does not re-plan"),
        "no start": (dict(planner="iterative", flown=first.views, initial=first.views),
                     PlanningErrorCode.INVALID_REQUEST, "vehicle's position"),
        "budget spent": (dict(planner="iterative", flown=first.views.subset(np.arange(12) % len(first.views)),
                              initial=first.views, start=np.array([0.0, 0.0, 30.0])),
                         PlanningErrorCode.NO_FEASIBLE_PLAN, "whole budget"),
    }
    for name, (fields, code, text) in cases.items():
        with pytest.raises(PlanningError) as caught:
            plan_acquisition(small, PlanRequest(**base, **fields))
        assert caught.value.code == code and text in caught.value.message, name


def test_open_tour_ends_at_its_end_point():
    """With ``end``, the order is a path start -> views -> end: on a line of stations, from
    one end of the line to a point past the other, it runs straight along the line."""
    positions = np.array([[x, 0.0, 30.0] for x in (40.0, 10.0, 30.0, 20.0, 0.0)])
    order = order_viewpoints(positions, np.array([-10.0, 0.0, 30.0]), TourConfig(time_limit_s=0.2),
                             end=np.array([60.0, 0.0, 30.0]))
    np.testing.assert_array_equal(positions[order][:, 0], [0.0, 10.0, 20.0, 30.0, 40.0])
    back = order_viewpoints(positions, np.array([60.0, 0.0, 30.0]), TourConfig(time_limit_s=0.2),
                            end=np.array([-10.0, 0.0, 30.0]))
    np.testing.assert_array_equal(positions[back][:, 0], [40.0, 30.0, 20.0, 10.0, 0.0])


def test_elimination_out_of_time_meets_the_image_budget_in_one_step(small):
    """With its time up, the elimination still cuts to max_views, but at once, most redundant
    first, instead of one removal (and its re-predictions) at a time: a dense zhou2020 start
    then meets its time limit."""
    from recon_core.planning.optimise import Budget, eliminate_redundant

    rng = np.random.default_rng(8)
    poses = [random_pose(rng, small) for _ in range(60)]
    runs = {}
    for name, budget in (("unlimited", Budget()), ("out of time", Budget(deadline=0.0))):
        evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                         small.caster, make_predictor("smith"))
        evaluator.add(poses)
        work = evaluator.points_predicted
        removed = eliminate_redundant(evaluator, 0.5, 10, lambda: None, budget)
        runs[name] = (removed, len(evaluator), evaluator.points_predicted - work)
    assert runs["unlimited"][:2] == runs["out of time"][:2] == (50, 10)
    assert runs["out of time"][2] < runs["unlimited"][2] / 5, runs


@pytest.mark.parametrize("predictor", ["smith", "learned"])
def test_probed_elimination_removes_the_same_views_for_less_work(small, predictor, monkeypatch):
    """The threshold rule's probe (a few weak points predicted first) keeps the removals and
    their order, and predicts fewer points; and the rule runs to its end: no view left could
    go. The learned predictor can rise when a view goes, so a stale redundancy is no upper
    bound there (before that was handled, the probe kept a view the exact rule removed). The
    threshold is a quantile of the start's values, whatever the predictor's scale."""
    from recon_core.planning import optimise

    rng = np.random.default_rng(3)
    poses = [random_pose(rng, small) for _ in range(40)]
    runs = {}
    for probe in (0, 8):
        monkeypatch.setattr(optimise, "PROBE_POINTS", probe)
        evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                         small.caster, make_predictor(predictor))
        evaluator.add(poses)
        threshold = float(np.quantile(evaluator.values[evaluator.views_per_point() > 0], 0.2))
        work = evaluator.points_predicted
        optimise.eliminate_redundant(evaluator, threshold, 0, lambda: None)
        runs[probe] = (evaluator.slots, evaluator.values, evaluator.points_predicted - work)
        assert all(optimise.redundancy(evaluator, slot, threshold) < threshold
                   for slot in evaluator.slots)
    assert 0 < len(runs[0][0]) < len(poses)  # some views went, some stayed
    assert runs[8][0] == runs[0][0]
    np.testing.assert_array_equal(runs[8][1], runs[0][1])
    assert runs[8][2] < runs[0][2], runs


@pytest.mark.parametrize("predictor", ["smith", "learned"])
def test_a_cut_to_the_budget_starts_from_probed_bounds_and_keeps_the_same_views(small, predictor,
                                                                                monkeypatch):
    """Cutting a plan to its budget (the pipeline's trim after the tour's climbs, an
    iteration's cut) removes the most redundant views whatever the threshold, so each value
    it acts on must be exact. Starting from the probes' upper bounds, made exact only when
    they reach the top, keeps the same views, with the learned predictor for less
    prediction: the full test of every view made the trim of the 300 m goal plan take 95 s
    (README, "Benchmarks"). Neither start is an exact greedy (a stale redundancy can rise as
    views go), so the order of the removals may differ on ties."""
    from recon_core.planning import optimise

    rng = np.random.default_rng(6)
    poses = [random_pose(rng, small) for _ in range(40)]
    runs = {}
    for probe in (0, 8):
        monkeypatch.setattr(optimise, "PROBE_POINTS", probe)
        evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                         small.caster, make_predictor(predictor))
        evaluator.add(poses)
        threshold = float(np.quantile(evaluator.values[evaluator.views_per_point() > 0], 0.8))
        work = evaluator.points_predicted
        optimise.eliminate_redundant(evaluator, threshold, 34, lambda: None, remove_redundant=False)
        runs[probe] = (evaluator.slots, evaluator.values, evaluator.points_predicted - work)
        assert len(evaluator) == 34
        np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), atol=1e-6)
    assert sorted(runs[8][0]) == sorted(runs[0][0])
    np.testing.assert_array_equal(runs[8][1], runs[0][1])
    if predictor == "learned":
        assert runs[8][2] < 0.8 * runs[0][2], runs


def test_an_adjustment_scored_on_a_sample_applies_only_what_all_points_gain(small):
    """Candidate poses scored on a sample of the points: every applied move raises the
    capped objective over all points, and the search still finds moves."""
    from recon_core.planning.optimise import AdjustSettings, adjust_view

    rng = np.random.default_rng(5)
    evaluator = IncrementalEvaluator(small.samples.positions, small.samples.normals, CAMERA,
                                     small.caster, make_predictor("smith"))
    slots = evaluator.add([random_pose(rng, small) for _ in range(10)])
    settings = AdjustSettings(5.0, 15.0, 12, cap=3.0, min_gain=0.01, sample_points=3)
    assert all(len(evaluator.seen_by(slot)) > 3 for slot in slots)  # the sample is used
    moved = 0
    for slot in slots:
        before = np.minimum(evaluator.values, 3.0).sum()
        if adjust_view(evaluator, slot, settings, small.safety, FlightConstraints(),
                       lambda: None) is not None:
            moved += 1
            assert np.minimum(evaluator.values, 3.0).sum() > before + 0.01
        np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), atol=1e-9)
    assert moved > 0


def test_a_planner_within_the_budget_leaves_room_for_its_climbs(downtown, monkeypatch):
    """Three views each side of the centre tower, which no leg under its top can pass: the
    tour needs a climb over it and another on the way back home (four more photos). A planner
    that plans within max_images = 8 gives up two views instead of failing with 10 images.
    The views go from the tour as it is, climbs kept, without ordering it again (the 300 m
    goal plan's second tour took 7 s), and the trim's prediction is the plan's score."""
    from recon_core.geometry.camera import ViewSet
    from recon_core.planning import pipeline
    from recon_core.planning.pipeline import PlannerEntry, score_views

    positions = np.array([[x, y, 30.0] for y in (-18.0, 18.0) for x in (-6.0, 0.0, 6.0)])
    views = ViewSet(positions, np.stack([look_at(p, [p[0], 0.0, 20.0]) for p in positions]), CAMERA)
    PLANNERS["fixed_views"] = PlannerEntry("fixed_views", "these six views", lambda *_: views,
                                           fits_budget=True)
    tours = []
    monkeypatch.setattr(pipeline, "order_viewpoints",
                        lambda *args, **kwargs: tours.append(1) or order_viewpoints(*args, **kwargs))
    try:
        request = PlanRequest(camera=CAMERA, planner="fixed_views", constraints=FlightConstraints(
            min_altitude=5.0, max_altitude=100.0, min_distance_to_proxy=5.0, max_images=8),
            home=np.array([0.0, -18.0, 1.0]), tour=TourConfig(time_limit_s=0.2))
        result = plan_acquisition(downtown, request)
    finally:
        del PLANNERS["fixed_views"]
    assert result.climb_views == 4 and len(result.views) == 8 and len(tours) == 1
    assert validate_mission(result.views, MissionLimits(request.constraints),
                            SafetyChecker(downtown.mesh), home=request.home) == []
    np.testing.assert_allclose(result.values, score_views(downtown, request, result.views, Progress()))


def test_a_trim_out_of_time_cuts_at_once_the_views_others_see_best(small):
    """A trim past its deadline predicts nothing to choose: the views whose points the most
    other views also see go, in one step, and the rest keep their order. With time, the
    trim tests only the likeliest views and keeps its choice exact for them."""
    from recon_core.geometry.camera import ViewSet
    from recon_core.planning.pipeline import _likely_redundant, _trim, score_views

    rng = np.random.default_rng(11)
    poses = [random_pose(rng, small) for _ in range(40)]
    views = ViewSet(np.array([p.position for p in poses]), np.stack([p.rotation for p in poses]), CAMERA)
    request = PlanRequest(camera=CAMERA, predictor="smith")
    full = small.evaluator("smith", CAMERA)
    full.add(poses)
    likeliest = _likely_redundant(full, np.arange(40))
    per_point = full.views_per_point()
    weakest = [per_point[full.seen_by(slot)].min() for slot in likeliest if len(full.seen_by(slot))]
    assert weakest == sorted(weakest, reverse=True) and weakest[0] > weakest[-1]
    kept, evaluator = _trim(views, 34, small, request, Progress(), deadline=0.0)
    assert kept.tolist() == sorted(set(range(40)) - set(likeliest[:6]))
    assert evaluator.points_predicted <= 2 * full.points_predicted  # the build and one removal
    np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), atol=1e-9)
    pinned = np.array(likeliest[:6])  # e.g. the climbs of a tour: they stay
    kept, evaluator = _trim(views, 30, small, request, Progress(), pinned=pinned)
    assert len(kept) == 36 and set(pinned) <= set(kept.tolist())
    np.testing.assert_allclose(evaluator.values, score_views(small, request, views.subset(kept),
                                                             Progress()))


def test_zhou2020s_pushes_out_of_obstacles_can_be_canceled(small):
    """Each push out along the normals tests every pending view: a cancel is heard between
    pushes, not only after the dense start is built."""
    from recon_core.planning.zhou_planner import Zhou2020Config, normal_views

    config = Zhou2020Config(view_distance=1.0, push_step_m=1.0, max_push_m=40.0)
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=80.0, min_distance_to_proxy=8.0)
    calls = []
    poses = normal_views(small, np.arange(len(small.samples)), config, constraints,
                         lambda: calls.append(1))
    assert len(poses) > 0 and len(calls) > 3  # views 1 m out are too close: pushed 8 m or more

    def cancel_at_the_third():
        calls.append(1)
        if len(calls) == 3:
            raise PlanningError(PlanningErrorCode.CANCELED, "canceled")

    calls.clear()
    with pytest.raises(PlanningError):
        normal_views(small, np.arange(len(small.samples)), config, constraints, cancel_at_the_third)
    assert len(calls) == 3
