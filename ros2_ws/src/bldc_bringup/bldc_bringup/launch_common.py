"""The launch description both launch files share: a drive node + transformer + EKF (+ recorder with
record:=true), all parameterised with one YAML. The launch modules are imported on call, so this file
imports without ros2launch (tests stub them)."""

from __future__ import annotations


def stack_description(stack: str, drive_package: str, drive_executable: str):
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.conditions import IfCondition
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from . import config_path

    params = LaunchConfiguration("params_file")

    def node(package, executable, **extra):
        kw = {"parameters": [params], **extra}
        return Node(package=package, executable=executable, name=executable, output="screen", **kw)

    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=str(config_path(stack)),
                              description="parameter YAML for all nodes"),
        DeclareLaunchArgument("record", default_value="false", description="also run the MCAP recorder"),
        DeclareLaunchArgument("bag", default_value="", description="recorder output; empty = bags/bldc_<time>.mcap"),
        node(drive_package, drive_executable),
        node("icl_estimator_node", "icl_estimator_node"),
        node("ekf_node", "ekf_node"),
        node("bldc_tools", "recorder", parameters=[params, {"output": LaunchConfiguration("bag")}],
             condition=IfCondition(LaunchConfiguration("record"))),
    ])
