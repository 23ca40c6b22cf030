"""Run the simulator node (lockstep by default) on the contract's topics.

    ros2 launch gsdrive_sim sim.launch.py scenario_seed:=3 mode:=lockstep
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='/gsdrive'),
        DeclareLaunchArgument('scenario_seed', default_value='0'),
        DeclareLaunchArgument('mode', default_value='lockstep'),
        Node(package='gsdrive_sim', executable='sim_node', name='gsdrive_sim',
             output='screen',
             parameters=[{'namespace': LaunchConfiguration('namespace'),
                          'scenario_seed': LaunchConfiguration('scenario_seed'),
                          'mode': LaunchConfiguration('mode')}]),
    ])
