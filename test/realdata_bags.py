"""Write rosbag2 bags from the real frames in ../shared/realdata, as a rover team would record.

Not a test module. The nuScenes key frame (scene-0061, six 1600x900 cameras, LIDAR_TOP) and
KITTI training frame 000001 (HDL-64E, image_2, calib) go into small rosbag2 bags with the
``rosbags`` writer: foxglove-style topic names (``/LIDAR_TOP``,
``/CAM_FRONT/image_rect_compressed``, ``/CAM_FRONT/camera_info``) or nuscenes2bag-style
(``/cam_front/raw`` bgr8 Image), kitti2bag-style for KITTI (``/kitti/velo/pointcloud`` with the
field ``i`` = reflectance 0-1), ``/tf_static`` and Odometry on ``/odom``.
"""
import json
from pathlib import Path

import cv2
import numpy as np

REAL = Path(__file__).resolve().parents[2] / 'shared' / 'realdata'
NUS = REAL / 'nuscenes_scene0061_sample'
KITTI = REAL / 'kitti_object_training_3frames' / 'training'
HAVE_NUS = (NUS / 'annotation' / 'sample.json').exists()
HAVE_KITTI = (KITTI / 'calib' / '000001.txt').exists()
CAMERAS = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK', 'CAM_BACK_LEFT',
           'CAM_BACK_RIGHT')
# the node camera names of config/scafusion_node_nuscenes.yaml, in the same order
NODE_NAMES = ('front', 'front_right', 'front_left', 'back', 'back_left', 'back_right')


def _quat_rot(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose(row):
    """4x4 of a nuScenes ``{translation, rotation [w, x, y, z]}`` row."""
    m = np.eye(4)
    m[:3, :3] = _quat_rot(row['rotation'])
    m[:3, 3] = row['translation']
    return m


def _rot_xyzw(r):
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(r).as_quat()  # x, y, z, w


class _Bag:
    def __init__(self, path, storage):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import get_typestore, Stores
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.T = self.ts.types
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.w = Writer(Path(path), version=9, storage_plugin=plugin)
        self.conns = {}
        self.msgs = []

    def header(self, ns, frame):
        T = self.T
        return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
            sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000)), frame_id=frame)

    def add(self, topic, ns, msg):
        self.msgs.append((int(ns), topic, msg))

    def vec(self, v):
        return self.T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, r):
        x, y, z, w = _rot_xyzw(r)
        return self.T['geometry_msgs/msg/Quaternion'](x=float(x), y=float(y), z=float(z),
                                                      w=float(w))

    def tf_static(self, ns, transforms):
        T = self.T
        trs = []
        for parent, child, m in transforms:
            tr = T['geometry_msgs/msg/Transform'](translation=self.vec(m[:3, 3]),
                                                  rotation=self.quat(m[:3, :3]))
            trs.append(T['geometry_msgs/msg/TransformStamped'](
                header=self.header(ns, parent), child_frame_id=child, transform=tr))
        self.add('/tf_static', ns, T['tf2_msgs/msg/TFMessage'](transforms=trs))

    def odom(self, topic, ns, m, child='base_link'):
        T = self.T
        pos = T['geometry_msgs/msg/Point'](x=float(m[0, 3]), y=float(m[1, 3]),
                                           z=float(m[2, 3]))
        p = T['geometry_msgs/msg/Pose'](position=pos, orientation=self.quat(m[:3, :3]))
        tw = T['geometry_msgs/msg/Twist'](linear=self.vec([0, 0, 0]), angular=self.vec([0, 0, 0]))
        self.add(topic, ns, T['nav_msgs/msg/Odometry'](
            header=self.header(ns, 'odom'), child_frame_id=child,
            pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=p, covariance=np.zeros(36)),
            twist=T['geometry_msgs/msg/TwistWithCovariance'](twist=tw,
                                                             covariance=np.zeros(36))))

    def cloud(self, topic, ns, frame, cols):
        """cols: list of (name, float32 array)."""
        T = self.T
        n = len(cols[0][1])
        arr = np.stack([np.asarray(c, np.float32) for _, c in cols], 1)
        pf = [T['sensor_msgs/msg/PointField'](name=name, offset=4 * i, datatype=7, count=1)
              for i, (name, _) in enumerate(cols)]
        step = 4 * len(cols)
        self.add(topic, ns, T['sensor_msgs/msg/PointCloud2'](
            header=self.header(ns, frame), height=1, width=n, fields=pf, is_bigendian=False,
            point_step=step, row_step=step * n, data=arr.view(np.uint8).reshape(-1),
            is_dense=True))

    def image(self, topic, ns, frame, bgr, compressed):
        T = self.T
        if compressed:
            ok, buf = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
            msg = T['sensor_msgs/msg/CompressedImage'](header=self.header(ns, frame),
                                                       format='jpeg',
                                                       data=np.frombuffer(buf, np.uint8))
        else:
            h, w = bgr.shape[:2]
            msg = T['sensor_msgs/msg/Image'](header=self.header(ns, frame), height=h, width=w,
                                             encoding='bgr8', is_bigendian=0, step=w * 3,
                                             data=np.ascontiguousarray(bgr).reshape(-1))
        self.add(topic, ns, msg)

    def camera_info(self, topic, ns, frame, w, h, k, p=None, r=None):
        T = self.T
        k = np.asarray(k, float).reshape(3, 3)
        p = np.concatenate([k, np.zeros((3, 1))], 1) if p is None else np.asarray(p, float)
        r = np.eye(3) if r is None else np.asarray(r, float)
        roi = T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        self.add(topic, ns, T['sensor_msgs/msg/CameraInfo'](
            header=self.header(ns, frame), height=h, width=w, distortion_model='plumb_bob',
            d=np.zeros(5), k=k.reshape(-1), r=r.reshape(-1), p=p.reshape(-1), binning_x=0,
            binning_y=0, roi=roi))

    def write(self):
        self.w.open()
        try:
            for ns, topic, msg in sorted(self.msgs, key=lambda r: (r[0], r[1])):
                if topic not in self.conns:
                    self.conns[topic] = self.w.add_connection(topic, msg.__msgtype__,
                                                              typestore=self.ts)
                self.w.write(self.conns[topic], ns,
                             bytes(self.ts.serialize_cdr(msg, msg.__msgtype__)))
        finally:
            self.w.close()


def nuscenes_tables():
    """Calibration of the frame: ``{channel: calibrated_sensor row}``, ego pose, box, files."""
    a = NUS / 'annotation'
    cs = json.loads((a / 'calibrated_sensor.json').read_text())
    sensors = {r['token']: r['channel'] for r in json.loads((a / 'sensor.json').read_text())}
    front = next(i for i, r in enumerate(cs) if r['token'] == '1d31c729b073425e8e0202c5c6e66ee1')
    by_channel = {sensors[r['sensor_token']]: r for r in cs[front - 6:front + 6]}
    sd = json.loads((a / 'sample_data.json').read_text())
    lidar = next(r for r in sd if r['channel'] == 'LIDAR_TOP')
    ego = next(r for r in json.loads((a / 'ego_pose.json').read_text())
               if r['token'] == lidar['ego_pose_token'])
    ann = json.loads((a / 'sample_annotation.json').read_text())[0]
    files = {c: next((NUS / 'data' / c).glob('*')) for c in CAMERAS + ('LIDAR_TOP',)}
    return by_channel, ego, ann, files, lidar['timestamp'] * 1000


def topic_names(style):
    """``{channel: (image topic, camera_info topic)}`` and the cloud topic of a style."""
    if style == 'foxglove':
        cams = {c: (f'/{c}/image_rect_compressed', f'/{c}/camera_info') for c in CAMERAS}
        return cams, '/LIDAR_TOP'
    cams = {c: (f'/{c.lower()}/raw', f'/{c.lower()}/camera_info') for c in CAMERAS}
    return cams, '/lidar_top'


def write_nuscenes_bag(path, style='foxglove', compressed=True, storage='mcap', odom=True,
                       tf_static=True, gt=True):
    """The nuScenes key frame as a bag; returns the path. ``ground_truth.json`` holds the box."""
    path = Path(path)
    by_channel, ego, ann, files, t_lidar = nuscenes_tables()
    cams, lidar_topic = topic_names(style)
    b = _Bag(path, storage)
    t_ego_lidar = pose(by_channel['LIDAR_TOP'])
    if tf_static:
        b.tf_static(t_lidar - 200_000_000, [('base_link', 'LIDAR_TOP', t_ego_lidar)] + [
            ('base_link', c, pose(by_channel[c])) for c in CAMERAS])
    if odom:
        for dt in (-200_000_000, 0, 200_000_000):  # the LiDAR's ego pose, held constant
            b.odom('/odom', t_lidar + dt, pose(ego))
    pts = np.fromfile(files['LIDAR_TOP'], np.float32).reshape(-1, 5)
    cols = [(n, pts[:, i]) for i, n in enumerate(('x', 'y', 'z', 'intensity', 'ring'))]
    b.cloud(lidar_topic, t_lidar, 'LIDAR_TOP', cols)
    for c in CAMERAS:
        t_cam = int(files[c].name.split('__')[-1].split('.')[0]) * 1000
        img = cv2.imread(str(files[c]))
        b.image(cams[c][0], t_cam, c, img, compressed)
        b.camera_info(cams[c][1], t_cam, c, img.shape[1], img.shape[0],
                      by_channel[c]['camera_intrinsic'])
    b.write()
    if gt:
        # the annotated box in the LiDAR frame: inv(ego @ T_ego_lidar) @ global
        m = np.linalg.inv(pose(ego) @ t_ego_lidar) @ pose(ann)
        yaw = float(np.arctan2(m[1, 0], m[0, 0]))
        w, length, h = ann['size']
        box = {'instance_id': ann['instance_token'], 'class': 'pedestrian',
               'center': [float(v) for v in m[:3, 3]], 'size': [length, w, h], 'yaw': yaw,
               'velocity': [0.0, 0.0], 'num_lidar_pts': int(ann['num_lidar_pts'])}
        (path / 'ground_truth.json').write_text(json.dumps({
            'version': 1, 'classes': ['pedestrian'],
            'keyframes': [{'stamp_ns': int(t_lidar), 'boxes': [box]}]}))
    return path


def nuscenes_remaps(style='foxglove', compressed=True):
    """``-r`` remaps from config/scafusion_node_nuscenes.yaml's topics to a style's names."""
    cams, lidar_topic = topic_names(style)
    out = [f'/LIDAR_TOP:={lidar_topic}']
    for c in CAMERAS:
        src = f'/{c}/image_raw' + ('/compressed' if compressed else '')
        out += [f'{src}:={cams[c][0]}', f'/{c}/camera_info:={cams[c][1]}']
    return [r for r in out if r.split(':=')[0] != r.split(':=')[1]]


def kitti_calib(frame='000001'):
    """``{P2 (3, 4), R0_rect (3, 3), Tr_velo_to_cam (4, 4)}`` of a KITTI frame."""
    vals = {}
    for line in (KITTI / 'calib' / f'{frame}.txt').read_text().splitlines():
        if ':' in line:
            k, v = line.split(':', 1)
            vals[k.strip()] = np.array([float(x) for x in v.split()])
    tr = np.eye(4)
    tr[:3] = vals['Tr_velo_to_cam'].reshape(3, 4)
    return {'P2': vals['P2'].reshape(3, 4), 'R0_rect': vals['R0_rect'].reshape(3, 3),
            'Tr_velo_to_cam': tr}


KITTI_T0 = 1_317_000_000 * 1_000_000_000  # 2011-09-26 (KITTI raw recordings), arbitrary


def write_kitti_bag(path, frame='000001', field='i', scale=1.0, storage='sqlite3'):
    """KITTI frame as a kitti2bag-style bag (no odometry: the object frames have none).

    The cloud carries ``field`` = reflectance x ``scale`` (float32); ``field='i', scale=1`` is
    kitti2bag's 0-1 ``i``, ``field='intensity', scale=255`` the 0-255 case.
    """
    path = Path(path)
    pts = np.fromfile(KITTI / 'velodyne' / f'{frame}.bin', np.float32).reshape(-1, 4)
    cal = kitti_calib(frame)
    img = cv2.imread(str(KITTI / 'image_2' / f'{frame}.png'))
    b = _Bag(path, storage)
    # frames as kitti2bag: velo_link (the LiDAR), camera_color_left = rectified-stereo cam0
    # frame before R0_rect (CameraInfo carries R = R0_rect and P = P2)
    b.tf_static(KITTI_T0 - 100_000_000, [
        ('base_link', 'velo_link', np.eye(4)),
        ('velo_link', 'camera_color_left', np.linalg.inv(cal['Tr_velo_to_cam']))])
    inten = pts[:, 3] * np.float32(scale)
    b.cloud('/kitti/velo/pointcloud', KITTI_T0, 'velo_link',
            [('x', pts[:, 0]), ('y', pts[:, 1]), ('z', pts[:, 2]), (field, inten)])
    t_img = KITTI_T0 - 5_000_000
    b.image('/kitti/camera_color_left/image_raw', t_img, 'camera_color_left', img, False)
    b.camera_info('/kitti/camera_color_left/camera_info', t_img, 'camera_color_left',
                  img.shape[1], img.shape[0], cal['P2'][:, :3], p=cal['P2'], r=cal['R0_rect'])
    b.write()
    return path


KITTI_REMAPS = ['/pc_scan:=/kitti/velo/pointcloud',
                '/rgb_data:=/kitti/camera_color_left/image_raw',
                '/rgb_data/camera_info:=/kitti/camera_color_left/camera_info']
