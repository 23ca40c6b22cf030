"""Run the policy node on the contract's topics (the sim, a replay or real cameras).

    ros2 launch gsdrive_policy policy.launch.py                  # the shipped policy
    ros2 launch gsdrive_policy policy.launch.py checkpoint:=runs/il/small.pt namespace:=/sim1

`checkpoint` empty (the default): the policy that ships with gsdrive_policy
(`models/dagger_image_free_map.pt` in its share folder; the IL camera policy is
`models/il_small.pt` beside it). `namespace` is the node's ROS namespace.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                'checkpoint',
                default_value='',
                description='Policy checkpoint (empty: the shipped policy)',
            ),
            DeclareLaunchArgument('namespace', default_value='/gsdrive'),
            DeclareLaunchArgument('calibration_yaml', default_value=''),
            Node(
                package='gsdrive_policy',
                executable='policy_node',
                name='gsdrive_policy',
                namespace=LaunchConfiguration('namespace'),
                output='screen',
                parameters=[
                    {
                        'checkpoint': LaunchConfiguration('checkpoint'),
                        'calibration_yaml': LaunchConfiguration('calibration_yaml'),
                    }
                ],
            ),
        ]
    )
