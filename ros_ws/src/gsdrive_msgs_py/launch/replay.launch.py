"""Replay an episode MCAP on its original topics (a recorded drive stands in for the sim).

`namespace` is the replay's ROS namespace: the recorded stack's topics go out under it.
The recorded policy outputs (<namespace>/policy/...) are not replayed unless
include_policy_outputs:=true (a live policy node publishes them); topics and exclude take
YAML lists (exact names; regular expressions matched against whole names).

    ros2 launch gsdrive_msgs_py replay.launch.py input:=episodes/run.mcap rate:=1.0
    ros2 launch gsdrive_msgs_py replay.launch.py input:=episodes/run.mcap \
        exclude:="['/gsdrive/perception/.*']"
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            DeclareLaunchArgument('input'),
            DeclareLaunchArgument('rate', default_value='1.0'),
            DeclareLaunchArgument('loop', default_value='false'),
            DeclareLaunchArgument('namespace', default_value='/gsdrive'),
            DeclareLaunchArgument(
                'topics',
                default_value="['']",
                description='Replay only these recorded topics (empty: all)',
            ),
            DeclareLaunchArgument(
                'exclude',
                default_value="['']",
                description='Regular expressions of topics not to replay',
            ),
            DeclareLaunchArgument(
                'include_policy_outputs',
                default_value='false',
                description='Also replay the recorded <namespace>/policy/...',
            ),
            Node(
                package='gsdrive_msgs_py',
                executable='replay',
                name='gsdrive_replay',
                namespace=LaunchConfiguration('namespace'),
                output='screen',
                parameters=[
                    {
                        'input': LaunchConfiguration('input'),
                        'rate': LaunchConfiguration('rate'),
                        'loop': LaunchConfiguration('loop'),
                        'topics': LaunchConfiguration('topics'),
                        'exclude': LaunchConfiguration('exclude'),
                        'include_policy_outputs': LaunchConfiguration('include_policy_outputs'),
                    }
                ],
            ),
        ]
    )
