"""End to end over real DDS: scafusion play -> scafusion_node (lunar-lite) -> a recorder."""
import threading

import numpy as np
import pytest

from scafusion_core.testing.bags import model_checkpoint, sim_bag
from scafusion_core.testing.fixtures import wait_until

pytestmark = pytest.mark.ros


def test_play_node_record(ros_context, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import OccupancyGrid
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosbags.highlevel import AnyReader
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    from msg_adapters.hazards import LETHAL, rasterize_hazards, read_detection_table
    from scafusion_ros.node import ScafusionNode
    from scafusion_ros.runtime import load_model
    from scafusion_ros.player import BagPlayer
    bag = sim_bag()
    model = load_model(model_checkpoint(tmp_path))
    node = ScafusionNode(model=model, context=ros_context, parameter_overrides=[
        Parameter('use_sim_time', value=True),
        Parameter('score_threshold.default', value=0.0),
        Parameter('diagnostics.period', value=0.2)])
    rec = Node('recorder', context=ros_context)
    got = {'markers': [], 'hazard': [], 'objects': [], 'diag': []}
    q = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    rec.create_subscription(MarkerArray, '/scafusion_node/output/markers',
                            got['markers'].append, q)
    rec.create_subscription(OccupancyGrid, '/scafusion_node/output/hazard_map',
                            got['hazard'].append, q)
    rec.create_subscription(PointCloud2, '/scafusion_node/output/objects',
                            got['objects'].append, q)
    rec.create_subscription(DiagnosticArray, '/diagnostics', got['diag'].append, q)
    pnode = Node('scafusion_player', context=ros_context)
    # half speed: the node takes clouds best-effort with depth 1, and under a loaded CI run
    # at full speed it once took 4 of the bag's 20 (this test checks what it publishes for
    # the clouds it takes, not its throughput)
    player = BagPlayer(pnode, str(bag), rate=0.5)
    ex = MultiThreadedExecutor(num_threads=3, context=ros_context)
    for n in (node, rec, pnode):
        ex.add_node(n)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        assert player.wait_for_subscribers(timeout=10.0)
        player.play()
        assert wait_until(lambda: got['objects'] and not node.worker.busy, 90, 0.2)

        def stamp(m):
            return m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
        # stragglers: the hazard map of every table received, and a diagnostics report
        wait_until(lambda: got['diag'] and {stamp(o) for o in got['objects']} <=
                   {stamp(g) for g in got['hazard']}, 10)
    finally:
        player.close()
        node.shutdown()
        ex.shutdown()
        th.join(5)
    with AnyReader([bag]) as r:
        stamps = set()
        for c, _, raw in r.messages(connections=[c for c in r.connections
                                                 if c.topic == '/pc_scan']):
            h = r.deserialize(raw, c.msgtype).header
            stamps.add(h.stamp.sec * 10 ** 9 + h.stamp.nanosec)
    assert got['markers'] and got['objects'] and got['hazard'] and got['diag']
    for m in got['markers']:
        adds = [x for x in m.markers if x.action == 0]
        for x in adds:
            assert x.header.frame_id == 'lidar'
            assert x.header.stamp.sec * 10 ** 9 + x.header.stamp.nanosec in stamps
    hz = {g.header.stamp.sec * 10 ** 9 + g.header.stamp.nanosec: g for g in got['hazard']}
    for o in got['objects']:
        t = o.header.stamp.sec * 10 ** 9 + o.header.stamp.nanosec
        assert o.header.frame_id == 'lidar'   # clears too: the cloud's frame
        dets = read_detection_table(o, model.cfg.class_names)
        if t not in stamps:
            # a LiDAR-timeout clear: after the bag, or mid-bag when playback stalls longer
            # than lidar_timeout of wall time on a loaded machine (the watchdog is wall-clock)
            assert len(dets) == 0 and t > min(stamps)
            continue
        g = hz[t]
        grid = np.asarray(g.data, np.int8).reshape(g.info.height, g.info.width)
        expect = rasterize_hazards(dets, node.cfg.hazard)
        assert np.array_equal(grid == LETHAL, expect == LETHAL)
    keys = {kv.key: kv.value for d in got['diag'] for s in d.status for kv in s.values}
    assert 'rate_cloud_hz' in keys and 'dropped' in keys and 'malformed_cloud' in keys
    assert node.worker.errors == 0 and node.driver.stats.process_errors == 0
    assert node.driver.stats.received['cloud'] >= 5
    try:
        import tf2_msgs.msg  # noqa: F401 (built by make; the player then republishes /tf_static)
    except ImportError:
        pass
    else:
        # the bag's /tf_static gave the extrinsics, equal to the rig parameters it was made with
        from scafusion_ros import params as P
        p = P.load()
        assert node.tf.source == {'lidar': 'tf', 'camera:front': 'tf'}, node.tf.missing
        np.testing.assert_allclose(node.driver.cfg.T_base_lidar, P.matrix(p['T_base_lidar']),
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(node.driver.cfg.cameras[0].T_base_camera,
                                   P.matrix(p['cameras.front.T_base_camera']), rtol=0,
                                   atol=1e-9)
    node.destroy_node()
    rec.destroy_node()
    pnode.destroy_node()
