"""Launch ``scafusion_node`` with the shipped lunar parameters (colcon installs only).

``ros2 launch scafusion_ros scafusion.launch.py [params_file:=F] [use_sim_time:=true]``.
Without colcon / launch_ros, run ``scafusion node`` directly.
"""
import os


def generate_launch_description():
    """Return the launch description (launch_ros is imported lazily)."""
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    default = os.path.join(get_package_share_directory('scafusion_ros'), 'config',
                           'scafusion_node.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default),
        DeclareLaunchArgument('use_sim_time', default_value='false'),
        Node(package='scafusion_ros', executable='scafusion_node', name='scafusion_node',
             output='screen',
             parameters=[LaunchConfiguration('params_file'),
                         {'use_sim_time': LaunchConfiguration('use_sim_time')}]),
    ])
