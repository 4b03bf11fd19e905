"""Launch ``scafusion_node`` with its parameters and topic remaps, and optionally rviz2.

``ros2 launch scafusion_ros scafusion.launch.py [params_file:=F] [use_sim_time:=true]
[pointcloud_topic:=/T] [image_topic:=/T] [camera_info_topic:=/T] [odom_topic:=/T]
[rviz:=true] [fixed_frame:=F]`` on a ROS 2 Jazzy install (colcon workspace). The topic
arguments remap the shipped input names (``/pc_scan``, ``/rgb_data`` + ``/compressed``,
``/rgb_data/camera_info``, ``/odom``) for the node and for rviz2; ``rviz:=true`` starts rviz2
with ``config/scafusion.rviz`` and the fixed frame from the parameter file (its
``output_frame``, else the cloud frame ``lidar``) unless ``fixed_frame`` is given.
Without colcon / launch_ros, run ``scafusion node`` directly.

The helpers above ``generate_launch_description`` need neither ``launch`` nor ROS (tests load
this file and call them).
"""
import os

NODE_NAME = 'scafusion_node'
PACKAGE = 'scafusion_ros'
# (launch argument, shipped topic name, description)
TOPIC_ARGS = (
    ('pointcloud_topic', '/pc_scan', 'sensor_msgs/PointCloud2 input'),
    ('image_topic', '/rgb_data', 'sensor_msgs/Image input (and <topic>/compressed)'),
    ('camera_info_topic', '/rgb_data/camera_info', 'sensor_msgs/CameraInfo input'),
    ('odom_topic', '/odom', 'nav_msgs/Odometry input (odometry_source odom)'),
)
DEFAULT_CLOUD_FRAME = 'lidar'


def share_file(*parts: str) -> str:
    """Path of an installed share file (ament index), else the source checkout's copy."""
    try:
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory(PACKAGE), *parts)
        if os.path.exists(path):
            return path
    except (ImportError, LookupError, OSError, ValueError):
        pass
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), *parts)


def remappings(topics: dict) -> list:
    """Return the ``(shipped name, new name)`` remap rules for ``{launch argument: topic}``."""
    out = []
    for arg, shipped, _ in TOPIC_ARGS:
        new = topics.get(arg, shipped)
        out.append((shipped, new))
        if arg == 'image_topic':
            out.append((shipped + '/compressed', new + '/compressed'))
    return out


def fixed_frame(params_file: str, override: str = '') -> str:
    """Return the rviz2 fixed frame: ``override``, else ``output_frame``, else ``lidar``."""
    if override:
        return override
    import yaml
    with open(params_file) as f:
        doc = yaml.safe_load(f) or {}
    for key in (NODE_NAME, '/' + NODE_NAME, '/**'):
        params = (doc.get(key) or {}).get('ros__parameters') or {}
        frame = params.get('output_frame')
        if frame:
            return str(frame)
    return DEFAULT_CLOUD_FRAME


def _launch_setup(context, *args, **kwargs):
    from launch.conditions import IfCondition
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    def arg(name):
        return LaunchConfiguration(name).perform(context)
    params_file = arg('params_file')
    remaps = remappings({name: arg(name) for name, _, _ in TOPIC_ARGS})
    node = Node(package=PACKAGE, executable='scafusion_node', name=NODE_NAME, output='screen',
                parameters=[params_file, {'use_sim_time': arg('use_sim_time') == 'true'}],
                remappings=remaps)
    rviz = Node(package='rviz2', executable='rviz2', name='rviz2', output='log',
                arguments=['-d', arg('rviz_config'), '-f',
                           fixed_frame(params_file, arg('fixed_frame'))],
                parameters=[{'use_sim_time': arg('use_sim_time') == 'true'}],
                remappings=remaps, condition=IfCondition(LaunchConfiguration('rviz')))
    return [node, rviz]


def generate_launch_description():
    """Return the launch description (launch / launch_ros imported lazily)."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    args = [
        DeclareLaunchArgument('params_file', default_value=share_file(
            'config', 'scafusion_node.yaml'), description='node parameter YAML'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='follow /clock (bag replay)'),
        DeclareLaunchArgument('rviz', default_value='false', description='start rviz2'),
        DeclareLaunchArgument('rviz_config', default_value=share_file(
            'config', 'scafusion.rviz'), description='rviz2 configuration'),
        DeclareLaunchArgument('fixed_frame', default_value='',
                              description='rviz2 fixed frame (empty: from params_file)'),
    ]
    args += [DeclareLaunchArgument(name, default_value=shipped, description=desc)
             for name, shipped, desc in TOPIC_ARGS]
    return LaunchDescription(args + [OpaqueFunction(function=_launch_setup)])
