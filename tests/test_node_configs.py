"""Every shipped parameters file names only parameters its node declares (a typo in a YAML
file would otherwise be ignored silently by rclpy)."""

import re
from pathlib import Path

import pytest
import yaml
from ros_helpers import REPO

from recon_core.graph_launcher import NODE_MODULES
from recon_core.prediction.predictors import PREDICTOR_OPTION_PARAMETERS

DECLARATION = re.compile(r"""\bp\(\s*["'](\w+)["']""")


def declared_parameters(node_name: str) -> set[str]:
    module = NODE_MODULES[node_name]
    source = (REPO / "src" / module.split(".")[0] / module.replace(".", "/")).with_suffix(".py")
    text = source.read_text()
    names = set(DECLARATION.findall(text))
    if "options_from_parameters(lambda name, default: p(name, default).value)" in text:
        names |= set(PREDICTOR_OPTION_PARAMETERS)  # declared by name from that table
    return names


def parameter_files() -> list[Path]:
    return sorted(REPO.glob("src/*/config/*.yaml")) + [REPO / "config" / "graph.yaml"]


@pytest.mark.parametrize("path", parameter_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_parameter_files_use_declared_names(path):
    sections = yaml.safe_load(path.read_text())
    checked = 0
    for section, body in sections.items():
        name = section.strip("/")
        if name == "recon_graph":
            continue
        assert name in NODE_MODULES, f"{path}: unknown node section {section}"
        unknown = set(body["ros__parameters"]) - declared_parameters(name)
        assert not unknown, f"{path}: {name} does not declare {sorted(unknown)}"
        checked += 1
    assert checked >= 1


def test_both_predicting_nodes_take_the_same_predictor_options():
    """view_planner predicts in-process: it must load the weights recon_predictor is given."""
    for node in ("recon_predictor", "view_planner"):
        assert set(PREDICTOR_OPTION_PARAMETERS) <= declared_parameters(node), node


def test_declarations_are_found():
    assert {"mavlink_endpoint", "geofence", "autostart"} <= declared_parameters("mission_bridge")
    assert {"source_path", "crop_size"} <= declared_parameters("proxy_builder")


def test_the_graph_plans_within_the_limits_its_bridge_accepts():
    """view_planner and mission_bridge in config/graph.yaml share the altitude band, the
    clearance, the fence and the mission size: a plan outside the bridge's would be refused
    at upload, after the planning time was spent."""
    sections = yaml.safe_load((REPO / "config" / "graph.yaml").read_text())
    planner = sections["/view_planner"]["ros__parameters"]
    bridge = sections["/mission_bridge"]["ros__parameters"]
    for name in ("min_altitude", "max_altitude", "min_distance_to_proxy", "geofence", "max_leg_m"):
        assert planner[name] == bridge[name], name
    assert planner["max_mission_items"] == bridge["max_items"]
    assert planner.get("altitude_above_ground", False) == bridge.get("altitude_above_ground", False)
