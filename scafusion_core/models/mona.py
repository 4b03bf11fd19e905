"""Mona: multi-cognitive visual adapter inserted into the Swin blocks (spec §3.1).

Per block: ``x = x + attn(norm1(x)); x = mona1(x, hw); x = x + ffn(norm2(x)); x = mona2(x, hw)``.
Mona runs on the unpadded ``H x W`` token grid.
"""
from dataclasses import dataclass
from typing import Tuple

import torch
from torch import nn
import torch.nn.functional as F


@dataclass
class MonaConfig:
    """Mona settings (hidden width fixed at 64 in the reference code)."""

    hidden: int = 64
    dropout: float = 0.1
    gamma_init: float = 1e-6
    gammax_init: float = 1.0


class MonaOp(nn.Module):
    """Average of depthwise 3/5/7 convs plus identity, then a 1x1 projection residual.

    ``(B, hidden, H, W)`` -> same.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, groups=channels)
        self.conv2 = nn.Conv2d(channels, channels, 5, padding=2, groups=channels)
        self.conv3 = nn.Conv2d(channels, channels, 7, padding=3, groups=channels)
        self.projector = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (self.conv1(x) + self.conv2(x) + self.conv3(x)) / 3.0 + x
        return y + self.projector(y)


class Mona(nn.Module):
    """Mona adapter on tokens: ``(B, H*W, C)`` -> ``(B, H*W, C)``.

    ``xn = LN(x) * gamma + x * gammax``; ``z = up(drop(gelu(op(down(xn)))))``; return ``x + z``.
    Parameters: ``133 * C + 9728`` for hidden 64.
    """

    def __init__(self, dim: int, cfg: MonaConfig = None):
        super().__init__()
        cfg = cfg or MonaConfig()
        self.cfg = cfg
        self.norm = nn.LayerNorm(dim)
        self.gamma = nn.Parameter(torch.full((dim,), cfg.gamma_init))
        self.gammax = nn.Parameter(torch.full((dim,), cfg.gammax_init))
        self.project1 = nn.Linear(dim, cfg.hidden)
        self.adapter_conv = MonaOp(cfg.hidden)
        self.dropout = nn.Dropout(cfg.dropout)
        self.project2 = nn.Linear(cfg.hidden, dim)

    def forward(self, x: torch.Tensor, hw_shape: Tuple[int, int]) -> torch.Tensor:
        """Adapt tokens ``x (B, H*W, C)`` laid out on the ``hw_shape = (H, W)`` grid."""
        b, n, _ = x.shape
        h, w = hw_shape
        if n != h * w:
            raise ValueError(f'Mona: {n} tokens do not match grid {h}x{w}')
        xn = self.norm(x) * self.gamma + x * self.gammax
        p = self.project1(xn)
        p = p.reshape(b, h, w, -1).permute(0, 3, 1, 2)
        p = self.adapter_conv(p)
        p = p.permute(0, 2, 3, 1).reshape(b, n, -1)
        z = self.project2(self.dropout(F.gelu(p)))
        return x + z
