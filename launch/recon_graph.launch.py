"""The whole graph with config/graph.yaml, for users with a full ROS 2 install (launch,
launch_ros). Without one, `recon graph --config config/graph.yaml` does the same.

    ros2 launch launch/recon_graph.launch.py params:=config/graph.yaml
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node

from launch import LaunchDescription


def generate_launch_description():
    params = LaunchConfiguration("params")
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value="config/graph.yaml",
                              description="ROS 2 parameters file with one section per node"),
        Node(package="proxy_builder_node", executable="proxy_builder", name="proxy_builder",
             parameters=[params], output="screen"),
        Node(package="recon_predictor_node", executable="recon_predictor", name="recon_predictor",
             parameters=[params], output="screen"),
        Node(package="view_planner_node", executable="view_planner", name="view_planner",
             parameters=[params], output="screen"),
        LifecycleNode(package="mission_bridge_node", executable="mission_bridge",
                      name="mission_bridge", namespace="", parameters=[params], output="screen"),
    ])
