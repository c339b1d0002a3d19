"""Launch verifier_node with config/verifier.yaml (for real ROS 2 Jazzy installs; launch_ros is not on PyPI, so this
file is only parse-checked by the tests here).

    ros2 launch dpcr_ros verifier.launch.py
    ros2 launch dpcr_ros verifier.launch.py params_file:=my.yaml namespace:=loop_closure use_sim_time:=true \
        large_clouds:=true
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("dpcr_ros")
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "verifier.yaml"),
                              description="verifier_node parameters"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node and its topics"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (bag replay)"),
        DeclareLaunchArgument("large_clouds", default_value="false",
                              description="use the Fast DDS profile for clouds over ~512 KiB (the cloud publisher "
                                          "needs it too)"),
        SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE",
                               os.path.join(share, "config", "fastdds_large_clouds.xml"),
                               condition=IfCondition(LaunchConfiguration("large_clouds"))),
        Node(
            package="dpcr_ros",
            executable="verifier_node",
            name="verifier_node",
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            parameters=[params_file, {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                                                     value_type=bool)}],
            # Inputs keep their relative names; remap them to the front end's topics here, e.g.
            # remappings=[("source_cloud", "/lidar/points"), ("target_cloud", "/map/points")],
        ),
    ])
