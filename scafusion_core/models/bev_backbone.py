"""SECOND BEV backbone and SECONDFPN neck (spec §3.8), BEVFusion's nuScenes config.

Layout ``(B, C, X, Y)``. Sub-module names (``blocks.{i}.{k}``, ``deblocks.{i}.{k}``) match
mmdet3d's, so BEVFusion ``decoder.backbone.*`` / ``decoder.neck.*`` keys load directly.
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
from torch import nn


@dataclass
class SECONDConfig:
    """SECOND sizes; defaults: in 256, out (128, 256), 5 extra convs per stage, strides (1, 2)."""

    in_channels: int = 256
    out_channels: Tuple[int, ...] = (128, 256)
    layer_nums: Tuple[int, ...] = (5, 5)
    layer_strides: Tuple[int, ...] = (1, 2)
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01


@dataclass
class SECONDFPNConfig:
    """SECONDFPN sizes; defaults: in (128, 256), out (256, 256), upsample (1, 2) -> 512 ch."""

    in_channels: Tuple[int, ...] = (128, 256)
    out_channels: Tuple[int, ...] = (256, 256)
    upsample_strides: Tuple[float, ...] = (1, 2)
    use_conv_for_no_stride: bool = True
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01


def _conv_bn_relu(c_in: int, c_out: int, stride: int, eps: float, mom: float) -> List[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(c_out, eps=eps, momentum=mom), nn.ReLU(inplace=True)]


class SECOND(nn.Module):
    """``(B, C_in, X, Y)`` -> list of ``(B, out_i, X / s_0..s_i, Y / ...)``.

    Stage ``i``: 3x3 conv with stride ``layer_strides[i]``, then ``layer_nums[i]`` 3x3 convs;
    each conv (no bias) + BN + ReLU. Stages are chained.
    """

    def __init__(self, cfg: SECONDConfig = None):
        super().__init__()
        self.cfg = cfg = cfg or SECONDConfig()
        in_filters = [cfg.in_channels, *cfg.out_channels[:-1]]
        blocks = []
        for i, n in enumerate(cfg.layer_nums):
            layers = _conv_bn_relu(in_filters[i], cfg.out_channels[i], cfg.layer_strides[i],
                                   cfg.bn_eps, cfg.bn_momentum)
            for _ in range(n):
                layers += _conv_bn_relu(cfg.out_channels[i], cfg.out_channels[i], 1,
                                        cfg.bn_eps, cfg.bn_momentum)
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return outs


class SECONDFPN(nn.Module):
    """List of ``(B, in_i, X_i, Y_i)`` -> ``(B, sum(out), X_0 * s_0, Y_0 * s_0)``.

    Branch ``i``: ConvTranspose(k = s = stride) for stride > 1, Conv(k = s = 1 / stride) for
    stride <= 1 (``use_conv_for_no_stride``); no bias; + BN + ReLU; outputs concatenated.
    """

    def __init__(self, cfg: SECONDFPNConfig = None):
        super().__init__()
        self.cfg = cfg = cfg or SECONDFPNConfig()
        deblocks = []
        for c_in, c_out, s in zip(cfg.in_channels, cfg.out_channels, cfg.upsample_strides):
            if s > 1 or (s == 1 and not cfg.use_conv_for_no_stride):
                k = int(s)
                up = nn.ConvTranspose2d(c_in, c_out, k, stride=k, bias=False)
            else:
                k = int(round(1 / s))
                up = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
            deblocks.append(nn.Sequential(
                up, nn.BatchNorm2d(c_out, eps=cfg.bn_eps, momentum=cfg.bn_momentum),
                nn.ReLU(inplace=True)))
        self.deblocks = nn.ModuleList(deblocks)

    def forward(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        ups = [deblock(x) for deblock, x in zip(self.deblocks, inputs)]
        return torch.cat(ups, dim=1) if len(ups) > 1 else ups[0]
