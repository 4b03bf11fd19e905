"""A tiny synthetic rosbag2 (+ ground_truth.json) for the Bag2nuS and reader tests.

The rover drives a straight line at constant velocity while its heading turns at a constant
rate, so lerp + slerp of the 20 Hz odometry reproduces the true pose exactly. ``make_bag``
returns the truth it used (world boxes, extrinsics) so tests can check the conversion.
"""
import json
from pathlib import Path

import cv2
import numpy as np

T0_NS = 1_700_000_000_000_000_000
LIDAR_XYZ, LIDAR_YAW = (0.2, 0.05, 1.5), 0.1
CAM_XYZ = (0.3, 0.0, 1.2)
K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])
WORLD_BOXES = [  # id, class, centre at t=0 (world), velocity (world), yaw, size l, w, h
    ('m1', 'meteor', (8.0, 3.0, 0.5), (2.0, 0.0), 0.5, (1.0, 0.8, 0.6)),
    ('p1', 'platform', (5.0, -4.0, 1.0), (0.0, 0.0), 1.2, (4.0, 3.0, 2.0)),
]


def ego_pose(s):
    """(x, y, z), yaw of base_link in odom at ``s`` seconds after T0."""
    return np.array([1.0 * s, 0.5 * s, 0.0]), 0.2 + 0.3 * s


def _rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def lidar_pose(s):
    """World rotation (3, 3), translation (3,) and yaw of the LiDAR at ``s``."""
    p, yaw = ego_pose(s)
    r = _rz(yaw)
    return r @ _rz(LIDAR_YAW), p + r @ np.array(LIDAR_XYZ), yaw + LIDAR_YAW


def boxes_lidar(s):
    """Ground-truth boxes in the LiDAR frame at ``s``: list of dicts (ground_truth.json)."""
    r, t, lyaw = lidar_pose(s)
    out = []
    for iid, cls, c0, v, yaw, size in WORLD_BOXES:
        cw = np.array(c0) + s * np.array([v[0], v[1], 0.0])
        c = r.T @ (cw - t)
        vl = r.T @ np.array([v[0], v[1], 0.0])
        yl = (yaw - lyaw + np.pi) % (2 * np.pi) - np.pi
        out.append({'instance_id': iid, 'class': cls, 'center': [float(x) for x in c],
                    'size': list(size), 'yaw': float(yl),
                    'velocity': [float(vl[0]), float(vl[1])]})
    return out


def _header(ts, ns, frame):
    return ts.types['std_msgs/msg/Header'](
        stamp=ts.types['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9),
        frame_id=frame)


def _quat_xyzw_of_rot(r):
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return x, y, z, w


CAM_ROT = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # optical frame axes in base_link


def make_bag(path, n_scans=21, compressed=False, storage='sqlite3', seed=0, gt_seed=None):
    """Write a bag folder ``path`` and its ``ground_truth.json``; return the GT dict."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    ty = ts.types
    rng = np.random.default_rng(seed)
    path = Path(path)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    msgs = []  # (ns, topic, msg, type)

    def vec(x, y, z):
        return ty['geometry_msgs/msg/Vector3'](x=float(x), y=float(y), z=float(z))

    def quat(x, y, z, w):
        return ty['geometry_msgs/msg/Quaternion'](x=float(x), y=float(y), z=float(z),
                                                  w=float(w))

    tfs = []
    for child, xyz, r in (('lidar', LIDAR_XYZ, _rz(LIDAR_YAW)),
                          ('camera_optical', CAM_XYZ, CAM_ROT)):
        tfs.append(ty['geometry_msgs/msg/TransformStamped'](
            header=_header(ts, T0_NS, 'base_link'), child_frame_id=child,
            transform=ty['geometry_msgs/msg/Transform'](translation=vec(*xyz),
                                                        rotation=quat(*_quat_xyzw_of_rot(r)))))
    msgs.append((T0_NS - 200_000_000, '/tf_static', ty['tf2_msgs/msg/TFMessage'](transforms=tfs),
                 'tf2_msgs/msg/TFMessage'))
    for k in range(-2, 2 * n_scans // 10 * 10 + 4):  # odometry 20 Hz, covering all sensors
        ns = T0_NS + k * 50_000_000
        p, yaw = ego_pose((ns - T0_NS) * 1e-9)
        pose = ty['geometry_msgs/msg/Pose'](
            position=ty['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
            orientation=quat(0, 0, np.sin(yaw / 2), np.cos(yaw / 2)))
        odom = ty['nav_msgs/msg/Odometry'](
            header=_header(ts, ns, 'odom'), child_frame_id='base_link',
            pose=ty['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
            twist=ty['geometry_msgs/msg/TwistWithCovariance'](
                twist=ty['geometry_msgs/msg/Twist'](linear=vec(1, 0.5, 0), angular=vec(0, 0, .3)),
                covariance=np.zeros(36)))
        msgs.append((ns, '/odom', odom, 'nav_msgs/msg/Odometry'))
    dt = np.dtype({'names': ['x', 'y', 'z', 'intensity', 'ring', 'time'],
                   'formats': ['<f4', '<f4', '<f4', '<f4', '<u2', '<f4'],
                   'offsets': [0, 4, 8, 12, 16, 20], 'itemsize': 24})
    fields = [ty['sensor_msgs/msg/PointField'](name=n, offset=o, datatype=d, count=1)
              for n, o, d in (('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('intensity', 12, 7),
                              ('ring', 16, 4), ('time', 20, 7))]
    keyframes = []
    for k in range(n_scans):
        ns = T0_NS + k * 100_000_000
        s = k * 0.1
        boxes = boxes_lidar(s)
        pts = [rng.uniform([-30, -30, -2], [30, 30, 2], (200, 3))]
        for b in boxes:
            local = rng.uniform(-0.4, 0.4, (15, 3)) * np.array(b['size'])
            c, sn = np.cos(b['yaw']), np.sin(b['yaw'])
            rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
            pts.append(local @ rot.T + np.array(b['center']))
        xyz = np.concatenate(pts)
        for b in boxes:
            c, sn = np.cos(b['yaw']), np.sin(b['yaw'])
            d = xyz - np.array(b['center'])
            lx, ly = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
            inside = ((abs(lx) <= b['size'][0] / 2) & (abs(ly) <= b['size'][1] / 2)
                      & (abs(d[:, 2]) <= b['size'][2] / 2))
            b['num_lidar_pts'] = int(inside.sum())
        arr = np.zeros(len(xyz), dt)
        arr['x'], arr['y'], arr['z'] = xyz.T
        arr['intensity'] = rng.uniform(0, 255, len(xyz))
        arr['ring'] = rng.integers(0, 32, len(xyz))
        arr['time'] = rng.uniform(0, 0.1, len(xyz))
        pc = ty['sensor_msgs/msg/PointCloud2'](
            header=_header(ts, ns, 'lidar'), height=1, width=len(arr), fields=fields,
            is_bigendian=False, point_step=24, row_step=24 * len(arr),
            data=arr.view(np.uint8).reshape(-1), is_dense=True)
        msgs.append((ns, '/pc_scan', pc, 'sensor_msgs/msg/PointCloud2'))
        if k % 5 == 0:
            keyframes.append({'stamp_ns': ns, 'boxes': boxes})
        # camera 10 Hz, +30 ms phase; frame 3 dropped
        if k == 3:
            continue
        cns = ns + 30_000_000
        img = np.zeros((48, 64, 3), np.uint8)
        img[..., 0] = (k * 10) % 255
        img[..., 1] = np.arange(64)[None] * 3
        hdr = _header(ts, cns, 'camera_optical')
        if compressed:
            _, buf = cv2.imencode('.jpg', img[..., ::-1])
            msg = ty['sensor_msgs/msg/CompressedImage'](header=hdr, format='rgb8; jpeg compressed '
                                                        'bgr8', data=buf.reshape(-1))
            msgs.append((cns, '/rgb_data', msg, 'sensor_msgs/msg/CompressedImage'))
        else:
            msg = ty['sensor_msgs/msg/Image'](header=hdr, height=48, width=64, encoding='rgb8',
                                              is_bigendian=0, step=64 * 3, data=img.reshape(-1))
            msgs.append((cns, '/rgb_data', msg, 'sensor_msgs/msg/Image'))
        info = ty['sensor_msgs/msg/CameraInfo'](
            header=hdr, height=48, width=64, distortion_model='plumb_bob', d=np.zeros(5),
            k=K.reshape(-1), r=np.eye(3).reshape(-1),
            p=np.concatenate([K, np.zeros((3, 1))], 1).reshape(-1), binning_x=0, binning_y=0,
            roi=ty['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                       do_rectify=False))
        msgs.append((cns, '/rgb_data/camera_info', info, 'sensor_msgs/msg/CameraInfo'))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for ns, topic, msg, typ in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], ns + 1_000_000, ts.serialize_cdr(msg, typ))
    gt = {'version': 1, 'classes': ['meteor', 'platform'], 'keyframes': keyframes}
    if gt_seed is not None:
        gt['seed'] = gt_seed
    (path / 'ground_truth.json').write_text(json.dumps(gt))
    return gt


def test_fixture_bag_reads_back(tmp_path):
    from rosbags.highlevel import AnyReader
    gt = make_bag(tmp_path / 'bag', n_scans=6)
    with AnyReader([tmp_path / 'bag']) as r:
        topics = {c.topic for c in r.connections}
    assert topics == {'/odom', '/pc_scan', '/rgb_data', '/rgb_data/camera_info', '/tf_static'}
    assert len(gt['keyframes']) == 2
