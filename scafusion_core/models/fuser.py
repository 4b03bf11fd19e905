"""ConvFuser (spec §3.6): concatenate camera and LiDAR BEV, 3x3 conv + BN + ReLU."""
from dataclasses import dataclass
from typing import Sequence, Tuple

import torch
from torch import nn


@dataclass
class ConvFuserConfig:
    """Channel sizes, camera first; defaults are nuScenes BEVFusion (80 + 256 -> 256)."""

    in_channels: Tuple[int, ...] = (80, 256)
    out_channels: int = 256


class ConvFuser(nn.Sequential):
    """``cat([cam (B, 80, X, Y), lidar (B, 256, X, Y)], 1)`` -> Conv3x3 (no bias) + BN + ReLU.

    Sub-module names ``0`` (conv) and ``1`` (BN) match BEVFusion's ``fuser.*`` keys.
    """

    def __init__(self, cfg: ConvFuserConfig = None):
        cfg = cfg or ConvFuserConfig()
        super().__init__(
            nn.Conv2d(sum(cfg.in_channels), cfg.out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(cfg.out_channels),
            nn.ReLU(inplace=True))
        self.cfg = cfg

    def forward(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        """Fuse ``[cam (B, C_cam, X, Y), lidar (B, C_lidar, X, Y)]`` -> ``(B, C_out, X, Y)``."""
        return super().forward(torch.cat(list(inputs), dim=1))
