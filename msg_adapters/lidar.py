"""``sensor_msgs/PointCloud2`` -> the detector's LiDAR points (node, replay and bag2nus).

:func:`decode_cloud` is the one decoding of a cloud into model points: ``(P, 4)`` float32
``[x, y, z, intensity]`` (+ optional extra columns), non-finite x/y/z rows dropped, a
non-finite intensity set to 0, ``intensity = intensity_field * intensity_scale`` (0 when the
field is absent). It reads through :func:`msg_adapters.pointcloud2.read_points`.
"""
from typing import List, Sequence, Tuple

import numpy as np

from msg_adapters.backend import header_stamp_ns
from msg_adapters.pointcloud2 import field_names, read_points


def decode_cloud(msg, intensity_field: str = 'intensity', intensity_scale: float = 1.0,
                 extra_fields: Sequence[str] = ()) -> Tuple[int, str, np.ndarray, List[str]]:
    """Decode a cloud to ``(stamp_ns, frame_id, points (P, 4 + k) float32, field names)``.

    ValueError when unusable (no valid stamp; ``x``, ``y`` or ``z`` missing or not a single
    ``count`` 1 field). ``extra_fields`` (e.g. ``('ring',)``) are appended after the
    intensity, 0 where the cloud lacks them.
    """
    stamp = header_stamp_ns(msg)
    names = field_names(msg)
    for c in ('x', 'y', 'z'):
        if c not in names:
            multi = f'{c}_0' in names
            raise ValueError(f'PointCloud2: field {c!r} ' + (
                'has count > 1 (expected a single value per point)' if multi else 'missing'))
    fld = intensity_field
    has_i = bool(fld) and fld in names
    extra = [f for f in extra_fields if f in names]
    cols = ('x', 'y', 'z') + ((fld,) if has_i else ()) + tuple(extra)
    raw = read_points(msg, cols, remove_nans=True)
    if has_i and not extra_fields:
        pts = raw if raw.flags.writeable else raw.copy()   # read_points returns a new array
    else:
        pts = np.zeros((len(raw), 4 + len(extra_fields)), np.float32)
        pts[:, :3 + int(has_i)] = raw[:, :3 + int(has_i)]
        j = 3 + int(has_i)
        for k, f in enumerate(extra_fields):
            if f in extra:
                pts[:, 4 + k] = raw[:, j]
                j += 1
    if has_i and len(pts):
        if intensity_scale != 1.0:
            pts[:, 3] *= np.float32(intensity_scale)
        inten = pts[:, 3]
        if not np.isfinite(inten).all():
            inten[~np.isfinite(inten)] = 0.0
    return stamp, str(msg.header.frame_id) or 'lidar', pts, names
