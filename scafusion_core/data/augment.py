"""Training-only random LiDAR augmentation with the matrix BEVFusion records (spec §3.11).

LiDAR (``GlobalRotScaleTrans`` + ``RandomFlip3D``): ``p' = F @ (s * (R(theta) @ p + t))`` with
the flip ``F`` (y -> -y and/or x -> -x); ``lidar_aug_matrix`` is that ``(4, 4)``. Boxes
``(M, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]`` get the same transform (yaw, velocity
included). All randomness comes from the ``numpy.random.Generator`` passed in.

The deterministic image resize / crop, box transform and range filters the deployed node also
uses live in :mod:`scafusion_core.data.transforms` (re-exported here for the training reader).
"""
from dataclasses import dataclass
from typing import Tuple

import numpy as np

from scafusion_core.data.transforms import (  # noqa: F401  (re-exported for the reader)
    augment_image, canonical_yaw, IMAGENET_MEAN, IMAGENET_STD, image_aug_matrix,
    image_aug_params, ImageAugConfig, normalize_image, range_mask_boxes, range_mask_points,
    transform_boxes)
from scafusion_core.geometry import points_in_box


@dataclass
class LidarAugConfig:
    rot_lim: Tuple[float, float] = (-0.78539816, 0.78539816)
    scale_lim: Tuple[float, float] = (0.9, 1.1)
    trans_std: float = 0.5
    flip: bool = True
    shuffle: bool = True


def lidar_aug_params(cfg: LidarAugConfig, rng):
    """Sample one ``lidar_aug_matrix`` ``(4, 4)`` (rotate, translate, scale, then flips)."""
    theta = float(rng.uniform(*cfg.rot_lim))
    scale = float(rng.uniform(*cfg.scale_lim))
    trans = rng.normal(0.0, cfg.trans_std, 3) if cfg.trans_std > 0 else np.zeros(3)
    c, s = np.cos(theta), np.sin(theta)
    a = np.eye(4)
    a[:3, :3] = scale * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    a[:3, 3] = scale * trans
    f = np.eye(4)
    if cfg.flip:
        if rng.random() < 0.5:
            f[1, 1] = -1.0  # horizontal BEV flip: y -> -y
        if rng.random() < 0.5:
            f[0, 0] = -1.0  # vertical BEV flip: x -> -x
    return f @ a


def augment_lidar(points, boxes, cfg: LidarAugConfig, rng):
    """Global rot/scale/trans + BEV flips (+ shuffle) of points ``(N, C)`` and boxes ``(M, 9)``.

    Returns ``(points, boxes, lidar_aug_matrix (4, 4), perm)``; ``perm`` is the shuffle
    (``points_out = transformed[perm]``).
    """
    m = lidar_aug_params(cfg, rng)
    pts = np.array(points, dtype=np.float32, copy=True)
    pts[:, :3] = (pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
    perm = rng.permutation(len(pts)) if cfg.shuffle else np.arange(len(pts))
    return pts[perm], transform_boxes(boxes, m), m, perm


#: Margin (m) added to each side of a box whose points :func:`drop_object_points` removes.
OBJECT_DROPOUT_MARGIN = 0.15


def drop_object_points(points, boxes, camera_seen, prob: float, rng,
                       margin: float = OBJECT_DROPOUT_MARGIN):
    """Remove the LiDAR points of some camera-seen boxes (per-object modality dropout).

    Each box with ``camera_seen`` loses, with probability ``prob``, every point inside it
    grown by ``margin`` on each side, in all merged sweeps: the head then sees objects that
    only the camera shows, as near the rover, where the lowest beams pass over small rocks.

    Args:
        points: ``(P, >= 3)`` in the LiDAR frame.
        boxes: ``(M, >= 7)`` ``[x, y, z, l, w, h, yaw, ...]``, gravity centre, same frame.
        camera_seen: ``(M,)`` bool.
        prob: in ``[0, 1]``.
        rng: ``numpy.random.Generator``.

    Returns:
        ``(P', C)`` the kept points (a new array when any box dropped, else ``points``).
    """
    if prob <= 0 or len(boxes) == 0:
        return points
    boxes = np.asarray(boxes, dtype=np.float64)
    chosen = np.asarray(camera_seen, bool) & (rng.random(len(boxes)) < prob)
    if not chosen.any():
        return points
    drop = np.zeros(len(points), bool)
    for b in boxes[chosen]:
        drop |= points_in_box(points, b[:3], np.asarray(b[3:6]) + 2 * margin, float(b[6]))
    return points[~drop]
