"""GeneralizedLSSFPN camera neck (spec §3.2, BEVFusion ``necks/generalized_lss.py``).

Top-down: for level ``i`` from the second-finest up to 0,
``x_i = conv3x3(conv1x1(cat[C_i, up(x_{i+1})]))`` where ``x_{last} = C_last``; ConvModules
are Conv(bias=False) + BN + ReLU; upsampling is bilinear (align_corners False).
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
from torch import nn
import torch.nn.functional as F


@dataclass
class GeneralizedLSSFPNConfig:
    """Neck settings; defaults are BEVFusion nuScenes (Swin-T outputs 1..3)."""

    in_channels: Sequence[int] = (192, 384, 768)
    out_channels: int = 256
    start_level: int = 0
    align_corners: bool = False
    bn_eps: float = 1e-5
    bn_momentum: float = 0.1


def conv_bn_relu(cin: int, cout: int, k: int, cfg: GeneralizedLSSFPNConfig) -> nn.Sequential:
    """Conv(k, bias=False) + BN + ReLU with ``k // 2`` padding."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout, eps=cfg.bn_eps, momentum=cfg.bn_momentum),
        nn.ReLU(inplace=True))


class GeneralizedLSSFPN(nn.Module):
    """``[C_0 (BN, c0, h, w), C_1, ..., C_L]`` -> tuple of L maps ``(BN, out, h_i, w_i)``.

    nuScenes: ``[(BN,192,32,88), (BN,384,16,44), (BN,768,8,22)]`` ->
    ``((BN,256,32,88), (BN,256,16,44))``.
    """

    def __init__(self, cfg: GeneralizedLSSFPNConfig = None):
        super().__init__()
        cfg = cfg or GeneralizedLSSFPNConfig()
        self.cfg = cfg
        ins = list(cfg.in_channels)
        end = len(ins) - 1
        out = cfg.out_channels
        self.lateral_convs = nn.ModuleList()
        self.fpn_convs = nn.ModuleList()
        for i in range(cfg.start_level, end):
            cin = ins[i] + (ins[i + 1] if i == end - 1 else out)
            self.lateral_convs.append(conv_bn_relu(cin, out, 1, cfg))
            self.fpn_convs.append(conv_bn_relu(out, out, 3, cfg))

    def forward(self, inputs: List[torch.Tensor]) -> Tuple[torch.Tensor, ...]:
        feats = list(inputs[self.cfg.start_level:])
        used = len(feats) - 1
        for i in range(used - 1, -1, -1):
            up = F.interpolate(feats[i + 1], size=feats[i].shape[2:], mode='bilinear',
                               align_corners=self.cfg.align_corners)
            x = torch.cat([feats[i], up], dim=1)
            feats[i] = self.fpn_convs[i](self.lateral_convs[i](x))
        return tuple(feats[:used])
