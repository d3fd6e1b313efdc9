"""`recon graph`: node processes from one parameters file, stopped cleanly by SIGTERM."""

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from ros_helpers import DEN_HAAG, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


def test_graph_starts_nodes_and_stops_them_on_sigterm(ros_context, tmp_path):
    import rclpy

    from recon_interfaces.srv import PredictReconstructability

    params = {
        "/recon_graph": {"ros__parameters": {
            "domain_id": int(os.environ["ROS_DOMAIN_ID"]), "localhost_only": True,
            "log_dir": str(tmp_path / "logs"), "nodes": ["proxy_builder", "recon_predictor"]}},
        "/proxy_builder": {"ros__parameters": {"source_path": str(DEN_HAAG), "crop_size": 60.0,
                                               "sample_spacing": 5.0}},
        "/recon_predictor": {"ros__parameters": {"max_points": 5000}},
    }
    config = tmp_path / "graph.yaml"
    config.write_text(yaml.safe_dump(params))
    launcher = subprocess.Popen([sys.executable, "-m", "recon_core.cli", "graph", "--config", str(config)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=os.environ | {"PYTHONUNBUFFERED": "1"})
    node = rclpy.create_node("graph_cli_test")
    try:
        client = node.create_client(PredictReconstructability, "/recon_predictor/predict")
        wait_for(lambda: client.wait_for_service(timeout_sec=0.2), 60.0, "the predictor in the graph")
        wait_for(lambda: "sample points" in (tmp_path / "logs" / "recon_predictor.log").read_text(),
                 60.0, "the predictor to get the proxy from proxy_builder")
        assert launcher.poll() is None
        launcher.send_signal(signal.SIGTERM)
        started = time.monotonic()
        output, _ = launcher.communicate(timeout=30)
        assert launcher.returncode == 0, output
        assert time.monotonic() - started < 15.0
    finally:
        node.destroy_node()
        if launcher.poll() is None:
            launcher.kill()
            launcher.communicate()
    assert "proxy_builder    running" in output and "recon_predictor  running" in output
    assert "proxy_builder    exited" in output and "recon_predictor  exited" in output
    names = {p.name for p in (tmp_path / "logs").glob("*.log")}
    assert names == {"proxy_builder.log", "recon_predictor.log"}
