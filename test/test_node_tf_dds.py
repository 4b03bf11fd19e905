"""scafusion_node over real DDS: TF input and ~/output/detections (vision_msgs).

Needs rclpy and the tf2_msgs / vision_msgs type support that ``make`` builds into .venv (on a
ROS 2 install: the system packages); skips cleanly without them. Each test runs in its own
DDS domain so parallel runs on the machine do not cross-talk.
"""
import os
import random
import threading
import time

import numpy as np
import pytest

from msg_adapters.detections import Detections
from scafusion_core.data.frames import sensor_to_sensor
from scafusion_ros import params as P
from test_node_pipeline import CFG, cloud, image, info, NS, odom, T0
from scafusion_core.testing.fixtures import wait_until

pytestmark = pytest.mark.ros
rclpy = pytest.importorskip('rclpy')
pytest.importorskip('tf2_msgs.msg', reason='tf2_msgs type support not built (make builds it)')
pytest.importorskip('vision_msgs.msg',
                    reason='vision_msgs type support not built (make builds it)')

IDENTITY16 = [float(v) for v in np.eye(4).reshape(-1)]


def steady(reasons):
    """Frame reasons less those that say which inputs a node held when the cloud came.

    Which odometry, camera_info or image a node has when a cloud arrives depends on DDS
    delivery order across topics, which differs between two nodes under load (seen in CI:
    one node's frame built before its first camera_info, ``no_camera_info:front``, or before
    the odometry of its stamp, ``no_odometry``, the other's after). What stays must agree.
    """
    return sorted(r for r in reasons if r.split(':')[0] not in INPUT_ORDER_REASONS)


INPUT_ORDER_REASONS = ('no_odometry', 'no_camera_info', 'no_image', 'stale_image',
                       'future_image')


def comparable(frames_a, frames_b, static=None):
    """``[(frame_a, frame_b)]`` at the stamps where both nodes built from the same inputs.

    Which image, past cloud or odometry a node holds when a cloud arrives depends on DDS
    delivery order, which differs between two nodes under load (a lost best-effort message, a
    late image that makes a frame wait for the next one, the odometry at the image's stamp not
    there yet); frames that differ there are not comparable. Only frames with odometry and a
    camera count, and only where both nodes held the same pose at the cloud stamp and both did
    or both did not have a pose at the image stamp (``camera2lidar`` is the static extrinsic
    ``static`` without it; seen in CI: one node moved the camera by the ego motion, the other
    held the static extrinsic).
    """
    fa = {f.stamp_ns: f for f in frames_a}
    fb = {f.stamp_ns: f for f in frames_b}
    out = []
    for s in sorted(set(fa) & set(fb)):
        ra, rb = fa[s], fb[s]
        if (ra.reasons != rb.reasons or list(ra.image_stamps) != list(rb.image_stamps)
                or [p[0] for p in ra.past] != [p[0] for p in rb.past]):
            continue
        if 'no_odometry' in ra.reasons or ra.camera_mask[0] == 0:
            continue
        if ra.pose is None or rb.pose is None or not np.allclose(ra.pose, rb.pose, rtol=0,
                                                                 atol=1e-9):
            continue
        if static is not None and (np.allclose(ra.camera2lidar[0], static, rtol=0, atol=1e-12)
                                   != np.allclose(rb.camera2lidar[0], static, rtol=0,
                                                  atol=1e-12)):
            continue
        out.append((ra, rb))
    return out


class BoxModel:
    """Fake SCAFusion: three fixed boxes per frame."""

    cfg = CFG
    BOXES = [[5.0, 2.0, 0.4, 2.0, 1.0, 0.8, 0.3, 0.0, 0.0],
             [-3.0, 7.5, 0.1, 4.0, 3.0, 0.2, -2.9, 0.0, 0.0],
             [10.0, -4.0, 0.3, 1.5, 1.5, 0.6, 1.2, 0.0, 0.0]]

    def __call__(self, batch):
        return [Detections(self.BOXES, [0.9, 0.6, 0.45], [0, 1, 0], CFG.class_names)]


@pytest.fixture
def ctx():
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    c = rclpy.context.Context()
    rclpy.init(context=c, domain_id=random.randint(120, 220),
               args=['--ros-args', '--params-file', P.default_config_path()])
    yield c
    rclpy.shutdown(context=c)


class Spinner:
    """Spin nodes in a thread until ``stop()`` (joins before shutting the executor down)."""

    def __init__(self, ctx, nodes):
        from rclpy.executors import MultiThreadedExecutor
        self.ex = MultiThreadedExecutor(num_threads=3, context=ctx)
        for n in nodes:
            self.ex.add_node(n)
        self._stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        while not self._stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)

    def stop(self):
        self._stop.set()
        self.th.join(10)
        self.ex.shutdown()


def wait_for(cond, timeout=20.0):
    """This module's waits: 20 s (DDS discovery of several nodes), polled every 50 ms."""
    return wait_until(cond, timeout, 0.05)


def make_node(ctx, name, overrides):
    from rclpy.parameter import Parameter
    from scafusion_ros.node import NODE_NAME, ScafusionNode
    node = ScafusionNode(model=BoxModel(), context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()],
        **({} if name == NODE_NAME else {'namespace': name}))
    return node


def test_tf_publisher_and_parameters_agree(ctx):
    """Node A: wrong matrices + the rig on /tf_static, odometry on /tf; node B: parameters."""
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from msg_adapters.tf import tf_message
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2
    from tf2_msgs.msg import TFMessage
    p = P.load()
    T_bl = P.matrix(p['T_base_lidar'])
    T_bc = P.matrix(p['cameras.front.T_base_camera'])
    common = {'evaluation_mode': True, 'input.pointcloud': '/tfdds/cloud',
              'input.odometry': '/tfdds/odom', 'cameras.front.image_topic': '/tfdds/image',
              'cameras.front.camera_info_topic': '/tfdds/info'}
    a = make_node(ctx, 'from_tf', dict(common, **{
        'T_base_lidar': IDENTITY16, 'cameras.front.T_base_camera': IDENTITY16,
        'odometry_source': 'tf'}))
    b = make_node(ctx, 'from_params', dict(common, **{
        'tf.enabled': False, 'T_base_lidar': [float(v) for v in T_bl.reshape(-1)],
        'cameras.front.T_base_camera': [float(v) for v in T_bc.reshape(-1)]}))
    # camera2lidar of a frame whose image stamp has no pose: the static extrinsic
    static = sensor_to_sensor(np.eye(4), T_bl, np.eye(4), T_bc)
    frames = {'a': [], 'b': []}
    # capture the frames (no inference needed here)
    a._submit = frames['a'].extend   # the frames each input made ready
    b._submit = frames['b'].extend
    src = Node('rig', context=ctx)
    static_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub_static = src.create_publisher(TFMessage, '/tf_static', static_qos)
    pub_tf = src.create_publisher(TFMessage, '/tf', 100)
    pubs = {'cloud': src.create_publisher(PointCloud2, '/tfdds/cloud', 10),
            'odom': src.create_publisher(Odometry, '/tfdds/odom', 10),
            'image': src.create_publisher(Image, '/tfdds/image', 10),
            'info': src.create_publisher(CameraInfo, '/tfdds/info', 10)}
    # static: base_link <- lidar, and base_link <- mast <- camera (a chain, as a URDF gives)
    T_bm = np.eye(4)
    T_bm[:3, 3] = [0.2, 0.0, 1.0]
    pub_static.publish(tf_message([('base_link', 'lidar', T_bl), ('base_link', 'mast', T_bm),
                                   ('mast', 'camera', np.linalg.inv(T_bm) @ T_bc)], T0))
    sp = Spinner(ctx, [a, b, src])
    try:
        assert wait_for(lambda: all(pub.get_subscription_count() >= 2
                                    for pub in pubs.values() if pub is not pubs['odom'])
                        and pubs['odom'].get_subscription_count() >= 1
                        and pub_tf.get_subscription_count() >= 1)
        assert wait_for(lambda: a.tf.buffer.can_transform('base_link', 'camera'))
        # 10 Hz rig; under load best-effort clouds may be lost, so keep going (up to 60
        # steps) until both nodes have 8 frames and 4 of them compare

        def enough():
            return (len(frames['a']) >= 8 and len(frames['b']) >= 8
                    and len(comparable(list(frames['a']), list(frames['b']), static)) >= 4)
        # Odometry runs one step ahead of the sensors: a node that got the cloud at t before
        # the odometry at t would hold the older pose (within pose_extrapolation_s) while the
        # other interpolates, and under load the two nodes' delivery orders differ.

        def publish_odometry(j):
            t_j, x, yaw = T0 + j * NS // 10, 0.3 * j / 10, 0.05 * j / 10
            pubs['odom'].publish(odom(t_j, x=x, yaw=yaw))
            Tp = np.eye(4)
            Tp[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            Tp[0, 3] = x
            pub_tf.publish(tf_message([('odom', 'base_link', Tp)], t_j))
        publish_odometry(0)
        for k in range(60):
            if k >= 12 and enough():
                break
            t = T0 + k * NS // 10
            publish_odometry(k + 1)
            if k >= 2:
                pubs['info'].publish(info(t - NS // 50))
                pubs['image'].publish(image(t - NS // 50))
                time.sleep(0.05)
                pubs['cloud'].publish(cloud(t, seed=k))
            time.sleep(0.05)
        assert wait_for(enough)
    finally:
        sp.stop()
    np.testing.assert_allclose(a.driver.cfg.T_base_lidar, T_bl, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.driver.cfg.cameras[0].T_base_camera, T_bc, rtol=0,
                               atol=1e-9)
    assert a.tf.source == {'lidar': 'tf', 'camera:front': 'tf'}
    fa = {f.stamp_ns: f for f in frames['a']}
    fb = {f.stamp_ns: f for f in frames['b']}
    both = sorted(set(fa) & set(fb))
    assert len(both) >= 6
    for s in both:
        assert steady(fa[s].reasons) == steady(fb[s].reasons)
    pairs = comparable(frames['a'], frames['b'], static)
    assert len(pairs) >= 4
    for ra, rb in pairs:
        np.testing.assert_allclose(ra.camera2lidar[0], rb.camera2lidar[0], rtol=0, atol=1e-9)
        for (_, _, Ta), (_, _, Tb) in zip(ra.past, rb.past):
            np.testing.assert_allclose(Ta, Tb, rtol=0, atol=1e-9)
    for t in (T0 + NS // 2, T0 + 9 * NS // 10):       # odometry from /tf == /odom
        np.testing.assert_allclose(a.driver.inputs.history.poses.lookup(t),
                                   b.driver.inputs.history.poses.lookup(t), rtol=0, atol=1e-9)
    diag = a.diagnostics_extra()
    assert diag['extrinsics_lidar'] == 'tf' and diag['tf_missing'] == ''
    assert diag['odometry_source'] == 'tf' and int(diag['tf_pose_samples']) >= 10
    for n in (a, b, src):
        if hasattr(n, 'shutdown'):
            n.shutdown()
        n.destroy_node()


def test_missing_transform_is_a_diagnostic_not_a_crash(ctx):
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    node = make_node(ctx, 'no_tf', {'evaluation_mode': True, 'input.pointcloud': '/notf/cloud'})
    src = Node('src', context=ctx)
    pub = src.create_publisher(PointCloud2, '/notf/cloud', 10)
    sp = Spinner(ctx, [node, src])
    try:
        assert wait_for(lambda: pub.get_subscription_count() >= 1)
        for k in range(3):
            pub.publish(cloud(T0 + k * NS // 10, frame='velodyne'))
            time.sleep(0.1)
        assert wait_for(lambda: node.published >= 1)
    finally:
        sp.stop()
    d = node.diagnostics_extra()
    assert d['extrinsics_lidar'] == 'parameters' and d['frame_lidar'] == 'velodyne'
    assert 'base_link <- velodyne' in d['tf_missing']
    assert node.worker.errors == 0
    node.shutdown()
    node.destroy_node()
    src.destroy_node()


def test_detection3d_array_subscriber_receives_what_the_markers_show(ctx):
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from vision_msgs.msg import Detection3DArray
    from visualization_msgs.msg import MarkerArray
    from msg_adapters.markers import LINE_LIST, TEXT_VIEW_FACING
    from msg_adapters.vision import read_detection3d_array
    from scafusion_core.boxes import box_corners
    # the shipped parameter file sets every class to 0.3: raise them all to 0.5
    node = make_node(ctx, 'scafusion_node', {
        'input.pointcloud': '/det3d/cloud', 'score_threshold.default': 0.5,
        **{f'score_threshold.{c}': 0.5 for c in CFG.class_names}})
    rec = Node('rec', context=ctx)
    got = {'markers': {}, 'dets': {}}
    q = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)

    def stamp(m):
        return m.header.stamp.sec * NS + m.header.stamp.nanosec
    rec.create_subscription(MarkerArray, '/scafusion_node/output/markers',
                            lambda m: got['markers'].setdefault(
                                stamp(m.markers[0]) if m.markers else -1, m), q)
    # frames only: a LiDAR-timeout clear (an empty array and marker deletes at one node-clock
    # stamp) can come between two clouds when a frame is slow on a loaded host
    rec.create_subscription(Detection3DArray, '/scafusion_node/output/detections',
                            lambda m: got['dets'].setdefault(stamp(m), m) if m.detections
                            else None, q)
    pub = rec.create_publisher(PointCloud2, '/det3d/cloud', 10)
    sp = Spinner(ctx, [node, rec])
    try:
        assert wait_for(lambda: pub.get_subscription_count() >= 1 and
                        node.pub_detections.get_subscription_count() >= 1)
        for k in range(3):
            pub.publish(cloud(T0 + k * NS // 10))
            # the next cloud once this one is out (a best-effort cloud lost: 20 s, go on)
            wait_for(lambda k=k: node.published > k)
        assert wait_for(lambda: len(set(got['dets']) & set(got['markers'])) >= 2)
    finally:
        sp.stop()
    for s in sorted(set(got['dets']) & set(got['markers'])):
        arr, ma = got['dets'][s], got['markers'][s]
        assert arr.header.frame_id == 'lidar'
        wires = [m for m in ma.markers if m.type == LINE_LIST and m.action == 0]
        texts = [m for m in ma.markers if m.type == TEXT_VIEW_FACING and m.action == 0]
        assert len(arr.detections) == len(wires) == len(texts) == 2   # score 0.45 is below
        dets = read_detection3d_array(arr, CFG.class_names)
        for k, d in enumerate(arr.detections):
            hyp = d.results[0].hypothesis
            name, score = texts[k].text.split()
            assert hyp.class_id == name == wires[k].ns
            assert f'{hyp.score:.2f}' == score
            pts = {tuple(np.round([p.x, p.y, p.z], 4)) for p in wires[k].points}
            assert pts == {tuple(np.round(c, 4)) for c in box_corners(dets.boxes[k:k + 1])[0]}
    node.shutdown()
    node.destroy_node()
    rec.destroy_node()
