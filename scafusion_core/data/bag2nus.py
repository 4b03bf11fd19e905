"""Bag2nuS: convert rosbag2 recordings into a nuScenes-format dataset.

``scafusion bag2nus BAG [BAG ...] --out DATAROOT [--version v1.0-lunar] [--split NAME]
[--params-file F] [-p NAME:=VALUE] [-r FROM:=TO]``

Input per bag (see docs/INTERFACES.md): the node's inputs, named as the node names them
(the parameter file, ``-p`` overrides and ``-r`` remaps of :mod:`scafusion_ros.inputs`;
default ``config/scafusion_node.yaml``: ``/odom`` (nav_msgs/Odometry), ``/pc_scan``
(PointCloud2 x, y, z, intensity[, ring]), ``/rgb_data`` (Image rgb8/bgr8/mono8 or
CompressedImage, also found on ``<topic>/compressed``) + ``/rgb_data/camera_info``),
``/tf_static`` and the sidecar ``BAG/ground_truth.json`` whose keyframes (LiDAR scan stamps)
become the samples. Every camera of ``cameras.names`` is converted, as channel
``CAM_<NAME>`` (``front`` -> ``CAM_FRONT``). The intensity column is ``intensity_field`` x
``intensity_scale``. Extrinsics come from ``/tf_static`` (else the parameters
``T_base_lidar`` / ``cameras.<c>.T_base_camera``, with a warning); without odometry every
ego pose is the identity (with a warning). A CameraInfo whose ``P`` carries a translation
(rectified stereo, KITTI's P2) is written as the equivalent pinhole camera (intrinsic
``P[:, :3]``, pose moved by ``R`` and ``P[:, :3]^-1 P[:, 3]``).

Output (``DATAROOT``):

- ``<version>/*.json``: the 13 nuScenes tables. One bag = one log = one scene. Every
  LiDAR scan and image becomes a ``sample_data`` (keyframes under ``samples/``, the rest under
  ``sweeps/``), each with its own ``ego_pose`` interpolated from odometry (lerp + slerp) at
  the message's header stamp. Timestamps are integer microseconds, quaternions ``[w,x,y,z]``,
  sizes ``[w, l, h]``; annotations are in the global (odometry) frame.
- ``<version>/splits.json``: ``{split name: [scene names]}``. A scene goes to
  ``--split`` if given; otherwise to ``lunar_benchmark`` if its seed (``ground_truth.json``
  key ``seed`` or ``seed<N>`` in the bag name) is a benchmark seed (see ``benchmark.py``),
  else to ``<prefix>_val`` for 1 in 5 scenes (by a hash of the scene name) and
  ``<prefix>_train`` for the rest; the prefix is ``lunar`` for a ``v1.0-lunar*`` version,
  else ``--split-prefix`` (default: the version without ``v1.0-``). The lists
  ``train``/``val`` alias them. ``log.vehicle`` / ``log.location`` are ``--vehicle`` /
  ``--location`` (default ``lunar-rover`` / ``lunar-south-pole`` for a lunar version, else
  ``rover`` / ``unknown``).
- ``maps/lunar_blank.png``: the blank map mask the devkit requires.

Tokens are uuid5 hashes of the bag name and the record's key, so converting the same bags
twice gives byte-identical files. The conversion writes into a hidden temporary folder next
to ``DATAROOT`` and renames it at the end: an interrupted run leaves no dataset behind.
"""
import argparse
import hashlib
import json
import os
from pathlib import Path
import re
import shutil
import sys
import uuid

import cv2
import numpy as np

from scafusion_core.data import benchmark
from scafusion_core.data import geometry as geo
from scafusion_core.data.categories import MOVING_SPEED  # GT attribute threshold (m/s)

LIDAR_CHANNEL = 'LIDAR_TOP'
CAMERA_CHANNEL = 'CAM_FRONT'
_NS = uuid.UUID('6f1c3b52-5d0e-4c1e-9a57-2f7f1e0a5c11')
_POINT_DTYPES = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}


def token(*parts) -> str:
    """Deterministic 32-hex token of ``parts``."""
    return uuid.uuid5(_NS, '/'.join(str(p) for p in parts)).hex


def stamp_ns(header) -> int:
    """Integer nanoseconds of a ROS header stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def decode_pointcloud2(msg, intensity_field: str = 'intensity', intensity_scale: float = 1.0):
    """Decode a PointCloud2 into ``(N, 5)`` float32 ``x, y, z, intensity, ring``.

    ``intensity`` is the field ``intensity_field`` times ``intensity_scale``. Missing
    intensity / ``ring`` fields are zero; non-finite points are dropped.
    """
    endian = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINT_DTYPES or f.count != 1:
            continue
        names.append(f.name)
        formats.append(endian + _POINT_DTYPES[f.datatype])
        offsets.append(f.offset)
    dt = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                   'itemsize': msg.point_step})
    n = msg.width * msg.height
    raw = np.asarray(msg.data, dtype=np.uint8)
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        raw = raw.reshape(msg.height, msg.row_step)[:, :msg.width * msg.point_step]
    arr = np.frombuffer(np.ascontiguousarray(raw).tobytes(), dtype=dt, count=n)
    out = np.zeros((n, 5), np.float32)
    for i, name in enumerate(('x', 'y', 'z', intensity_field or '', 'ring')):
        if name and name in arr.dtype.names:
            out[:, i] = arr[name]
    if intensity_scale != 1.0:
        out[:, 3] *= np.float32(intensity_scale)
    return out[np.isfinite(out[:, :3]).all(1)]


def encode_image(msg, msgtype):
    """Return ``(jpeg bytes, width, height)`` of an Image or CompressedImage message."""
    if msgtype.endswith('CompressedImage'):
        data = np.asarray(msg.data, dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError('undecodable CompressedImage')
        if data[:2].tobytes() == b'\xff\xd8':
            return data.tobytes(), img.shape[1], img.shape[0]
        ok, buf = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        return buf.tobytes(), img.shape[1], img.shape[0]
    enc = msg.encoding.lower()
    ch = {'rgb8': 3, 'bgr8': 3, 'mono8': 1, 'rgba8': 4, 'bgra8': 4}.get(enc)
    if ch is None:
        raise ValueError(f'unsupported image encoding {msg.encoding!r}')
    raw = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    img = raw[:, :msg.width * ch].reshape(msg.height, msg.width, ch)
    conv = {'rgb8': cv2.COLOR_RGB2BGR, 'rgba8': cv2.COLOR_RGBA2BGR, 'bgra8': cv2.COLOR_BGRA2BGR,
            'mono8': cv2.COLOR_GRAY2BGR}
    img = cv2.cvtColor(img, conv[enc]) if enc in conv else np.ascontiguousarray(img)
    ok, buf = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return buf.tobytes(), msg.width, msg.height


class _TfTree:
    """Static transforms parent->child; ``lookup(a, b)`` gives ``T_a_b``."""

    def __init__(self):
        self.edges = {}

    def add(self, parent, child, t):
        self.edges[(parent.lstrip('/'), child.lstrip('/'))] = t

    def lookup(self, target, source):
        target, source = target.lstrip('/'), source.lstrip('/')
        graph = {}
        for (p, c), t in self.edges.items():
            graph.setdefault(p, []).append((c, t))
            graph.setdefault(c, []).append((p, geo.inv_transform(t)))
        stack, seen = [(target, np.eye(4))], {target}
        while stack:
            frame, t_tf = stack.pop()
            if frame == source:
                return t_tf
            for nxt, t in graph.get(frame, []):
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, t_tf @ t))
        raise KeyError(f'no static transform {target} -> {source}')


def channel_of(camera_name: str) -> str:
    """Return the nuScenes channel of a camera name: ``front_left`` -> ``CAM_FRONT_LEFT``."""
    up = re.sub(r'[^A-Za-z0-9]+', '_', str(camera_name)).strip('_').upper()
    return up if up.startswith('CAM') else f'CAM_{up}'


def bag_options(params_file=None, param_items=(), remaps=(), overrides=None) -> dict:
    """Resolve the node's inputs for bag2nus: ``{p, lidar, odom, cameras: [...], notes}``."""
    from scafusion_ros import inputs as ins_mod
    p = ins_mod.load_params(params_file, param_items, overrides)
    ins, notes = ins_mod.inputs_of(p, remaps)
    by = {(x.role, x.camera): x.topic for x in ins}
    cams = []
    for i, name in enumerate(p['cameras.names']):
        topic = by[('image', i)]
        alt = topic[:-len('/compressed')] if topic.endswith('/compressed') else \
            topic + '/compressed'
        cams.append({'name': name, 'channel': channel_of(name), 'image': topic, 'alt': alt,
                     'info': by[('camera_info', i)],
                     'T_base_camera': np.asarray(p[f'cameras.{name}.T_base_camera'],
                                                 float).reshape(4, 4)})
    chans = [c['channel'] for c in cams]
    if len(set(chans)) != len(chans):
        raise ValueError(f'cameras.names {list(p["cameras.names"])} give duplicate channels '
                         f'{chans}')
    return {'p': p, 'lidar': by[('pointcloud', -1)], 'odom': by[('odometry', -1)],
            'cameras': cams, 'notes': notes,
            'intensity_field': str(p['intensity_field'] or ''),
            'intensity_scale': float(p['intensity_scale']),
            'T_base_lidar': np.asarray(p['T_base_lidar'], float).reshape(4, 4),
            'base_frame': str(p['base_frame'])}


def _warn(text):
    print(f'bag2nus: warning: {text}', file=sys.stderr)


IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')


def read_bag(path, opts=None, warn=_warn):
    """Read one bag into plain numpy data (points kept in memory: bags are small).

    ``opts``: :func:`bag_options` (default: the shipped lunar parameter file). Raises
    ValueError naming the problem when the bag has no usable point cloud.
    """
    from rosbags.typesys import get_typestore, Stores

    from scafusion_ros import inputs as ins_mod
    opts = opts or bag_options()
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = Path(path)
    odom_topic, lidar_topic = opts['odom'], opts['lidar']
    out = {'odom': [], 'scans': [], 'tf': _TfTree(), 'base_frame': opts['base_frame'],
           'lidar_frame': None, 'cameras': []}
    reader = ins_mod.open_bag(path, ts)
    try:
        topics = ins_mod.bag_topics(reader)
        have = ins_mod.has_topic
        if not have(topics, lidar_topic, ins_mod.POINTCLOUD2):
            has_pc2 = any(t == ins_mod.POINTCLOUD2 and n for t, n in topics.values())
            if not has_pc2:
                raise ValueError(
                    f'{path.name}: no sensor_msgs/msg/PointCloud2 in the bag: bag2nus needs a '
                    'PointCloud2 topic; a packets-only recording (Velodyne, Hesai, Ouster '
                    'driver packets) must be decoded into PointCloud2 first; '
                    f'{ins_mod.listing(topics)}')
            raise ValueError(f'{path.name}: no sensor_msgs/msg/PointCloud2 on {lidar_topic} '
                             f'(input.pointcloud; remap with -r {lidar_topic}:=TOPIC); '
                             f'{ins_mod.listing(topics)}')
        if not have(topics, odom_topic, ins_mod.ODOMETRY):
            warn(f'{path.name}: no odometry on {odom_topic}: every ego pose is the identity '
                 '(global = base frame)')
        cams = []   # per camera: dict(image topic used, info, images, frame)
        route = {}  # topic -> (kind, camera index)
        for i, c in enumerate(opts['cameras']):
            use = None
            for t in (c['image'], c['alt']):
                if topics.get(t, ('', 0))[0] in IMAGE_TYPES and topics[t][1]:
                    use = t
                    break
            if use is None:
                warn(f'{path.name}: camera {c["name"]}: no Image/CompressedImage on '
                     f'{c["image"]}: {c["channel"]} is not converted; '
                     f'{ins_mod.listing(topics)}')
            elif use != c['image']:
                warn(f'{path.name}: camera {c["name"]}: nothing on {c["image"]}, converting '
                     f'{use} ({topics[use][0]}) instead (use_compressed_images)')
            if use is not None and not have(topics, c['info'], ins_mod.CAMERA_INFO):
                raise ValueError(f'{path.name}: camera {c["name"]}: images on {use} but no '
                                 f'CameraInfo on {c["info"]} (remap with -r '
                                 f'{c["info"]}:=TOPIC); {ins_mod.listing(topics)}')
            cams.append({'spec': c, 'topic': use, 'info': None, 'images': [], 'frame': None})
            if use is not None:
                route[use] = ('image', i)
                route[c['info']] = ('info', i)
        out['cameras'] = cams
        wanted = {odom_topic, lidar_topic, '/tf_static', *route}
        conns = [cn for cn in reader.connections if cn.topic in wanted]
        for conn, _, raw in reader.messages(connections=conns):
            topic = conn.topic
            msg = reader.deserialize(raw, conn.msgtype)
            if topic == odom_topic and conn.msgtype == ins_mod.ODOMETRY:
                p = msg.pose.pose
                out['base_frame'] = msg.child_frame_id.lstrip('/') or out['base_frame']
                out['odom'].append((stamp_ns(msg.header), [p.position.x, p.position.y,
                                    p.position.z], geo.xyzw_to_wxyz(
                    [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])))
            elif topic == lidar_topic and conn.msgtype == ins_mod.POINTCLOUD2:
                out['lidar_frame'] = msg.header.frame_id
                out['scans'].append((stamp_ns(msg.header), decode_pointcloud2(
                    msg, opts['intensity_field'], opts['intensity_scale'])))
                if opts['intensity_field'] and len(out['scans']) == 1 and \
                        opts['intensity_field'] not in [f.name for f in msg.fields]:
                    warn(f'{path.name}: the cloud has no field {opts["intensity_field"]!r} '
                         f'(fields: {", ".join(f.name for f in msg.fields)}): intensity is 0; '
                         'set intensity_field')
            elif topic == '/tf_static' and conn.msgtype == ins_mod.TF:
                for tr in msg.transforms:
                    q = tr.transform.rotation
                    v = tr.transform.translation
                    out['tf'].add(tr.header.frame_id, tr.child_frame_id, geo.transform_matrix(
                        [v.x, v.y, v.z], geo.xyzw_to_wxyz([q.x, q.y, q.z, q.w])))
            elif topic in route:
                kind, i = route[topic]
                cam = cams[i]
                if kind == 'image' and conn.msgtype in IMAGE_TYPES:
                    cam['frame'] = cam['frame'] or msg.header.frame_id
                    jpg, w, h = encode_image(msg, conn.msgtype)
                    cam['images'].append((stamp_ns(msg.header), jpg, w, h))
                elif kind == 'info' and conn.msgtype == ins_mod.CAMERA_INFO:
                    cam['info'] = msg
                    cam['frame'] = cam['frame'] or msg.header.frame_id
    finally:
        reader.close()
    out['scans'].sort(key=lambda r: r[0])
    out['odom'].sort(key=lambda r: r[0])
    for cam in out['cameras']:
        cam['images'].sort(key=lambda r: r[0])
    if not out['scans']:
        raise ValueError(f'{path}: no point clouds on {lidar_topic}')
    if not out['odom']:
        out['odom'] = [(out['scans'][0][0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])]
    scan = out['scans'][0][1]
    if opts['intensity_field'] and len(scan):
        hi = float(scan[:, 3].max())
        if 0.0 < hi <= 1.0:
            warn(f'{path.name}: intensity ({opts["intensity_field"]!r} x '
                 f'{opts["intensity_scale"]:g}) spans 0..{hi:.3g}: a 0-1 reflectance, but the '
                 'models are trained on 0-255; set intensity_scale: '
                 f'{255 * opts["intensity_scale"]:g}')
    return out


def _extrinsic(bag, frame, fallback, what, path, warn):
    """``T_base_frame`` from /tf_static, else the parameter ``what`` (with a warning)."""
    try:
        return bag['tf'].lookup(bag['base_frame'], frame)
    except KeyError:
        warn(f'{Path(path).name}: no /tf_static transform {bag["base_frame"]} -> {frame}: '
             f'using the parameter {what}')
        return fallback


def _scene_seed(bag_name, gt):
    if 'seed' in gt:
        return int(gt['seed'])
    m = re.search(r'seed[_-]?(\d+)', bag_name)
    return int(m.group(1)) if m else None


def _default_split(scene_name, seed, prefix='lunar'):
    if seed is not None and benchmark.is_benchmark_seed(seed):
        return benchmark.BENCHMARK_SPLIT
    h = int(hashlib.sha1(scene_name.encode()).hexdigest(), 16)
    return f'{prefix}_val' if h % 5 == 0 else f'{prefix}_train'


def naming(version, split_prefix=None, vehicle=None, location=None):
    """``(split prefix, vehicle, location)``: lunar names for a lunar version only."""
    lunar = 'lunar' in str(version).lower()
    prefix = split_prefix or ('lunar' if lunar else re.sub(
        r'[^A-Za-z0-9_]+', '_', str(version).removeprefix('v1.0-')).strip('_') or 'data')
    return (prefix, vehicle or ('lunar-rover' if lunar else 'rover'),
            location or ('lunar-south-pole' if lunar else 'unknown'))


class _Tables:
    NAMES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
             'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')

    def __init__(self):
        self.t = {n: [] for n in self.NAMES}


def _link(records):
    for i, r in enumerate(records):
        r['prev'] = records[i - 1]['token'] if i > 0 else ''
        r['next'] = records[i + 1]['token'] if i + 1 < len(records) else ''


def convert_bag(path, scene_name, tables, root, classes_acc, opts=None, names=None,
                warn=_warn):
    """Append one bag's records to ``tables`` and write its blobs under ``root``.

    ``opts``: :func:`bag_options`; ``names``: ``(vehicle, location)``. Returns the seed.
    """
    path = Path(path)
    opts = opts or bag_options()
    vehicle, location = names or ('lunar-rover', 'lunar-south-pole')
    bag = read_bag(path, opts, warn)
    gt_file = (path if path.is_dir() else path.parent) / 'ground_truth.json'
    if not gt_file.is_file():
        raise FileNotFoundError(f'{gt_file}: missing; bag2nus needs the keyframes and boxes '
                                '(schema: scafusion_core/sim/record.py; README "Your own data")')
    gt = json.loads(gt_file.read_text())
    t = tables.t
    log_tok = token(scene_name, 'log')
    odom_st = np.array([r[0] for r in bag['odom']], np.int64)
    odom_tr = np.array([r[1] for r in bag['odom']], float)
    odom_q = np.array([r[2] for r in bag['odom']], float)

    def ego_at(ns):
        tr, q = geo.interpolate_pose(odom_st, odom_tr, odom_q, ns)
        return tr, q

    t_base_lidar = _extrinsic(bag, bag['lidar_frame'], opts['T_base_lidar'], 'T_base_lidar',
                              path, warn)
    for cls in gt.get('classes', []):
        if cls not in classes_acc:
            classes_acc.append(cls)

    first_us = bag['scans'][0][0] // 1000
    t['log'].append({'token': log_tok, 'logfile': path.name, 'vehicle': vehicle,
                     'date_captured': str(np.datetime64(first_us, 'us').astype('datetime64[D]')),
                     'location': location})
    lidar_tr, lidar_q = geo.matrix_to_tq(t_base_lidar)
    cs_lidar = {'token': token(scene_name, 'cs', LIDAR_CHANNEL),
                'sensor_token': token('sensor', LIDAR_CHANNEL),
                'translation': lidar_tr, 'rotation': lidar_q, 'camera_intrinsic': []}
    t['calibrated_sensor'].append(cs_lidar)
    cam_cs = []   # (channel, calibrated_sensor, images)
    for cam in bag['cameras']:
        if not cam['images']:
            continue
        spec = cam['spec']
        if cam['info'] is None:
            raise ValueError(f'{path}: camera {spec["name"]}: images but no CameraInfo on '
                             f'{spec["info"]}')
        from msg_adapters.camera_info import camera_info_to_intrinsics
        from scafusion_ros.pipeline import camera_projection
        k, t_rect_cam, uses_p = camera_projection(camera_info_to_intrinsics(cam['info']))
        t_base_cam = _extrinsic(bag, cam['frame'], spec['T_base_camera'],
                                f'cameras.{spec["name"]}.T_base_camera', path, warn)
        if uses_p:
            t_base_cam = t_base_cam @ np.linalg.inv(t_rect_cam)
        cam_tr, cam_q = geo.matrix_to_tq(t_base_cam)
        ch = spec['channel']
        cs_cam = {'token': token(scene_name, 'cs', ch), 'sensor_token': token('sensor', ch),
                  'translation': cam_tr, 'rotation': cam_q,
                  'camera_intrinsic': [[float(v) for v in row] for row in k]}
        t['calibrated_sensor'].append(cs_cam)
        cam_cs.append((ch, cs_cam, cam['images']))

    # keyframes: each GT keyframe -> the LiDAR scan with that stamp (nearest within 50 ms)
    scan_st = np.array([s[0] for s in bag['scans']], np.int64)
    key_scans = {}
    for kf in sorted(gt.get('keyframes', []), key=lambda k: k['stamp_ns']):
        i = int(np.argmin(np.abs(scan_st - int(kf['stamp_ns']))))
        if abs(int(scan_st[i]) - int(kf['stamp_ns'])) > 50_000_000 or i in key_scans:
            print(f'bag2nus: {path.name}: keyframe {kf["stamp_ns"]} has no LiDAR scan; skipped',
                  file=sys.stderr)
            continue
        key_scans[i] = kf
    if not key_scans:
        raise ValueError(f'{path}: no keyframe matches a LiDAR scan')
    key_idx = sorted(key_scans)
    samples = []
    for i in key_idx:
        us = int(scan_st[i]) // 1000
        samples.append({'token': token(scene_name, 'sample', us), 'timestamp': us,
                        'scene_token': token(scene_name, 'scene')})
    _link(samples)
    sample_us = np.array([s['timestamp'] for s in samples], np.int64)

    def owner_sample(us):
        j = int(np.searchsorted(sample_us, us, side='left'))
        return samples[min(j, len(samples) - 1)]['token']

    def add_sd(channel, cs, recs):
        """recs: list of (us, is_key, sample_token, rel filename, bytes, w, h, fmt)."""
        sds = []
        for us, is_key, s_tok, rel, blob, w, h, fmt in recs:
            tok = token(scene_name, channel, us)
            tr, q = ego_at(us * 1000)
            t['ego_pose'].append({'token': tok, 'timestamp': us,
                                  'translation': [float(v) for v in tr],
                                  'rotation': [float(v) for v in q]})
            dst = root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(blob)
            sds.append({'token': tok, 'sample_token': s_tok, 'ego_pose_token': tok,
                        'calibrated_sensor_token': cs['token'], 'timestamp': us,
                        'fileformat': fmt, 'is_key_frame': is_key, 'height': h, 'width': w,
                        'filename': rel})
        _link(sds)
        t['sample_data'].extend(sds)

    recs = []
    for i, (ns, pts) in enumerate(bag['scans']):
        us = ns // 1000
        is_key = i in key_scans
        folder = 'samples' if is_key else 'sweeps'
        rel = f'{folder}/{LIDAR_CHANNEL}/{scene_name}__{LIDAR_CHANNEL}__{us}.pcd.bin'
        s_tok = samples[key_idx.index(i)]['token'] if is_key else owner_sample(us)
        recs.append((us, is_key, s_tok, rel, pts.astype('<f4').tobytes(), 0, 0, 'pcd'))
    add_sd(LIDAR_CHANNEL, cs_lidar, recs)

    for ch, cs_cam, images in cam_cs:
        img_us = np.array([im[0] // 1000 for im in images], np.int64)
        key_img = {}
        for s in samples:
            key_img[int(np.argmin(np.abs(img_us - s['timestamp'])))] = s['token']
        recs = []
        for i, (ns, jpg, w, h) in enumerate(images):
            us = ns // 1000
            is_key = i in key_img
            folder = 'samples' if is_key else 'sweeps'
            rel = f'{folder}/{ch}/{scene_name}__{ch}__{us}.jpg'
            s_tok = key_img[i] if is_key else owner_sample(us)
            recs.append((us, is_key, s_tok, rel, jpg, w, h, 'jpg'))
        add_sd(ch, cs_cam, recs)

    # annotations: global = ego(t) * T_base_lidar * box_lidar
    by_inst = {}
    for s, i in zip(samples, key_idx):
        kf = key_scans[i]
        tr, q = ego_at(int(scan_st[i]))
        t_glob_lidar = geo.transform_matrix(tr, q) @ t_base_lidar
        pts = bag['scans'][i][1]
        for b in kf.get('boxes', []):
            cls = b['class']
            if cls not in classes_acc:
                classes_acc.append(cls)
            box = geo.transform_matrix(b['center'], geo.yaw_to_quat(float(b['yaw'])))
            g_tr, g_q = geo.matrix_to_tq(t_glob_lidar @ box)
            size_l, size_w, size_h = (float(v) for v in b['size'])
            n_pts = b.get('num_lidar_pts')
            if n_pts is None:
                n_pts = int(geo.points_in_box(pts, b['center'], b['size'], b['yaw']).sum())
            vel = np.asarray(b.get('velocity', [0.0, 0.0]), float)
            state = 'moving' if np.hypot(*vel[:2]) > MOVING_SPEED else 'static'
            inst_tok = token(scene_name, 'instance', b['instance_id'])
            ann = {'token': token(scene_name, 'ann', b['instance_id'], s['timestamp']),
                   'sample_token': s['token'], 'instance_token': inst_tok,
                   'visibility_token': '', 'attribute_tokens': [token('attribute', cls, state)],
                   'translation': g_tr, 'size': [size_w, size_l, size_h], 'rotation': g_q,
                   'num_lidar_pts': int(n_pts), 'num_radar_pts': 0}
            by_inst.setdefault(inst_tok, (cls, []))[1].append(ann)
    for inst_tok in sorted(by_inst, key=lambda k: by_inst[k][1][0]['token']):
        cls, anns = by_inst[inst_tok]
        _link(anns)
        t['sample_annotation'].extend(anns)
        t['instance'].append({'token': inst_tok, 'category_token': token('category', cls),
                              'nbr_annotations': len(anns),
                              'first_annotation_token': anns[0]['token'],
                              'last_annotation_token': anns[-1]['token']})
    t['sample'].extend(samples)
    t['scene'].append({'token': token(scene_name, 'scene'), 'log_token': log_tok,
                       'nbr_samples': len(samples), 'first_sample_token': samples[0]['token'],
                       'last_sample_token': samples[-1]['token'], 'name': scene_name,
                       'description': f'scene from bag {path.name}'})
    return _scene_seed(path.name, gt)


def _write_json(path, obj):
    with open(path, 'w') as f:
        json.dump(obj, f, indent=1)
        f.write('\n')


def convert(bags, out, version='v1.0-lunar', split=None, opts=None, split_prefix=None,
            vehicle=None, location=None, warn=_warn):
    """Convert ``bags`` into the nuScenes dataroot ``out`` (must not exist). Returns ``out``.

    ``opts``: the inputs (:func:`bag_options`; default the shipped lunar parameter file).
    """
    out = Path(out)
    opts = opts or bag_options()
    for note in opts.get('notes', ()):
        warn(note)
    prefix, vehicle, location = naming(version, split_prefix, vehicle, location)
    if out.exists():
        raise FileExistsError(f'{out} exists; remove it or pick another --out')
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f'.{out.name}.bag2nus-tmp-{os.getpid()}'
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir()
        tables = _Tables()
        classes = []
        names, splits = set(), {}
        for bag in bags:
            base = re.sub(r'[^A-Za-z0-9_.-]', '_', Path(bag).name.removesuffix('.mcap'))
            name, k = base, 1
            while name in names:
                k += 1
                name = f'{base}-{k}'
            names.add(name)
            seed = convert_bag(bag, name, tables, tmp, classes, opts, (vehicle, location), warn)
            splits.setdefault(split or _default_split(name, seed, prefix), []).append(name)
        t = tables.t
        t['sensor'] = [{'token': token('sensor', LIDAR_CHANNEL), 'channel': LIDAR_CHANNEL,
                        'modality': 'lidar'}]
        for c in opts['cameras']:
            t['sensor'].append({'token': token('sensor', c['channel']), 'channel': c['channel'],
                                'modality': 'camera'})
        for cls in classes:
            t['category'].append({'token': token('category', cls), 'name': cls,
                                  'description': cls})
            for state in ('moving', 'static'):
                t['attribute'].append({'token': token('attribute', cls, state),
                                       'name': f'{cls}.{state}',
                                       'description': f'{cls} {state} (speed threshold '
                                                      f'{MOVING_SPEED} m/s)'})
        levels = ['v0-40', 'v40-60', 'v60-80', 'v80-100']
        t['visibility'] = [{'token': str(i + 1), 'level': lv,
                            'description': f'visibility of whole object is {lv[1:]}%'}
                           for i, lv in enumerate(levels)]
        (tmp / 'maps').mkdir()
        cv2.imwrite(str(tmp / 'maps' / 'lunar_blank.png'), np.zeros((100, 100), np.uint8))
        t['map'] = [{'token': token('map', 'lunar_blank'), 'category': 'semantic_prior',
                     'filename': 'maps/lunar_blank.png',
                     'log_tokens': [lg['token'] for lg in t['log']]}]
        vdir = tmp / version
        vdir.mkdir()
        for name in _Tables.NAMES:
            _write_json(vdir / f'{name}.json', t[name])
        splits = {k: sorted(v) for k, v in sorted(splits.items())}
        for alias, src in (('train', f'{prefix}_train'), ('val', f'{prefix}_val')):
            if src in splits and alias not in splits:
                splits[alias] = splits[src]
        _write_json(vdir / 'splits.json', splits)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def main(argv=None) -> int:
    """Entry point of ``scafusion bag2nus``."""
    ap = argparse.ArgumentParser(prog='scafusion bag2nus', description=__doc__.split('\n')[0])
    ap.add_argument('bags', nargs='+', help='rosbag2 folders (each with ground_truth.json)')
    ap.add_argument('--out', required=True, help='output dataroot (must not exist)')
    ap.add_argument('--version', default='v1.0-lunar', help='table folder name')
    ap.add_argument('--split', default=None,
                    help='put every scene into this split (default: by seed / hash)')
    ap.add_argument('--split-prefix', default=None,
                    help='default split names PREFIX_train / PREFIX_val (default: lunar for a '
                         'lunar version, else the version name)')
    ap.add_argument('--vehicle', default=None, help='log.vehicle (default: by version)')
    ap.add_argument('--location', default=None, help='log.location (default: by version)')
    from scafusion_ros import inputs as ins_mod
    ins_mod.add_arguments(ap)
    args = ap.parse_args(ins_mod.strip_ros_args(argv))
    try:
        opts = bag_options(args.params_file, args.param, args.remap)
        out = convert(args.bags, args.out, args.version, args.split, opts, args.split_prefix,
                      args.vehicle, args.location)
    except (FileExistsError, FileNotFoundError, ValueError, KeyError) as e:
        print(f'bag2nus: error: {e}', file=sys.stderr)
        return 1
    print(f'bag2nus: wrote {out}')
    return 0
