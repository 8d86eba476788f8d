"""Simulated motor + transformer + EKF (+ MCAP recorder):  ros2 launch bldc_bringup sim.launch.py [record:=true bag:=run.mcap]

The same nodes and the same parameter file as `bldc up --sim` (bldc_tools.launcher.STACKS["sim"]).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("bldc_bringup"), "config", "sim.yaml")
    params = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params, description="parameter YAML for all nodes"),
        DeclareLaunchArgument("record", default_value="false", description="also run the MCAP recorder"),
        DeclareLaunchArgument("bag", default_value="", description="recorder output; empty = bags/bldc_<time>.mcap"),
        Node(package="bldc_sim_node", executable="sim_node", name="sim_node", parameters=[params], output="screen"),
        Node(package="icl_estimator_node", executable="icl_estimator_node", name="icl_estimator_node",
             parameters=[params], output="screen"),
        Node(package="ekf_node", executable="ekf_node", name="ekf_node", parameters=[params], output="screen"),
        Node(package="bldc_tools", executable="recorder", name="recorder",
             parameters=[params, {"output": LaunchConfiguration("bag")}], output="screen",
             condition=IfCondition(LaunchConfiguration("record"))),
    ])
