"""Battery sorties: a tour longer than one battery, split into flights from home."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from recon_core.flight.sorties import home_legs_ok, sortie_time, split_into_sorties
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.planning.constraints import FlightConstraints, SafetyChecker, flight_path

HOME = np.array([0.0, 0.0, 2.0])


def lawnmower(rows: int = 6, per_row: int = 20, spacing: float = 15.0) -> ViewSet:
    positions = []
    for r in range(rows):
        xs = np.arange(per_row) * spacing
        for x in (xs if r % 2 == 0 else xs[::-1]):
            positions.append([x + 20.0, r * spacing, 50.0 + 5.0 * (r % 2)])
    return ViewSet(np.array(positions), np.stack([gimbal_to_optical(0.0, -90.0)] * len(positions)),
                   CameraModel.from_hfov(640, 480, 70.0))


def test_a_tour_over_the_battery_is_cut_into_sorties_that_each_fit():
    views = lawnmower()
    battery_s, reserve = 240.0, 0.2
    whole, _ = sortie_time(views.positions, HOME, 8.0, 2.0)
    assert whole > battery_s  # the single flight would not fit
    sorties = split_into_sorties(views, HOME, 8.0, 2.0, battery_s, reserve)
    assert len(sorties) >= 2
    assert sorties[0].start == 0 and sorties[-1].stop == len(views)
    assert all(a.stop == b.start for a, b in zip(sorties, sorties[1:]))  # no photo skipped or repeated
    for k, sortie in enumerate(sorties):
        # The time from the full path (climb, tour, return, descent), computed independently.
        expected, length = sortie_time(views.positions[sortie.start:sortie.stop], HOME, 8.0, 2.0)
        assert sortie.flight_time_s == pytest.approx(expected)
        assert sortie.path_length_m == pytest.approx(length)
        assert sortie.flight_time_s <= battery_s * (1 - reserve)
        if k < len(sorties) - 1:  # greedy: one more viewpoint would not have fitted
            longer, _ = sortie_time(views.positions[sortie.start:sortie.stop + 1], HOME, 8.0, 2.0)
            assert longer > battery_s * (1 - reserve)


def test_a_viewpoint_beyond_one_battery_is_an_error():
    views = lawnmower(rows=1, per_row=2)
    views.positions[1] = [5000.0, 0.0, 50.0]
    with pytest.raises(ValueError, match="viewpoint 1 alone needs"):
        split_into_sorties(views, HOME, 8.0, 2.0, 600.0)
    with pytest.raises(ValueError, match="reserve"):
        split_into_sorties(views, HOME, 8.0, 2.0, 600.0, reserve_fraction=1.0)


def test_sorties_are_cut_only_where_the_ways_from_and_to_home_are_clear():
    """A tower stands between home and the middle of every row of a survey behind it: a
    sortie that began or ended there would fly its level leg from home through the tower."""
    tower = trimesh.util.concatenate([
        trimesh.creation.box((400, 300, 1)).apply_translation([100, 0, -0.5]),
        trimesh.creation.box((8, 8, 60)).apply_translation([40, 0, 30])])
    safety, constraints = SafetyChecker(tower), FlightConstraints(min_distance_to_proxy=8.0)
    positions = []
    for r in range(6):  # rows along y behind the tower, in lawn-mower order
        ys = np.arange(-90.0, 91.0, 15.0)
        positions += [[90.0 + 15.0 * r, y, 40.0] for y in (ys if r % 2 == 0 else ys[::-1])]
    views = ViewSet(np.array(positions), np.stack([gimbal_to_optical(0.0, -90.0)] * len(positions)),
                    CameraModel.from_hfov(640, 480, 70.0))
    home = np.array([0.0, 0.0, 0.0])
    assert len(safety.unsafe_legs(views.positions, constraints)) == 0  # the survey itself is clear

    def blocked(sorties):  # the path the mission bridge checks before a sortie may fly
        return [k for k, s in enumerate(sorties) if len(safety.unsafe_legs(
            flight_path(views.positions[s.start:s.stop], home, 8.0), constraints))]

    battery_s = 150.0
    # Cut by time alone, some sortie flies through the tower (the setup matters).
    assert blocked(split_into_sorties(views, home, 8.0, 2.0, battery_s))
    may_begin, may_end = home_legs_ok(safety, views.positions, home, constraints)
    assert not may_begin.all() and may_begin.any()
    sorties = split_into_sorties(views, home, 8.0, 2.0, battery_s, 0.2, may_begin, may_end)
    assert len(sorties) >= 2 and blocked(sorties) == []
    assert sorties[0].start == 0 and sorties[-1].stop == len(views)
    assert all(a.stop == b.start for a, b in zip(sorties, sorties[1:]))  # no photo skipped or repeated
    assert all(s.flight_time_s <= battery_s * 0.8 for s in sorties)
    with pytest.raises(ValueError, match="no safe place to end"):
        split_into_sorties(views, home, 8.0, 2.0, battery_s, 0.2, may_begin, np.zeros(len(views), bool))


def test_plan_writes_one_export_per_sortie(tmp_path):
    from recon_core.flight.mavlink_client import MissionClient
    from recon_core.flight.mission import mission_item_count
    from recon_core.geometry.views_io import load_views

    trimesh.util.concatenate([
        trimesh.creation.box((160, 160, 1)).apply_translation([0, 0, -0.5]),
        trimesh.creation.box((20, 20, 20)).apply_translation([0, 0, 10])]).export(tmp_path / "proxy.ply")
    out = tmp_path / "plan"
    command = [sys.executable, "-m", "recon_core.cli", "plan", "--proxy", str(tmp_path / "proxy.ply"),
               "--planner", "oblique", "--altitude", "50", "--front-overlap", "0.6",
               "--side-overlap", "0.5", "--spacing", "4", "--tour-time", "0.2",
               "--home=-70,-70,0", "--battery-minutes", "4", "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    sorties = summary["sorties"]
    assert len(sorties) >= 2 and sum(s["views"] for s in sorties) == summary["views"]
    assert all(s["flight_time_s"] <= 0.8 * 240.0 for s in sorties)
    whole = load_views(out / "plan.json")
    for k, sortie in enumerate(sorties, start=1):
        part = load_views(out / "sorties" / f"{k:02d}" / "plan.json")
        np.testing.assert_allclose(part.positions, whole.positions[sortie["first_view"]:
                                                                   sortie["first_view"] + sortie["views"]])
        # Its time by hand: up from home (-70, -70, 0), the legs, back above home and down, at
        # the default 8 m/s, plus 2 s a photo; within the 4-minute battery less 20 %.
        home = np.array([-70.0, -70.0, 0.0])
        path = np.vstack([home, [-70.0, -70.0, part.positions[0, 2]], part.positions,
                          [-70.0, -70.0, part.positions[-1, 2]], home])
        by_hand = np.linalg.norm(np.diff(path, axis=0), axis=1).sum() / 8.0 + 2.0 * len(part)
        assert sortie["flight_time_s"] == pytest.approx(by_hand, abs=0.01) and by_hand <= 0.8 * 240.0
        plan_file = out / "sorties" / f"{k:02d}" / "mission.plan"
        items = MissionClient("udpin://127.0.0.1:1").import_qgc_plan(plan_file)
        assert len(items) == mission_item_count(len(part))
