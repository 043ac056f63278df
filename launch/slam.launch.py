"""Launch softcore_node and accelerator_node with one params file (ROS 2 Jazzy install).

With ``scan:=true`` also landmark_extractor_node: ``scan`` (LaserScan) → ``landmarks``.
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(
        get_package_share_directory('ekf_fpga_slam'), 'config', 'default.yaml')
    params_file = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    common = [params_file, {'use_sim_time': use_sim_time}]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS 2 params YAML read by both nodes'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='use /clock (bag playback)'),
        Node(package='ekf_fpga_slam', executable='accelerator_node', name='accelerator_node',
             output='screen', parameters=common, respawn=True, respawn_delay=1.0),
        Node(package='ekf_fpga_slam', executable='softcore_node', name='softcore_node',
             output='screen', parameters=common, respawn=True, respawn_delay=1.0),
        DeclareLaunchArgument('scan', default_value='false',
                              description='also run landmark_extractor_node (scan -> landmarks)'),
        Node(package='ekf_fpga_slam', executable='landmark_extractor_node',
             name='landmark_extractor_node', output='screen', parameters=common,
             respawn=True, respawn_delay=1.0, condition=IfCondition(LaunchConfiguration('scan'))),
    ])
