"""Quaternion and rigid-transform helpers (numpy, float64).

Quaternions are nuScenes / pyquaternion order ``[w, x, y, z]`` unless a name says ``xyzw``
(ROS message order). A transform ``T_a_b`` is a ``(4, 4)`` matrix mapping points in frame
``b`` to frame ``a``.
"""
import numpy as np


def quat_normalize(q):
    """Return ``q`` (4,) scaled to unit norm, with a non-negative ``w``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_to_rot(q):
    """Rotation matrix ``(3, 3)`` of a ``[w, x, y, z]`` quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(r):
    """``[w, x, y, z]`` quaternion (``w >= 0``) of a rotation matrix ``(3, 3)``."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def xyzw_to_wxyz(q):
    """Reorder a ROS ``[x, y, z, w]`` quaternion to ``[w, x, y, z]``."""
    x, y, z, w = q
    return np.array([w, x, y, z], dtype=np.float64)


def yaw_to_quat(yaw):
    """``[w, x, y, z]`` of a rotation by ``yaw`` about +z."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def rot_to_yaw(r):
    """Heading (rad) of the rotated +x axis projected onto the xy plane."""
    r = np.asarray(r)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def slerp(q0, q1, a):
    """Spherical interpolation between unit quaternions at fraction ``a`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        return quat_normalize(q0 + a * (q1 - q0))
    th = np.arccos(np.clip(d, -1.0, 1.0))
    return quat_normalize((np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th))


def transform_matrix(translation, rotation_wxyz):
    """``(4, 4)`` matrix of a translation (3,) and a ``[w, x, y, z]`` rotation."""
    t = np.eye(4)
    t[:3, :3] = quat_to_rot(rotation_wxyz)
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def matrix_to_tq(t):
    """Split a ``(4, 4)`` rigid transform into (translation list, ``[w,x,y,z]`` list)."""
    return [float(v) for v in t[:3, 3]], [float(v) for v in rot_to_quat(t[:3, :3])]


def inv_transform(t):
    """Inverse of a rigid ``(4, 4)`` transform."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def interpolate_pose(stamps, translations, quats, t):
    """Pose at time ``t`` by lerp (translation) and slerp (rotation) of a sorted track.

    ``stamps`` (K,) sorted, ``translations`` (K, 3), ``quats`` (K, 4) ``[w,x,y,z]``. Times outside
    the track are clamped to its ends. Returns ``(translation (3,), quat (4,))``.
    """
    stamps = np.asarray(stamps)
    if t <= stamps[0]:
        return np.array(translations[0], float), quat_normalize(quats[0])
    if t >= stamps[-1]:
        return np.array(translations[-1], float), quat_normalize(quats[-1])
    i = int(np.searchsorted(stamps, t, side='right'))
    t0, t1 = stamps[i - 1], stamps[i]
    a = 0.0 if t1 == t0 else float(t - t0) / float(t1 - t0)
    tr = (1 - a) * np.asarray(translations[i - 1], float) + a * np.asarray(translations[i], float)
    return tr, slerp(quats[i - 1], quats[i], a)


def points_in_box(points, center, size_lwh, yaw):
    """Boolean mask ``(N,)`` of ``points`` (N, >=3) inside an upright box (gravity centre)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points)[:, :3] - np.asarray(center)[None]
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    l, w, h = size_lwh
    return (np.abs(lx) <= l / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)
