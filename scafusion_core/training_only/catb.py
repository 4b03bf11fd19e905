"""Camera Auxiliary Training Branch (CATB), training only (spec §3.10).

BEVFusion's camera-only decoder, run on the camera BEV ``(B, 80, X, Y)`` taken from the view
transform **before** the fuser (not detached, so its gradient trains the camera branch):

- :class:`GeneralizedResNet` (BasicBlocks, stages ``[[2, 128, 2], [2, 256, 2], [2, 512, 1]]``):
  ``(B, 80, X, Y)`` -> ``[(B, 128, X/2, Y/2), (B, 256, X/4, Y/4), (B, 512, X/4, Y/4)]``.
- :class:`LSSFPN` (the paper's FPN*): stage 3 (512) bilinearly resized onto stage 1 (128),
  concatenated, fused and upsampled x2 -> ``(B, 256, X, Y)``.
- :class:`CenterHead`: shared Conv3x3 (256 -> 64) and one :class:`SeparateHead` per task with
  ``reg 2, height 1, dim 3, rot 2, vel 2, heatmap n_cls`` maps, each ``(B, k, X, Y)``.

Targets follow BEVFusion's ``CenterHead.get_targets`` (CenterPoint): per task a gaussian
heatmap indexed ``[cls, x, y]`` and, per object (at most ``max_objs``), the 10-D regression
target ``[dx_cell, dy_cell, z_gravity, log l, log w, log h, sin yaw, cos yaw, vx, vy]``
gathered at flat index ``x * Y + y``. Losses: Gaussian focal loss on ``clip_sigmoid(heatmap)``
(averaged over the number of peaks) and L1 (weight 0.25, code weights ``[1] * 8 + [0.2, 0.2]``,
averaged over the number of objects). :meth:`CameraAuxBranch.loss` returns them **unscaled**
as ``heatmap/task{i}`` and ``bbox/task{i}``; the model multiplies every one by 0.05.

The whole branch is dropped at inference.
"""
from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn
import torch.nn.functional as F

from scafusion_core.models.losses import gaussian_focal_loss, l1_loss
from scafusion_core.models.target_utils import (clip_sigmoid, draw_heatmap_gaussian,
                                                gaussian_radius)

NUSCENES_TASKS = (
    ('car',),
    ('truck', 'construction_vehicle'),
    ('bus', 'trailer'),
    ('barrier',),
    ('motorcycle', 'bicycle'),
    ('pedestrian', 'traffic_cone'),
)
LUNAR_TASKS = (('meteor',), ('platform',))

# name -> output channels of the regression maps, in the order of the 10-D target.
COMMON_HEADS = (('reg', 2), ('height', 1), ('dim', 3), ('rot', 2), ('vel', 2))


@dataclass
class CATBConfig:
    """Configuration of :class:`CameraAuxBranch` (defaults: nuScenes spec values)."""

    in_channels: int = 80
    # GeneralizedResNet stages: (num_blocks, out_channels, stride)
    resnet_blocks: Tuple[Tuple[int, int, int], ...] = ((2, 128, 2), (2, 256, 2), (2, 512, 1))
    # LSSFPN: which ResNet outputs (upsampled one first) and their channels
    fpn_in_indices: Tuple[int, int] = (-1, 0)
    fpn_in_channels: Tuple[int, int] = (512, 128)
    fpn_out_channels: int = 256
    fpn_scale_factor: int = 2
    # CenterHead
    share_conv_channel: int = 64
    head_conv: int = 64
    final_kernel: int = 3
    init_bias: float = -2.19
    tasks: Tuple[Tuple[str, ...], ...] = NUSCENES_TASKS
    # Label order of ``gt_labels`` (index -> name); None = the tasks flattened in order.
    class_names: Optional[Tuple[str, ...]] = None
    # Target grid: BEV size = (range extent / voxel_size / out_size_factor) per axis.
    point_cloud_range: Tuple[float, ...] = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    voxel_size: Tuple[float, float] = (0.075, 0.075)
    out_size_factor: int = 8
    gaussian_overlap: float = 0.1
    min_radius: int = 2
    max_objs: int = 500
    dense_reg: int = 1
    norm_bbox: bool = True
    code_weights: Tuple[float, ...] = (1.0,) * 8 + (0.2, 0.2)
    loss_bbox_weight: float = 0.25
    focal_alpha: float = 2.0
    focal_gamma: float = 4.0
    weight: float = 0.05  # every CATB loss is scaled by this, by the caller

    @property
    def feature_map_size(self) -> Tuple[int, int]:
        """Target heatmap size ``(X, Y)`` (180 x 180 for nuScenes)."""
        pcr, vs, osf = self.point_cloud_range, self.voxel_size, self.out_size_factor
        grid_x = int(round((pcr[3] - pcr[0]) / vs[0]))
        grid_y = int(round((pcr[4] - pcr[1]) / vs[1]))
        return grid_x // osf, grid_y // osf

    @classmethod
    def lunar(cls) -> 'CATBConfig':
        """Return the nuScenes-width branch with the lunar tasks ``[[meteor], [platform]]``."""
        return cls(tasks=LUNAR_TASKS)


# ---------------------------------------------------------------- layers


def conv_bn_relu(cin: int, cout: int, kernel: int, stride: int = 1) -> nn.Sequential:
    """Conv(no bias) + BN + ReLU with 'same' padding (mmcv ``ConvModule`` with BN)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """ResNet basic block (mmcv): conv3x3(stride)-BN-ReLU-conv3x3-BN + shortcut, ReLU."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, inplanes, H, W)`` -> ``(B, planes, H / stride, W / stride)``."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def make_res_layer(inplanes: int, planes: int, num_blocks: int, stride: int) -> nn.Sequential:
    """Stack ``num_blocks`` BasicBlocks; only the first strides / changes width."""
    layers = [BasicBlock(inplanes, planes, stride)]
    layers += [BasicBlock(planes, planes, 1) for _ in range(num_blocks - 1)]
    return nn.Sequential(*layers)


class GeneralizedResNet(nn.ModuleList):
    """BEVFusion's ``GeneralizedResNet``: a list of BasicBlock stages, all outputs returned."""

    def __init__(self, in_channels: int, blocks: Sequence[Sequence[int]]):
        super().__init__()
        for num_blocks, out_channels, stride in blocks:
            self.append(make_res_layer(in_channels, out_channels, num_blocks, stride))
            in_channels = out_channels

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        """``(B, C_in, X, Y)`` -> list of stage outputs ``(B, C_i, X_i, Y_i)``."""
        outputs = []
        for stage in self:
            x = stage(x)
            outputs.append(x)
        return outputs


class LSSFPN(nn.Module):
    """BEVFusion's ``LSSFPN``: fuse a deep and a shallow stage, then upsample.

    ``x[in_indices[0]]`` (``in_channels[0]``) is bilinearly resized (align_corners) onto
    ``x[in_indices[1]]`` (``in_channels[1]``), concatenated in that order, fused by
    Conv1x1 + BN + ReLU -> Conv3x3 + BN + ReLU, and (``scale_factor > 1``) upsampled
    bilinearly followed by Conv3x3 + BN + ReLU.
    """

    def __init__(self, in_indices: Sequence[int], in_channels: Sequence[int],
                 out_channels: int, scale_factor: int = 1):
        super().__init__()
        self.in_indices = tuple(in_indices)
        self.in_channels = tuple(in_channels)
        self.scale_factor = scale_factor
        self.fuse = nn.Sequential(
            *conv_bn_relu(in_channels[0] + in_channels[1], out_channels, 1),
            *conv_bn_relu(out_channels, out_channels, 3),
        )
        self.upsample_conv = (conv_bn_relu(out_channels, out_channels, 3)
                              if scale_factor > 1 else None)

    def forward(self, feats: Sequence[torch.Tensor]) -> torch.Tensor:
        """List of stage outputs -> ``(B, out, H1 * scale, W1 * scale)``."""
        x1 = feats[self.in_indices[0]]
        x2 = feats[self.in_indices[1]]
        if x1.shape[1] != self.in_channels[0] or x2.shape[1] != self.in_channels[1]:
            raise ValueError(f'LSSFPN expects {self.in_channels} channels, got '
                             f'{(x1.shape[1], x2.shape[1])}')
        x1 = F.interpolate(x1, size=x2.shape[-2:], mode='bilinear', align_corners=True)
        x = self.fuse(torch.cat([x1, x2], dim=1))
        if self.upsample_conv is not None:
            x = F.interpolate(x, scale_factor=self.scale_factor, mode='bilinear',
                              align_corners=True)
            x = self.upsample_conv(x)
        return x


class SeparateHead(nn.Module):
    """CenterPoint ``SeparateHead``: per output, ConvBNReLU(k) -> Conv(k, bias).

    Outputs ``reg 2, height 1, dim 3, rot 2, vel 2, heatmap num_cls``. The heatmap bias starts
    at ``init_bias`` (-2.19, prior 0.1); the other convs get kaiming (fan_out) init.
    """

    def __init__(self, in_channels: int, head_conv: int, num_cls: int, final_kernel: int = 3,
                 init_bias: float = -2.19):
        super().__init__()
        self.heads = nn.ModuleDict()
        for name, out_ch in COMMON_HEADS + (('heatmap', num_cls),):
            self.heads[name] = nn.Sequential(
                conv_bn_relu(in_channels, head_conv, final_kernel),
                nn.Conv2d(head_conv, out_ch, final_kernel, padding=final_kernel // 2,
                          bias=True),
            )
        for name, head in self.heads.items():
            if name == 'heatmap':
                nn.init.constant_(head[-1].bias, init_bias)
                continue
            for m in head.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``(B, C, X, Y)`` -> dict name -> ``(B, k, X, Y)``."""
        return {name: head(x) for name, head in self.heads.items()}


class CenterHead(nn.Module):
    """CenterPoint head body: shared ConvBNReLU then one SeparateHead per task."""

    def __init__(self, in_channels: int, num_classes: Sequence[int], share_conv_channel: int,
                 head_conv: int, final_kernel: int = 3, init_bias: float = -2.19):
        super().__init__()
        self.shared_conv = conv_bn_relu(in_channels, share_conv_channel, 3)
        self.task_heads = nn.ModuleList(
            SeparateHead(share_conv_channel, head_conv, n, final_kernel, init_bias)
            for n in num_classes)

    def forward(self, x: torch.Tensor) -> List[Dict[str, torch.Tensor]]:
        """``(B, C, X, Y)`` -> per task a dict of ``(B, k, X, Y)`` maps."""
        x = self.shared_conv(x)
        return [task(x) for task in self.task_heads]


# ---------------------------------------------------------------- branch


class CameraAuxBranch(nn.Module):
    """Camera auxiliary decoder + CenterPoint loss on the camera BEV (training only)."""

    def __init__(self, cfg: CATBConfig = None):
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else CATBConfig()
        if len(cfg.code_weights) != 10:
            raise ValueError('code_weights must have 10 entries')
        self.resnet = GeneralizedResNet(cfg.in_channels, cfg.resnet_blocks)
        self.fpn = LSSFPN(cfg.fpn_in_indices, cfg.fpn_in_channels, cfg.fpn_out_channels,
                          cfg.fpn_scale_factor)
        self.num_classes = [len(t) for t in cfg.tasks]
        self.head = CenterHead(cfg.fpn_out_channels, self.num_classes, cfg.share_conv_channel,
                               cfg.head_conv, cfg.final_kernel, cfg.init_bias)

    def forward(self, cam_bev: torch.Tensor) -> List[Dict[str, torch.Tensor]]:
        """Run the decoder.

        Args:
            cam_bev: ``(B, 80, X, Y)`` camera BEV (dim 2 = x, dim 3 = y).

        Returns:
            One dict per task with ``reg (B, 2, X, Y)``, ``height (B, 1, X, Y)``,
            ``dim (B, 3, X, Y)``, ``rot (B, 2, X, Y)``, ``vel (B, 2, X, Y)`` and
            ``heatmap (B, n_cls, X, Y)`` (logits).
        """
        return self.head(self.fpn(self.resnet(cam_bev)))

    # ------------------------------------------------------------ targets

    def _task_lookup(self, class_names: Optional[Sequence[str]]) -> Dict[int, Tuple[int, int]]:
        """Map label index -> (task, class-in-task); labels in no task are left out."""
        tasks = self.cfg.tasks
        if class_names is None:
            class_names = self.cfg.class_names
        if class_names is None:
            class_names = [name for task in tasks for name in task]
        where = {name: (t, c) for t, task in enumerate(tasks) for c, name in enumerate(task)}
        return {i: where[name] for i, name in enumerate(class_names) if name in where}

    def get_targets_single(self, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
                           class_names: Optional[Sequence[str]] = None,
                           device: Optional[torch.device] = None):
        """Build CenterPoint targets for one sample.

        Args:
            gt_boxes: ``(M, 9)`` gravity-centre ``[x, y, z_c, l, w, h, yaw, vx, vy]`` (M may
                be 0); ``(M, 7)`` boxes get zero velocity.
            gt_labels: ``(M,)`` int64 indices into ``class_names``.
            class_names: label index -> name; default ``cfg.class_names`` / flattened tasks.
            device: device of the returned tensors (default: ``gt_boxes.device``).

        Returns:
            Per task lists ``heatmaps`` ``(n_cls, X, Y)``, ``anno_boxes`` ``(max_objs, 10)``,
            ``inds`` ``(max_objs,)`` int64 (flat index ``x * Y + y``) and ``masks``
            ``(max_objs,)`` uint8. Object slots follow the GT order within each task.
            Centres are binned with ``floor``, so an object just outside the range (BEVFusion
            truncates towards zero and would keep it in cell 0) is dropped.
        """
        cfg = self.cfg
        device = gt_boxes.device if device is None else device
        fx, fy = cfg.feature_map_size
        max_objs = cfg.max_objs * cfg.dense_reg
        cell_x = cfg.voxel_size[0] * cfg.out_size_factor
        cell_y = cfg.voxel_size[1] * cfg.out_size_factor
        x0, y0 = cfg.point_cloud_range[0], cfg.point_cloud_range[1]

        boxes = gt_boxes.detach().to('cpu', torch.float64)
        if boxes.shape[-1] == 7:
            boxes = torch.cat([boxes, boxes.new_zeros(boxes.shape[0], 2)], dim=1)
        boxes = boxes.reshape(-1, 9)
        labels = gt_labels.detach().to('cpu').reshape(-1).tolist()
        lookup = self._task_lookup(class_names)

        heatmaps = [torch.zeros(n, fx, fy) for n in self.num_classes]
        anno_boxes = [torch.zeros(max_objs, 10) for _ in self.num_classes]
        inds = [torch.zeros(max_objs, dtype=torch.int64) for _ in self.num_classes]
        masks = [torch.zeros(max_objs, dtype=torch.uint8) for _ in self.num_classes]
        slot = [0] * len(self.num_classes)

        for k, label in enumerate(labels):
            if label not in lookup:
                continue
            task, cls_id = lookup[label]
            new_idx = slot[task]
            if new_idx >= max_objs:
                continue
            slot[task] += 1
            x, y, z, l, w, h, yaw, vx, vy = boxes[k].tolist()
            size_x, size_y = l / cell_x, w / cell_y
            if not (size_x > 0 and size_y > 0):
                continue
            radius = gaussian_radius((size_y, size_x), min_overlap=cfg.gaussian_overlap)
            radius = max(cfg.min_radius, int(radius))
            cx, cy = (x - x0) / cell_x, (y - y0) / cell_y
            ix, iy = math.floor(cx), math.floor(cy)
            if not (0 <= ix < fx and 0 <= iy < fy):
                continue
            # heatmap rows index x, columns index y: the drawing centre is (col, row) = (y, x)
            draw_heatmap_gaussian(heatmaps[task][cls_id], (iy, ix), radius)
            inds[task][new_idx] = ix * fy + iy
            masks[task][new_idx] = 1
            dims = [l, w, h]
            if cfg.norm_bbox:
                dims = [math.log(v) if v > 0 else float('nan') for v in dims]
            anno_boxes[task][new_idx] = torch.tensor(
                [cx - ix, cy - iy, z] + dims + [math.sin(yaw), math.cos(yaw), vx, vy])

        def move(ts):
            return [t.to(device) for t in ts]

        return move(heatmaps), move(anno_boxes), move(inds), move(masks)

    def get_targets(self, gt_boxes: Sequence[torch.Tensor], gt_labels: Sequence[torch.Tensor],
                    class_names: Optional[Sequence[str]] = None,
                    device: Optional[torch.device] = None):
        """Batch :meth:`get_targets_single`; returns per task ``(B, ...)`` stacked tensors."""
        per_sample = [self.get_targets_single(b, lab, class_names, device)
                      for b, lab in zip(gt_boxes, gt_labels)]
        num_tasks = len(self.num_classes)
        return tuple([torch.stack([s[j][t] for s in per_sample]) for t in range(num_tasks)]
                     for j in range(4))

    # ------------------------------------------------------------ loss

    def loss(self, preds: List[Dict[str, torch.Tensor]], gt_boxes: Sequence[torch.Tensor],
             gt_labels: Sequence[torch.Tensor],
             class_names: Optional[Sequence[str]] = None) -> Dict[str, torch.Tensor]:
        """Compute the CenterPoint losses, unscaled (the model multiplies each by 0.05).

        Args:
            preds: output of :meth:`forward`.
            gt_boxes: list of B ``(M_b, 9)`` gravity-centre boxes (``M_b`` may be 0).
            gt_labels: list of B ``(M_b,)`` int64 labels, indices into ``class_names``.
            class_names: label index -> name (default ``cfg.class_names`` / flattened tasks);
                classes in no task are ignored.

        Returns:
            ``{'heatmap/task{i}': scalar, 'bbox/task{i}': scalar}`` for every task.
        """
        cfg = self.cfg
        if len(preds) != len(self.num_classes):
            raise ValueError(f'expected {len(self.num_classes)} task outputs, got {len(preds)}')
        if len(gt_boxes) != len(gt_labels) or len(gt_boxes) != preds[0]['heatmap'].shape[0]:
            raise ValueError('gt_boxes, gt_labels and preds disagree on the batch size')
        fmap = tuple(preds[0]['heatmap'].shape[2:])
        if fmap != cfg.feature_map_size:
            raise ValueError(f'prediction grid {fmap} != target grid {cfg.feature_map_size} '
                             '(check point_cloud_range / voxel_size / out_size_factor)')
        device = preds[0]['heatmap'].device
        heatmaps, anno_boxes, inds, masks = self.get_targets(gt_boxes, gt_labels, class_names,
                                                             device)
        code_weights = torch.tensor(cfg.code_weights, device=device)
        losses = {}
        for t, pred in enumerate(preds):
            hm_pred = clip_sigmoid(pred['heatmap'].float())
            num_pos = float(heatmaps[t].eq(1).float().sum().item())
            losses[f'heatmap/task{t}'] = gaussian_focal_loss(
                hm_pred, heatmaps[t], alpha=cfg.focal_alpha, gamma=cfg.focal_gamma,
                avg_factor=max(num_pos, 1.0))

            box_pred = torch.cat([pred[name] for name, _ in COMMON_HEADS], dim=1).float()
            b, c = box_pred.shape[:2]
            box_pred = box_pred.permute(0, 2, 3, 1).reshape(b, -1, c)       # (B, X*Y, 10)
            box_pred = box_pred.gather(1, inds[t].unsqueeze(2).expand(-1, -1, c))
            target = anno_boxes[t]
            weight = masks[t].unsqueeze(2).float() * (~torch.isnan(target)).float()
            weight = weight * code_weights
            target = torch.nan_to_num(target, nan=0.0)
            num = masks[t].float().sum()
            losses[f'bbox/task{t}'] = cfg.loss_bbox_weight * l1_loss(
                box_pred, target, weight=weight, avg_factor=num + 1e-4)
        return losses
