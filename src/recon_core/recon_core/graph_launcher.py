"""``recon graph``: start the node graph as separate processes from one parameters file.

This replaces ``ros2 launch`` where ROS 2 comes from PyPI wheels (no launch packages). The
parameters file is a normal ROS 2 one (``/node: ros__parameters:``) that every node reads;
the launcher's own settings live under ``/recon_graph: ros__parameters:``::

    /recon_graph:
      ros__parameters:
        domain_id: 42                 # ROS_DOMAIN_ID of every node
        localhost_only: true          # ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
        nodes: [proxy_builder, recon_predictor, view_planner, mission_bridge]

Each node's output is prefixed with its name and copied to ``<log_dir>/<node>.log``.
Ctrl-C or SIGTERM stops the nodes with SIGINT, then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

NODE_MODULES = {
    "proxy_builder": "proxy_builder_node.node",
    "recon_predictor": "recon_predictor_node.node",
    "view_planner": "view_planner_node.node",
    "mission_bridge": "mission_bridge_node.node",
    "sim_camera": "sim_camera_node.node",
}
DEFAULT_NODES = ["proxy_builder", "recon_predictor", "view_planner", "mission_bridge"]
"""What a file naming no nodes starts: the graph, without sim_camera (a simulation fake that
runs only when named)."""


@dataclass
class GraphConfig:
    """Launcher settings read from the parameters file."""

    params_file: Path
    nodes: list[str]
    domain_id: int = 0
    localhost_only: bool = True
    log_dir: Path = Path("out/graph/logs")


def read_graph_config(params_file: Path, domain_id: int | None = None,
                      log_dir: Path | None = None) -> GraphConfig:
    try:
        data = yaml.safe_load(Path(params_file).read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"cannot read graph config {params_file}: {error}") from error
    if not isinstance(data, dict):
        raise ValueError(f"{params_file}: expected a ROS 2 parameters file (a mapping of "
                         f"/node: ros__parameters:), got a {type(data).__name__}")
    section = data.get("/recon_graph") or data.get("recon_graph") or {}
    settings = (section.get("ros__parameters") if isinstance(section, dict) else None) or {}
    if not isinstance(settings, dict):
        raise ValueError(f"{params_file}: /recon_graph ros__parameters must be a mapping")
    nodes = settings.get("nodes", list(DEFAULT_NODES))
    if isinstance(nodes, str) or not isinstance(nodes, list):
        raise ValueError(f"{params_file}: nodes must be a list of node names, got {nodes!r}")
    unknown = [n for n in nodes if n not in NODE_MODULES]
    if unknown:
        raise ValueError(f"unknown nodes {unknown}; known: {sorted(NODE_MODULES)}")
    if len(set(nodes)) != len(nodes) or not nodes:
        raise ValueError(f"{params_file}: nodes must name each node once, at least one: {nodes}")
    chosen_domain = int(settings.get("domain_id", 0) if domain_id is None else domain_id)
    if not 0 <= chosen_domain <= 232:
        raise ValueError(f"ROS domain id must be in 0..232, got {chosen_domain}")
    return GraphConfig(Path(params_file), nodes, chosen_domain,
                       bool(settings.get("localhost_only", True)),
                       Path(log_dir or settings.get("log_dir", "out/graph/logs")))


def graph_environment(config: GraphConfig) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(config.domain_id)
    if config.localhost_only:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    return env


class NodeGraph:
    """The running node processes."""

    def __init__(self, config: GraphConfig, echo: bool = True):
        self.config = config
        self.echo = echo
        self.processes: dict[str, subprocess.Popen] = {}
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        self.config.log_dir.mkdir(parents=True, exist_ok=True)
        env = graph_environment(self.config)
        for name in self.config.nodes:
            command = [sys.executable, "-m", NODE_MODULES[name], "--ros-args",
                       "--params-file", str(self.config.params_file)]
            process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True, bufsize=1)
            self.processes[name] = process
            thread = threading.Thread(target=self._pump, args=(name, process), daemon=True)
            thread.start()
            self._threads.append(thread)

    def _pump(self, name: str, process: subprocess.Popen) -> None:
        with open(self.config.log_dir / f"{name}.log", "w", encoding="utf-8") as log:
            for line in process.stdout:
                log.write(line)
                log.flush()
                if self.echo:
                    print(f"[{name}] {line}", end="", flush=True)

    def states(self) -> dict[str, str]:
        out = {}
        for name, process in self.processes.items():
            code = process.poll()
            out[name] = f"running (pid {process.pid})" if code is None else f"exited ({code})"
        return out

    def print_states(self) -> None:
        print(f"graph on ROS_DOMAIN_ID={self.config.domain_id}"
              f"{' (localhost only)' if self.config.localhost_only else ''}:", flush=True)
        for name, state in self.states().items():
            print(f"  {name:16s} {state}", flush=True)

    def stop(self, timeout_s: float = 5.0) -> dict[str, int]:
        """SIGINT (the nodes' clean shutdown), then SIGTERM, then SIGKILL."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [p for p in self.processes.values() if p.poll() is None]
            if not alive:
                break
            for process in alive:
                process.send_signal(sig)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)
        for thread in self._threads:
            thread.join(timeout=2.0)
        return {name: p.returncode for name, p in self.processes.items()}


def run_graph(config: GraphConfig) -> int:
    """Start the graph and supervise it until Ctrl-C / SIGTERM or a node dies."""
    graph = NodeGraph(config)
    stopping = threading.Event()

    def request_stop(signum, _frame):
        stopping.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        graph.start()
        graph.print_states()
        while not stopping.wait(0.2):
            if any(p.poll() is not None for p in graph.processes.values()):
                print("a node exited; stopping the graph", flush=True)
                break
    finally:
        codes = graph.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    graph.print_states()
    failed = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT)}
    return 1 if failed and not stopping.is_set() else 0
