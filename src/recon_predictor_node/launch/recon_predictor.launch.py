"""Start recon_predictor with its YAML parameters (needs a full ROS 2 install with launch_ros;
without one, use `recon graph`)."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    share = Path(get_package_share_directory("recon_predictor_node"))
    config = share / "config" / "recon_predictor.yaml"
    return LaunchDescription([
        Node(package="recon_predictor_node", executable="recon_predictor", name="recon_predictor",
             parameters=[str(config)], output="screen"),
    ])
