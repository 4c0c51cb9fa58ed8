"""Start the rolling-bonxai server node (rclpy) and, optionally, foxglove_bridge.

Arguments (the original's where they make sense):
  params_file    parameter file (default: this package's params/rolling_bonxai_params.yaml)
  foxglove_port  foxglove_bridge port (default 8765, as the original)
  use_foxglove   start foxglove_bridge (default true, as the original)

The original's ``container_name`` is not offered: this node is a Python process, not a
C++ component, so there is no container to name.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """The node with its parameter file, plus foxglove_bridge."""
    default_params = os.path.join(
        get_package_share_directory("rolling_bonxai_ros"), "params", "rolling_bonxai_params.yaml"
    )
    return LaunchDescription(
        [
            DeclareLaunchArgument("params_file", default_value=default_params),
            DeclareLaunchArgument("foxglove_port", default_value="8765"),
            DeclareLaunchArgument("use_foxglove", default_value="true"),
            Node(
                package="rolling_bonxai_ros",
                executable="rolling_bonxai_server_node",
                name="rolling_bonxai_server_node",
                parameters=[LaunchConfiguration("params_file")],
                output="screen",
            ),
            Node(
                package="foxglove_bridge",
                executable="foxglove_bridge",
                name="foxglove_bridge",
                parameters=[
                    {
                        "port": ParameterValue(LaunchConfiguration("foxglove_port"), value_type=int),
                        "address": "0.0.0.0",
                        "send_buffer_limit": 10000000,
                    }
                ],
                condition=IfCondition(LaunchConfiguration("use_foxglove")),
                output="screen",
            ),
        ]
    )
