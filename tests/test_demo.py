"""`make demo`'s script end to end on a smaller block: pre-flight bag, proxy from the stream,
plans, flight on the simulated vehicle, lab scores; its report.html opened in headless
Chromium."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from ros_helpers import REPO
from test_html_report import open_in_browser

from recon_core import bags

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def test_the_demo_runs_the_onsite_loop_and_reports_it(tmp_path):
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "demo.py"), "--crop-size", "60",
                           "--max-images", "40", "--planning-time", "20", "--replan-every", "15",
                           "--replan-time", "8", "--out", str(out)],
                          capture_output=True, text=True, timeout=840)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    # The pre-flight bag the proxy was streamed from, as ROS 2's tools read it.
    info = bags.summary(out / "preflight_bag")
    assert {t.name: t.count for t in info.topics}["/camera/image_raw"] == summary["preflight_images"]
    assert f"from {summary['preflight_images']} images" in summary["proxy"]["message"]
    assert summary["proxy"]["roof_distance_median_m"] < 1.5
    # Every photo of the flown plan (re-planned in flight) was taken where the bridge says.
    photos = summary["photos"]
    assert photos["logged"] == photos["planned"] == summary["runs"]["iterative"]["images"]
    assert photos["max_position_error_m"] < 0.05
    mission = summary["mission"]
    assert mission["replans"] + mission["replans_kept_old"] >= 1, mission
    assert len(mission["replan_notes"]) == mission["replans"] + mission["replans_kept_old"]
    # The vehicle logged every photo for sim_camera, and view_planner's re-plans used them.
    captures = [json.loads(line) for line in (out / "capture_log.jsonl").read_text().splitlines()]
    assert len(captures) == photos["logged"]
    replanned = [n["note"] for n in mission["replan_notes"] if "re-planned" in n["note"]]
    assert replanned, mission["replan_notes"]  # an empty list would pass the next line
    assert all(int(re.search(r"with (\d+) in-flight images", n).group(1)) >= 15 for n in replanned), replanned
    for name in ("iterative", "oblique"):
        run = summary["runs"][name]
        assert 0 < run["images"] <= 40 and run["registered_images"] > 0
        assert 0.0 < run["f_score"] <= 1.0 and 0.0 < run["precision"] <= 1.0
    dom, console = open_in_browser(out / "report.html")
    assert 'data-figures="2/2"' in dom
    assert not re.search(r"CONSOLE.*(Uncaught|Error)", console), console
