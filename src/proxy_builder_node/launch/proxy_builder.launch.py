"""Start proxy_builder with its YAML parameters (needs a full ROS 2 install with launch_ros;
without one, use `recon graph`)."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    share = Path(get_package_share_directory("proxy_builder_node"))
    config = share / "config" / "proxy_builder.yaml"
    return LaunchDescription([
        Node(package="proxy_builder_node", executable="proxy_builder", name="proxy_builder",
             parameters=[str(config)], output="screen"),
    ])
