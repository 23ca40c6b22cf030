"""Run the policy node on the contract's topics (the sim, a replay or real cameras).

    ros2 launch gsdrive_policy policy.launch.py checkpoint:=runs/il/small.pt
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument('checkpoint'),
        DeclareLaunchArgument('namespace', default_value='/gsdrive'),
        DeclareLaunchArgument('calibration_yaml', default_value=''),
        Node(package='gsdrive_policy', executable='policy_node', name='gsdrive_policy',
             output='screen',
             parameters=[{'checkpoint': LaunchConfiguration('checkpoint'),
                          'namespace': LaunchConfiguration('namespace'),
                          'calibration_yaml': LaunchConfiguration('calibration_yaml')}]),
    ])
