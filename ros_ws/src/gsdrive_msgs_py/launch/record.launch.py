"""Record every gsdrive topic of a namespace into an episode MCAP.

    ros2 launch gsdrive_msgs_py record.launch.py namespace:=/gsdrive output:=episodes/run.mcap

`namespace` is the recorder's ROS namespace: it records the stack running there.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            DeclareLaunchArgument('namespace', default_value='/gsdrive'),
            DeclareLaunchArgument('output', default_value=''),
            DeclareLaunchArgument('source', default_value='live'),
            Node(
                package='gsdrive_msgs_py',
                executable='record',
                name='gsdrive_record',
                namespace=LaunchConfiguration('namespace'),
                output='screen',
                parameters=[
                    {
                        'output': LaunchConfiguration('output'),
                        'source': LaunchConfiguration('source'),
                    }
                ],
            ),
        ]
    )
