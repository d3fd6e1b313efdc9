"""``recon graph``: the launcher's settings and process supervision, with stand-in nodes."""

import textwrap
import time
from pathlib import Path

import pytest

from recon_core import graph_launcher
from recon_core.graph_launcher import (
    GraphConfig,
    NodeGraph,
    graph_environment,
    read_graph_config,
    run_graph,
)

ALL_NODES = ["proxy_builder", "recon_predictor", "view_planner", "mission_bridge"]


def write(tmp_path, text, name="graph.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


FULL = """\
    /recon_graph:
      ros__parameters:
        domain_id: 42
        localhost_only: false
        log_dir: some/logs
        nodes: [view_planner, proxy_builder]
    /view_planner:
      ros__parameters:
        flight_altitude: 60.0
    """


def test_read_full_config(tmp_path):
    path = write(tmp_path, FULL)
    config = read_graph_config(path)
    assert config.params_file == path
    assert config.nodes == ["view_planner", "proxy_builder"]  # the file's order
    assert config.domain_id == 42
    assert config.localhost_only is False
    assert config.log_dir == Path("some/logs")


def test_overrides_win_including_domain_zero(tmp_path):
    path = write(tmp_path, FULL)
    assert read_graph_config(path, domain_id=7).domain_id == 7
    assert read_graph_config(path, domain_id=0).domain_id == 0  # 0 is an override, not "unset"
    assert read_graph_config(path, log_dir=tmp_path / "x").log_dir == tmp_path / "x"


def test_section_name_without_slash(tmp_path):
    path = write(tmp_path, """\
        recon_graph:
          ros__parameters:
            domain_id: 3
            nodes: [mission_bridge]
        """)
    config = read_graph_config(path)
    assert (config.domain_id, config.nodes) == (3, ["mission_bridge"])


def test_missing_section_defaults_to_every_node(tmp_path):
    path = write(tmp_path, """\
        /view_planner:
          ros__parameters:
            flight_altitude: 60.0
        """)
    config = read_graph_config(path)
    assert sorted(config.nodes) == sorted(ALL_NODES)
    assert config.domain_id == 0 and config.localhost_only is True
    assert config.log_dir == Path("out/graph/logs")
    assert sorted(read_graph_config(write(tmp_path, "", "empty.yaml")).nodes) == sorted(ALL_NODES)


def test_empty_parameters_section_is_not_a_crash(tmp_path):
    """``ros__parameters:`` with nothing under it is YAML null: the defaults, as for an empty
    file, not an AttributeError traceback."""
    path = write(tmp_path, """\
        /recon_graph:
          ros__parameters:
        """)
    config = read_graph_config(path)
    assert sorted(config.nodes) == sorted(ALL_NODES)
    assert config.domain_id == 0 and config.localhost_only is True


def test_non_mapping_file_is_a_clear_error(tmp_path):
    """A parameters file that is a YAML list is not a parameters file: a ValueError naming the
    file, not an AttributeError."""
    path = write(tmp_path, "- proxy_builder\n- view_planner\n")
    with pytest.raises(ValueError, match="graph.yaml"):
        read_graph_config(path)


def test_unknown_node_is_a_clear_error(tmp_path):
    path = write(tmp_path, """\
        /recon_graph:
          ros__parameters:
            nodes: [view_planner, teleporter]
        """)
    with pytest.raises(ValueError) as caught:
        read_graph_config(path)
    message = str(caught.value)
    assert "teleporter" in message and "view_planner" in message  # the culprit and the choices
    assert "'view_planner'" not in message.split(";")[0]


def test_a_node_listed_twice_is_not_started_twice(tmp_path):
    """NodeGraph keys processes by node name, so a second copy of a node would be started but
    never stopped: the config must reject the duplicate or drop it."""
    path = write(tmp_path, """\
        /recon_graph:
          ros__parameters:
            nodes: [view_planner, proxy_builder, view_planner]
        """)
    try:
        config = read_graph_config(path)
    except ValueError as error:
        assert "view_planner" in str(error)
        return
    assert sorted(config.nodes) == ["proxy_builder", "view_planner"]


@pytest.mark.parametrize("domain", [-1, 233])
def test_domain_out_of_range(tmp_path, domain):
    path = write(tmp_path, f"/recon_graph:\n  ros__parameters:\n    domain_id: {domain}\n")
    with pytest.raises(ValueError, match="domain"):
        read_graph_config(path)
    with pytest.raises(ValueError, match="domain"):
        read_graph_config(write(tmp_path, FULL, "ok.yaml"), domain_id=domain)


def test_unreadable_files(tmp_path):
    with pytest.raises(ValueError, match="missing.yaml"):
        read_graph_config(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="bad.yaml"):
        read_graph_config(write(tmp_path, "/recon_graph: [unclosed\n", "bad.yaml"))


def test_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    monkeypatch.setenv("KEEP_ME", "yes")
    local = graph_environment(GraphConfig(tmp_path / "g.yaml", ["view_planner"], 17, True))
    assert local["ROS_DOMAIN_ID"] == "17" and local["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert local["KEEP_ME"] == "yes" and local["PYTHONUNBUFFERED"] == "1"
    wide = graph_environment(GraphConfig(tmp_path / "g.yaml", ["view_planner"], 0, False))
    assert wide["ROS_DOMAIN_ID"] == "0" and "ROS_AUTOMATIC_DISCOVERY_RANGE" not in wide


# --- supervision, with tiny stand-in node modules (no ROS) ---------------------------------

STUB = """\
import os, signal, sys, time
print("args", " ".join(sys.argv[1:]), flush=True)
print("domain", os.environ.get("ROS_DOMAIN_ID"), os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"),
      flush=True)
mode = "{mode}"
if mode == "exit":
    sys.exit({code})
if mode == "stubborn":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
try:
    print("ready", flush=True)
    time.sleep(30)
except KeyboardInterrupt:
    print("clean shutdown", flush=True)
    sys.exit(0)
"""


@pytest.fixture
def stub_nodes(tmp_path, monkeypatch):
    """Point the launcher's node modules at stand-ins; returns a function to make one."""
    package = tmp_path / "stubs"
    package.mkdir()
    monkeypatch.setenv("PYTHONPATH", str(package))

    def make(node, mode="wait", code=0):
        module = f"stub_{node}"
        (package / f"{module}.py").write_text(STUB.format(mode=mode, code=code))
        monkeypatch.setitem(graph_launcher.NODE_MODULES, node, module)
    return make


def wait_for(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def config_for(tmp_path, nodes, domain_id=5):
    params = write(tmp_path, "/recon_graph:\n  ros__parameters: {}\n", "params.yaml")
    return GraphConfig(params, nodes, domain_id, True, tmp_path / "logs")


def test_node_graph_start_logs_and_clean_stop(tmp_path, stub_nodes):
    stub_nodes("view_planner")
    stub_nodes("mission_bridge", mode="stubborn")
    config = config_for(tmp_path, ["view_planner", "mission_bridge"])
    graph = NodeGraph(config, echo=False)
    graph.start()
    try:
        logs = {n: config.log_dir / f"{n}.log" for n in config.nodes}
        assert wait_for(lambda: all(p.exists() and "ready" in p.read_text() for p in logs.values()),
                        timeout_s=30.0)
        assert all(s.startswith("running (pid") for s in graph.states().values())
        text = logs["view_planner"].read_text()
        assert f"args --ros-args --params-file {config.params_file}" in text
        assert "domain 5 LOCALHOST" in text
    finally:
        codes = graph.stop(timeout_s=3.0)
    # The well-behaved node exits cleanly on SIGINT; the one ignoring it gets SIGTERM.
    assert codes == {"view_planner": 0, "mission_bridge": -15}
    assert "clean shutdown" in logs["view_planner"].read_text()
    assert graph.states() == {"view_planner": "exited (0)", "mission_bridge": "exited (-15)"}


@pytest.mark.parametrize("code, expected", [(0, 0), (3, 1)])
def test_run_graph_stops_when_a_node_exits(tmp_path, stub_nodes, capsys, code, expected):
    stub_nodes("proxy_builder", mode="exit", code=code)
    stub_nodes("recon_predictor")
    config = config_for(tmp_path, ["proxy_builder", "recon_predictor"])
    started = time.monotonic()
    assert run_graph(config) == expected
    assert time.monotonic() - started < 10.0
    out = capsys.readouterr().out
    assert "a node exited" in out and "ROS_DOMAIN_ID=5" in out
    assert f"exited ({code})" in out
