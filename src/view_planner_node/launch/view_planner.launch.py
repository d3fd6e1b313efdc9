"""Start view_planner with its YAML parameters (needs a full ROS 2 install with launch_ros;
without one, use `recon graph`)."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    share = Path(get_package_share_directory("view_planner_node"))
    config = share / "config" / "view_planner.yaml"
    return LaunchDescription([
        Node(package="view_planner_node", executable="view_planner", name="view_planner",
             parameters=[str(config)], output="screen"),
    ])
