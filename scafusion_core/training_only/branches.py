"""The training-only parts of SCAFusion, held together so the deploy model can omit them."""
from typing import Dict, List, Optional

import torch
from torch import nn

from scafusion_core.models.losses import TrainingOutput
from scafusion_core.training_only.cam import ContrastiveAlignment
from scafusion_core.training_only.catb import CameraAuxBranch
from scafusion_core.training_only.depth_supervision import depth_loss


class TrainingBranches(nn.Module):
    """Contrastive Alignment Module, Camera Auxiliary Training Branch and depth supervision.

    Built only when training (never part of a deploy checkpoint). ``forward`` returns the
    weighted losses: ``loss/cam/align`` (CAM x ``cfg.cam.weight`` = 0.2),
    ``loss/catb/heatmap_task{i}``, ``loss/catb/bbox_task{i}`` (CATB x ``cfg.catb.weight`` =
    0.05) and, when ``cfg.depth_supervision.weight`` > 0 (no preset sets it),
    ``loss/depth/bce`` (:mod:`~scafusion_core.training_only.depth_supervision`).
    """

    def __init__(self, cfg):
        super().__init__()
        self.class_names = tuple(cfg.class_names)
        self.cam: Optional[ContrastiveAlignment] = (
            ContrastiveAlignment(cfg.cam) if cfg.use_cam else None)
        self.catb: Optional[CameraAuxBranch] = (
            CameraAuxBranch(cfg.catb) if cfg.use_catb else None)
        self.cam_weight = float(cfg.cam.weight)
        self.catb_weight = float(cfg.catb.weight)
        self.depth_weight = float(cfg.depth_supervision.weight)
        self.dbound = tuple(cfg.vtransform.dbound)

    def forward(self, intermediates: Dict[str, torch.Tensor], cam_bev: torch.Tensor,
                gt_boxes: List[torch.Tensor], gt_labels: List[torch.Tensor]
                ) -> TrainingOutput:
        """Losses of the training-only branches.

        Args:
            intermediates: ``img_feat (BN, C, fH, fW)``, ``depth_feat (BN, Cd, fH, fW)``,
                ``depth (B, N, D, fH, fW)`` and ``depth_image (B, N, 1, H, W)`` from the view
                transform.
            cam_bev: camera BEV ``(B, C_cam, X, Y)``, not detached (gradients reach the camera).
            gt_boxes: list of ``(M_b, 9)`` gravity-centre boxes.
            gt_labels: list of ``(M_b,)`` int64 labels.
        """
        losses = {}
        if self.cam is not None:
            raw = self.cam(intermediates['img_feat'], intermediates['depth_feat'])
            losses['loss/cam/align'] = raw * self.cam_weight
        if self.catb is not None:
            preds = self.catb(cam_bev)
            for name, value in self.catb.loss(preds, gt_boxes, gt_labels,
                                              self.class_names).items():
                # CameraAuxBranch.loss names 'heatmap/task0' -> 'loss/catb/heatmap_task0'
                losses['loss/catb/' + name.replace('/', '_')] = value * self.catb_weight
        if self.depth_weight > 0:
            losses['loss/depth/bce'] = self.depth_weight * depth_loss(
                intermediates['depth'], intermediates['depth_image'], self.dbound)
        return TrainingOutput(losses)
