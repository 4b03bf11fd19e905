"""The node's inputs in a bag: topic options shared by ``replay`` and ``bag2nus``, checks.

Both verbs take the node's topic and camera options: the parameter file (``--params-file``),
``-p NAME:=VALUE`` overrides and ``-r FROM:=TO`` remaps. A remap applies, as in ROS 2, to the
exact name the node subscribes to: ``input.pointcloud``, ``input.odometry``, each camera's
``image_topic`` (or ``<image_topic>/compressed`` with ``use_compressed_images``) and its
``camera_info_topic``; remapping ``/rgb_data`` does not move ``/rgb_data/camera_info``.
A leading ``--ros-args`` is accepted, so the node's command line can be pasted.

:func:`check_bag` compares the configured inputs with what a bag holds (topic, type, count):
a missing or mistyped point cloud is fatal (:class:`InputError`, one line naming the topic
and listing the bag's topics), a missing camera, camera_info or odometry is a warning.
"""
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED = 'sensor_msgs/msg/CompressedImage'
CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
ODOMETRY = 'nav_msgs/msg/Odometry'
TF = 'tf2_msgs/msg/TFMessage'


class InputError(ValueError):
    """The bag cannot be run: no usable point cloud (one line naming the problem)."""


@dataclass
class Input:
    """One subscribed input: role (``pointcloud``, ``odometry``, ``image``, ``camera_info``)."""

    role: str
    topic: str
    types: Tuple[str, ...]
    camera: int = -1          # camera index for image / camera_info
    camera_name: str = ''
    count: int = 0            # messages of an accepted type on ``topic`` in the bag
    found_type: str = ''      # the type the bag has on ``topic`` ('' = absent)

    @property
    def label(self) -> str:
        """``pointcloud`` or ``camera front image``."""
        return f'camera {self.camera_name} {self.role}' if self.camera >= 0 else self.role


def _abs(name: str) -> str:
    name = str(name).strip()
    return name if name.startswith('/') else '/' + name


def add_arguments(ap) -> None:
    """Add ``--params-file``, ``-p`` and ``-r`` to an argparse parser."""
    ap.add_argument('--params-file', default=None,
                    help='node parameter YAML (default: the shipped lunar rig file, '
                         'config/scafusion_node.yaml)')
    ap.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                    help='override one node parameter (YAML value), e.g. -p intensity_field:=i')
    ap.add_argument('-r', '--remap', action='append', default=[], metavar='FROM:=TO',
                    help='remap a subscribed topic as the node does, e.g. -r /pc_scan:=/LIDAR_TOP')


def strip_ros_args(argv: Optional[Sequence[str]]) -> Optional[List[str]]:
    """Drop ``--ros-args`` (and a closing ``--``) so the node's arguments can be pasted."""
    if argv is None:
        import sys
        argv = sys.argv[1:]
    return [a for a in argv if a not in ('--ros-args', '--')]


def parse_assignments(items: Sequence[str], what: str) -> List[Tuple[str, str]]:
    """``['a:=b', ...]`` -> ``[(a, b)]``; ValueError naming a malformed one."""
    out = []
    for it in items or ():
        if ':=' not in it:
            raise ValueError(f'{what} {it!r}: expected FROM:=TO' if what == 'remap' else
                             f'{what} {it!r}: expected NAME:=VALUE')
        a, b = it.split(':=', 1)
        if not a.strip() or not b.strip():
            raise ValueError(f'{what} {it!r}: empty side')
        out.append((a.strip(), b.strip()))
    return out


def param_overrides(items: Sequence[str]) -> Dict[str, object]:
    """``-p NAME:=VALUE`` -> ``{NAME: value}`` with YAML typing (as ``ros2 run -p``)."""
    import yaml
    out = {}
    for name, val in parse_assignments(items, 'parameter'):
        try:
            out[name] = yaml.safe_load(val)
        except yaml.YAMLError:
            out[name] = val
    return out


def load_params(params_file: Optional[str], param_items: Sequence[str] = (),
                overrides: Optional[dict] = None) -> dict:
    """Resolve and validate the node parameters: file, ``-p`` items, then ``overrides``."""
    from scafusion_ros import params as P
    ov = param_overrides(param_items)
    ov.update(overrides or {})
    p = P.load(params_file, ov)
    known = set(P.PARAM_BY_NAME) | {'use_sim_time'} | {
        d.name for c in p['cameras.names'] for d in P.camera_param_defs(c)}
    unknown = sorted(k for k in ov if k not in known and not k.startswith('score_threshold.'))
    if unknown:
        raise ValueError(f'unknown parameter(s) {", ".join(unknown)} (see scafusion_ros/'
                         'params.py)')
    P.validate(p)
    return p


def inputs_of(p: dict, remaps: Sequence[str] = ()) -> Tuple[List[Input], List[str]]:
    """Return the inputs after remapping, and a warning per remap that matched nothing."""
    compressed = bool(p['use_compressed_images'])
    img_types = (COMPRESSED,) if compressed else (IMAGE,)
    ins = [Input('pointcloud', _abs(p['input.pointcloud']), (POINTCLOUD2,)),
           Input('odometry', _abs(p['input.odometry']), (ODOMETRY,))]
    for i, cam in enumerate(p['cameras.names']):
        it = _abs(p[f'cameras.{cam}.image_topic'])
        ins.append(Input('image', it + '/compressed' if compressed else it, img_types, i, cam))
        ins.append(Input('camera_info', _abs(p[f'cameras.{cam}.camera_info_topic']),
                         (CAMERA_INFO,), i, cam))
    notes = []
    for src, dst in parse_assignments(remaps, 'remap'):
        src, dst = _abs(src), _abs(dst)
        hit = [x for x in ins if x.topic == src]
        for x in hit:
            x.topic = dst
        if not hit:
            notes.append(f'remap {src}:={dst} matches no input (inputs: '
                         f'{", ".join(x.topic for x in ins)})')
    return ins, notes


def open_bag(bag, ts):
    """Open a rosbag2 folder / ROS 1 bag with rosbags; ValueError naming the problem."""
    from rosbags.highlevel import AnyReader
    bag = Path(bag)
    if not bag.exists():
        raise FileNotFoundError(f'{bag}: no such bag')
    try:
        reader = AnyReader([bag], default_typestore=ts)
        reader.open()
    except Exception as e:  # noqa: B902 (rosbags raises its own error classes)
        raise ValueError(f'{bag}: not a readable rosbag2 folder or ROS 1 bag '
                         f'({type(e).__name__}: {e})') from None
    return reader


def bag_topics(reader) -> Dict[str, Tuple[str, int]]:
    """``{topic: (type, message count)}`` of an open rosbags reader."""
    out: Dict[str, Tuple[str, int]] = {}
    for c in reader.connections:
        typ, n = out.get(c.topic, (c.msgtype, 0))
        out[c.topic] = (typ, n + int(getattr(c, 'msgcount', 0) or 0))
    return out


def listing(topics: Dict[str, Tuple[str, int]]) -> str:
    """Return ``the bag has: /a (type, n), ...``."""
    if not topics:
        return 'the bag has no topics'
    return 'the bag has: ' + ', '.join(f'{t} ({typ}, {n})' for t, (typ, n) in
                                       sorted(topics.items()))


def _hint(x: Input, p: dict, topics: Dict[str, Tuple[str, int]]) -> str:
    """Suggest the parameter or remap that would fix a missing input."""
    flag = {'pointcloud': 'input.pointcloud', 'odometry': 'input.odometry'}.get(x.role)
    if x.role == 'image':
        if x.found_type in (IMAGE, COMPRESSED):
            want = 'true' if x.found_type == COMPRESSED else 'false'
            return f'; set use_compressed_images: {want}'
        other = x.topic[:-len('/compressed')] if x.topic.endswith('/compressed') else \
            x.topic + '/compressed'
        if other in topics and topics[other][0] in (IMAGE, COMPRESSED):
            want = 'true' if topics[other][0] == COMPRESSED else 'false'
            return (f'; {other} holds {topics[other][0]}: set use_compressed_images: {want}')
    parent = x.topic.rsplit('/', 1)[0]
    same = sorted((t for t, (typ, n) in topics.items() if typ in x.types and n),
                  key=lambda t: (t.rsplit('/', 1)[0] != parent, t))
    if same:
        fix = f'-r {x.topic}:={same[0]}'
        if flag:
            fix += f' (or -p {flag}:={same[0]})'
        return f'; {x.types[0]} topics in the bag: {", ".join(same)}: e.g. {fix}'
    return ''


def check_bag(reader, p: dict, remaps: Sequence[str] = (), who: str = 'replay'
              ) -> Tuple[List[Input], List[str], List[str]]:
    """Match the inputs with the bag: ``(inputs, info lines, warning lines)``.

    Raises :class:`InputError` when the point cloud cannot be read (absent, another type, or
    a bag without any ``sensor_msgs/PointCloud2``, e.g. a packets-only driver recording).
    """
    topics = bag_topics(reader)
    ins, warnings = inputs_of(p, remaps)
    info = []
    for x in ins:
        typ, n = topics.get(x.topic, ('', 0))
        x.found_type = typ
        x.count = n if typ in x.types else 0
        info.append(f'{x.label}: {x.topic} ({"/".join(x.types)}): {x.count} messages'
                    + (f' (the bag has {typ} there)' if typ and typ not in x.types else ''))
    cloud = ins[0]
    if cloud.count == 0:
        has_pc2 = any(typ == POINTCLOUD2 and n for typ, n in topics.values())
        if not has_pc2:
            raise InputError(
                f'no sensor_msgs/msg/PointCloud2 in the bag: {who} needs a PointCloud2 topic '
                f'(x, y, z[, intensity]); a packets-only recording (Velodyne, Hesai, Ouster '
                f'driver packets) must be decoded into PointCloud2 first (run the driver and '
                f'record its cloud); {listing(topics)}')
        what = (f'{cloud.topic} holds {cloud.found_type}, not sensor_msgs/msg/PointCloud2'
                if cloud.found_type else f'no messages on {cloud.topic}')
        raise InputError(f'{what} (input.pointcloud){_hint(cloud, p, topics)}; '
                         f'{listing(topics)}')
    warnings += missing_input_lines(ins[1:], p, topics)
    return ins, info, warnings


def missing_input_lines(ins: Sequence[Input], p: dict, topics: Dict[str, Tuple[str, int]],
                        what_has: str = 'the bag', unit: str = 'messages') -> List[str]:
    """One warning per input without messages (``count`` 0): what is wrong, its effect, a fix."""
    out, listed = [], False
    for x in ins:
        if x.count:
            continue
        what = (f'{x.topic} holds {x.found_type}, not {"/".join(x.types)}' if x.found_type
                else f'no {unit} on {x.topic}')
        if x.role == 'pointcloud':
            effect = 'nothing is detected'
        elif x.role == 'odometry':
            effect = ('ego pose = identity (global = base frame in results_nusc.json), no '
                      'past sweeps merged, no ego-motion compensation')
        elif x.role == 'image':
            effect = f'camera {x.camera_name} is masked (LiDAR only)'
        else:
            effect = f'camera {x.camera_name} has no intrinsics and is masked (LiDAR only)'
        lst = listing(topics).replace('the bag', what_has, 1)
        out.append(f'{x.label}: {what}: {effect}{_hint(x, p, topics)}; '
                   + (lst if not listed else f'{what_has} topics listed above'))
        listed = True
    return out


def graph_check(p: dict, subscribed: Sequence[Tuple[str, str, int]],
                graph: Dict[str, Sequence[str]], publishers) -> List[str]:
    """Warnings for the live node: subscribed inputs that nobody publishes.

    ``subscribed``: ``(role, resolved topic, camera index)`` per subscription (after the ROS
    remaps); ``graph``: ``{topic: [types]}`` (``get_topic_names_and_types``);
    ``publishers(topic) -> int``.
    """
    ins, _ = inputs_of(p)
    by_role = {(x.role, x.camera): x for x in ins}
    topics = {}  # published topics only (the node's own subscriptions are in the graph too)
    for t, types in graph.items():
        n = int(publishers(t))
        if n and types:
            topics[t] = (types[0], n)
    checked = []
    for role, topic, cam in subscribed:
        x = by_role.get((role, cam))
        if x is None:
            continue
        x.topic = topic
        typ, n = topics.get(topic, ('', 0))
        x.found_type = typ
        x.count = n if typ in x.types else 0
        checked.append(x)
    return missing_input_lines(checked, p, topics, 'the ROS graph', 'publisher')


def has_topic(topics: Dict[str, Tuple[str, int]], topic: str, msgtype: str) -> bool:
    """Tell whether ``topic`` holds ``msgtype`` messages."""
    typ, n = topics.get(topic, ('', 0))
    return typ == msgtype and n > 0
