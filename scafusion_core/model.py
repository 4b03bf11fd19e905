"""SCAFusion: the whole detector, assembled from one module per stage.

``SCAFusion.forward`` reads like the paper's Fig. 1::

    images --Swin-T(+Mona)--> GeneralizedLSSFPN --DepthLSS (+LiDAR depth)--> camera BEV --+
    points --voxelize--> SparseEncoder -----------------------------------> LiDAR BEV ---+
        ConvFuser --> SCA --> SECOND --> SECONDFPN --> TransFusionHead --> 3D boxes
        (optional) PointScoreRefiner: rescore the boxes from the raw points around them

Training-only parts (the Contrastive Alignment Module on the LSS input and the Camera Auxiliary
Training Branch on the camera BEV) live in :mod:`scafusion_core.training_only` and are held in
``self.training_branches``; a deploy model (``build_training_branches=False``) never builds them.
"""
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

from scafusion_core.boxes import bottom_to_gravity
from scafusion_core.structures import Detections
from scafusion_core.config import SCAFusionConfig
from scafusion_core.models.attention import SectionAwareCoordAttention
from scafusion_core.models.backbone import SwinTransformer
from scafusion_core.models.bev_backbone import SECOND, SECONDFPN
from scafusion_core.models.camera_cache import CameraFeatureCache
from scafusion_core.models.fuser import ConvFuser
from scafusion_core.models.heads.point_refine import PointScoreRefiner
from scafusion_core.models.heads.transfusion import TransFusionHead
from scafusion_core.models.lidar_encoder import SparseEncoder
from scafusion_core.models.neck import GeneralizedLSSFPN
from scafusion_core.models.voxelize import Voxelization
from scafusion_core.models.vtransform import DepthLSSTransform
from scafusion_core.training_only.branches import TrainingBranches
from scafusion_core.training_only.depth_supervision import depth_input_keep
from scafusion_core.training_only.modality_dropout import (blank_images, lidar_keep,
                                                           lidar_targets_of_blanked)


class SCAFusion(nn.Module):
    """Camera + LiDAR BEV fusion detector with Mona, CAM, SCA and CATB switches.

    Args:
        cfg: the preset (see :mod:`scafusion_core.config`).
        build_training_branches: build CAM / CATB (if switched on). ``False`` for deployment.
    """

    def __init__(self, cfg: SCAFusionConfig, build_training_branches: bool = True):
        super().__init__()
        self.cfg = cfg
        # camera stream
        self.backbone = SwinTransformer(cfg.backbone)
        self.neck = GeneralizedLSSFPN(cfg.neck)
        self.vtransform = DepthLSSTransform(cfg.vtransform)
        # LiDAR stream
        self.voxelize = Voxelization(cfg.voxelize)
        self.lidar_encoder = SparseEncoder(cfg.lidar_encoder)
        # fusion and BEV trunk
        self.fuser = ConvFuser(cfg.fuser)
        self.attention = SectionAwareCoordAttention(cfg.sca) if cfg.use_sca else None
        self.bev_backbone = SECOND(cfg.second)
        self.bev_neck = SECONDFPN(cfg.second_fpn)
        self.head = TransFusionHead(cfg.head)
        # second stage, fitted after the detector (``scafusion refine``); eval only
        self.point_refiner: Optional[PointScoreRefiner] = None
        if cfg.point_refine is not None:
            self.point_refiner = PointScoreRefiner(cfg.point_refine, cfg.class_names)
        # training only (never part of a deploy checkpoint)
        self.training_branches: Optional[TrainingBranches] = None
        if build_training_branches and (cfg.use_cam or cfg.use_catb
                                        or cfg.depth_supervision.weight > 0):
            self.training_branches = TrainingBranches(cfg)
        if cfg.use_mona:
            self.backbone.freeze_non_mona()
        self.inference_prepared = False
        # deploy graph only (prepare_for_inference): neck features of the last images
        self.camera_cache: Optional[CameraFeatureCache] = None

    def prepare_for_inference(self) -> 'SCAFusion':
        """Turn this model into the lean deploy graph, in place; returns ``self``.

        Eval mode, no gradients, every BatchNorm folded into its conv / linear
        (:func:`~scafusion_core.models.fuse.fold_batchnorm`), the SparseEncoder's ReLUs and
        residual adds fused into its convolutions (:func:`~.models.fuse.fuse_sparse_relu`),
        and the camera stream's work reused across frames (:attr:`camera_cache`, a
        :class:`~.models.camera_cache.CameraFeatureCache`: the neck features of images equal to
        the last ones; a batch whose cameras are all masked skips the camera stream, see
        :meth:`forward`). Outputs equal the unprepared eval model's to float rounding; the state
        dict changes (BatchNorms gone, conv biases added), so a prepared model is never
        exported or trained again.
        """
        if not self.inference_prepared:
            from scafusion_core.models.fuse import fold_batchnorm, fuse_sparse_relu
            self.eval().requires_grad_(False)
            self.folded_batchnorms = fold_batchnorm(self)
            self.fused_sparse_relus = fuse_sparse_relu(self)
            self.camera_cache = CameraFeatureCache()
            self.inference_prepared = True
        return self

    def train(self, mode: bool = True) -> 'SCAFusion':
        """As :meth:`nn.Module.train`; a model prepared for inference cannot train."""
        if mode and getattr(self, 'inference_prepared', False):
            raise RuntimeError('this SCAFusion was prepared for inference (BatchNorms folded); '
                               'load the checkpoint again to train it')
        return super().train(mode)

    # ------------------------------------------------------------------ stages
    def extract_camera_features(self, img: torch.Tensor) -> torch.Tensor:
        """Images ``(B, N, 3, H, W)`` -> neck feature ``(B, N, C, fH, fW)``.

        In eval mode with a :attr:`camera_cache` (the deploy graph), images equal to the last
        call's return its features without running the Swin and the neck.
        """
        if self.camera_cache is not None and not self.training:
            return self.camera_cache.get(img, self.compute_camera_features)
        return self.compute_camera_features(img)

    def compute_camera_features(self, img: torch.Tensor) -> torch.Tensor:
        """Images ``(B, N, 3, H, W)`` -> neck feature ``(B, N, C, fH, fW)``, never cached."""
        b, n = img.shape[:2]
        x = self.backbone(img.flatten(0, 1))
        x = self.neck(x)[0]
        return x.view(b, n, *x.shape[1:])

    def extract_lidar_features(self, points: List[torch.Tensor]) -> torch.Tensor:
        """Points (list of ``(P_b, 5)``) -> LiDAR BEV ``(B, C_l, X, Y)``."""
        feats, coords, _ = self.voxelize(points)
        return self.lidar_encoder(feats, coords, len(points))

    def depth_input_keep(self, img_feat: torch.Tensor,
                         keep_lidar: Optional[torch.Tensor] = None) -> Optional[torch.Tensor]:
        """Training-only mask ``(B, N, 1, fH, fW)`` of the depth net's LiDAR input, else None.

        Cells hidden by ``depth_supervision.input_dropout``, and every cell of a sample whose
        ``keep_lidar`` ``(B,)`` flag is 0 (LiDAR dropout).
        """
        p = float(self.cfg.depth_supervision.input_dropout)
        if not self.training or (p <= 0 and keep_lidar is None):
            return None
        b, n, _, fh, fw = img_feat.shape
        keep = depth_input_keep(b, n, (fh, fw), max(p, 0.0), img_feat.device)
        if keep_lidar is not None:
            keep = keep * keep_lidar.view(b, 1, 1, 1, 1).to(keep.dtype)
        return keep

    # ------------------------------------------------------------------ forward
    def forward(self, batch: Dict):
        """Run the pipeline.

        Args:
            batch: the collated batch (``docs/INTERFACES.md``): ``img (B, N, 3, H, W)``,
                ``points`` list of ``(P_b, 5)``, the per-camera 4x4 matrices, optional
                ``camera_mask (B, N)``; in training also ``gt_boxes`` / ``gt_labels``.

        Returns:
            training: :class:`~scafusion_core.models.losses.TrainingOutput` (weighted losses
            ``loss/<branch>/<name>`` and, apart, the statistics);
            eval: list of B :class:`Detections` in the LiDAR frame (gravity-centre z).
        """
        need_intermediates = self.training and self.training_branches is not None
        blanked = None
        keep_lidar = lidar_keep(batch['img'].shape[0], self.cfg.modality_dropout.lidar,
                                batch['img'].device) if self.training else None
        if self.cameras_all_masked(batch):
            # the camera BEV of masked cameras, without the camera stream (same values)
            cam_bev, intermediates = self.vtransform.masked_bev(
                batch['img'].shape[0], batch['img'].dtype, batch['img'].device), None
        else:
            img = batch['img']
            if self.training:            # training-only image blanking (modality_dropout.py)
                img, blanked = blank_images(img, self.cfg.modality_dropout.camera)
            img_feat = self.extract_camera_features(img)
            cam_out = self.vtransform(
                img_feat, batch['points'], batch['camera2lidar'], batch['camera_intrinsics'],
                batch['img_aug_matrix'], batch['lidar_aug_matrix'], batch['lidar2image'],
                camera_mask=batch.get('camera_mask'), return_intermediates=need_intermediates,
                depth_input_keep=self.depth_input_keep(img_feat, keep_lidar))
            cam_bev, intermediates = cam_out if need_intermediates else (cam_out, None)
        lidar_bev = self.extract_lidar_features(batch['points'])
        if keep_lidar is not None:       # training-only LiDAR dropout (modality_dropout.py)
            lidar_bev = lidar_bev * keep_lidar.view(-1, 1, 1, 1).to(lidar_bev.dtype)
        x = self.fuser([cam_bev, lidar_bev])
        if self.attention is not None:
            x = self.attention(x)
        x = self.bev_neck(self.bev_backbone(x))
        preds = self.head(x)

        if self.training:
            gt_boxes, gt_labels = batch['gt_boxes'], batch['gt_labels']
            if blanked is not None and self.cfg.modality_dropout.camera_targets == 'lidar':
                gt_boxes, gt_labels = lidar_targets_of_blanked(gt_boxes, gt_labels,
                                                               batch['points'], blanked)
            losses = self.head.loss(preds, gt_boxes, gt_labels)
            if self.training_branches is not None:
                losses.update(self.training_branches(intermediates, cam_bev, gt_boxes,
                                                     gt_labels))
            return losses
        return self.decode(preds, batch)

    def cameras_all_masked(self, batch: Dict) -> bool:
        """Eval only: whether ``batch['camera_mask']`` drops every camera of every sample.

        The view transform multiplies a masked camera's context by 0 before pooling, so such a
        batch's camera BEV is the downsample of an all-zero BEV
        (:meth:`~.models.vtransform.DepthLSSTransform.masked_bev`), whatever the (finite) image.
        """
        mask = batch.get('camera_mask')
        return (not self.training and mask is not None and mask.numel() > 0
                and not bool(mask.any()))

    def decode(self, preds, batch: Dict) -> List[Detections]:
        """Head output -> boxes (refined scores if the model has a point refiner)."""
        decoded = self.head.get_bboxes(preds)
        if self.point_refiner is not None:
            decoded = self.point_refiner(batch['points'], decoded)
        return self.to_detections(decoded, batch)

    def to_detections(self, decoded, batch: Dict) -> List[Detections]:
        """Head output (bottom-centre boxes) -> :class:`Detections` (gravity centre)."""
        out = []
        metas = batch.get('metas') or [{} for _ in decoded]
        masks = batch.get('camera_mask')
        for i, (boxes, scores, labels) in enumerate(decoded):
            boxes = boxes.detach().float().cpu().numpy().astype(np.float32).copy()
            if len(boxes):
                boxes = bottom_to_gravity(boxes)
            degraded = bool(masks is not None and float(masks[i].min()) < 0.5)
            meta = metas[i] if i < len(metas) else {}
            out.append(Detections(
                boxes, scores.detach().float().cpu().numpy(), labels.detach().cpu().numpy(),
                self.cfg.class_names, frame_id=meta.get('frame_id', 'lidar'),
                stamp_ns=int(meta.get('stamp_ns', 0)), degraded=degraded))
        return out
