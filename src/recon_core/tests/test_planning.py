"""The planning core: oblique grid, safety constraints, OR-Tools tour and the pipeline."""

import itertools
import math
import time

import numpy as np
import pytest
import trimesh

from recon_core.errors import PlanningError, PlanningErrorCode
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical, look_at, optical_to_gimbal
from recon_core.planning import PLANNERS, PlanningContext, PlanRequest, Progress, plan_acquisition
from recon_core.planning.constraints import (
    FlightConstraints,
    SafetyChecker,
    flown_path,
    polygon_from_flat,
)
from recon_core.planning.oblique import ObliqueGridConfig, grid_stations, plan_oblique_grid
from recon_core.planning.pipeline import PlannerEntry, register_planner
from recon_core.planning.tour import TourConfig, order_viewpoints, tour_length

# A ground slab (top at z = 1) with one box building; every box is (centre, size).
GROUND = ((0.0, 0.0, 0.5), (80.0, 80.0, 1.0))
BUILDING = ((0.0, 0.0, 13.0), (16.0, 16.0, 24.0))


def box_scene(boxes=(GROUND, BUILDING), shift=(0.0, 0.0, 0.0)):
    parts = [trimesh.creation.box(size).apply_translation(np.add(centre, shift))
             for centre, size in boxes]
    return trimesh.util.concatenate(parts)


def distance_to_boxes(points, boxes=(GROUND, BUILDING)):
    """Distance from points outside every box to the nearest box (axis-aligned, exact)."""
    points = np.atleast_2d(points)
    out = np.full(len(points), np.inf)
    for centre, size in boxes:
        gap = np.maximum(np.abs(points - centre) - np.asarray(size) / 2.0, 0.0)
        out = np.minimum(out, np.linalg.norm(gap, axis=1))
    return out


def inside_boxes(points, boxes=(GROUND, BUILDING)):
    points = np.atleast_2d(points)
    return np.any([np.all(np.abs(points - c) < np.asarray(s) / 2.0, axis=1) for c, s in boxes],
                  axis=0)


@pytest.fixture(scope="module")
def scene():
    return box_scene()


@pytest.fixture(scope="module")
def checker(scene):
    return SafetyChecker(scene)


# --- oblique grid -------------------------------------------------------------------------

# Non-square pixels and a non-square image, so swapping width/height or fx/fy is detected.
CAMERA = CameraModel(1000, 600, fx=800.0, fy=750.0, cx=500.0, cy=300.0)


def pinhole_footprint(camera, height):
    """Ground extent of a nadir image: tan(half fov) = (size / 2) / focal length."""
    return 2.0 * height * (camera.width / 2.0) / camera.fx, 2.0 * height * (camera.height / 2.0) / camera.fy


def axes(heading_deg):
    h = math.radians(heading_deg)
    return np.array([math.sin(h), math.cos(h)]), np.array([math.cos(h), -math.sin(h)])


def stations_of(views, per_station=5):
    positions = views.positions
    stations = positions[::per_station]
    for k in range(per_station):
        np.testing.assert_allclose(positions[k::per_station], stations)
    return stations


@pytest.mark.parametrize("heading_deg, front, side", [(0.0, 0.8, 0.7), (90.0, 0.6, 0.3),
                                                      (30.0, 0.75, 0.65)])
def test_oblique_spacing_follows_overlap_footprint_and_height(heading_deg, front, side):
    shift = (5.0, -3.0, 7.0)  # proxy's lowest point at z = 7: height above it is altitude - 7
    mesh = box_scene(shift=shift)
    config = ObliqueGridConfig(flight_altitude=57.0, front_overlap=front, side_overlap=side,
                               oblique_pitch_deg=45.0, heading_deg=heading_deg)
    views = plan_oblique_grid(mesh, CAMERA, config)
    height = 57.0 - 7.0
    across_m, along_m = pinhole_footprint(CAMERA, height)
    photo_spacing, line_spacing = along_m * (1 - front), across_m * (1 - side)

    stations = stations_of(views)
    np.testing.assert_allclose(views.positions[:, 2], 57.0)
    along_axis, across_axis = axes(heading_deg)
    a, c = stations[:, :2] @ along_axis, stations[:, :2] @ across_axis

    lines = np.unique(np.round(c, 6))
    np.testing.assert_allclose(np.diff(lines), line_spacing, rtol=1e-9)
    for offset in lines:
        on_line = np.isclose(c, offset, atol=1e-6)
        np.testing.assert_allclose(np.diff(np.sort(a[on_line])), photo_spacing, rtol=1e-9)
    # Every line has the same photo positions: a rectangular grid.
    ticks = np.unique(np.round(a, 6))
    assert len(stations) == len(lines) * len(ticks)

    # The grid extends the proxy's footprint by height / tan(pitch) and is centred on it.
    margin = height / math.tan(math.radians(45.0))
    lo, hi = mesh.bounds[:, :2]
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    for values, corner_values, step in ((a, corners @ along_axis, photo_spacing),
                                        (c, corners @ across_axis, line_spacing)):
        need_lo, need_hi = corner_values.min() - margin, corner_values.max() + margin
        assert values.min() <= need_lo + 1e-6 and values.max() >= need_hi - 1e-6
        assert values.max() - values.min() < need_hi - need_lo + step + 1e-6
        assert 0.5 * (values.min() + values.max()) == pytest.approx(0.5 * (need_lo + need_hi))


def test_oblique_stations_fly_a_lawn_mower():
    config = ObliqueGridConfig(flight_altitude=50.0, front_overlap=0.7, side_overlap=0.6)
    stations = stations_of(plan_oblique_grid(box_scene(), CAMERA, config))
    steps = np.diff(stations, axis=0)[:, :2]
    lengths = np.linalg.norm(steps, axis=1)
    across_m, along_m = pinhole_footprint(CAMERA, 50.0)
    in_line = np.isclose(lengths, along_m * 0.3)
    # Heading 0: lines run North-South; each line change steps East by the line spacing.
    np.testing.assert_allclose(steps[in_line, 0], 0.0, atol=1e-9)
    line_changes = np.nonzero(~in_line)[0]
    np.testing.assert_allclose(steps[line_changes], [[across_m * 0.4, 0.0]] * len(line_changes),
                               atol=1e-9)
    directions = np.sign(steps[in_line, 1])
    line_id = np.cumsum(~in_line)[in_line]
    for line in np.unique(line_id):
        assert len(set(directions[line_id == line])) == 1
    # Consecutive lines are flown in opposite directions.
    first_dirs = [directions[line_id == line][0] for line in np.unique(line_id)]
    assert all(x == -y for x, y in zip(first_dirs, first_dirs[1:]))


def test_oblique_views_point_in_four_directions_at_the_pitch():
    config = ObliqueGridConfig(flight_altitude=45.0, oblique_pitch_deg=35.0, heading_deg=30.0,
                               front_overlap=0.5, side_overlap=0.5)
    views = plan_oblique_grid(box_scene(), CAMERA, config)
    assert len(views) % 5 == 0 and len(views) > 5
    heading, pitch = optical_to_gimbal(views.rotations)
    want_heading = np.tile([30.0, 30.0, 120.0, 210.0, 300.0], len(views) // 5)
    want_pitch = np.tile([-90.0, -35.0, -35.0, -35.0, -35.0], len(views) // 5)
    np.testing.assert_allclose((heading - want_heading + 180) % 360 - 180, 0.0, atol=1e-9)
    np.testing.assert_allclose(pitch, want_pitch, atol=1e-9)
    # The optical axes themselves: horizontal part along the compass heading, dipping 35 deg.
    forward = views.optical_axes
    h, p = np.radians(want_heading), np.radians(want_pitch)
    np.testing.assert_allclose(forward, np.column_stack([np.sin(h) * np.cos(p), np.cos(h) * np.cos(p),
                                                         np.sin(p)]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(views.rotations), 1.0)
    np.testing.assert_allclose(views.rotations[:, 2, 0], 0.0, atol=1e-12)  # no roll


def test_oblique_margin_override_and_minimum_spacing():
    bounds = np.array([[0.0, 0.0], [40.0, 20.0]])
    config = ObliqueGridConfig(front_overlap=0.999, side_overlap=0.0, margin=0.0)
    stations, line_spacing, photo_spacing = grid_stations(bounds, CAMERA, 10.0, config)
    assert photo_spacing == 1.0  # 7.5 m * 0.001 is clamped to one metre
    assert line_spacing == pytest.approx(pinhole_footprint(CAMERA, 10.0)[0])
    assert stations[:, 1].min() <= 0.0 and stations[:, 1].max() >= 20.0
    assert stations[:, 1].max() - stations[:, 1].min() < 21.0
    assert stations[:, 0].min() <= 0.0 and stations[:, 0].max() >= 40.0


@pytest.mark.parametrize("bad", [dict(front_overlap=1.0), dict(side_overlap=-0.1)])
def test_oblique_rejects_bad_overlap(bad):
    with pytest.raises(ValueError, match="overlap"):
        plan_oblique_grid(box_scene(), CAMERA, ObliqueGridConfig(**bad))


def test_oblique_rejects_altitude_below_ground():
    with pytest.raises(ValueError, match="not above"):
        plan_oblique_grid(box_scene(shift=(0, 0, 30)), CAMERA, ObliqueGridConfig(flight_altitude=25.0))


# --- constraints --------------------------------------------------------------------------

def test_polygon_from_flat():
    assert polygon_from_flat([0, 0, 10, 0, 10, 5]) == [(0.0, 0.0), (10.0, 0.0), (10.0, 5.0)]
    assert polygon_from_flat([]) == []
    assert polygon_from_flat([0.0]) == []  # the ROS parameter default: no fence
    with pytest.raises(ValueError, match="at least 3 vertices"):
        polygon_from_flat([0, 0, 1, 1])
    for odd in ([0, 0, 10, 0, 10], [0, 0, 10, 0, 10, 5, 3]):
        with pytest.raises(ValueError, match="even"):
            polygon_from_flat(odd)


FENCE = [(-60.0, -60.0), (60.0, -60.0), (60.0, 60.0), (-60.0, 60.0)]
CASES = {
    "safe": ([30.0, 30.0, 50.0], []),
    "in_building": ([2.0, -3.0, 22.0], ["inside the proxy"]),
    "close": ([13.0, 0.0, 22.0], ["from the proxy", "minimum"]),
    "low": ([30.0, 30.0, 15.0], ["altitude band"]),
    "high": ([30.0, 30.0, 130.0], ["altitude band"]),
    "outside_fence": ([70.0, 0.0, 50.0], ["geofence"]),
    "under_ground": ([30.0, 30.0, 0.5], ["altitude band", "inside the proxy"]),
}


def test_safety_checker_flags_each_violation(checker):
    names = list(CASES)
    positions = np.array([CASES[n][0] for n in names])
    constraints = FlightConstraints(min_altitude=20.0, max_altitude=120.0,
                                    min_distance_to_proxy=8.0, geofence=FENCE)
    report = checker.check(positions, constraints)
    assert report.ok.tolist() == [n == "safe" for n in names]
    np.testing.assert_array_equal(report.inside_proxy, inside_boxes(positions))
    outside = ~inside_boxes(positions)
    np.testing.assert_allclose(report.clearance_m[outside], distance_to_boxes(positions[outside]),
                               atol=1e-6)
    for index, name in enumerate(names):
        reasons = report.reasons(index)
        expected = CASES[name][1]
        assert bool(reasons) == bool(expected), (name, reasons)
        text = "; ".join(reasons)
        for word in expected:
            assert word in text, (name, reasons)
    assert "5.0 m from the proxy" in "; ".join(report.reasons(names.index("close")))
    assert "[20.0, 120.0]" in report.reasons(names.index("low"))[0]


def test_safety_checker_without_fence_and_clearance_threshold(checker):
    positions = np.array([[70.0, 0.0, 50.0], [13.0, 0.0, 22.0]])
    report = checker.check(positions, FlightConstraints(min_altitude=20.0,
                                                        min_distance_to_proxy=4.9))
    assert report.in_geofence.all() and report.ok.all()
    assert not checker.check(positions, FlightConstraints(min_distance_to_proxy=5.1)).ok[1]
    empty = checker.check(np.zeros((0, 3)), FlightConstraints(geofence=FENCE))
    assert empty.ok.shape == (0,)


# --- tour ---------------------------------------------------------------------------------

def closed_length(home, positions, order):
    """The closed tour's length, what the tour solver minimises."""
    return tour_length(np.vstack([home, positions[order], home]))


def flown_length(home, positions, order):
    """The length flown in that order (the climb and the descent straight up and down)."""
    return tour_length(flown_path(positions[order], home))


def test_tour_visits_every_station_once_and_beats_the_input_order():
    rng = np.random.default_rng(3)
    positions = np.column_stack([rng.uniform(-100, 100, (40, 2)), rng.uniform(40, 60, 40)])
    home = np.array([0.0, -120.0, 0.0])
    order = order_viewpoints(positions, home, TourConfig(time_limit_s=0.3))
    assert sorted(order.tolist()) == list(range(40))
    naive = closed_length(home, positions, np.arange(40))
    planned = closed_length(home, positions, order)
    assert planned <= naive + 1e-3
    assert planned < 0.6 * naive  # a random order of 40 points is far from a good tour


def test_tour_is_optimal_on_a_small_set_and_repeatable():
    rng = np.random.default_rng(11)
    positions = np.column_stack([rng.uniform(-50, 50, (7, 2)), np.full(7, 30.0)])
    home = np.array([10.0, -70.0, 0.0])
    best = min(closed_length(home, positions, list(p)) for p in itertools.permutations(range(7)))
    first = order_viewpoints(positions, home, TourConfig(time_limit_s=0.2))
    second = order_viewpoints(positions, home, TourConfig(time_limit_s=0.2))
    assert closed_length(home, positions, first) == pytest.approx(best, abs=0.01)
    assert closed_length(home, positions, second) == pytest.approx(best, abs=0.01)


def test_tour_leaves_and_returns_home_by_the_nearest_stations():
    angles = np.radians(np.arange(12) * 30.0 + 7.0)
    ring = np.column_stack([40 * np.cos(angles), 40 * np.sin(angles), np.full(12, 50.0)])
    scrambled = ring[[5, 0, 9, 2, 11, 7, 3, 10, 1, 6, 8, 4]]
    home = np.array([800.0, 0.0, 50.0])
    order = order_viewpoints(scrambled, home, TourConfig(time_limit_s=0.3))
    nearest = set(np.argsort(np.linalg.norm(scrambled - home, axis=1))[:2].tolist())
    assert {int(order[0]), int(order[-1])} == nearest
    steps = np.linalg.norm(np.diff(scrambled[order], axis=0), axis=1)
    np.testing.assert_allclose(steps, 2 * 40 * math.sin(math.radians(15)), rtol=1e-9)


@pytest.mark.parametrize("neighbours", [8, 1])
def test_the_tour_takes_its_time_limit_once_when_no_order_avoids_an_unsafe_leg(neighbours):
    """Two rows of stations either side of a wall no leg passes: every order crosses it
    twice. The leg-check rounds share one time limit and stop once a solution uses no leg
    not yet checked (with 8 neighbours the crossings are checked up front; with 1 they are
    learned in rounds). They used to solve again, with the whole limit each time, until
    their 8 rounds were spent: 9 s for a 1 s limit."""
    wall = ((0.0, 0.0, 13.0), (70.0, 2.0, 24.0))
    checker = SafetyChecker(box_scene((GROUND, wall)))
    constraints = FlightConstraints(min_distance_to_proxy=3.0)
    positions = np.array([[x, y, 15.0] for y in (8.0, -8.0) for x in np.arange(-25.0, 26.0, 10.0)])

    def legs_ok(starts, ends):
        return checker.legs_ok(starts, ends, constraints)

    started = time.perf_counter()
    order = order_viewpoints(positions, np.array([0.0, 30.0, 1.0]),
                             TourConfig(time_limit_s=1.0, safe_leg_neighbours=neighbours),
                             legs_ok=legs_ok)
    assert time.perf_counter() - started < 1.5
    assert sorted(order.tolist()) == list(range(len(positions)))
    toured = positions[order]
    assert int((~legs_ok(toured[:-1], toured[1:])).sum()) == 2  # the two crossings, no more


def test_tour_keeps_the_views_of_a_station_together_in_input_order():
    rng = np.random.default_rng(5)
    stations = np.column_stack([rng.uniform(-80, 80, (9, 2)), np.full(9, 40.0)])
    positions = np.repeat(stations, 5, axis=0)
    order = order_viewpoints(positions, np.zeros(3), TourConfig(time_limit_s=0.2))
    assert sorted(order.tolist()) == list(range(45))
    blocks = order.reshape(9, 5)
    assert all(np.array_equal(b, np.arange(b[0], b[0] + 5)) for b in blocks)
    assert all(b[0] % 5 == 0 for b in blocks)


def test_tour_trivial_inputs():
    assert order_viewpoints(np.zeros((0, 3)), np.zeros(3)).tolist() == []
    assert order_viewpoints([[1.0, 2.0, 3.0]], np.zeros(3)).tolist() == [0]
    one_station = np.tile([5.0, 5.0, 40.0], (5, 1))
    assert order_viewpoints(one_station, np.zeros(3)).tolist() == [0, 1, 2, 3, 4]
    assert tour_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12]])) == pytest.approx(17.0)
    assert tour_length(np.zeros((1, 3))) == 0.0


# --- pipeline -----------------------------------------------------------------------------

def request(**constraints):
    return PlanRequest(camera=CameraModel.from_hfov(800, 600, 70.0), planner="oblique",
                       constraints=FlightConstraints(**constraints),
                       grid=ObliqueGridConfig(flight_altitude=50.0, front_overlap=0.7,
                                              side_overlap=0.6),
                       home=np.array([50.0, -50.0, 1.0]), tour=TourConfig(time_limit_s=0.2))


def test_plan_acquisition_oblique_returns_only_safe_views(scene):
    req = request(min_altitude=20.0, max_altitude=120.0, geofence=FENCE)
    calls = []
    progress = Progress(report=lambda i, n, mean, p10: calls.append((i, n)))
    result = plan_acquisition(PlanningContext(scene), req, progress)
    proposal = plan_oblique_grid(scene, req.camera, req.grid)
    outside = (np.abs(proposal.positions[:, :2]) >= 60.0).any(axis=1)
    assert outside.any() and not outside.all()
    assert result.proposed == len(proposal)
    assert result.dropped_unsafe == int(outside.sum())
    assert len(result.views) == len(proposal) - int(outside.sum())
    assert SafetyChecker(scene).check(result.views.positions, req.constraints).ok.all()
    assert calls == [(1, len(result.views))]

    # The same views (position and orientation), reordered into a tour that starts and ends home.
    def keys(views):
        return sorted(map(tuple, np.round(np.hstack([views.positions,
                                                     views.rotations.reshape(-1, 9)]), 6)))
    assert keys(result.views) == keys(proposal.subset(np.nonzero(~outside)[0]))
    # The path as the bridge flies it: straight up from home to the first view's altitude,
    # the views, back above home at the last one's, and down.
    home, first, last = np.asarray(req.home), result.views.positions[0], result.views.positions[-1]
    np.testing.assert_allclose(result.path[0], home)
    np.testing.assert_allclose(result.path[1], [home[0], home[1], first[2]])
    np.testing.assert_allclose(result.path[2:-2], result.views.positions)
    np.testing.assert_allclose(result.path[-2], [home[0], home[1], last[2]])
    np.testing.assert_allclose(result.path[-1], home)
    length = np.linalg.norm(np.diff(result.path, axis=0), axis=1).sum()
    assert result.path_length_m == pytest.approx(length)
    assert result.flight_time_s == pytest.approx(length / 8.0 + 2.0 * len(result.views))
    naive = tour_length(flown_path(proposal.positions[~outside], home))
    assert result.path_length_m <= naive + 1e-3


def test_plan_acquisition_drops_views_in_and_near_the_building(scene):
    req = request(min_altitude=10.0, max_altitude=120.0)
    req.grid.flight_altitude = 20.0  # below the 25 m roof
    result = plan_acquisition(PlanningContext(scene), req)
    proposal = plan_oblique_grid(scene, req.camera, req.grid)
    stations = proposal.positions
    unsafe = inside_boxes(stations) | (distance_to_boxes(stations) < 8.0)
    assert unsafe.any()
    assert result.dropped_unsafe == int(unsafe.sum())
    kept = result.views.positions
    assert not inside_boxes(kept).any() and (distance_to_boxes(kept) >= 8.0).all()


@pytest.mark.parametrize("change, code, words", [
    (dict(planner="no_such_planner"), PlanningErrorCode.UNKNOWN_PLANNER, "no_such_planner"),
    (dict(min_altitude=50.0, max_altitude=50.0), PlanningErrorCode.INVALID_REQUEST, "empty"),
    (dict(speed=0.0), PlanningErrorCode.INVALID_REQUEST, "speed"),
    (dict(min_distance_to_proxy=-1.0), PlanningErrorCode.INVALID_REQUEST, "min_distance"),
    (dict(front_overlap=1.0), PlanningErrorCode.INVALID_REQUEST, "front_overlap"),
    (dict(max_altitude=40.0), PlanningErrorCode.NO_FEASIBLE_PLAN, "altitude band"),
    (dict(max_images=10), PlanningErrorCode.NO_FEASIBLE_PLAN, "max_images"),
    (dict(max_flight_time_s=60.0), PlanningErrorCode.NO_FEASIBLE_PLAN, "flight time"),
])
def test_plan_acquisition_errors(scene, change, code, words):
    req = request()
    for key, value in change.items():
        target = req if key == "planner" else req.grid if key.endswith("overlap") else req.constraints
        setattr(target, key, value)
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), req)
    assert caught.value.code == code
    assert words in caught.value.message
    if code == PlanningErrorCode.UNKNOWN_PLANNER:
        assert "oblique" in caught.value.message  # lists what is available


def test_plan_acquisition_cancel(scene):
    polls = []

    def canceled():
        polls.append(1)
        return len(polls) >= 2  # cancel at the second check, after the safety filter

    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), request(), Progress(canceled=canceled))
    assert caught.value.code == PlanningErrorCode.CANCELED
    assert len(polls) == 2
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), request(), Progress(canceled=lambda: True))
    assert caught.value.code == PlanningErrorCode.CANCELED


def test_registry_custom_planner_is_filtered_and_ordered(scene, monkeypatch):
    camera = CameraModel.from_hfov(800, 600, 70.0)
    # Listed in a poor order: home -> first -> third -> fourth -> home is not the shortest.
    positions = np.array([[-30, 30, 50], [0, 0, 20], [30, -30, 50], [30, 30, 50]], float)
    proposal = ViewSet(positions, np.stack([look_at(p, [0, 0, 0]) for p in positions]), camera)
    seen = {}

    def fixed(context, req, config, progress):
        seen["mesh"] = context.mesh
        return proposal

    def broken(context, req, config, progress):
        raise ValueError("cannot plan this")

    monkeypatch.setitem(PLANNERS, "fixed", PlannerEntry("fixed", "test", fixed))
    monkeypatch.setitem(PLANNERS, "broken", PlannerEntry("broken", "test", broken))
    req = request()
    req.planner = "fixed"
    result = plan_acquisition(PlanningContext(scene), req)
    assert seen["mesh"] is scene
    assert result.proposed == 4 and result.dropped_unsafe == 1  # the one inside the building
    assert sorted(map(tuple, result.views.positions)) == sorted(map(tuple, positions[[0, 2, 3]]))
    for view_pos, rot in zip(result.views.positions, result.views.rotations):
        np.testing.assert_allclose(rot, look_at(view_pos, [0, 0, 0]))
    safe = positions[[0, 2, 3]]
    lengths = [flown_length(req.home, safe, list(p)) for p in itertools.permutations(range(3))]
    assert flown_length(req.home, safe, [0, 1, 2]) > min(lengths) + 10.0
    assert result.path_length_m == pytest.approx(min(lengths), abs=0.01)
    req.planner = "broken"
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), req)
    assert caught.value.code == PlanningErrorCode.INVALID_REQUEST
    assert "cannot plan this" in caught.value.message
    with pytest.raises(ValueError, match="twice"):
        register_planner("oblique", "again")(fixed)
    assert PLANNERS["oblique"].description.startswith("industry oblique")


def test_gimbal_helper_matches_oblique_nadir():
    views = plan_oblique_grid(box_scene(), CAMERA, ObliqueGridConfig(heading_deg=0.0))
    np.testing.assert_allclose(views.rotations[0], gimbal_to_optical(0.0, -90.0), atol=1e-12)
    np.testing.assert_allclose(views.rotations[0], look_at([0, 0, 60], [0, 0, 0]), atol=1e-12)


def test_cancel_stops_the_tour_search_early(scene):
    req = request()
    req.tour = TourConfig(time_limit_s=6.0)
    started = {}

    def canceled():
        started.setdefault("t", time.perf_counter())
        return time.perf_counter() - started["t"] > 0.3

    t0 = time.perf_counter()
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), req, Progress(canceled=canceled))
    assert caught.value.code == PlanningErrorCode.CANCELED
    assert time.perf_counter() - t0 < 3.0  # not the 6 s search time limit

    rng = np.random.default_rng(8)
    positions = np.column_stack([rng.uniform(-100, 100, (30, 2)), np.full(30, 40.0)])
    t0 = time.perf_counter()
    order = order_viewpoints(positions, np.zeros(3), TourConfig(time_limit_s=6.0),
                             should_stop=lambda: time.perf_counter() - t0 > 0.2)
    assert time.perf_counter() - t0 < 3.0
    assert sorted(order.tolist()) == list(range(30))
    naive = closed_length(np.zeros(3), positions, np.arange(30))
    assert closed_length(np.zeros(3), positions, order) <= naive + 1e-3


def test_an_empty_proposal_is_no_feasible_plan(scene, monkeypatch):
    """A planner that finds nothing to propose gets the NO_FEASIBLE_PLAN answer, not an
    IndexError from building the message about the first (absent) viewpoint."""
    camera = CameraModel.from_hfov(800, 600, 70.0)

    def nothing(context, req, config, progress):
        return ViewSet(np.zeros((0, 3)), np.zeros((0, 3, 3)), camera)

    monkeypatch.setitem(PLANNERS, "nothing", PlannerEntry("nothing", "test", nothing))
    req = request()
    req.planner = "nothing"
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(PlanningContext(scene), req)
    assert caught.value.code == PlanningErrorCode.NO_FEASIBLE_PLAN


def test_a_cancel_does_not_wait_for_a_slow_predictor_load(scene, monkeypatch):
    """The learned predictors' first load takes seconds (torch, the weights): a cancel during it
    is answered within the cancel poll, and the load, finished in the background, serves the
    next goal without a second load. The slow load is the smith predictor made 3 s late."""
    from recon_core.geometry.sampling import sample_surface
    from recon_core.planning import pipeline

    made, cancel_at = [], []

    def slow_make(name, options):
        made.append(name)
        cancel_at.append(time.monotonic() + 0.5)  # the cancel comes 0.5 s into the load
        time.sleep(3.0)
        return real_make("smith", options)

    real_make = pipeline.make_predictor
    monkeypatch.setattr(pipeline, "make_predictor", slow_make)
    context = PlanningContext(scene, sample_surface(scene, 4.0, seed=0))
    with pytest.raises(PlanningError) as caught:
        plan_acquisition(context, request(), Progress(
            canceled=lambda: bool(cancel_at) and time.monotonic() > cancel_at[0]))
    assert caught.value.code == PlanningErrorCode.CANCELED
    assert made == ["smith"], "canceled before the load began"
    assert time.monotonic() - cancel_at[0] < 0.5, "the cancel waited for the load"
    result = plan_acquisition(context, request())
    assert len(result.views) > 0 and made == ["smith"]
