"""MissionClient against the simulated vehicle: real MAVSDK on both ends, over UDP loopback."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time

import pymap3d
import pytest

from recon_core.flight.exports import write_qgc_plan
from recon_core.flight.mavlink_client import LinkError, MissionClient, UploadError, free_udp_port
from recon_core.flight.mission import (
    FENCE_CEILING_PARAMS,
    MissionWaypoint,
    fence_items,
    mission_differences,
    mission_item_count,
    waypoints_to_raw_items,
)
from recon_core.flight.vehicle_sim import SimulatedVehicle

HOME = (52.0787, 4.2889, 3.0)
SPEEDUP = 20.0
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_IMAGE_START_CAPTURE = 2000

pytestmark = pytest.mark.timeout(60)


def waypoints_near_home(count: int = 4) -> list[MissionWaypoint]:
    """A loop of 20-50 m legs, each waypoint with its own altitude, speed and camera pointing."""
    plan = [  # east, north, relative altitude, speed, gimbal pitch, camera heading
        (30.0, 0.0, 20.0, 8.0, -30.0, 45.0),
        (30.0, 40.0, 25.0, 12.0, -45.0, 135.0),
        (0.0, 40.0, 30.0, 10.0, -60.0, 225.0),
        (-20.0, 10.0, 20.0, 9.0, -90.0, 315.0),
    ]
    waypoints = []
    for east, north, altitude, speed, pitch, heading in plan[:count]:
        latitude, longitude, _ = pymap3d.enu2geodetic(east, north, altitude, *HOME)
        waypoints.append(MissionWaypoint(float(latitude), float(longitude), altitude, speed, pitch, heading))
    return waypoints


def distance_m(latitude, longitude, relative_altitude, waypoint: MissionWaypoint) -> float:
    east, north, up = pymap3d.geodetic2enu(latitude, longitude, HOME[2] + relative_altitude,
                                           waypoint.latitude_deg, waypoint.longitude_deg,
                                           HOME[2] + waypoint.relative_altitude_m)
    return math.sqrt(east**2 + north**2 + up**2)


def angle_difference_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} within {timeout_s} s"
        time.sleep(0.05)


def wait_until_finished(client: MissionClient, timeout_s: float = 20.0) -> None:
    wait_for(client.is_finished, timeout_s, "mission finished")


@pytest.fixture
def port() -> int:
    return free_udp_port()


@pytest.fixture
def vehicle(port):
    with SimulatedVehicle(port, home=HOME, speed_m_s=10.0, speedup=SPEEDUP) as simulated:
        yield simulated


@pytest.fixture
def client(port, vehicle):
    with MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as connected:
        connected.connect()
        yield connected


def test_mission_is_flown_and_photos_fire_at_the_waypoints(vehicle, client):
    waypoints = waypoints_near_home()
    client.upload(waypoints_to_raw_items(waypoints))
    total = mission_item_count(len(waypoints))
    assert client.progress() == (0, total)
    client.start()
    wait_until_finished(client)

    assert client.progress() == (total, total)
    assert vehicle.is_finished
    photos = vehicle.photo_log
    assert len(photos) == len(waypoints)
    assert [photo["time_s"] for photo in photos] == sorted(photo["time_s"] for photo in photos)
    for photo, waypoint in zip(photos, waypoints, strict=True):
        assert distance_m(photo["latitude_deg"], photo["longitude_deg"], photo["relative_altitude_m"],
                          waypoint) < 0.1
        assert photo["gimbal_pitch_deg"] == pytest.approx(waypoint.gimbal_pitch_deg, abs=1e-3)
        assert angle_difference_deg(photo["gimbal_yaw_deg"], waypoint.gimbal_yaw_deg) < 1e-3

    # The mission ends with a return to launch: home, landed, disarmed.
    wait_for(lambda: not client.is_armed(), 5.0, "disarmed after landing")
    position = client.position()
    assert position is not None
    latitude, longitude, relative_altitude, absolute_altitude = position
    assert pymap3d.geodetic2enu(latitude, longitude, absolute_altitude, *HOME) == pytest.approx(
        (0.0, 0.0, 0.0), abs=0.1)
    assert relative_altitude == pytest.approx(0.0, abs=0.1)


def test_capture_log_streams_each_photo_while_the_vehicle_flies(port, tmp_path):
    """The capture log is the camera's trigger feed: a line per photo as it fires, readable
    by another process during the flight, the same entries as photo_log."""
    capture_log = tmp_path / "captures.jsonl"
    capture_log.write_text("left over from an earlier run\n")
    waypoints = waypoints_near_home()
    with SimulatedVehicle(port, home=HOME, speedup=10.0, capture_log=capture_log) as vehicle, \
            MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
        assert capture_log.read_text() == ""
        client.connect()
        client.upload(waypoints_to_raw_items(waypoints))
        client.start()
        wait_for(lambda: capture_log.read_text().endswith("\n"), 10.0, "the first photo's line")
        assert not vehicle.is_finished  # three photos and the return to launch are still to fly
        wait_until_finished(client)
        lines = [json.loads(line) for line in capture_log.read_text().splitlines()]
        photos = vehicle.photo_log
    assert len(photos) == len(waypoints)
    assert [line.pop("photo_index") for line in lines] == list(range(len(photos)))
    assert lines == photos


def test_downloaded_mission_and_qgc_import_equal_the_uploaded_items(vehicle, client, tmp_path):
    waypoints = waypoints_near_home(3)
    items = waypoints_to_raw_items(waypoints)
    client.upload(items)
    assert mission_differences(items, client.download()) == []
    # The simulator hears of the upload through a MAVSDK callback, shortly after the client.
    wait_for(lambda: len(vehicle.mission_items) == len(items), 2.0, "vehicle has the mission")
    assert [item.command for item in vehicle.mission_items] == [item.command for item in items]

    plan = tmp_path / "mission.plan"
    write_qgc_plan(plan, items, HOME, cruise_speed=8.0, firmware="generic")
    assert mission_differences(items, client.import_qgc_plan(plan)) == []
    offline = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(plan)
    assert mission_differences(items, offline) == []


def test_mission_differences_notice_a_changed_item():
    items = waypoints_to_raw_items(waypoints_near_home(2))
    moved = list(items)
    moved[1] = dataclasses.replace(items[1], x=items[1].x + 1)
    assert mission_differences(items, moved) == [f"item 1: x {items[1].x} != {items[1].x + 1}"]
    assert mission_differences(items, items[:-1]) == [f"{len(items)} items expected, {len(items) - 1} found"]


def test_broken_plan_file_is_a_clear_error(tmp_path):
    (tmp_path / "broken.plan").write_text("{not json")
    with pytest.raises(ValueError, match="broken.plan"):
        MissionClient("udpin://127.0.0.1:1").import_qgc_plan(tmp_path / "broken.plan")
    with pytest.raises(FileNotFoundError):
        MissionClient("udpin://127.0.0.1:1").import_qgc_plan(tmp_path / "missing.plan")


def test_connect_without_vehicle_raises_link_error_in_time(port):
    client = MissionClient(f"udpin://127.0.0.1:{port}")
    started = time.monotonic()
    with pytest.raises(LinkError, match=str(port)):
        client.connect(timeout_s=1.0)
    assert time.monotonic() - started < 3.0
    assert not client.is_connected()


def test_vehicle_lost_before_upload_fails_cleanly_and_a_new_vehicle_works(port):
    waypoints = waypoints_near_home(2)
    with MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
        first = SimulatedVehicle(port, home=HOME, speedup=SPEEDUP)
        first.start()
        client.connect()
        first.stop()
        started = time.monotonic()
        with pytest.raises((UploadError, LinkError), match="upload"):
            client.upload(waypoints_to_raw_items(waypoints))
        assert time.monotonic() - started < client.system_timeout_s + 2.0

        with SimulatedVehicle(port, home=HOME, speedup=SPEEDUP) as second:
            client.connect()
            client.upload(waypoints_to_raw_items(waypoints))
            wait_for(lambda: sum(item.command == MAV_CMD_NAV_WAYPOINT for item in second.mission_items) == 2,
                     2.0, "second vehicle has both waypoints")
            assert client.progress() == (0, mission_item_count(2))


def test_command_line_simulator_writes_its_photo_log(port, tmp_path):
    photo_log = tmp_path / "photos.json"
    command = [sys.executable, "-m", "recon_core.flight.vehicle_sim", "--port", str(port),
               "--home", ",".join(map(str, HOME)), "--speed", "10", "--speedup", str(SPEEDUP),
               "--photo-log", str(photo_log)]
    simulator = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                 env=os.environ | {"PYTHONUNBUFFERED": "1"})
    try:
        ready = f"simulated vehicle ready on udpout://127.0.0.1:{port}"
        lines = iter(simulator.stdout.readline, "")  # MAVSDK logs to stdout as well
        assert any(line.strip() == ready for line in lines)
        waypoints = waypoints_near_home(2)
        with MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
            client.connect()
            client.upload(waypoints_to_raw_items(waypoints))
            client.start()
            wait_until_finished(client)
        simulator.send_signal(signal.SIGTERM)
        assert simulator.wait(timeout=10) == 0
    finally:
        simulator.kill()
        simulator.wait()

    photos = json.loads(photo_log.read_text())
    assert len(photos) == len(waypoints)
    for photo, waypoint in zip(photos, waypoints, strict=True):
        assert distance_m(photo["latitude_deg"], photo["longitude_deg"], photo["relative_altitude_m"],
                          waypoint) < 0.1


@pytest.fixture
def ardupilot(port):
    with SimulatedVehicle(port, home=HOME, speed_m_s=10.0, speedup=SPEEDUP,
                          firmware="ardupilot") as simulated:
        yield simulated


@pytest.fixture
def ardupilot_client(port, ardupilot):
    with MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as connected:
        connected.connect()
        yield connected


def test_ardupilot_mission_skips_home_and_flies_every_photo(ardupilot, ardupilot_client):
    waypoints = waypoints_near_home()
    items = waypoints_to_raw_items(waypoints, firmware="ardupilot", home_lla=HOME)
    ardupilot_client.upload(items)
    ardupilot_client.start()
    wait_until_finished(ardupilot_client)
    total = mission_item_count(len(waypoints), "ardupilot")
    assert ardupilot_client.progress() == (total, total) and ardupilot.refusal is None
    photos = ardupilot.photo_log
    assert len(photos) == len(waypoints)
    for photo, waypoint in zip(photos, waypoints, strict=True):
        assert distance_m(photo["latitude_deg"], photo["longitude_deg"], photo["relative_altitude_m"],
                          waypoint) < 0.1


def test_a_px4_mission_on_ardupilot_loses_its_first_item_and_stays_on_the_ground(
        ardupilot, ardupilot_client):
    """ArduPilot never flies seq 0: a mission made for PX4 loses its take-off there, and AUTO
    on the ground without one does not take off."""
    ardupilot_client.upload(waypoints_to_raw_items(waypoints_near_home(2), firmware="px4"))
    ardupilot_client.start()
    wait_for(lambda: ardupilot.refusal is not None, 5.0, "the start refused")
    assert ardupilot.refusal == "Missing Takeoff Cmd"
    time.sleep(1.0)  # 20 simulated seconds
    _, _, relative_altitude, _ = ardupilot_client.position()
    assert relative_altitude == pytest.approx(0.0, abs=0.05) and ardupilot.photo_log == []


def test_an_unsupported_command_is_refused_not_skipped(vehicle, client):
    items = waypoints_to_raw_items(waypoints_near_home(2))
    items.insert(2, dataclasses.replace(items[1], command=31000))  # MAV_CMD_USER_1
    items = [dataclasses.replace(item, seq=k) for k, item in enumerate(items)]
    client.upload(items)
    client.start()
    wait_for(lambda: vehicle.refusal is not None, 5.0, "the start refused")
    assert "command 31000" in vehicle.refusal and vehicle.photo_log == []


# A fence square 100 m on a side around home, in map metres with the origin at home.
FENCE = [(-60.0, -40.0), (60.0, -40.0), (60.0, 80.0), (-60.0, 80.0)]


@pytest.mark.parametrize("firmware", ["px4", "ardupilot"])
def test_fence_and_ceiling_are_stored_apart_from_the_mission_and_read_back(port, firmware):
    with SimulatedVehicle(port, home=HOME, speedup=SPEEDUP, firmware=firmware) as vehicle, \
            MissionClient(f"udpin://127.0.0.1:{port}", system_timeout_s=5.0) as client:
        client.connect()
        mission = waypoints_to_raw_items(waypoints_near_home(), firmware=firmware, home_lla=HOME)
        client.upload(mission)
        fence = fence_items(FENCE, HOME)
        client.upload_fence(fence)
        assert mission_differences(fence, client.download_fence()) == []
        assert mission_differences(mission, client.download()) == []  # the fence left it alone
        assert client.set_param_float(FENCE_CEILING_PARAMS[firmware], 45.0) == pytest.approx(45.0)
        wait_for(lambda: vehicle.fence_ceiling_m == pytest.approx(45.0), 2.0, "ceiling set")
        wait_for(lambda: len(vehicle.fence_items) == len(FENCE), 2.0, "vehicle has the fence")
        assert len(vehicle.mission_items) == len(mission)

        client.start()  # every waypoint lies inside the fence and below the ceiling
        wait_until_finished(client)
        assert len(vehicle.photo_log) == 4 and vehicle.fence_breaches == []


def test_leaving_the_fence_returns_the_vehicle_home_without_more_photos(vehicle, client):
    """The vehicle itself enforces the fence: a mission that leaves it (uploaded past the
    bridge's checks) is cut short by a return to launch."""
    waypoints = waypoints_near_home()
    client.upload(waypoints_to_raw_items(waypoints))
    narrow = [(-25.0, -10.0), (40.0, -10.0), (40.0, 30.0), (-25.0, 30.0)]  # 2nd waypoint outside
    client.upload_fence(fence_items(narrow, HOME))
    client.start()
    wait_for(lambda: vehicle.fence_breaches, 10.0, "a fence breach")
    wait_for(lambda: client.position()[2] < 0.1, 10.0, "back on the ground")
    wait_for(lambda: not client.is_armed(), 5.0, "disarmed")
    breach = vehicle.fence_breaches[0]
    assert breach["reason"] == "outside the geofence polygon"
    east, north, _ = breach["position_enu"]
    # On the leg north, within one simulation step past the edge (1 simulated s at 20 Hz and
    # this speedup, at the mission's speed: its first waypoint's), well before the waypoint
    # at 40 m north (a fence checked only on arrival would put the breach there).
    step_m = waypoints[0].speed_m_s * SPEEDUP / 20.0
    assert 30.0 < north <= 30.0 + step_m + 0.5 < 40.0 and east == pytest.approx(30.0, abs=0.5)
    assert len(vehicle.photo_log) == 1 and not client.is_finished()
    latitude, longitude, _, absolute_altitude = client.position()
    assert pymap3d.geodetic2enu(latitude, longitude, absolute_altitude, *HOME) == pytest.approx(
        (0.0, 0.0, 0.0), abs=0.1)


def test_climbing_over_the_ceiling_is_a_breach(vehicle, client):
    waypoints = waypoints_near_home()
    client.upload(waypoints_to_raw_items(waypoints))
    client.set_param_float(FENCE_CEILING_PARAMS["px4"], 22.0)  # the 2nd waypoint is at 25 m
    wait_for(lambda: vehicle.fence_ceiling_m == pytest.approx(22.0), 2.0, "ceiling set")
    client.start()
    wait_for(lambda: vehicle.fence_breaches, 10.0, "a fence breach")
    assert "over the 22 m ceiling" in vehicle.fence_breaches[0]["reason"]
    wait_for(lambda: client.position()[2] < 0.1, 10.0, "back on the ground")
    assert len(vehicle.photo_log) == 1
