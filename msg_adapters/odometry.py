"""``nav_msgs/Odometry`` -> poses, and the quaternion helpers of the adapters.

Pose tracking over time (bounded, interpolating) is the core's
:class:`scafusion_core.data.frames.PoseTrack`, fed with :func:`odometry_to_tq`.
"""
from dataclasses import dataclass

import numpy as np

from msg_adapters.backend import stamp_to_ns


@dataclass
class OdomSample:
    """One odometry message as numpy.

    Attributes:
        stamp_ns: header stamp (ns). frame_id / child_frame_id: pose and twist frames.
        pose: (4, 4) float64 pose of ``child_frame_id`` in ``frame_id`` (unit quaternion).
        twist: (6,) ``[vx, vy, vz, wx, wy, wz]`` in ``child_frame_id``.
        pose_covariance, twist_covariance: (6, 6).
    """

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    pose: np.ndarray
    twist: np.ndarray
    pose_covariance: np.ndarray
    twist_covariance: np.ndarray


def quat_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of a quaternion ``(x, y, z, w)`` (normalised first)."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f'quaternion {q.tolist()} is zero or non-finite')
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(R) -> np.ndarray:
    """Return the unit quaternion ``(x, y, z, w)`` (w >= 0) of a (3, 3) rotation."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``(x, y, z, w)`` (shortest path)."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(min(d, 1.0))
    s = np.sin(th)
    return (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / s


def odometry_to_pose(msg) -> OdomSample:
    """Parse an Odometry; ValueError on non-finite values or a zero quaternion."""
    try:
        p = msg.pose.pose.position
        o = msg.pose.pose.orientation
        tl, ta = msg.twist.twist.linear, msg.twist.twist.angular
        pos = np.array([p.x, p.y, p.z], np.float64)
        q = np.array([o.x, o.y, o.z, o.w], np.float64)
        twist = np.array([tl.x, tl.y, tl.z, ta.x, ta.y, ta.z], np.float64)
        pc = np.asarray(msg.pose.covariance, np.float64).reshape(-1)
        tc = np.asarray(msg.twist.covariance, np.float64).reshape(-1)
        stamp = stamp_to_ns(msg.header.stamp)
        frame, child = str(msg.header.frame_id), str(msg.child_frame_id)
    except AttributeError as e:
        raise ValueError(f'Odometry: not an Odometry message ({e})') from None
    for name, a in (('position', pos), ('orientation', q), ('twist', twist),
                    ('pose covariance', pc), ('twist covariance', tc)):
        if not np.isfinite(a).all():
            raise ValueError(f'Odometry: non-finite {name}')
    if pc.size != 36 or tc.size != 36:
        raise ValueError('Odometry: covariances must have 36 values')
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = pos
    return OdomSample(stamp, frame, child, T, twist, pc.reshape(6, 6).copy(),
                      tc.reshape(6, 6).copy())


def odometry_to_tq(msg):
    """``(stamp_ns, translation (3,), quaternion [w, x, y, z] (4,))`` of an Odometry.

    The pose as the message carries it (the quaternion is not renormalised), for the core's
    pose tracks (:class:`scafusion_core.data.frames.PoseTrack`, the ``ego_pose`` table of
    bag2nus). ValueError as :func:`odometry_to_pose`.
    """
    odometry_to_pose(msg)   # validates every field
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return (stamp_to_ns(msg.header.stamp), np.array([p.x, p.y, p.z], np.float64),
            np.array([o.w, o.x, o.y, o.z], np.float64))
