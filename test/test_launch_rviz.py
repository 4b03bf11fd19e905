"""launch/scafusion.launch.py and config/scafusion.rviz.

The launch description itself is parsed where ``launch`` / ``launch_ros`` import (a ROS 2
install; they have no PyPI wheel) and skipped elsewhere; the launch file's helpers and the
rviz2 configuration are checked everywhere.
"""
import importlib.util
from pathlib import Path

import pytest
import yaml

from scafusion_ros import params as P

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'scafusion.launch.py'
RVIZ = ROOT / 'config' / 'scafusion.rviz'


def load_launch_module():
    spec = importlib.util.spec_from_file_location('scafusion_launch', LAUNCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def rviz_displays():
    doc = yaml.safe_load(RVIZ.read_text())
    return doc, {d['Name']: d for d in doc['Visualization Manager']['Displays']}


def test_remappings_and_fixed_frame(tmp_path):
    mod = load_launch_module()
    shipped = P.load()
    # the shipped names the launch file remaps are the shipped parameter file's topics
    assert [s for _, s, _ in mod.TOPIC_ARGS] == [
        shipped['input.pointcloud'], shipped['cameras.front.image_topic'],
        shipped['cameras.front.camera_info_topic'], shipped['input.odometry']]
    rules = mod.remappings({'pointcloud_topic': '/rover/lidar/points',
                            'image_topic': '/rover/cam/image_raw'})
    assert rules == [('/pc_scan', '/rover/lidar/points'),
                     ('/rgb_data', '/rover/cam/image_raw'),
                     ('/rgb_data/compressed', '/rover/cam/image_raw/compressed'),
                     ('/rgb_data/camera_info', '/rgb_data/camera_info'), ('/odom', '/odom')]
    assert mod.fixed_frame(P.default_config_path()) == 'lidar'
    f = tmp_path / 'p.yaml'
    f.write_text('scafusion_node:\n  ros__parameters:\n    output_frame: base_link\n')
    assert mod.fixed_frame(str(f)) == 'base_link'
    assert mod.fixed_frame(str(f), 'map') == 'map'
    assert Path(mod.share_file('config', 'scafusion.rviz')).is_file()
    assert Path(mod.share_file('config', 'scafusion_node.yaml')).is_file()


def test_rviz_config_shows_the_node_outputs_and_inputs():
    doc, disp = rviz_displays()
    p = P.load()
    mod = load_launch_module()
    gopt = doc['Visualization Manager']['Global Options']
    assert gopt['Fixed Frame'] == mod.fixed_frame(P.default_config_path())
    want = {'LiDAR cloud': ('rviz_default_plugins/PointCloud2', p['input.pointcloud']),
            'Camera': ('rviz_default_plugins/Image', p['cameras.front.image_topic']),
            'Detections': ('rviz_default_plugins/MarkerArray', '/scafusion_node/output/markers'),
            'Hazard map': ('rviz_default_plugins/Map', '/scafusion_node/output/hazard_map'),
            'TF': ('rviz_default_plugins/TF', None)}
    for name, (cls, topic) in want.items():
        assert disp[name]['Class'] == cls and disp[name]['Enabled'] is True, name
        if topic:
            assert disp[name]['Topic']['Value'] == topic, name
    # the node publishes reliable + volatile: a transient-local subscriber would not match
    for name in ('Detections', 'Hazard map'):
        assert disp[name]['Topic']['Durability Policy'] == 'Volatile'
        assert disp[name]['Topic']['Reliability Policy'] == 'Reliable'
    for name in ('LiDAR cloud', 'Camera'):      # sensors: best effort matches any offer
        assert disp[name]['Topic']['Reliability Policy'] == 'Best Effort'


def test_setup_installs_the_rviz_config_and_launch_file():
    text = (ROOT / 'setup.py').read_text()
    assert "glob('config/*.rviz')" in text and "glob('launch/*.launch.py')" in text


def test_launch_description_parses():
    launch = pytest.importorskip('launch', reason='launch (ROS 2) is not importable')
    if not hasattr(launch, 'LaunchDescription'):    # e.g. this repo's launch/ folder
        pytest.skip('launch (ROS 2) is not importable ("launch" is not ROS 2 launch here)')
    pytest.importorskip('launch_ros', reason='launch_ros (ROS 2) is not importable')
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch_ros.actions import Node
    mod = load_launch_module()
    ld = mod.generate_launch_description()
    assert isinstance(ld, launch.LaunchDescription)
    declared = {a.name: a for a in ld.entities if isinstance(a, DeclareLaunchArgument)}
    assert {'params_file', 'use_sim_time', 'rviz', 'rviz_config', 'fixed_frame',
            'pointcloud_topic', 'image_topic', 'camera_info_topic', 'odom_topic'} <= \
        set(declared)
    ctx = launch.LaunchContext()
    for a in declared.values():
        a.visit(ctx)                               # sets the defaults
    ctx.launch_configurations['pointcloud_topic'] = '/rover/points'
    opaque = [e for e in ld.entities if isinstance(e, OpaqueFunction)]
    assert len(opaque) == 1
    nodes = opaque[0].execute(ctx)
    assert all(isinstance(n, Node) for n in nodes) and len(nodes) == 2
    node = nodes[0]
    assert node.node_package == 'scafusion_ros' and node.node_executable == 'scafusion_node'
    node._perform_substitutions(ctx)
    remaps = dict(node.expanded_remapping_rules)
    assert remaps['/pc_scan'] == '/rover/points' and remaps['/odom'] == '/odom'
