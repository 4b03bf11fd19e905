"""Hungarian one-to-one assignment of TransFusion proposals to GT boxes.

Cost = FocalLossCost (w 0.15, alpha 0.25, gamma 2) + BBoxBEVL1Cost (xy normalised by the
point-cloud range, w 0.25) + IoU3DCost (-IoU3D, w 0.25), solved with
``scipy.optimize.linear_sum_assignment`` (spec 3.9; mmdet3d ``HungarianAssigner3D``).
"""
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
from scipy.optimize import linear_sum_assignment
import torch

from .iou3d import iou3d


@dataclass
class HungarianAssignerConfig:
    cls_weight: float = 0.15
    cls_alpha: float = 0.25
    cls_gamma: float = 2.0
    reg_weight: float = 0.25
    iou_weight: float = 0.25
    point_cloud_range: List[float] = field(
        default_factory=lambda: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0])


@dataclass
class AssignResult:
    """Result for one sample.

    ``assigned_gt_inds`` ``(P,)``: 0 = background, ``j + 1`` = matched to GT ``j``;
    ``max_overlaps`` ``(P,)``: IoU3D with the matched GT (0 elsewhere);
    ``labels`` ``(P,)``: matched GT label or -1.
    """

    num_gts: int
    assigned_gt_inds: torch.Tensor
    max_overlaps: torch.Tensor
    labels: torch.Tensor

    @property
    def pos_inds(self) -> torch.Tensor:
        """Return the indices of the matched proposals."""
        return torch.nonzero(self.assigned_gt_inds > 0, as_tuple=False).squeeze(-1)

    @property
    def pos_assigned_gt_inds(self) -> torch.Tensor:
        """Return the GT index of each positive, aligned with ``pos_inds``."""
        return self.assigned_gt_inds[self.pos_inds] - 1


def focal_loss_cost(cls_logits: torch.Tensor, gt_labels: torch.Tensor, weight: float = 0.15,
                    alpha: float = 0.25, gamma: float = 2.0,
                    eps: float = 1e-12) -> torch.Tensor:
    """Focal classification cost ``(P, M)`` from logits ``(P, C)`` and labels ``(M,)``."""
    prob = cls_logits.sigmoid()
    neg = -(1 - prob + eps).log() * (1 - alpha) * prob.pow(gamma)
    pos = -(prob + eps).log() * alpha * (1 - prob).pow(gamma)
    return (pos[:, gt_labels] - neg[:, gt_labels]) * weight


def bbox_bev_l1_cost(bboxes: torch.Tensor, gt_bboxes: torch.Tensor,
                     point_cloud_range: List[float], weight: float = 0.25) -> torch.Tensor:
    """L1 distance ``(P, M)`` of the xy centres normalised by the point-cloud range."""
    start = bboxes.new_tensor(point_cloud_range[0:2])
    size = bboxes.new_tensor(point_cloud_range[3:5]) - start
    a = (bboxes[:, :2] - start) / size
    b = (gt_bboxes[:, :2].to(bboxes.dtype) - start) / size
    return torch.cdist(a, b, p=1) * weight


class HungarianAssigner3D:
    """Hungarian matcher (no parameters; not an ``nn.Module``)."""

    def __init__(self, cfg: Optional[HungarianAssignerConfig] = None):
        self.cfg = cfg or HungarianAssignerConfig()

    def assign(self, bboxes: torch.Tensor, gt_bboxes: torch.Tensor, gt_labels: torch.Tensor,
               cls_logits: torch.Tensor) -> AssignResult:
        """Match proposals to GT.

        Args:
            bboxes: ``(P, >=7)`` decoded proposals, bottom-centre.
            gt_bboxes: ``(M, >=7)`` GT, bottom-centre.
            gt_labels: ``(M,)`` int64.
            cls_logits: ``(P, C)`` classification logits of the proposals.

        Returns:
            The :class:`AssignResult`.
        """
        cfg = self.cfg
        num_gts, num_bboxes = gt_bboxes.shape[0], bboxes.shape[0]
        device = bboxes.device
        assigned = torch.zeros(num_bboxes, dtype=torch.long, device=device)
        labels = torch.full((num_bboxes,), -1, dtype=torch.long, device=device)
        overlaps = bboxes.new_zeros(num_bboxes)
        if num_gts == 0 or num_bboxes == 0:
            return AssignResult(num_gts, assigned, overlaps, labels)
        with torch.no_grad():
            bboxes = bboxes.detach()
            gt = gt_bboxes.detach().to(bboxes.dtype)
            cls_cost = focal_loss_cost(cls_logits.detach(), gt_labels, cfg.cls_weight,
                                       cfg.cls_alpha, cfg.cls_gamma)
            reg_cost = bbox_bev_l1_cost(bboxes, gt, cfg.point_cloud_range, cfg.reg_weight)
            iou = iou3d(bboxes[:, :7], gt[:, :7])
            cost = cls_cost + reg_cost - iou * cfg.iou_weight
            cost = torch.nan_to_num(cost, nan=1e6, posinf=1e6, neginf=-1e6)
        rows, cols = linear_sum_assignment(cost.cpu().double().numpy())
        rows_t = torch.from_numpy(np.asarray(rows, dtype=np.int64)).to(device)
        cols_t = torch.from_numpy(np.asarray(cols, dtype=np.int64)).to(device)
        assigned[rows_t] = cols_t + 1
        labels[rows_t] = gt_labels[cols_t].long()
        overlaps[rows_t] = iou[rows_t, cols_t].to(overlaps.dtype)
        return AssignResult(num_gts, assigned, overlaps, labels)
