"""Replay an episode MCAP on its original topics (a recorded drive stands in for the sim).

    ros2 launch gsdrive_msgs_py replay.launch.py input:=episodes/run.mcap rate:=1.0
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument('input'),
        DeclareLaunchArgument('rate', default_value='1.0'),
        DeclareLaunchArgument('loop', default_value='false'),
        Node(package='gsdrive_msgs_py', executable='replay', name='gsdrive_replay',
             output='screen',
             parameters=[{'input': LaunchConfiguration('input'),
                          'rate': LaunchConfiguration('rate'),
                          'loop': LaunchConfiguration('loop')}]),
    ])
