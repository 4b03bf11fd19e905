"""Mona: multi-cognitive visual adapter inserted into the Swin blocks (spec §3.1).

Per block: ``x = x + attn(norm1(x)); x = mona1(x, hw); x = x + ffn(norm2(x)); x = mona2(x, hw)``.
Mona runs on the unpadded ``H x W`` token grid.
"""
from dataclasses import dataclass
from typing import Tuple

import torch
from torch import nn
import torch.nn.functional as F


LINEAR_INITS = ('torch', 'trunc_normal')


@dataclass
class MonaConfig:
    """Mona settings (hidden width fixed at 64 in the reference code)."""

    hidden: int = 64
    dropout: float = 0.1
    gamma_init: float = 1e-6
    gammax_init: float = 1.0
    # Init of the two Linear layers inside a Swin (applied by SwinTransformer._init_linear):
    # 'trunc_normal' = trunc_normal(std 0.02) weights and zero biases like every other Swin
    # Linear, as the Mona reference code does (this project's default and the shipped
    # model's); 'torch' = PyTorch's default init, as SCAFusion's code leaves them. Neither
    # zeroes project2, so fresh adapters change a loaded backbone's features at init
    # (bench/mona_init_perturbation.py measures by how much).
    linear_init: str = 'trunc_normal'

    def __post_init__(self):
        if self.linear_init not in LINEAR_INITS:
            raise ValueError(f'MonaConfig.linear_init {self.linear_init!r}: choose one of '
                             f'{LINEAR_INITS}')


class MonaOp(nn.Module):
    """Average of depthwise 3/5/7 convs plus identity, then a 1x1 projection residual.

    ``(B, hidden, H, W)`` -> same. In training mode (or whenever gradients flow to the
    weights) the three convs run as written; otherwise the same linear map runs
    re-parameterised (RepVGG-style): one depthwise 7x7 conv whose kernel is
    ``(pad(k3) + pad(k5) + k7) / 3 + delta`` and one 1x1 conv with weight ``I + P``.
    The fused kernels are derived from the current weights and rebuilt whenever a weight changes
    (tracked by the tensors' version counters), so they are never stale and never saved.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, groups=channels)
        self.conv2 = nn.Conv2d(channels, channels, 5, padding=2, groups=channels)
        self.conv3 = nn.Conv2d(channels, channels, 7, padding=3, groups=channels)
        self.projector = nn.Conv2d(channels, channels, 1)
        self._fused = None          # (key, dw_weight, dw_bias, pw_weight, pw_bias)

    def _params(self):
        return (self.conv1.weight, self.conv1.bias, self.conv2.weight, self.conv2.bias,
                self.conv3.weight, self.conv3.bias, self.projector.weight, self.projector.bias)

    @torch.no_grad()
    def fused_weights(self) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``(dw (C,1,7,7), dw_bias (C,), pw (C,C,1,1), pw_bias (C,))`` of the fused op."""
        params = self._params()
        key = tuple((id(t), t._version, t.device, t.dtype) for t in params)
        if self._fused is None or self._fused[0] != key:
            w1, b1, w2, b2, w3, b3, wp, bp = params
            with torch.inference_mode(False):   # plain tensors, usable outside inference mode
                dw = (F.pad(w1, (2, 2, 2, 2)) + F.pad(w2, (1, 1, 1, 1)) + w3) / 3.0
                dw[:, 0, 3, 3] += 1.0
                c = wp.shape[0]
                pw = wp + torch.eye(c, dtype=wp.dtype, device=wp.device).view(c, c, 1, 1)
                self._fused = (key, dw.contiguous(), (b1 + b2 + b3) / 3.0, pw.contiguous(),
                               bp.clone())
        return self._fused[1:]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or (torch.is_grad_enabled() and self.conv1.weight.requires_grad):
            y = (self.conv1(x) + self.conv2(x) + self.conv3(x)) / 3.0 + x
            return y + self.projector(y)
        dw, db, pw, pb = self.fused_weights()
        y = F.conv2d(x, dw, db, padding=3, groups=dw.shape[0])
        return F.conv2d(y, pw, pb)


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
        self._fused_norm = None     # (key, weight * gamma, bias * gamma)

    @torch.no_grad()
    def fused_norm(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return the LayerNorm affine with ``gamma`` folded in: ``(weight*gamma, bias*gamma)``.

        ``LN(x) * gamma == layer_norm(x, weight * gamma, bias * gamma)``; cached like
        :meth:`MonaOp.fused_weights` (rebuilt whenever a weight changes, never saved).
        """
        params = (self.norm.weight, self.norm.bias, self.gamma)
        key = tuple((id(t), t._version, t.device, t.dtype) for t in params)
        if self._fused_norm is None or self._fused_norm[0] != key:
            with torch.inference_mode(False):
                w, b, g = params
                self._fused_norm = (key, w * g, b * g)
        return self._fused_norm[1:]

    def forward(self, x: torch.Tensor, hw_shape: Tuple[int, int]) -> torch.Tensor:
        """Adapt tokens ``x (B, H*W, C)`` laid out on the ``hw_shape = (H, W)`` grid.

        Without gradients the same map runs with ``gamma`` folded into the LayerNorm affine,
        the ``x * gammax`` add in place and the residual as the GEMM's accumulator (three
        fewer ``(B, H*W, C)`` buffers and passes per call); equal to float rounding.
        """
        b, n, c = x.shape
        h, w = hw_shape
        if n != h * w:
            raise ValueError(f'Mona: {n} tokens do not match grid {h}x{w}')
        if self.training or torch.is_grad_enabled():
            xn = self.norm(x) * self.gamma + x * self.gammax
        else:
            nw, nb = self.fused_norm()
            xn = F.layer_norm(x, (c,), nw, nb, self.norm.eps).addcmul_(x, self.gammax)
        p = self.project1(xn)
        p = p.reshape(b, h, w, -1).permute(0, 3, 1, 2)
        p = self.adapter_conv(p)
        p = p.permute(0, 2, 3, 1).reshape(b, n, -1)
        if self.training or torch.is_grad_enabled():
            return x + self.project2(self.dropout(F.gelu(p)))
        # x + b2 first, then the GEMM accumulates into it: two passes over (B, H*W, C)
        # instead of three (Linear's bias copy, its GEMM, the residual add)
        z = x.add(self.project2.bias)
        z.view(b * n, c).addmm_(F.gelu(p).view(b * n, -1), self.project2.weight.t())
        return z
