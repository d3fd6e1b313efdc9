"""From viewpoints to MAVLink mission items, and the checks before a mission may fly."""

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from recon_core.flight.mission import (
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_NAV_TAKEOFF,
    MissionLimits,
    MissionWaypoint,
    RawMissionItem,
    goal_limits,
    mission_differences,
    mission_item_count,
    validate_mission,
    viewpoints_done,
    viewpoints_to_waypoints,
    waypoints_to_raw_items,
)
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import geodetic_to_enu, gimbal_to_optical, look_at
from recon_core.planning.constraints import FlightConstraints, SafetyChecker

ORIGIN = (52.0705, 4.3007, 3.5)  # The Hague, origin altitude 3.5 m
CAMERA = CameraModel.from_hfov(800, 600, 70.0)
RNG = np.random.default_rng(21)


@pytest.fixture(scope="module")
def checker():
    ground = trimesh.creation.box((400.0, 400.0, 1.0)).apply_translation([0, 0, -0.5])
    building = trimesh.creation.box((20.0, 20.0, 30.0)).apply_translation([0, 0, 15.0])
    return SafetyChecker(trimesh.util.concatenate([ground, building]))


def gimbal_views(n=12):
    positions = np.column_stack([RNG.uniform(-150, 150, (n, 2)), RNG.uniform(20, 110, n)])
    headings = RNG.uniform(0, 360, n)
    pitches = RNG.uniform(-90, 0, n)
    pitches[0] = -90.0
    return ViewSet(positions, gimbal_to_optical(headings, pitches), CAMERA), headings, pitches


def safe_line(n=6, spacing=20.0):
    positions = np.column_stack([60.0 + spacing * np.arange(n), np.full(n, 50.0), np.full(n, 60.0)])
    return ViewSet(positions, np.stack([gimbal_to_optical(0.0, -90.0)] * n), CAMERA)


# --- viewpoints -> waypoints ----------------------------------------------------------------

def test_waypoints_round_trip_to_enu_and_relative_altitude():
    views, _, _ = gimbal_views()
    home_altitude = 2.25
    waypoints = viewpoints_to_waypoints(views, ORIGIN, home_altitude=home_altitude, speed_m_s=6.5,
                                        acceptance_radius_m=2.0)
    assert len(waypoints) == len(views)
    lla = np.array([[w.latitude_deg, w.longitude_deg, ORIGIN[2] + home_altitude + w.relative_altitude_m]
                    for w in waypoints])
    np.testing.assert_allclose(geodetic_to_enu(lla, ORIGIN), views.positions, atol=0.01)
    np.testing.assert_allclose([w.relative_altitude_m for w in waypoints],
                               views.positions[:, 2] - home_altitude, atol=1e-9)
    assert all(w.speed_m_s == 6.5 and w.acceptance_radius_m == 2.0 for w in waypoints)
    # North of the origin is a larger latitude, East a larger longitude.
    lat = np.array([w.latitude_deg for w in waypoints])
    lon = np.array([w.longitude_deg for w in waypoints])
    np.testing.assert_array_equal(np.sign(lon - ORIGIN[1]), np.sign(views.positions[:, 0]))
    np.testing.assert_array_equal(np.sign(lat - ORIGIN[0]), np.sign(views.positions[:, 1]))


def test_waypoint_heading_and_pitch_match_the_gimbal_angles():
    views, headings, pitches = gimbal_views()
    waypoints = viewpoints_to_waypoints(views, ORIGIN)
    yaw = np.array([w.gimbal_yaw_deg for w in waypoints])
    pitch = np.array([w.gimbal_pitch_deg for w in waypoints])
    np.testing.assert_allclose((yaw - headings + 180) % 360 - 180, 0.0, atol=1e-7)
    np.testing.assert_allclose(pitch, pitches, atol=1e-7)
    assert np.all((yaw >= 0) & (yaw < 360))


def test_waypoint_heading_and_pitch_of_look_at_views():
    positions = np.array([[0, 0, 50], [30, 0, 40], [0, -20, 60], [-10, 10, 30]], float)
    targets = np.array([[0, 40, 0], [0, 0, 10], [5, -20, 0], [-20, 0, 30]], float)
    views = ViewSet(positions, np.stack([look_at(p, t) for p, t in zip(positions, targets)]), CAMERA)
    waypoints = viewpoints_to_waypoints(views, ORIGIN)
    d = targets - positions
    want_yaw = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360  # clockwise from North
    want_pitch = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
    np.testing.assert_allclose([w.gimbal_yaw_deg for w in waypoints], want_yaw, atol=1e-7)
    np.testing.assert_allclose([w.gimbal_pitch_deg for w in waypoints], want_pitch, atol=1e-7)
    assert want_yaw.tolist() == pytest.approx([0.0, 270.0, 90.0, 225.0])


def test_single_viewpoint_mission():
    views = ViewSet([[10.0, 20.0, 30.0]], [gimbal_to_optical(45.0, -30.0)], CAMERA)
    (waypoint,) = viewpoints_to_waypoints(views, ORIGIN)
    assert waypoint.gimbal_yaw_deg == pytest.approx(45.0)
    assert waypoint.gimbal_pitch_deg == pytest.approx(-30.0)
    assert len(waypoints_to_raw_items([waypoint])) == mission_item_count(1)


# --- waypoints -> raw items ---------------------------------------------------------------

def waypoint(lat=52.0, lon=4.0, **extra):
    values = dict(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=40.0, speed_m_s=7.0,
                  gimbal_pitch_deg=-45.0, gimbal_yaw_deg=90.0, acceptance_radius_m=1.5) | extra
    return MissionWaypoint(**values)


HOME_LLA = (52.0702, 4.2993, 3.5)


@pytest.mark.parametrize("firmware", ["px4", "ardupilot"])
def test_raw_items_structure(firmware):
    views, _, _ = gimbal_views(5)
    waypoints = viewpoints_to_waypoints(views, ORIGIN, home_altitude=1.0, speed_m_s=9.0)
    items = waypoints_to_raw_items(waypoints, hold_s=2.5, firmware=firmware, home_lla=HOME_LLA)
    assert [item.seq for item in items] == list(range(len(items)))
    preamble = 3 if firmware == "ardupilot" else 2
    assert len(items) == preamble + 3 * len(waypoints) + 1
    if firmware == "ardupilot":  # seq 0 is home, AMSL: ArduPilot never flies it
        home = items[0]
        assert (home.command, home.frame) == (16, 0)  # NAV_WAYPOINT, MAV_FRAME_GLOBAL
        assert (home.x, home.y, home.z) == (520702000, 42993000, 3.5)
    takeoff, speed = items[preamble - 2], items[preamble - 1]
    assert (takeoff.command, takeoff.frame) == (22, 3)  # NAV_TAKEOFF, GLOBAL_RELATIVE_ALT
    assert takeoff.z == waypoints[0].relative_altitude_m and (takeoff.x, takeoff.y) == (0, 0)
    assert math.isnan(takeoff.param4)  # keep the heading
    rtl = items[-1]
    assert (rtl.command, rtl.frame, rtl.autocontinue) == (20, 2, 1)  # NAV_RETURN_TO_LAUNCH
    assert (speed.command, speed.frame) == (178, 2)  # DO_CHANGE_SPEED, MAV_FRAME_MISSION
    assert (speed.param1, speed.param2, speed.param3) == (1.0, 9.0, -1.0)  # ground speed 9 m/s
    for k, wp in enumerate(waypoints):
        nav, gimbal, capture = items[preamble + 3 * k: preamble + 3 + 3 * k]
        assert (nav.command, nav.frame) == (16, 3)  # NAV_WAYPOINT, GLOBAL_RELATIVE_ALT
        assert (nav.param1, nav.param2, nav.param4) == (2.5, wp.acceptance_radius_m, wp.gimbal_yaw_deg)
        assert nav.x == round(wp.latitude_deg * 1e7) and nav.y == round(wp.longitude_deg * 1e7)
        assert isinstance(nav.x, int) and isinstance(nav.y, int)
        assert nav.z == wp.relative_altitude_m
        assert (gimbal.command, gimbal.frame) == (1000, 2)
        assert (gimbal.param1, gimbal.param2) == (wp.gimbal_pitch_deg, wp.gimbal_yaw_deg)
        assert gimbal.x == 16  # GIMBAL_MANAGER_FLAGS_YAW_LOCK: yaw in the earth frame
        assert (capture.command, capture.frame) == (2000, 2)
        assert capture.param3 == 1.0  # one image
        assert all(item.autocontinue == 1 for item in (nav, gimbal, capture))


def test_ardupilot_missions_need_a_home_and_firmwares_are_checked():
    with pytest.raises(ValueError, match="home position"):
        waypoints_to_raw_items([waypoint()], firmware="ardupilot")
    with pytest.raises(ValueError, match="unknown firmware 'px5'"):
        waypoints_to_raw_items([waypoint()], firmware="px5")


def test_raw_items_round_latitude_and_longitude_to_nearest():
    # 521234567.6 and -41234567.6 (times 1e7): truncation would give ...567 for both
    items = waypoints_to_raw_items([waypoint(lat=52.12345676, lon=-4.12345676),
                                    waypoint(lat=-33.00000004, lon=151.00000004)])
    assert (items[2].x, items[2].y) == (521234568, -41234568)
    assert (items[5].x, items[5].y) == (-330000000, 1510000000)


def test_raw_items_fly_at_the_first_speed_and_need_a_waypoint():
    items = waypoints_to_raw_items([waypoint(speed_m_s=4.0), waypoint(speed_m_s=12.0)])
    assert items[1].command == 178 and items[1].param2 == 4.0
    with pytest.raises(ValueError):
        waypoints_to_raw_items([])


@pytest.mark.parametrize("firmware", ["px4", "ardupilot"])
@pytest.mark.parametrize("n", [1, 2, 7])
def test_item_count_and_viewpoints_done_agree_with_the_items(n, firmware):
    items = waypoints_to_raw_items([waypoint(lat=52.0 + 1e-4 * k) for k in range(n)],
                                   firmware=firmware, home_lla=HOME_LLA)
    assert mission_item_count(n, firmware) == len(items)
    for done in range(len(items) + 1):
        captured = sum(item.command == 2000 for item in items[:done])
        assert viewpoints_done(done, n, firmware) == captured, done
    assert viewpoints_done(len(items) + 5, n, firmware) == n
    assert viewpoints_done(-3, n, firmware) == 0


# --- validate_mission ---------------------------------------------------------------------

LIMITS = MissionLimits(FlightConstraints(min_altitude=20.0, max_altitude=120.0,
                                         min_distance_to_proxy=8.0))


def test_a_safe_mission_validates(checker):
    assert validate_mission(safe_line(), LIMITS, checker) == []


def test_validate_too_many_items(checker):
    views = safe_line(6)
    exact = MissionLimits(LIMITS.constraints, max_items=mission_item_count(6))
    assert validate_mission(views, exact, checker) == []
    tight = MissionLimits(LIMITS.constraints, max_items=mission_item_count(6) - 1)
    (problem,) = validate_mission(views, tight, checker)
    assert f"{mission_item_count(6)} mission items" in problem and str(tight.max_items) in problem


def test_validate_too_long_leg(checker):
    positions = safe_line(5).positions.copy()
    positions[3:, 1] += 300.0  # leg 2 -> 3 is hypot(20, 300) m
    views = ViewSet(positions, np.stack([gimbal_to_optical(0.0, -90.0)] * 5), CAMERA)
    limits = MissionLimits(FlightConstraints(min_altitude=20.0, geofence=[]), max_leg_m=250.0)
    (problem,) = validate_mission(views, limits, checker)
    assert "leg 2 -> 3" in problem and f"{math.hypot(20, 300):.0f} m" in problem and "250" in problem
    assert validate_mission(views, MissionLimits(limits.constraints, max_leg_m=301.0), checker) == []


def test_validate_non_finite_positions(checker):
    for bad in (np.nan, np.inf):
        positions = safe_line(4).positions.copy()
        positions[2, 0] = bad
        views = ViewSet(positions, np.stack([np.eye(3)] * 4), CAMERA)
        problems = validate_mission(views, LIMITS, checker)
        assert len(problems) == 1 and "NaN" in problems[0]


def test_validate_without_proxy_and_empty():
    problems = validate_mission(safe_line(), LIMITS, None)
    assert len(problems) == 1 and "no proxy" in problems[0]
    empty = ViewSet(np.zeros((0, 3)), np.zeros((0, 3, 3)), CAMERA)
    assert validate_mission(empty, LIMITS, None) == ["the mission has no viewpoints"]


def test_validate_lists_unsafe_viewpoints_by_index(checker):
    positions = safe_line(6, spacing=4.0).positions.copy()
    positions[2] = [3.0, -2.0, 25.0]   # inside the building
    positions[4] = [positions[4, 0], 50.0, 12.0]  # under the altitude band
    positions[5] = [14.0, 0.0, 25.0]   # 4 m from the building's wall
    views = ViewSet(positions, np.stack([gimbal_to_optical(0.0, -90.0)] * 6), CAMERA)
    problems = validate_mission(views, MissionLimits(LIMITS.constraints, max_leg_m=1000.0), checker)
    assert [p.split(" at ")[0] for p in problems] == ["viewpoint 2", "viewpoint 4", "viewpoint 5"]
    assert "inside the proxy" in problems[0] and "[3.0, -2.0, 25.0]" in problems[0]
    assert "altitude band" in problems[1]
    assert "4.0 m from the proxy" in problems[2]


def test_validate_caps_the_list_of_unsafe_viewpoints(checker):
    positions = np.column_stack([np.linspace(-50, 50, 25), np.full(25, 80.0), np.full(25, 10.0)])
    views = ViewSet(positions, np.stack([np.eye(3)] * 25), CAMERA)
    problems = validate_mission(views, LIMITS, checker)
    assert len(problems) == 11
    assert problems[-1] == "... and 15 more unsafe viewpoints"
    assert [p.split(" at ")[0] for p in problems[:10]] == [f"viewpoint {i}" for i in range(10)]


# --- mission_differences ------------------------------------------------------------------

def sample_items():
    return waypoints_to_raw_items([waypoint(lat=52.0 + 1e-4 * k, gimbal_yaw_deg=10.0 * k + 0.123456789)
                                   for k in range(3)])


def test_mission_differences_same_mission():
    items = sample_items()
    assert mission_differences(items, list(items)) == []
    as_float32 = [dataclasses.replace(i, param4=float(np.float32(i.param4)),
                                      param2=float(np.float32(i.param2)), z=float(np.float32(i.z)))
                  for i in items]
    assert mission_differences(items, as_float32) == []


def test_mission_differences_reports_each_change():
    items = sample_items()
    changed = list(items)
    changed[1] = dataclasses.replace(items[1], x=items[1].x + 1)
    changed[2] = dataclasses.replace(items[2], param1=items[2].param1 + 0.01)
    changed[6] = dataclasses.replace(items[6], command=21)
    problems = mission_differences(items, changed)
    assert len(problems) == 3
    assert problems[0].startswith("item 1: x") and problems[1].startswith("item 2: param1")
    assert problems[2].startswith("item 6: command")
    assert mission_differences(items, items[:-1]) == [f"{len(items)} items expected, {len(items) - 1} found"]


def test_mission_differences_nan_params():
    a = [RawMissionItem(0, 2, 178, param4=float("nan"))]
    assert mission_differences(a, [RawMissionItem(0, 2, 178, param4=float("nan"))]) == []
    (problem,) = mission_differences(a, [RawMissionItem(0, 2, 178, param4=0.0)])
    assert "param4" in problem


def test_validate_rejects_a_leg_through_the_building_between_safe_viewpoints(checker):
    # West and East of the 30 m building at 25 m: both viewpoints are 20 m clear of it, the
    # straight leg between them goes through it; a leg passing 8.5 m south of it is fine.
    positions = np.array([[-30.0, 0.0, 25.0], [30.0, 0.0, 25.0], [30.0, -18.5, 25.0],
                          [-30.0, -18.5, 25.0]])
    views = ViewSet(positions, np.stack([gimbal_to_optical(90.0, -30.0)] * 4), CAMERA)
    limits = MissionLimits(FlightConstraints(min_altitude=20.0, max_altitude=120.0,
                                             min_distance_to_proxy=8.0, geofence=[]))
    assert checker.check(positions, limits.constraints).ok.all()
    (problem,) = validate_mission(views, limits, checker)
    assert problem.startswith("leg 0 -> 1 passes") and "8.0 m" in problem
    assert checker.unsafe_legs(positions[1:], limits.constraints).size == 0


def test_take_off_climb_and_legs_to_and_from_home_are_checked():
    """A tower between home and the first viewpoint, and one beside home: the viewpoints and
    the legs between them are safe, the way there and back is not."""
    ground = trimesh.creation.box((400, 400, 1)).apply_translation([0, 0, -0.5])
    between = trimesh.creation.box((10, 10, 36)).apply_translation([50, 0, 18])
    beside = trimesh.creation.box((10, 10, 60)).apply_translation([-50, -105, 30])
    safety = SafetyChecker(trimesh.util.concatenate([ground, between, beside]))
    views = ViewSet(np.array([[0.0, 0, 40], [0.0, 30, 40], [-30.0, 30, 40]]),
                    np.stack([gimbal_to_optical(0.0, -90.0)] * 3), CameraModel.from_hfov(640, 480, 70.0))
    limits = MissionLimits(FlightConstraints(20.0, 120.0, 8.0))
    assert validate_mission(views, limits, safety) == []
    out_problems = validate_mission(views, limits, safety, home=np.array([100.0, 0, 0]))
    # out over the tower, and back past its corner (6.5 m away)
    assert out_problems == ["leg above home -> 0 passes within 8.0 m of the proxy or through it",
                            "leg 2 -> return above home passes within 8.0 m of the proxy or through it"]
    climb = validate_mission(views, limits, safety, home=np.array([-50.0, -95.0, 0]))
    assert "leg take-off -> above home passes within 8.0 m of the proxy or through it" in climb
    assert validate_mission(views, limits, safety, home=np.array([0.0, -60, 0])) == []


def test_safe_takeoff_point_is_the_nearest_open_ground_with_a_clear_climb():
    from recon_core.planning.constraints import CLIMB_MARGIN_M, flight_path, safe_takeoff_point

    ground = trimesh.creation.box((200, 200, 1)).apply_translation([0, 0, -0.5])
    over_origin = trimesh.creation.box((30, 30, 25)).apply_translation([0, 0, 12.5])
    safety = SafetyChecker(trimesh.util.concatenate([ground, over_origin]))
    home = safe_takeoff_point(safety, 8.0, 40.0, step_m=1.0)
    # Open ground 8 m and the planners' 0.25 m margin from the block's side: x or y = 15 + 8.25,
    # 24 on the 1 m grid, the other 0.
    assert home is not None and home[2] == pytest.approx(0.0, abs=1e-6)
    assert sorted(np.abs(home[:2]).tolist()) == [0.0, 24.0]
    views = ViewSet(np.array([[home[0], home[1], 40.0], [home[0] + 10, home[1], 40.0]]),
                    np.stack([gimbal_to_optical(0.0, -90.0)] * 2), CameraModel.from_hfov(640, 480, 70.0))
    path = flight_path(views.positions, home, 8.0)
    assert path[0][2] == pytest.approx(8.0 + CLIMB_MARGIN_M)
    assert len(safety.unsafe_legs(path[:2], FlightConstraints(min_distance_to_proxy=8.0))) == 0
    roofed = SafetyChecker(trimesh.creation.box((500, 500, 25)).apply_translation([0, 0, 12.5]))
    assert safe_takeoff_point(roofed, 8.0, 40.0) is None  # only roofs: nowhere to take off


def test_fence_items_hold_the_polygon_in_wgs84_and_refuse_bad_polygons():
    from recon_core.flight.mission import fence_ceiling_m, fence_items
    from recon_core.geometry.frames import geodetic_to_enu
    from recon_core.planning.constraints import FlightConstraints

    origin = (52.0787, 4.2889, 3.0)
    square = [(-50.0, -50.0), (50.0, -50.0), (50.0, 50.0), (-50.0, 50.0)]
    items = fence_items(square, origin)
    assert [i.seq for i in items] == [0, 1, 2, 3] and {i.param1 for i in items} == {4.0}
    lla = np.array([[i.x / 1e7, i.y / 1e7, origin[2]] for i in items])
    assert geodetic_to_enu(lla, origin)[:, :2] == pytest.approx(np.array(square), abs=0.02)
    for bad in ([(0.0, 0.0), (1.0, 1.0)], [(0.0, 0.0), (1.0, 0.0), (float("nan"), 1.0)]):
        with pytest.raises(ValueError):
            fence_items(bad, origin)
    assert fence_ceiling_m(FlightConstraints(max_altitude=120.0), home_z=4.0) == 116.0
    with pytest.raises(ValueError, match="not above the take-off point"):
        fence_ceiling_m(FlightConstraints(max_altitude=120.0), home_z=130.0)


def test_geojson_geofence_errors_name_the_problem(tmp_path):
    import json

    from recon_core.planning.constraints import geofence_from_geojson

    def fence(coordinates, kind="Polygon"):
        path = tmp_path / f"{len(list(tmp_path.iterdir()))}.geojson"
        path.write_text(json.dumps({"type": kind, "coordinates": coordinates}))
        return path

    origin = (52.0, 4.0, 0.0)
    bow_tie = [[[4.0, 52.0], [4.001, 52.001], [4.001, 52.0], [4.0, 52.001], [4.0, 52.0]]]
    cases = {"intersects itself": fence(bow_tie),
             "at least 3": fence([[[4.0, 52.0], [4.001, 52.0], [4.0, 52.0]]]),
             "longitude, latitude": fence([[[52.0, 4.0], [52.0, 184.0], [52.1, 4.0]]]),
             "must be a GeoJSON Polygon": fence([[4.0, 52.0], [4.1, 52.0]], "LineString")}
    for message, path in cases.items():
        with pytest.raises(ValueError, match=message):
            geofence_from_geojson(path, origin)
    (tmp_path / "broken.geojson").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        geofence_from_geojson(tmp_path / "broken.geojson", origin)


def test_bridge_limits_are_applied_whole_or_refused_naming_the_problem():
    from recon_core.flight.mission import bridge_limits

    good = {"min_altitude": 20.0, "max_altitude": 120.0, "min_distance_to_proxy": 8.0,
            "geofence": [0.0], "max_items": 2000, "max_leg_m": 500.0, "speed": 8.0,
            "home": [1.0, 2.0, 3.0]}
    limits, home, speed = bridge_limits(good)
    assert limits.constraints.max_altitude == 120.0 and home.tolist() == [1.0, 2.0, 3.0] and speed == 8.0
    wrong = [({"min_altitude": 130.0}, "is empty"), ({"speed": 0.0}, "speed must be positive"),
             ({"home": [0.0, 0.0]}, "home must be"), ({"max_altitude": float("nan")}, "finite"),
             ({"geofence": [0.0, 0.0, 1.0, 1.0]}, "at least 3 vertices"),
             ({"min_altitude": -5.0, "max_altitude": 2.0}, "take-off point")]
    for change, message in wrong:
        with pytest.raises(ValueError, match=message):
            bridge_limits(good | change)


def test_goal_limits_narrow_the_bridge_fence_and_never_widen_it():
    bridge = MissionLimits(FlightConstraints(20.0, 120.0, 8.0, geofence=[(-100, -100), (100, -100),
                                                                          (100, 100), (-100, 100)]))
    assert goal_limits(bridge, [], False) == bridge
    inner = [-50.0, -50.0, 50.0, -50.0, 50.0, 50.0, -50.0, 50.0]
    narrowed = goal_limits(bridge, inner, True)
    assert narrowed.constraints.geofence == [(-50, -50), (50, -50), (50, 50), (-50, 50)]
    assert narrowed.constraints.above_ground and not bridge.constraints.above_ground
    assert narrowed.constraints.max_altitude == 120.0 and narrowed.max_items == bridge.max_items
    with pytest.raises(ValueError, match="leaves the bridge's geofence"):
        goal_limits(bridge, [-50.0, -50.0, 150.0, -50.0, 150.0, 50.0, -50.0, 50.0], False)
    with pytest.raises(ValueError, match="intersects itself"):
        goal_limits(bridge, [0.0, 0.0, 10.0, 10.0, 10.0, 0.0, 0.0, 10.0], False)  # a bow tie
    with pytest.raises(ValueError, match="3 vertices"):
        goal_limits(bridge, [0.0, 0.0, 10.0, 10.0], False)
    unfenced = MissionLimits(FlightConstraints(20.0, 120.0, 8.0))
    assert goal_limits(unfenced, inner, False).constraints.geofence == narrowed.constraints.geofence


def test_a_continuation_has_no_take_off_and_counts_its_photos():
    """The rest of a mission uploaded in flight: no take-off item, the photos counted from
    its own preamble, on both firmwares."""
    views = ViewSet(np.array([[0.0, 0.0, 40.0], [10.0, 0.0, 40.0]]),
                    np.stack([gimbal_to_optical(0.0, -90.0)] * 2), CameraModel.from_hfov(800, 600, 70.0))
    waypoints = viewpoints_to_waypoints(views, (52.0, 4.3, 0.0))
    for firmware in ("px4", "ardupilot"):
        items = waypoints_to_raw_items(waypoints, firmware=firmware, home_lla=(52.0, 4.3, 0.0),
                                       takeoff=False)
        assert MAV_CMD_NAV_TAKEOFF not in [item.command for item in items]
        assert len(items) == mission_item_count(2, firmware, takeoff=False) \
            == mission_item_count(2, firmware) - 1
        first_capture = [item.command for item in items].index(MAV_CMD_IMAGE_START_CAPTURE)
        assert viewpoints_done(first_capture, 2, firmware, takeoff=False) == 0
        assert viewpoints_done(first_capture + 1, 2, firmware, takeoff=False) == 1


def test_a_continuation_checks_the_leg_from_the_vehicle():
    """validate_mission with ``start``: the leg from where the vehicle holds to the first
    viewpoint is checked (here it crosses a tower), the take-off climb is not."""
    tower = trimesh.creation.box((20.0, 20.0, 60.0)).apply_translation((0.0, 0.0, 30.0))
    safety = SafetyChecker(tower)
    views = ViewSet(np.array([[40.0, 0.0, 40.0]]), gimbal_to_optical(0.0, -45.0)[None],
                    CameraModel.from_hfov(800, 600, 70.0))
    home = np.array([60.0, 0.0, 0.0])
    assert validate_mission(views, LIMITS, safety, home=home, start=np.array([60.0, 0.0, 40.0])) == []
    problems = validate_mission(views, LIMITS, safety, home=home, start=np.array([-40.0, 0.0, 40.0]))
    assert any("vehicle position -> 0" in problem for problem in problems), problems
    assert validate_mission(views, LIMITS, safety, home=home,
                            start=np.array([np.nan, 0.0, 40.0])) != []


def test_a_leg_across_the_gap_of_a_u_shaped_fence_is_unsafe_for_planner_and_bridge():
    """Two views inside the two arms of a U-shaped fence: the straight leg between them leaves
    the fence over the gap, which a check of the views alone cannot see."""
    fence = [(-50.0, -50.0), (50.0, -50.0), (50.0, 50.0), (20.0, 50.0), (20.0, -20.0),
             (-20.0, -20.0), (-20.0, 50.0), (-50.0, 50.0)]
    ground = trimesh.creation.box((200, 200, 1)).apply_translation([0, 0, -0.5])
    safety = SafetyChecker(ground)
    constraints = FlightConstraints(min_altitude=20.0, max_altitude=120.0, min_distance_to_proxy=8.0,
                                    geofence=fence)
    views = ViewSet(np.array([[-35.0, 30.0, 40.0], [35.0, 30.0, 40.0]]),
                    np.stack([gimbal_to_optical(0.0, -90.0)] * 2), CameraModel.from_hfov(640, 480, 70.0))
    assert safety.check(views.positions, constraints).ok.all()  # each view is inside
    assert not safety.legs_ok(views.positions[:1], views.positions[1:], constraints)[0]
    assert safety.unsafe_legs(views.positions, constraints).tolist() == [0]
    problems = validate_mission(views, MissionLimits(constraints), safety)
    assert any("leg 0 -> 1" in p and "geofence" in p for p in problems), problems
    around = ViewSet(np.array([[-35.0, 30.0, 40.0], [-35.0, -35.0, 40.0], [35.0, -35.0, 40.0],
                               [35.0, 30.0, 40.0]]), np.stack([gimbal_to_optical(0.0, -90.0)] * 4),
                     views.camera)
    assert validate_mission(around, MissionLimits(constraints), safety) == []  # along the U


def test_a_leg_through_a_thin_wall_between_its_clearance_samples_is_unsafe():
    """A 10 cm wall crossed 0.7 m from the nearest points the clearance is tested at (every
    2 m): with a clearance of 0.3 m no sample is too close, and only the leg's own ray sees
    it go through."""
    ground = trimesh.creation.box((200, 200, 1)).apply_translation([0, 0, -0.5])
    wall = trimesh.creation.box((0.1, 40.0, 40.0)).apply_translation([-0.3, 0.0, 20.0])
    safety = SafetyChecker(trimesh.util.concatenate([ground, wall]))
    constraints = FlightConstraints(min_altitude=5.0, max_altitude=120.0, min_distance_to_proxy=0.3,
                                    geofence=[])
    through = np.array([[-1.0, 0.0, 20.0], [2.0, 0.0, 20.0]])
    beside = np.array([[2.0, 0.0, 20.0], [2.0, 3.0, 20.0]])  # along the wall, 2.3 m from it
    assert safety.check(np.vstack([through, beside]), constraints).ok.all()
    assert safety.legs_ok(through[:1], through[1:], constraints).tolist() == [False]
    assert safety.legs_ok(beside[:1], beside[1:], constraints).tolist() == [True]
    assert safety.unsafe_legs(np.vstack([through, beside[1:]]), constraints).tolist() == [0]
