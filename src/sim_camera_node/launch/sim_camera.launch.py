"""Start sim_camera with its YAML parameters (needs a full ROS 2 install with launch_ros;
without one, use `recon graph`)."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    share = Path(get_package_share_directory("sim_camera_node"))
    config = share / "config" / "sim_camera.yaml"
    return LaunchDescription([
        Node(package="sim_camera_node", executable="sim_camera", name="sim_camera",
             parameters=[str(config)], output="screen"),
    ])
