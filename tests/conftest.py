"""Cross-package tests: real DDS between real processes, isolated per run."""

import os

import pytest

# Each test run gets its own DDS domain and discovery stays on this machine.
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


@pytest.fixture(scope="session")
def ros_context():
    import rclpy
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.fixture
def isolated_ros(monkeypatch):
    """An rclpy context on a DDS domain of its own (215-232: outside the runs' 100-199, and
    ports above Linux's ephemeral range, where free_udp_port's MAVLink ports come from),
    inherited by the node processes the test starts: what it latches (a /proxy/mesh) cannot
    reach the nodes of later tests, which share the run's domain."""
    import random

    import rclpy
    domain = random.randint(215, 232)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    yield context
    rclpy.try_shutdown(context=context)
