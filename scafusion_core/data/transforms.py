"""Deterministic geometry of the sensor-to-batch path, shared by training and deployment.

Image (BEVFusion ``ImageAug3D``): resize by ``r``, crop a ``final_dim`` window at the bottom
(``bot_pct_lim``), optional horizontal flip and rotation (training only, from the
``numpy.random.Generator`` passed in); the ``img_aug_matrix`` ``(4, 4)`` maps original pixel
coordinates ``(u, v)`` to augmented ones: ``[u', v'] = M[:2, :2] @ [u, v] + M[:2, 3]``. At test
time ``r = mean(resize_lim)`` (or ``test_resize``), the crop is centred horizontally and there
is no flip / rotation, so the node and the dataset reader give the same image and matrix.

Boxes ``(M, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]`` under a similarity matrix
(:func:`transform_boxes`) and the point / box range filters.

The training-only random LiDAR augmentation is :mod:`scafusion_core.data.augment`.
"""
from dataclasses import dataclass
from typing import Optional, Tuple

import cv2
import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ImageAugConfig:
    final_dim: Tuple[int, int] = (256, 704)  # (H, W) after augmentation
    resize_lim: Tuple[float, float] = (0.38, 0.55)  # train range; test uses the mean
    bot_pct_lim: Tuple[float, float] = (0.0, 0.0)
    rot_lim: Tuple[float, float] = (-5.4, 5.4)  # degrees (train)
    rand_flip: bool = True  # (train)
    test_resize: Optional[float] = None  # None: mean(resize_lim); nuScenes test uses 0.48


def image_aug_params(width, height, cfg: ImageAugConfig, train, rng=None):
    """Sample (train) or fix (test) ``resize, resize_dims, crop, flip, rotate`` for one image."""
    fh, fw = cfg.final_dim
    if train:
        resize = float(rng.uniform(*cfg.resize_lim))
    else:
        resize = cfg.test_resize if cfg.test_resize is not None else float(np.mean(
            cfg.resize_lim))
    nw, nh = int(width * resize), int(height * resize)
    if train:
        crop_h = int((1 - rng.uniform(*cfg.bot_pct_lim)) * nh) - fh
        crop_w = int(rng.uniform(0, max(0, nw - fw)))
        flip = bool(cfg.rand_flip and rng.integers(0, 2))
        rotate = float(rng.uniform(*cfg.rot_lim))
    else:
        crop_h = int((1 - np.mean(cfg.bot_pct_lim)) * nh) - fh
        crop_w = int(max(0, nw - fw) / 2)
        flip, rotate = False, 0.0
    return resize, (nw, nh), (crop_w, crop_h, crop_w + fw, crop_h + fh), flip, rotate


def image_aug_matrix(resize, crop, flip, rotate):
    """``(4, 4)`` img_aug_matrix of BEVFusion's resize -> crop -> flip -> rotate chain."""
    rot = np.eye(2) * resize
    tran = -np.array(crop[:2], float)
    if flip:
        a = np.array([[-1.0, 0.0], [0.0, 1.0]])
        rot, tran = a @ rot, a @ tran + np.array([crop[2] - crop[0], 0.0])
    th = rotate / 180 * np.pi
    a = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    b = np.array([crop[2] - crop[0], crop[3] - crop[1]], float) / 2
    b = a @ -b + b
    rot, tran = a @ rot, a @ tran + b
    m = np.eye(4)
    m[:2, :2] = rot
    m[:2, 3] = tran
    return m


def augment_image(img, cfg: ImageAugConfig, train=False, rng=None):
    """Augment an ``(H, W, 3)`` uint8 image; return ``(img (fH, fW, 3), img_aug_matrix (4, 4))``.

    The image is resized with area interpolation to the rounded size, then the crop, flip and
    rotation are one affine warp with exactly the matrix returned (relative to the resized
    image), so the matrix maps original pixels to augmented pixels.
    """
    h, w = img.shape[:2]
    resize, dims, crop, flip, rotate = image_aug_params(w, h, cfg, train, rng)
    m = image_aug_matrix(resize, crop, flip, rotate)
    small = cv2.resize(img, dims, interpolation=cv2.INTER_AREA if resize < 1 else
                       cv2.INTER_LINEAR)
    sx, sy = dims[0] / w, dims[1] / h  # actual scales after rounding
    # m maps original -> augmented; the warp maps resized -> augmented
    to_orig = np.diag([1.0 / sx, 1.0 / sy])
    aff = np.concatenate([m[:2, :2] @ to_orig, m[:2, 3:4]], 1)
    fh, fw = cfg.final_dim
    out = cv2.warpAffine(small, aff, (fw, fh), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, m


def normalize_image(img):
    """``(H, W, 3)`` uint8 RGB -> ``(3, H, W)`` float32 tensor, ImageNet mean/std."""
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std


def _wrap(yaw):
    return (yaw + np.pi) % (2 * np.pi) - np.pi


def canonical_yaw(boxes, half_turn):
    """Return ``boxes`` with the yaw of the rows in ``half_turn`` wrapped to ``[-pi/2, pi/2)``.

    ``boxes`` ``(M, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]``; ``half_turn`` ``(M,)`` bool: boxes
    that look the same after a 180-degree turn (yaw modulo pi). Velocities are world vectors
    in the LiDAR frame, so they do not change. Returns a new array.
    """
    out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 9)
    m = np.asarray(half_turn, bool).reshape(-1)
    out[m, 6] = (out[m, 6] + np.pi / 2) % np.pi - np.pi / 2
    return out


def transform_boxes(boxes, matrix):
    """Apply a similarity ``matrix`` (4, 4) (rotation about z, uniform scale, flips) to boxes.

    ``boxes`` ``(M, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]``; returns a new array.
    """
    b = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 9)
    if len(b) == 0:
        return b
    lin = matrix[:3, :3]
    scale = abs(np.linalg.det(lin)) ** (1.0 / 3.0)
    b[:, :3] = b[:, :3] @ lin.T + matrix[:3, 3]
    b[:, 3:6] *= scale
    head = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], 1) @ lin[:2, :2].T
    b[:, 6] = _wrap(np.arctan2(head[:, 1], head[:, 0]))
    b[:, 7:9] = b[:, 7:9] @ lin[:2, :2].T
    return b


def range_mask_points(points, pcr):
    """Mask of points inside ``pcr`` = ``[x0, y0, z0, x1, y1, z1]`` (half-open)."""
    p = points
    return ((p[:, 0] >= pcr[0]) & (p[:, 0] < pcr[3]) & (p[:, 1] >= pcr[1]) & (p[:, 1] < pcr[4])
            & (p[:, 2] >= pcr[2]) & (p[:, 2] < pcr[5]))


def range_mask_boxes(boxes, pcr):
    """Mask of boxes whose BEV centre lies inside ``pcr`` (mmdet3d ``ObjectRangeFilter``)."""
    b = np.asarray(boxes).reshape(-1, 9)
    return (b[:, 0] > pcr[0]) & (b[:, 0] < pcr[3]) & (b[:, 1] > pcr[1]) & (b[:, 1] < pcr[4])
