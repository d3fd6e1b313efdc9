"""Start the mission_bridge lifecycle node with its YAML parameters (needs a full ROS 2 install
with launch_ros; without one, use `recon graph`). Drive it with
``ros2 lifecycle set /mission_bridge configure`` then ``activate``, or set autostart."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch_ros.actions import LifecycleNode

from launch import LaunchDescription


def generate_launch_description():
    share = Path(get_package_share_directory("mission_bridge_node"))
    config = share / "config" / "mission_bridge.yaml"
    return LaunchDescription([
        LifecycleNode(package="mission_bridge_node", executable="mission_bridge",
                      name="mission_bridge", namespace="", parameters=[str(config)],
                      output="screen"),
    ])
