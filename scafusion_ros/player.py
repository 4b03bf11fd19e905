"""``scafusion play BAG [--rate R] [--loop]``: publish a bag into the live ROS graph.

What ``ros2 bag play --clock`` does, with rclpy only (ros.md §5.3): one publisher per topic of
the native rclpy type (types rclpy cannot import, e.g. ``tf2_msgs`` where ``make`` did not
build it, are skipped with a warning), offering the recorded QoS when every recorded publisher
of the topic agrees on reliability and durability (else the rosbag2 default: reliable,
volatile), depth 10. The raw CDR bytes of each message are republished as they are
(``Publisher.publish(bytes)``: no deserialisation). ``/clock`` (rosgraph_msgs/Clock) carries
the bag time before every message, so nodes with ``use_sim_time`` follow the bag. Before
playing, the player waits (bounded) for a subscriber on each of ``--wait-for`` (default: the
bag's sensor topics) so the first messages are not lost. ``--rate 0`` plays as fast as
possible; ``--loop`` restarts at the end (stamps and /clock jump back: subscribers see a time
jump).
"""
import argparse
import importlib
from pathlib import Path
import sys
import time
from typing import Dict, List, Optional, Sequence

SENSOR_TYPES = ('sensor_msgs/msg/PointCloud2', 'sensor_msgs/msg/Image',
                'sensor_msgs/msg/CompressedImage', 'sensor_msgs/msg/CameraInfo',
                'nav_msgs/msg/Odometry')


def msg_class(msgtype: str):
    """Return the rclpy class of ``'pkg/msg/Name'`` (None when not importable)."""
    pkg, _, name = msgtype.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        return None


def recorded_qos(profiles):
    """Return the rclpy QoSProfile for a topic's recorded offers (the rosbag2 rule)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    default = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
    if not profiles:
        return default
    rel = {int(getattr(q.reliability, 'value', q.reliability)) for q in profiles}
    dur = {int(getattr(q.durability, 'value', q.durability)) for q in profiles}
    if len(rel) != 1 or len(dur) != 1:
        return default
    r, d = rel.pop(), dur.pop()
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=10,
        reliability=ReliabilityPolicy.BEST_EFFORT if r == 2 else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if d == 1 else DurabilityPolicy.VOLATILE)


class BagPlayer:
    """Publishes a bag through ``node`` (an rclpy Node the caller spins or not)."""

    def __init__(self, node, bag: str, rate: float = 1.0, loop: bool = False,
                 topics: Optional[Sequence[str]] = None, clock: bool = True):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import get_typestore, Stores
        from rosgraph_msgs.msg import Clock
        self.node = node
        self.bag = Path(bag)
        self.rate = float(rate)
        self.loop = bool(loop)
        self._Clock = Clock
        self.reader = AnyReader([self.bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        self.reader.open()
        self.pubs: Dict[int, object] = {}
        self.published = 0
        self.loops = 0
        self.stopped = False
        self.conns = []
        by_topic = {}
        for c in self.reader.connections:
            if topics and c.topic not in topics:
                continue
            by_topic.setdefault(c.topic, []).append(c)
        for topic, conns in by_topic.items():
            cls = msg_class(conns[0].msgtype)
            if cls is None:
                node.get_logger().warning(f'play: {topic} ({conns[0].msgtype}) skipped: type '
                                          'not importable in rclpy')
                continue
            profiles = [q for c in conns for q in (c.ext.offered_qos_profiles or [])]
            pub = node.create_publisher(cls, topic, recorded_qos(profiles))
            for c in conns:
                self.pubs[c.id] = pub
                self.conns.append(c)
        self.clock_pub = node.create_publisher(Clock, '/clock', 10) if clock else None
        self.sensor_topics = sorted({c.topic for c in self.conns if c.msgtype in SENSOR_TYPES})

    def wait_for_subscribers(self, topics: Optional[List[str]] = None, timeout: float = 10.0,
                             spin=None) -> bool:
        """Wait until each topic has a subscriber (bounded); True when all have one."""
        topics = self.sensor_topics if topics is None else topics
        pubs = {c.topic: self.pubs[c.id] for c in self.conns if c.topic in topics}
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in pubs.values()):
                return True
            if spin is not None:
                spin(0.05)
            else:
                time.sleep(0.05)
        missing = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
        self.node.get_logger().warning(f'play: no subscriber on {missing} after {timeout} s; '
                                       'playing anyway')
        return False

    def _publish_clock(self, t_ns: int):
        if self.clock_pub is None:
            return
        from builtin_interfaces.msg import Time
        self.clock_pub.publish(self._Clock(clock=Time(sec=t_ns // 1_000_000_000,
                                                      nanosec=t_ns % 1_000_000_000)))

    def play_once(self, spin=None):
        """Play the bag once at ``rate`` (``spin(timeout)`` is called while waiting)."""
        wall0 = time.monotonic()
        t0 = None
        for conn, t_ns, raw in self.reader.messages(connections=self.conns):
            if self.stopped:
                return
            if t0 is None:
                t0 = t_ns
            if self.rate > 0:
                target = wall0 + (t_ns - t0) / 1e9 / self.rate
                while True:
                    left = target - time.monotonic()
                    if left <= 0 or self.stopped:
                        break
                    if spin is not None:
                        spin(min(left, 0.01))
                    else:
                        time.sleep(min(left, 0.01))
            self._publish_clock(t_ns)
            self.pubs[conn.id].publish(bytes(raw))
            self.published += 1

    def play(self, spin=None):
        """Play once, or until stopped with ``loop``."""
        while not self.stopped:
            self.play_once(spin)
            self.loops += 1
            if not self.loop:
                break

    def stop(self):
        """Stop at the next message."""
        self.stopped = True

    def close(self):
        """Close the bag."""
        self.reader.close()


def main(argv=None) -> int:
    """Entry point of ``scafusion play``."""
    ap = argparse.ArgumentParser(prog='scafusion play', description=__doc__.split('\n')[0])
    ap.add_argument('bag', help='rosbag2 folder or .mcap file')
    ap.add_argument('--rate', type=float, default=1.0, help='speed factor (0 = no sleeping)')
    ap.add_argument('--loop', action='store_true', help='restart at the end')
    ap.add_argument('--topics', nargs='*', default=None, help='only these topics')
    ap.add_argument('--wait-for', nargs='*', default=None,
                    help='topics that need a subscriber before playing (default: sensors)')
    ap.add_argument('--wait', type=float, default=10.0, help='seconds to wait for them')
    ap.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    args, ros = ap.parse_known_args(argv)
    import rclpy
    from rclpy.executors import ExternalShutdownException
    rclpy.init(args=['scafusion_player'] + ros)
    node = rclpy.create_node('scafusion_player')
    player = None
    try:
        player = BagPlayer(node, args.bag, args.rate, args.loop, args.topics,
                           clock=not args.no_clock)

        def spin(timeout):
            rclpy.spin_once(node, timeout_sec=timeout)
        player.wait_for_subscribers(args.wait_for, args.wait, spin)
        player.play(spin)
        node.get_logger().info(f'play: published {player.published} messages')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (FileNotFoundError, ValueError) as e:
        print(f'scafusion play: error: {e}', file=sys.stderr)
        return 1
    finally:
        if player is not None:
            player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
