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
