"""Issue 12 over real DDS (loopback): diagnostics level bytes, clears, SIGINT exit.

Bounded: every wait has a deadline; the node uses a fake (or slow fake) model except in the
SIGINT test, which runs ``scafusion node`` with the shipped checkpoint in a subprocess.
"""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from test_node_pipeline import CFG, cloud, FakeModel, image, info, odom
from scafusion_core.testing.fixtures import wait_until as _wait

pytestmark = pytest.mark.ros
NS = 1_000_000_000
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope='module')
def ctx(ros_context):
    return ros_context


class SlowModel(FakeModel):
    """A fake model that takes ``delay`` s per frame (frames are in flight for a while)."""

    def __init__(self, delay):
        super().__init__()
        self.delay = delay

    def __call__(self, batch):
        time.sleep(self.delay)
        return super().__call__(batch)


def _setup(ctx, model, overrides, ns):
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import OccupancyGrid, Odometry
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from scafusion_ros.node import ScafusionNode
    topics = {'input.pointcloud': f'/{ns}/cloud', 'input.odometry': f'/{ns}/odom',
              'cameras.front.image_topic': f'/{ns}/image',
              'cameras.front.camera_info_topic': f'/{ns}/info'}
    params = [Parameter(k, value=v) for k, v in dict(topics, **overrides).items()]
    node = ScafusionNode(model=model, context=ctx, namespace=ns,
                         parameter_overrides=params)
    peer = Node(f'{ns}_peer', context=ctx)
    got = {'diag': [], 'hazard': [], 'objects': []}
    q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

    def stamp_now(m, key):
        got[key].append((time.monotonic(), m))
    peer.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: stamp_now(m, 'diag'), q)
    peer.create_subscription(OccupancyGrid, f'/{ns}/scafusion_node/output/hazard_map',
                             lambda m: stamp_now(m, 'hazard'), q)
    peer.create_subscription(PointCloud2, f'/{ns}/scafusion_node/output/objects',
                             lambda m: stamp_now(m, 'objects'), q)
    pubs = {'cloud': peer.create_publisher(PointCloud2, topics['input.pointcloud'],
                                           qos_profile_sensor_data),
            'odom': peer.create_publisher(Odometry, topics['input.odometry'],
                                          qos_profile_sensor_data),
            'image': peer.create_publisher(Image, topics['cameras.front.image_topic'],
                                           qos_profile_sensor_data),
            'info': peer.create_publisher(CameraInfo, topics['cameras.front.camera_info_topic'],
                                          qos_profile_sensor_data)}
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    ex.add_node(node)
    ex.add_node(peer)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()

    def close():
        node.shutdown(timeout=5.0)
        ex.shutdown(timeout_sec=2.0)
        th.join(5)
        node.destroy_node()
        peer.destroy_node()
    return node, got, pubs, close


def _wait_quiet(count, quiet, timeout):
    """Wait until ``count()`` has not changed for ``quiet`` s (False after ``timeout`` s)."""
    end = time.monotonic() + timeout
    last, changed = count(), time.monotonic()
    while time.monotonic() < end:
        time.sleep(0.02)
        now, n = time.monotonic(), count()
        if n != last:
            last, changed = n, now
        elif now - changed >= quiet:
            return True
    return False


def _levels(got, since=0.0):
    out = []
    for t, m in got['diag']:
        for s in m.status:
            if s.name.startswith('scafusion_node') and t >= since:
                out.append((s.level, s.message))
    return out


def _stream(pubs, t0, seconds, cam=True, frame='lidar', until=None, taken=None):
    """Publish a 10 Hz rig for ``seconds``, or until ``until()`` holds (then ``seconds`` is
    the deadline); returns the next stamp.

    ``taken``: a count of the clouds the node took; when given, each cloud waits (up to 2 s)
    until the node took the one before, so a loaded machine slows the stream instead of
    overwriting the node's depth-1 queue (which the node rightly reports as clouds not taken).
    """
    t = t0
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        pubs['odom'].publish(odom(t))
        if cam:
            pubs['info'].publish(info(t))
            pubs['image'].publish(image(t))
        n = taken() if taken is not None else 0
        pubs['cloud'].publish(cloud(t, seed=k, frame=frame))
        if taken is not None:
            _wait(lambda: taken() > n, 2.0)
        k += 1
        t += NS // 10
        time.sleep(0.1)
        if until is not None and until():
            break
    return t


def test_diagnostics_level_bytes_over_dds(ctx):
    """Level bytes are exactly 0 / 1 / 2 on the wire and follow the sensors.

    Each phase streams until its level shows (deadline 15 s; 30 s for OK, which needs every
    input on time at once: a clean-clone CI run once saw none in 15 s), so a loaded machine
    that delivers late changes how long a phase lasts, not the verdict. The clouds go in
    lock step with the node (``taken``) and the timeouts are 1 s: a clean-clone CI run saw
    the node take only half the clouds of a free-running 10 Hz stream, and warn so (correctly).
    """
    node, got, pubs, close = _setup(ctx, FakeModel(), {
        'diagnostics.period': 0.2, 'lidar_timeout': 1.0, 'camera_timeout': 1.0,
        'evaluation_mode': True}, 'diaglvl')

    def taken():
        return node.driver.stats.received['cloud']

    def seen(level, since, text=''):
        return [m for lv, m in _levels(got, since) if lv == level and text in m]

    def distinct(since):
        """Each (level, message) seen since ``since`` once, with its count."""
        out = {}
        for lv, m in _levels(got, since):
            out[(lv, m)] = out.get((lv, m), 0) + 1
        return sorted(out.items(), key=lambda kv: -kv[1])[:12]
    try:
        # nothing published yet: ERROR "no point cloud received"
        assert _wait(lambda: seen(b'\x02', 0.0), 10.0), _levels(got)
        assert all(len(lv) == 1 and lv[0] <= 2 for lv, _ in _levels(got))
        t = 1_700_000_000 * NS
        mark = time.monotonic()
        t = _stream(pubs, t, 30.0, until=lambda: seen(b'\x00', mark), taken=taken)
        assert seen(b'\x00', mark), distinct(mark)
        mark = time.monotonic()
        # camera outage: WARN, camera silent (the LiDAR keeps coming)
        t = _stream(pubs, t, 15.0, cam=False, taken=taken,
                    until=lambda: seen(b'\x01', mark, 'camera front silent'))
        assert seen(b'\x01', mark, 'camera front silent'), _levels(got, mark)
        mark = time.monotonic()
        # everything stops: ERROR, lidar timeout
        assert _wait(lambda: seen(b'\x02', mark, 'lidar timeout'), 15.0), _levels(got, mark)
        assert all(len(lv) == 1 and lv[0] <= 2 for lv, _ in _levels(got))
    finally:
        close()


def test_watchdog_and_diagnostics_run_without_clock(ctx):
    """use_sim_time with /clock stopped: diagnostics keep coming and the timeout still fires."""
    node, got, pubs, close = _setup(ctx, FakeModel(), {
        'use_sim_time': True, 'diagnostics.period': 0.2, 'lidar_timeout': 0.3,
        'evaluation_mode': True}, 'simtime')
    try:
        assert node.get_clock().now().nanoseconds == 0      # no /clock at all
        _stream(pubs, 1_700_000_000 * NS, 0.5)
        # Under load DDS delivers late, and a delivery gap may time out mid-stream (then
        # clouds resume). So wait until no cloud has come in for twice the timeout, and judge
        # only the diagnostics received one period after that: the last cloud is then older
        # than the timeout, and a status computed before it fired has arrived. A cloud the
        # executor takes even later (a clean-clone CI run: ERROR, then OK twice) starts the
        # judgement again; only a window with no cloud in it is judged (3 tries).

        def clouds():
            return node.driver.stats.received['cloud']
        for _ in range(3):
            assert _wait_quiet(clouds, 0.6, 10.0)
            assert _wait(lambda: node.driver.stats.timeouts >= 1, 5.0)
            before, after = clouds(), time.monotonic() + 0.2
            assert _wait(lambda: len(_levels(got, since=after)) >= 3, 5.0)
            if clouds() == before:
                break
        assert clouds() == before, 'clouds kept arriving after the stream ended'
        assert _levels(got, since=after)[-1][0] == b'\x02', _levels(got, since=after)
    finally:
        close()


def test_no_output_older_than_the_clear_over_dds(ctx):
    """A frame still in the (slow) worker when the LiDAR times out is never published."""
    from msg_adapters.hazards import occupancy_grid_to_numpy, read_detection_table
    node, got, pubs, close = _setup(ctx, SlowModel(0.8), {
        'lidar_timeout': 0.3, 'evaluation_mode': True, 'camera_wait': 0.0,
        'diagnostics.period': 5.0}, 'clearng')
    try:
        t = 1_700_000_000 * NS
        # discovery both ways (the peer's subscriptions matched too), then 3 clouds; the worker
        # holds one and queues the newest
        assert _wait(lambda: node.subs[0].get_publisher_count() > 0
                     and node.pub_hazard.get_subscription_count() > 0
                     and node.pub_objects.get_subscription_count() > 0, 5.0)
        _stream(pubs, t, 0.3, frame='velodyne')
        assert _wait(lambda: node.driver.stats.timeouts == 1, 5.0)
        t_clear = time.monotonic()
        assert _wait(lambda: not node.worker.busy, 5.0)
        # the worker is idle, so whatever the node will publish is out: wait until the peer
        # holds every hazard map the node published (frames and the clear), then judge
        _wait(lambda: len(got['hazard']) >= node.published + node.driver.stats.timeouts, 5.0)
        clears = [(ts, m) for ts, m in got['objects']
                  if len(read_detection_table(m, CFG.class_names)) == 0]
        assert clears and all(m.header.frame_id == 'velodyne' for _, m in clears)
        t_first_clear = min(ts for ts, _ in clears)
        late = [m for ts, m in got['hazard'] if ts > t_first_clear and
                (occupancy_grid_to_numpy(m) == 100).any()]
        assert not late, 'a hazard map older than the clear was published after it'
        assert node.driver.stats.stale_results >= 1
        assert t_first_clear - t_clear < 1.0
    finally:
        close()


def _run_node_and_interrupt(tmp_env, pubs, t):
    """Start ``scafusion node`` (shipped model), flood it with clouds, SIGINT it."""
    proc = subprocess.Popen(
        [sys.executable, '-m', 'scafusion_ros.node_main', '--evaluation-mode', '--ros-args',
         '-p', 'input.pointcloud:=/sigint/cloud', '-p', 'input.odometry:=/sigint/odom'],
        cwd=ROOT, env=tmp_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        assert _wait(lambda: any('scafusion_node ready' in ln for ln in lines), 60.0), lines
        end = time.monotonic() + 3.0
        k = 0
        while time.monotonic() < end:           # keep the executor and the worker busy
            pubs['odom'].publish(odom(t))
            pubs['cloud'].publish(cloud(t, n=20000, seed=k))
            t += NS // 20
            k += 1
            time.sleep(0.01)
        t_sig = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
        return rc, time.monotonic() - t_sig, lines, t
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_sigint_exits_cleanly_while_busy(ctx):
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    peer = Node('sigint_peer', context=ctx)
    pubs = {'cloud': peer.create_publisher(PointCloud2, '/sigint/cloud',
                                           qos_profile_sensor_data),
            'odom': peer.create_publisher(Odometry, '/sigint/odom', qos_profile_sensor_data)}
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(peer)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''),
               PYTHONUNBUFFERED='1')
    t = 1_700_000_000 * NS
    try:
        for _ in range(2):
            rc, dt, lines, t = _run_node_and_interrupt(env, pubs, t)
            text = ''.join(lines)
            assert rc == 0, text[-3000:]
            assert 'RCLError' not in text and 'Traceback' not in text, text[-3000:]
            print(f"SIGINT exit after {dt:.2f} s, rc {rc}")
            assert dt < 2.0, f"exit took {dt:.2f} s"
    finally:
        ex.shutdown(timeout_sec=2.0)
        th.join(5)
        peer.destroy_node()
    assert np.isfinite(dt)


class _DiagListener:
    """/diagnostics subscriber spinning in a thread (started early: discovery takes time)."""

    def __init__(self, ctx):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        self.node = Node('transport_diag', context=ctx)
        self.got = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.got.append, 50)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.th = threading.Thread(target=self.ex.spin, daemon=True)
        self.th.start()

    def values(self, name_prefix):
        return [{kv.key: kv.value for kv in s.values} for m in list(self.got)
                for s in m.status if s.name.startswith(name_prefix)]

    def close(self):
        self.ex.shutdown(timeout_sec=2.0)
        self.th.join(5)
        self.node.destroy_node()


def test_transport_profile_delivers_full_clouds():
    """Pub/sub in two processes: Fast DDS defaults lose big clouds, the shipped profile not."""
    sys.path.insert(0, os.path.join(ROOT, 'bench'))
    import transport
    for beams in (32, 128):
        shm = transport.measure(beams=beams, count=40, rate=20.0, profile='shm',
                                topic=f'/transport_test_{beams}')
        assert shm['published'] == 40 and shm['received'] >= 38, shm
        assert shm['lost_in_transport'] <= 2, shm
    dflt = transport.measure(beams=128, count=40, rate=20.0, profile='',
                             topic='/transport_test_default')
    assert dflt['received'] < 30, dflt   # the loss the profile exists for
    assert dflt['lost_in_transport'] > 0, dflt   # and message_lost reports it
    # a depth-1 reader behind a slow callback misses clouds the transport delivered: they
    # are neither taken nor reported lost (overwritten in the reader's history)
    slow = transport.measure(beams=128, count=20, rate=10.0, profile='shm', depth=1,
                             work_ms=250.0, topic='/transport_test_slow')
    assert slow['received'] + slow['lost_in_transport'] < 16, slow


def test_node_with_transport_profile_receives_128_beam_clouds(ctx):
    """``scafusion node`` with ``transport.profile:=shm`` loads the profile and gets clouds.

    The transport loses (almost) none of them: the cloud subscription's ``message_lost``
    count (``cloud_lost_in_transport``) stays near 0. How many the node *takes* depends on
    its executor: its cloud input is best-effort depth 1, so a cloud that arrives while the
    executor is still busy replaces the one waiting (4 to 30 of 30 on a loaded 2-core machine,
    docs/transport.md); that is not asserted.
    """
    sys.path.insert(0, os.path.join(ROOT, 'bench'))
    import transport
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''),
               PYTHONUNBUFFERED='1')
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    proc = subprocess.Popen(
        [sys.executable, '-m', 'scafusion_ros.node_main', '--ros-args', '-p',
         'transport.profile:=shm', '-p', 'input.pointcloud:=/transport_node/cloud', '-p',
         'diagnostics.period:=0.5', '-r', '__node:=scafusion_transport_node'],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    diag = _DiagListener(ctx)
    try:
        assert _wait(lambda: any('ready' in ln for ln in lines), 180.0), lines
        assert _wait(lambda: diag.values('scafusion_node'), 10.0), ''.join(lines)[-2000:]
        # 10 Hz, as a LiDAR (the node's input is best-effort depth 1: a node slower than the
        # stream would drop samples itself, which is not what this test is about)
        pub = transport.measure(beams=128, count=30, rate=10.0, profile='shm',
                                topic='/transport_node/cloud', timeout=30.0)
        assert pub['published'] == 30
        # three reports (1 s at the 0.5 s period) after the last cloud: its counts are in
        n0 = len(diag.values('scafusion_node'))
        assert _wait(lambda: len(diag.values('scafusion_node')) >= n0 + 3, 10.0)
        last = diag.values('scafusion_node')[-1]
        assert last['transport_profile'].endswith('fastdds_large_shm.xml')
        print(f"node received {last['received_cloud']} of 30 128-beam clouds, "
              f"{last['cloud_lost_in_transport']} lost in transport")
        assert int(last['received_cloud']) >= 1 and int(last['malformed_cloud']) == 0, last
        # 0 normally; 2 and 3 of 30 with the node starved of CPU (it took 8 and 3);
        # Fast DDS defaults lose 25-27 of 30
        assert 0 <= int(last['cloud_lost_in_transport']) <= 10, last
    finally:
        diag.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
