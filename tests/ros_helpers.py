"""Helpers for cross-process tests: node processes, waiting with useful failure output."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from recon_core.data import DEN_HAAG  # noqa: F401  (re-exported for the tests)

REPO = Path(__file__).resolve().parents[1]


class NodeProcess:
    """A node started as its own process, its log kept for failure messages."""

    def __init__(self, module: str, log_path: Path, params: dict | None = None,
                 params_file: Path | None = None):
        args = [sys.executable, "-m", module, "--ros-args"]
        if params_file is not None:  # a /node: ros__parameters: file, as config/*.yaml
            args += ["--params-file", str(params_file)]
        for name, value in (params or {}).items():
            args += ["-p", f"{name}:={value}"]
        self.log_path = log_path
        self.log = open(log_path, "w")
        self.process = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()

    def stop(self, timeout: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """Stop with ``sig`` (SIGINT: as `ros2 launch` and `recon graph` do), SIGKILL after
        ``timeout``."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log.close()
        return self.process.returncode


def bridge_and_vehicle(log_path: Path, home: tuple[float, float, float], speedup: float):
    """A simulated vehicle at ``home`` (WGS84 deg, m; not started) and a mission_bridge process
    on its MAVLink port, configuring and activating itself, the map origin at ``home``:
    (bridge, vehicle)."""
    from recon_core.flight.mavlink_client import free_udp_port
    from recon_core.flight.vehicle_sim import SimulatedVehicle

    port = free_udp_port()
    vehicle = SimulatedVehicle(port, home=home, speed_m_s=10.0, speedup=speedup)
    bridge = NodeProcess("mission_bridge_node.node", log_path, {
        "mavlink_endpoint": f"udpin://127.0.0.1:{port}", "autostart": True,
        "origin_latitude": home[0], "origin_longitude": home[1], "origin_altitude": home[2],
        "connect_timeout_s": 10.0, "min_altitude": 10.0, "max_altitude": 120.0})
    return bridge, vehicle


def _described(what) -> str:
    return what() if callable(what) else what


def wait_for(predicate, timeout: float, what, process: NodeProcess | None = None):
    """Poll ``predicate`` until true; else fail, saying ``what`` (a string, or a callable that
    describes the state at the time of failure)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if process is not None and process.process.poll() is not None:
            pytest.fail(f"{_described(what)}: process exited early:\n{process.output()}")
        time.sleep(0.1)
    pytest.fail(f"timed out after {timeout} s waiting for {_described(what)}"
                + (f"\n{process.output()}" if process else ""))
