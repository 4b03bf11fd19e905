"""How many big best-effort clouds reach a subscriber in another process (real DDS, loopback).

``python bench/transport.py [--beams 32] [--count 200] [--rate 10] [--profile ''|shm|PATH]
[--depth N] [--work-ms MS]`` starts a subscriber process (best-effort as the node's cloud
input, with a history as deep as the count so that a stalled subscriber does not drop
samples itself) and a publisher process (best-effort, as a LiDAR driver), both with the same
Fast DDS profile, and prints one JSON line: clouds published, received, bytes per cloud, and
the subscription's ``message_lost`` count (samples the middleware saw go missing on the way:
transport loss, as opposed to samples overwritten in a full KEEP_LAST history before the
callback took them). ``--depth 1 --work-ms 150`` is the node's cloud input behind a busy
executor. ``--profile shm`` is ``config/fastdds_large_shm.xml``; ``''`` the middleware
defaults.
"""
import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import time

ROOT = Path(__file__).resolve().parents[1]


def profile_path(profile: str) -> str:
    """File of a ``transport.profile`` value ('' = none, 'shm' = the shipped one)."""
    if not profile:
        return ''
    if profile == 'shm':
        return str(ROOT / 'config' / 'fastdds_large_shm.xml')
    return str(Path(profile).resolve())


def _sub(args):
    import rclpy
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    rclpy.init()
    node = rclpy.create_node('transport_sub')
    got = []
    # best-effort like the node, but a deep history: a stalled (niced, loaded) subscriber
    # must not turn its own slowness into "transport" loss
    qos = QoSProfile(depth=args.depth or args.count, reliability=ReliabilityPolicy.BEST_EFFORT,
                     history=HistoryPolicy.KEEP_LAST)
    idx = []
    lost = [0]

    def on_cloud(m):
        got.append(len(m.data))
        idx.append(int(m.header.stamp.nanosec))
        if args.work_ms:   # a callback as slow as a busy node's (sleeping: no CPU taken)
            time.sleep(args.work_ms / 1e3)

    def on_lost(ev):
        lost[0] = int(ev.total_count)
    node.create_subscription(PointCloud2, args.topic, on_cloud, qos,
                             event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost))
    print('READY', flush=True)
    end = time.monotonic() + args.timeout
    last = None
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        if got and last is None:
            last = time.monotonic()
        if got:
            last = time.monotonic() if len(got) != getattr(_sub, 'n', 0) else last
            _sub.n = len(got)
            if time.monotonic() - last > 2.0:
                break
    missing = sorted(set(range(args.count)) - set(idx))
    print(json.dumps({'received': len(got), 'bytes': got[0] if got else 0,
                      'missing': missing[:20], 'lost_in_transport': lost[0]}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def _pub(args):
    import numpy as np
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from msg_adapters.pointcloud2 import to_pointcloud2
    rclpy.init()
    node = rclpy.create_node('transport_pub')
    pub = node.create_publisher(PointCloud2, args.topic, qos_profile_sensor_data)
    n = args.beams * 1800
    rng = np.random.default_rng(0)
    cols = {k: rng.normal(size=n).astype(np.float32) for k in ('x', 'y', 'z', 'intensity')}
    msg = to_pointcloud2(cols, 'lidar', 1)
    end = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(0.5)
    t0 = time.monotonic()
    for k in range(args.count):
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_000, k
        pub.publish(msg)
        target = t0 + (k + 1) / args.rate
        time.sleep(max(0.0, target - time.monotonic()))
    time.sleep(0.5)
    print(json.dumps({'published': args.count, 'bytes': len(msg.data)}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def measure(beams=32, count=200, rate=10.0, profile='', topic='/transport_bench',
            timeout=60.0, depth=0, work_ms=0.0):
    """Run the two processes; return ``{'published', 'received', 'bytes', 'profile'}``."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    path = profile_path(profile)
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if path:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    common = ['--beams', str(beams), '--count', str(count), '--rate', str(rate),
              '--topic', topic, '--timeout', str(timeout), '--depth', str(depth),
              '--work-ms', str(work_ms)]
    sub = subprocess.Popen([sys.executable, __file__, '--role', 'sub'] + common, env=env,
                           stdout=subprocess.PIPE, text=True)
    try:
        assert sub.stdout.readline().strip() == 'READY'
        pub = subprocess.run([sys.executable, __file__, '--role', 'pub'] + common, env=env,
                             capture_output=True, text=True, timeout=timeout)
        out, _ = sub.communicate(timeout=timeout)
    finally:
        if sub.poll() is None:
            sub.kill()
    p = json.loads(pub.stdout.strip().splitlines()[-1])
    s = json.loads(out.strip().splitlines()[-1])
    return {'profile': profile or 'default', 'beams': beams, 'bytes': p['bytes'],
            'published': p['published'], 'received': s['received'], 'missing': s['missing'],
            'lost_in_transport': s['lost_in_transport'], 'depth': depth, 'work_ms': work_ms}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--role', default='bench', choices=['bench', 'pub', 'sub'])
    ap.add_argument('--beams', type=int, default=32)
    ap.add_argument('--count', type=int, default=200)
    ap.add_argument('--rate', type=float, default=10.0)
    ap.add_argument('--profile', default='')
    ap.add_argument('--topic', default='/transport_bench')
    ap.add_argument('--timeout', type=float, default=60.0)
    ap.add_argument('--depth', type=int, default=0, help='subscriber depth (0: --count)')
    ap.add_argument('--work-ms', type=float, default=0.0,
                    help='time the subscriber callback takes per cloud (a busy node)')
    args = ap.parse_args(argv)
    if args.role == 'pub':
        return _pub(args)
    if args.role == 'sub':
        return _sub(args)
    print(json.dumps(measure(args.beams, args.count, args.rate, args.profile, args.topic,
                             args.timeout, args.depth, args.work_ms)))


if __name__ == '__main__':
    main()
