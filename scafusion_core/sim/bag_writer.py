"""rosbag2 (metadata v9) writer for the simulator, building rosbags Jazzy messages directly.

QoS offered in the metadata, as the real drivers would: ``/pc_scan`` and ``/odom`` reliable
(velodyne / wheel-odometry drivers use the default reliable profile), ``/rgb_data`` and its
``camera_info`` best_effort (sensor-data profile of camera drivers), ``/tf_static`` reliable +
transient_local depth 1, ``/ground_truth/markers`` reliable.
"""
import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

from scafusion_core.sim.geom import quat_from_matrix

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
_ZT = QosTime(0, 0)
# "infinite" duration as rosbag2 writes it
_INF = QosTime(9223372036, 854775807)


def qos(reliable=True, transient=False, depth=10):
    """Return one offered QoS profile."""
    return Qos(QosHistory.KEEP_LAST, depth,
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient else QosDurability.VOLATILE,
               _INF, _INF, QosLiveliness.AUTOMATIC, _INF, False)


def header(t_ns, frame):
    """Return a ``std_msgs/Header``."""
    return T['std_msgs/msg/Header'](
        stamp=T['builtin_interfaces/msg/Time'](sec=int(t_ns // 1_000_000_000),
                                               nanosec=int(t_ns % 1_000_000_000)),
        frame_id=frame)


POINT_DTYPE = np.dtype({'names': ['x', 'y', 'z', 'intensity', 'ring', 'time'],
                        'formats': ['<f4', '<f4', '<f4', '<f4', '<u2', '<f4'],
                        'offsets': [0, 4, 8, 12, 16, 20], 'itemsize': 24})


def pointcloud2(t_ns, frame, scan):
    """Return a ``sensor_msgs/PointCloud2`` (x y z intensity f4, ring u2, time f4; step 24)."""
    n = len(scan['xyz'])
    arr = np.zeros(n, POINT_DTYPE)
    arr['x'], arr['y'], arr['z'] = scan['xyz'].T
    arr['intensity'] = scan['intensity']
    arr['ring'] = scan['ring']
    arr['time'] = scan['time']
    pf = T['sensor_msgs/msg/PointField']
    fields = [pf(name='x', offset=0, datatype=7, count=1),
              pf(name='y', offset=4, datatype=7, count=1),
              pf(name='z', offset=8, datatype=7, count=1),
              pf(name='intensity', offset=12, datatype=7, count=1),
              pf(name='ring', offset=16, datatype=4, count=1),
              pf(name='time', offset=20, datatype=7, count=1)]
    return T['sensor_msgs/msg/PointCloud2'](
        header=header(t_ns, frame), height=1, width=n, fields=fields, is_bigendian=False,
        point_step=24, row_step=24 * n, data=arr.view(np.uint8).reshape(-1), is_dense=True)


def image(t_ns, frame, rgb):
    """Return a ``sensor_msgs/Image`` rgb8."""
    h, w = rgb.shape[:2]
    return T['sensor_msgs/msg/Image'](header=header(t_ns, frame), height=h, width=w,
                                      encoding='rgb8', is_bigendian=0, step=w * 3,
                                      data=np.ascontiguousarray(rgb).reshape(-1))


def compressed_image(t_ns, frame, rgb, quality=90):
    """Return a ``sensor_msgs/CompressedImage`` (jpeg, transport-style format string)."""
    import cv2
    ok, buf = cv2.imencode('.jpg', rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return T['sensor_msgs/msg/CompressedImage'](header=header(t_ns, frame),
                                                format='rgb8; jpeg compressed bgr8',
                                                data=np.frombuffer(buf.tobytes(), np.uint8))


def camera_info(t_ns, frame, cam):
    """Return the ``sensor_msgs/CameraInfo`` of a ``Camera`` (plumb_bob, D = 0)."""
    k, d, r, p = cam.camera_info_arrays()
    roi = T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                do_rectify=False)
    return T['sensor_msgs/msg/CameraInfo'](header=header(t_ns, frame), height=cam.cfg.height,
                                           width=cam.cfg.width, distortion_model='plumb_bob',
                                           d=d, k=k, r=r, p=p, binning_x=0, binning_y=0, roi=roi)


def _pose(rot, pos):
    q = quat_from_matrix(rot)
    return T['geometry_msgs/msg/Pose'](
        position=T['geometry_msgs/msg/Point'](x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
        orientation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))


def _vec(v):
    return T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def odometry(t_ns, rot, pos, v, w, pose_cov, twist_cov):
    """Return a ``nav_msgs/Odometry`` odom -> base_link with twist in base_link."""
    return T['nav_msgs/msg/Odometry'](
        header=header(t_ns, 'odom'), child_frame_id='base_link',
        pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=_pose(rot, pos),
                                                       covariance=np.asarray(pose_cov, float)),
        twist=T['geometry_msgs/msg/TwistWithCovariance'](
            twist=T['geometry_msgs/msg/Twist'](linear=_vec([v, 0, 0]), angular=_vec([0, 0, w])),
            covariance=np.asarray(twist_cov, float)))


def tf_static(t_ns, transforms):
    """Return a ``tf2_msgs/TFMessage`` from ``[(parent, child, (4, 4))]``."""
    out = []
    for parent, child, m in transforms:
        q = quat_from_matrix(m[:3, :3])
        out.append(T['geometry_msgs/msg/TransformStamped'](
            header=header(t_ns, parent), child_frame_id=child,
            transform=T['geometry_msgs/msg/Transform'](
                translation=_vec(m[:3, 3]),
                rotation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))))
    return T['tf2_msgs/msg/TFMessage'](transforms=out)


_COLORS = {'meteor': (0.9, 0.5, 0.1, 0.6), 'platform': (0.1, 0.6, 0.9, 0.6)}


def markers(t_ns, frame, boxes):
    """Return a ``visualization_msgs/MarkerArray``: DELETEALL then one CUBE per GT box."""
    mk = T['visualization_msgs/msg/Marker']
    dur = T['builtin_interfaces/msg/Duration'](sec=0, nanosec=0)
    empty_tex = T['sensor_msgs/msg/CompressedImage'](header=header(0, ''), format='',
                                                     data=np.zeros(0, np.uint8))
    mesh = T['visualization_msgs/msg/MeshFile'](filename='', data=np.zeros(0, np.uint8))

    def base(i, typ, action, ns):
        return dict(header=header(t_ns, frame), ns=ns, id=i, type=typ, action=action,
                    lifetime=dur, frame_locked=False, points=[], colors=[], texture_resource='',
                    texture=empty_tex, uv_coordinates=[], text='', mesh_resource='',
                    mesh_file=mesh, mesh_use_embedded_materials=False)

    ident = _pose(np.eye(3), [0, 0, 0])
    zero = _vec([0, 0, 0])
    col = T['std_msgs/msg/ColorRGBA']
    out = [mk(pose=ident, scale=zero, color=col(r=0.0, g=0.0, b=0.0, a=0.0),
              **base(0, 3, 3, ''))]
    for i, b in enumerate(boxes):
        c, yaw = b['center'], b['yaw']
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        r, g, bl, a = _COLORS[b['class']]
        out.append(mk(pose=_pose(rz, c), scale=_vec(b['size']), color=col(r=r, g=g, b=bl, a=a),
                      **base(i, 1, 0, b['class'])))
    return T['visualization_msgs/msg/MarkerArray'](markers=out)


class BagWriter:
    """Thin wrapper over ``rosbags.rosbag2.Writer(version=9)`` with our topic table."""

    def __init__(self, path, storage='mcap', compressed=False):
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.compressed = compressed
        self.conns = {}

    def __enter__(self):
        """Open the bag and register the connections."""
        self.writer.open()
        img_type = ('sensor_msgs/msg/CompressedImage' if self.compressed
                    else 'sensor_msgs/msg/Image')
        table = [('/odom', 'nav_msgs/msg/Odometry', qos(True)),
                 ('/pc_scan', 'sensor_msgs/msg/PointCloud2', qos(True)),
                 ('/rgb_data', img_type, qos(False)),
                 ('/rgb_data/camera_info', 'sensor_msgs/msg/CameraInfo', qos(False)),
                 ('/tf_static', 'tf2_msgs/msg/TFMessage', qos(True, True, 1)),
                 ('/ground_truth/markers', 'visualization_msgs/msg/MarkerArray', qos(True))]
        for topic, typ, q in table:
            self.conns[topic] = self.writer.add_connection(topic, typ, typestore=TS,
                                                           offered_qos_profiles=[q])
        return self

    def write(self, topic, t_ns, msg):
        """Serialize and write ``msg`` on ``topic`` at bag time ``t_ns``."""
        self.writer.write(self.conns[topic], int(t_ns), TS.serialize_cdr(msg, msg.__msgtype__))

    def __exit__(self, *exc):
        """Close the bag."""
        self.writer.close()
        return False
