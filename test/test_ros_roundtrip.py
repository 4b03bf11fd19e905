"""PointCloud2 and MarkerArray over real DDS on loopback, adapters in both directions."""
import os
import time

import numpy as np
import pytest

from msg_adapters.detections import Detections
from msg_adapters.markers import MarkerPublisherState
from msg_adapters.pointcloud2 import read_points, to_pointcloud2

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
rclpy = pytest.importorskip('rclpy')


@pytest.mark.ros
def test_pointcloud_and_markers_over_dds():
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('msg_adapters_roundtrip', context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        got = {}
        node.create_subscription(PointCloud2, 'rt_cloud', lambda m: got.setdefault('cloud', m),
                                 10)
        node.create_subscription(MarkerArray, 'rt_markers',
                                 lambda m: got.setdefault('markers', m), 10)
        pub_c = node.create_publisher(PointCloud2, 'rt_cloud', 10)
        pub_m = node.create_publisher(MarkerArray, 'rt_markers', 10)
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(500, 4)).astype(np.float32)
        cloud = to_pointcloud2({'x': pts[:, 0], 'y': pts[:, 1], 'z': pts[:, 2],
                                'intensity': pts[:, 3]}, 'lidar', 1_000_000_007)
        dets = Detections([[1, 2, 0, 4, 2, 1.5, 0.3, 0, 0]], [0.8], [0], ('car',), 'lidar', 7)
        markers = MarkerPublisherState().build(dets)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and len(got) < 2:
            if 'cloud' not in got:
                pub_c.publish(cloud)
            if 'markers' not in got:
                pub_m.publish(markers)
            ex.spin_once(timeout_sec=0.1)
        assert 'cloud' in got and 'markers' in got, f'received only {sorted(got)}'
        rc = got['cloud']
        assert rc.header.frame_id == 'lidar' and rc.header.stamp.nanosec == 7
        np.testing.assert_array_equal(read_points(rc, ('x', 'y', 'z', 'intensity')), pts)
        rm = got['markers']
        assert [(m.ns, m.id, m.type) for m in rm.markers] == \
            [(m.ns, m.id, m.type) for m in markers.markers]
        assert rm.markers[1].text == 'car 0.80'
        ex.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
