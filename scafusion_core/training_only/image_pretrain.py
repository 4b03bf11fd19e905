"""Camera-stream pretraining on image-plane targets (``scafusion train --stage image``).

Not part of the spec's SCAFusion or BEVFusion recipes, which start the Swin-T from ImageNet
weights. None can be downloaded here: the lunar-lite Swin was trained from random weights for
600 iterations in stage 1 and then frozen under Mona, and on LiDAR-stripped frames the camera
path of every model trained that way detects no rock (``docs/detection_quality.md``). This
stage gives the camera backbone a dense, direct signal of its own, as CenterNet / FCOS3D-style
perspective heads do for monocular 3D detectors, at a fraction of a detector iteration's cost
(no view transform, no LiDAR branch, no BEV):

- :class:`PerspectiveHead` on the neck feature ``(B*N, C, fH, fW)`` (stride ``s`` pixels):
  per-class centre heatmaps ``(B*N, K, fH, fW)`` and the camera-frame log-depth of the centre
  ``(B*N, 1, fH, fW)``.
- Targets (:func:`perspective_targets`): each GT box's gravity centre, projected through the
  batch's own ``lidar2image`` and ``img_aug_matrix`` (after undoing ``lidar_aug_matrix``, as
  the view transform's depth image does), a Gaussian peak at its feature cell with the
  CornerNet radius of the box's projected extent. Boxes behind the camera, outside the image
  or flagged not camera-visible (``gt_camera_visible``: fewer than the GT filter's minimum
  visible pixels; absent = visible) draw nothing.
- Losses (:meth:`PerspectiveHead.loss`): Gaussian focal loss on the heatmaps (averaged over
  the peaks) and L1 on the log-depth at the peaks, as ``loss/perspective/heatmap`` and
  ``loss/perspective/depth``.

:class:`ImagePretrainer` holds ``backbone``, ``neck`` and ``perspective_head`` under the
detector's own key names, so its checkpoint initialises a detector with
``--pretrained-swin`` (the Swin) or ``--load-from`` (Swin and neck); the head is training-only
and never part of a deploy checkpoint.
"""
from dataclasses import dataclass
import math
from typing import Dict, Optional, Sequence

import torch
from torch import nn

from scafusion_core.models.backbone import SwinTransformer
from scafusion_core.models.losses import TrainingOutput, gaussian_focal_loss
from scafusion_core.models.neck import GeneralizedLSSFPN
from scafusion_core.models.target_utils import (clip_sigmoid, draw_heatmap_gaussian,
                                                gaussian_radius)

# the 8 corners of a unit box around its gravity centre, (8, 3)
_UNIT_CORNERS = torch.tensor([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5)
                              for z in (-0.5, 0.5)])


@dataclass
class PerspectiveConfig:
    """``in_channels``: the neck's output channels; ``stride``: image pixels per feature cell.

    ``min_overlap``: CornerNet radius parameter (CenterNet's 0.7); ``min_radius`` cells;
    ``depth_weight``: scale of the log-depth L1 against the heatmap loss.
    """

    in_channels: int = 64
    num_classes: int = 2
    hidden_channels: int = 64
    stride: int = 8
    min_overlap: float = 0.7
    min_radius: int = 0
    depth_weight: float = 1.0
    min_depth: float = 0.5


def project_boxes(boxes: torch.Tensor, lidar2image: torch.Tensor, img_aug_matrix: torch.Tensor,
                  lidar_aug_matrix: Optional[torch.Tensor]) -> torch.Tensor:
    """Project gravity-centre boxes into every camera of one sample.

    Args:
        boxes: ``(M, >= 7)`` ``[x, y, z, l, w, h, yaw, ...]`` in the augmented LiDAR frame.
        lidar2image, img_aug_matrix: ``(N, 4, 4)``.
        lidar_aug_matrix: ``(4, 4)`` or None (identity).

    Returns:
        ``(N, M, 9, 3)``: per camera and box, the centre then the 8 corners as augmented-image
        ``(u, v, z)`` (column, row, camera-frame depth; ``u, v`` meaningless where ``z <= 0``).
    """
    b = boxes.to(lidar2image.dtype)
    m = b.shape[0]
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    rot = torch.zeros(m, 3, 3, dtype=b.dtype, device=b.device)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
    rot[:, 2, 2] = 1.0
    unit = _UNIT_CORNERS.to(b)
    corners = (unit[None] * b[:, None, 3:6]) @ rot.transpose(1, 2) + b[:, None, :3]
    pts = torch.cat([b[:, None, :3], corners], 1).reshape(-1, 3)       # (M*9, 3)
    if lidar_aug_matrix is not None:
        la = lidar_aug_matrix.to(b)
        pts = (pts - la[:3, 3]) @ torch.inverse(la[:3, :3]).T
    cam = pts @ lidar2image[:, :3, :3].transpose(1, 2) + lidar2image[:, None, :3, 3]
    z = cam[..., 2]
    zc = z.clamp(min=1e-5)
    uvz = torch.stack([cam[..., 0] / zc, cam[..., 1] / zc, z], -1)
    uvz = uvz @ img_aug_matrix[:, :3, :3].transpose(1, 2) + img_aug_matrix[:, None, :3, 3]
    uvz[..., 2] = z  # the augmentation is 2-D: keep the camera depth itself
    return uvz.reshape(lidar2image.shape[0], m, 9, 3)


def perspective_targets(batch: Dict, feature_size: Sequence[int], cfg: PerspectiveConfig):
    """Heatmaps ``(B*N, K, fH, fW)``, log-depth targets ``(B*N, 1, fH, fW)`` and peak mask.

    Reads ``gt_boxes`` / ``gt_labels`` (lists of B), ``lidar2image`` / ``img_aug_matrix``
    ``(B, N, 4, 4)``, optional ``lidar_aug_matrix`` ``(B, 4, 4)``, ``camera_mask`` ``(B, N)``
    and ``gt_camera_visible`` (list of B ``(M_b,)`` bool). Where two boxes share a peak cell
    the nearer one's depth is kept.
    """
    l2i = batch['lidar2image']
    ia = batch['img_aug_matrix']
    b, n = l2i.shape[:2]
    fh, fw = int(feature_size[0]), int(feature_size[1])
    heat = torch.zeros(b * n, cfg.num_classes, fh, fw)
    depth = torch.zeros(b * n, 1, fh, fw)
    peak = torch.zeros(b * n, 1, fh, fw, dtype=torch.bool)
    mask = batch.get('camera_mask')
    visible = batch.get('gt_camera_visible')
    la = batch.get('lidar_aug_matrix')
    s = float(cfg.stride)
    for bi in range(b):
        boxes = batch['gt_boxes'][bi]
        if boxes.shape[0] == 0:
            continue
        labels = batch['gt_labels'][bi]
        vis = (visible[bi].bool() if visible is not None
               else torch.ones(boxes.shape[0], dtype=torch.bool))
        uvz = project_boxes(boxes.double(), l2i[bi].double(), ia[bi].double(),
                            None if la is None else la[bi].double())
        for ci in range(n):
            if mask is not None and float(mask[bi, ci]) < 0.5:
                continue
            k = bi * n + ci
            # nearest first, so that a far box sharing a cell does not overwrite its depth
            order = torch.argsort(uvz[ci, :, 0, 2], descending=True)
            for j in order.tolist():
                u, v, z = (float(t) for t in uvz[ci, j, 0])
                if not vis[j] or z < cfg.min_depth:
                    continue
                cx, cy = int(math.floor(u / s)), int(math.floor(v / s))
                if not (0 <= cx < fw and 0 <= cy < fh):
                    continue
                corners = uvz[ci, j, 1:]
                if bool((corners[:, 2] > cfg.min_depth).all()):
                    w_cells = float(corners[:, 0].max() - corners[:, 0].min()) / s
                    h_cells = float(corners[:, 1].max() - corners[:, 1].min()) / s
                else:  # a box straddling the image plane: its centre's cell only
                    w_cells = h_cells = 1.0
                radius = max(cfg.min_radius, int(gaussian_radius((h_cells, w_cells),
                                                                 cfg.min_overlap)))
                draw_heatmap_gaussian(heat[k, int(labels[j])], (cx, cy), radius)
                depth[k, 0, cy, cx] = math.log(z)
                peak[k, 0, cy, cx] = True
    return heat, depth, peak


class PerspectiveHead(nn.Module):
    """Centre heatmaps and centre log-depth on the neck feature (training only)."""

    def __init__(self, cfg: PerspectiveConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.hidden_channels
        self.shared = nn.Sequential(
            nn.Conv2d(cfg.in_channels, c, 3, padding=1, bias=False), nn.BatchNorm2d(c),
            nn.ReLU(inplace=True))
        self.heatmap = nn.Conv2d(c, cfg.num_classes, 1)
        self.depth = nn.Conv2d(c, 1, 1)
        nn.init.constant_(self.heatmap.bias, -2.19)  # CenterNet's prior of 0.1

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``(B*N, C, fH, fW)`` -> ``heatmap (B*N, K, fH, fW)`` logits, ``depth (B*N, 1, ..)``."""
        y = self.shared(x)
        return {'heatmap': self.heatmap(y), 'depth': self.depth(y)}

    def loss(self, preds: Dict[str, torch.Tensor], batch: Dict, targets=None) -> TrainingOutput:
        """Unit-weighted heatmap and depth losses, and the number of peaks as a statistic.

        ``targets``: :func:`perspective_targets` of ``batch`` if the caller has them already.
        """
        if targets is None:
            targets = perspective_targets(batch, preds['heatmap'].shape[-2:], self.cfg)
        heat, depth, peak = targets
        dev = preds['heatmap'].device
        heat, depth, peak = heat.to(dev), depth.to(dev), peak.to(dev)
        n_peaks = float(peak.sum())
        hm = gaussian_focal_loss(clip_sigmoid(preds['heatmap'].float()), heat,
                                 avg_factor=max(n_peaks, 1.0))
        if n_peaks > 0:
            err = (preds['depth'].float() - depth).abs()[peak]
            d = err.sum() / n_peaks
        else:
            d = preds['depth'].sum() * 0.0
        return TrainingOutput(
            {'loss/perspective/heatmap': hm,
             'loss/perspective/depth': d * self.cfg.depth_weight},
            {'perspective/peaks': torch.tensor(n_peaks)})


class ImagePretrainer(nn.Module):
    """The detector's camera stream (Swin, neck) with a :class:`PerspectiveHead` on top.

    Args:
        backbone_cfg, neck_cfg: the detector config's ``backbone`` / ``neck`` (Mona off).
        head_cfg: the perspective head.
    """

    def __init__(self, backbone_cfg, neck_cfg, head_cfg: PerspectiveConfig):
        super().__init__()
        self.backbone = SwinTransformer(backbone_cfg)
        self.neck = GeneralizedLSSFPN(neck_cfg)
        self.perspective_head = PerspectiveHead(head_cfg)

    def forward(self, batch: Dict) -> TrainingOutput:
        """Training forward on a collated batch (``img (B, N, 3, H, W)``, GT, matrices)."""
        img = batch['img']
        x = self.neck(self.backbone(img.flatten(0, 1)))[0]          # (B*N, C, fH, fW)
        return self.perspective_head.loss(self.perspective_head(x), batch)


def perspective_config(cfg) -> PerspectiveConfig:
    """Return the perspective head of a detector config (neck channels, classes, stride)."""
    ih = int(cfg.vtransform.image_size[0])
    fh = int(cfg.vtransform.feature_size[0])
    return PerspectiveConfig(in_channels=int(cfg.neck.out_channels),
                             num_classes=len(cfg.class_names), stride=ih // fh)
