"""Run the simulator node (lockstep by default) on the contract's topics.

    ros2 launch gsdrive_sim sim.launch.py scenario_seed:=3 mode:=lockstep
    ros2 launch gsdrive_sim sim.launch.py namespace:=/sim1 tf_in_namespace:=true

`namespace` is the node's ROS namespace (the standard `__ns`): the node, its topics and
its services move with it. TF is global (`/tf`, `/tf_static`, where RViz and Foxglove look);
`tf_in_namespace:=true` remaps it into the namespace, as nav2's multi-robot launch does, so
that several sims on one domain keep their TF apart.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

TF_INTO_NAMESPACE = [('/tf', 'tf'), ('/tf_static', 'tf_static')]


def generate_launch_description() -> LaunchDescription:
    common = dict(
        package='gsdrive_sim',
        executable='sim_node',
        name='gsdrive_sim',
        namespace=LaunchConfiguration('namespace'),
        output='screen',
        parameters=[
            {
                'scenario_seed': LaunchConfiguration('scenario_seed'),
                'mode': LaunchConfiguration('mode'),
            }
        ],
    )
    tf_in_ns = LaunchConfiguration('tf_in_namespace')
    return LaunchDescription(
        [
            DeclareLaunchArgument('namespace', default_value='/gsdrive'),
            DeclareLaunchArgument('scenario_seed', default_value='0'),
            DeclareLaunchArgument('mode', default_value='lockstep'),
            DeclareLaunchArgument(
                'tf_in_namespace',
                default_value='false',
                description='Remap /tf and /tf_static into the namespace',
            ),
            Node(**common, condition=UnlessCondition(tf_in_ns)),
            Node(**common, condition=IfCondition(tf_in_ns), remappings=TF_INTO_NAMESPACE),
        ]
    )
