"""Section-aware Coordinate Attention (SCA, spec §3.7; paper eqs. 3-6).

Two branches on the fused BEV ``x (B, C, X, Y)``:

* CPEM, coordinate attention (houqb's CoordAtt, reduction 32): average-pool along Y giving
  ``(B, C, X, 1)`` and along X giving ``(B, C, 1, Y)``, a shared 1x1 conv ``C -> mip``
  (``mip = max(8, C // 32)``) + BN + h_swish, then 1x1 convs back to C and sigmoid:
  ``a_x (B, C, X, 1)``, ``a_y (B, C, 1, Y)``.
* SAEM, spatial gate: channel mean and channel max ``(B, 2, X, Y)`` -> 1x1 conv ``2 -> 1``
  -> gate ``a_s (B, 1, X, Y)``.

``mode='parallel'`` (paper, default): both branches see ``x``, sigmoid gate,
``y = x * a_x * a_y * a_s``. ``mode='sequential'`` (the authors' unfinished code): CA first,
then the spatial gate computed on CA's output with an h_swish gate activation.
Sub-module names (``ca.conv1/bn1/conv2/conv3``, ``conv``) follow the authors' ``ca.py``.
"""
from dataclasses import dataclass
from typing import Dict, Tuple, Union

import torch
from torch import nn
import torch.nn.functional as F

from . import sparse_native


def h_swish(x: torch.Tensor) -> torch.Tensor:
    """Hard swish ``x * relu6(x + 3) / 6``."""
    return x * F.relu6(x + 3.0) / 6.0


@dataclass
class SCAConfig:
    """SCA sizes; defaults give 6,683 parameters for C = 256 (spec §4)."""

    channels: int = 256
    reduction: int = 32
    min_mip: int = 8
    spatial_kernel: int = 1  # 7 would be the CBAM-style variant (6,779 params)
    mode: str = 'parallel'  # 'parallel' (paper) | 'sequential' (authors' code)


class CoordAttention(nn.Module):
    """CPEM: ``(B, C, X, Y)`` -> gates ``a_x (B, C, X, 1)``, ``a_y (B, C, 1, Y)`` in (0, 1)."""

    def __init__(self, channels: int, reduction: int = 32, min_mip: int = 8):
        super().__init__()
        mip = max(min_mip, channels // reduction)
        self.conv1 = nn.Conv2d(channels, mip, 1)
        self.bn1 = nn.BatchNorm2d(mip)
        self.conv2 = nn.Conv2d(mip, channels, 1)  # x-axis gate (CoordAtt conv_h)
        self.conv3 = nn.Conv2d(mip, channels, 1)  # y-axis gate (CoordAtt conv_w)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        p_x = x.mean(dim=3, keepdim=True)  # (B, C, X, 1)
        p_y = x.mean(dim=2, keepdim=True).transpose(2, 3)  # (B, C, Y, 1)
        return self.gates(p_x, p_y)

    def gates(self, p_x: torch.Tensor, p_y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Map the poolings ``p_x (B, C, X, 1)``, ``p_y (B, C, Y, 1)`` to the two gates.

        Returns ``a_x (B, C, X, 1)`` and ``a_y (B, C, 1, Y)``.
        """
        nx, ny = p_x.shape[2], p_y.shape[2]
        y = h_swish(self.bn1(self.conv1(torch.cat([p_x, p_y], dim=2))))
        y_x, y_y = torch.split(y, [nx, ny], dim=2)
        a_x = torch.sigmoid(self.conv2(y_x))  # (B, C, X, 1)
        a_y = torch.sigmoid(self.conv3(y_y.transpose(2, 3)))  # (B, C, 1, Y)
        return a_x, a_y


class SectionAwareCoordAttention(nn.Module):
    """SCA: ``(B, C, X, Y)`` -> ``(B, C, X, Y)`` (spec §3.7)."""

    def __init__(self, cfg: SCAConfig = None):
        super().__init__()
        self.cfg = cfg = cfg or SCAConfig()
        if cfg.mode not in ('parallel', 'sequential'):
            raise ValueError(f"mode must be 'parallel' or 'sequential', got {cfg.mode!r}")
        self.ca = CoordAttention(cfg.channels, cfg.reduction, cfg.min_mip)
        self.conv = nn.Conv2d(2, 1, cfg.spatial_kernel, padding=cfg.spatial_kernel // 2)
        # inference on CPU float32 runs the parallel form in two C passes (csrc/sca.c) when
        # the kernels are built; False keeps the torch form
        self.native = True

    def _spatial(self, x: torch.Tensor) -> torch.Tensor:
        s = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return self.conv(s)  # (B, 1, X, Y), pre-activation

    def _native_lib(self, x: torch.Tensor):
        """Return the C kernels when their inference form applies, else None.

        It applies without gradients, in parallel mode, on CPU float32, outside a traced graph.
        """
        if not self.native or torch.is_grad_enabled() or self.cfg.mode != 'parallel':
            return None
        if x.device.type != 'cpu' or x.dtype != torch.float32 or x.dim() != 4:
            return None
        if torch.jit.is_tracing() or torch.compiler.is_compiling() or \
                torch.onnx.is_in_onnx_export():
            return None      # a traced graph (ONNX export, torch.compile) keeps the torch ops
        return sparse_native.load()

    def _forward_native(self, x: torch.Tensor, lib) -> torch.Tensor:
        """Run the parallel form in two C passes over ``x (B, C, X, Y)`` (``csrc/sca.c``).

        Pass 1 gives all four poolings at once; the gate networks run in torch on them;
        pass 2 writes ``((x * a_x) * a_y) * a_s``, the torch form's products in its order.
        Equal to the torch form to float rounding (the sums run in another order).
        """
        x = x.contiguous()
        b, c, nx, ny = x.shape
        threads = max(1, torch.get_num_threads())
        px = x.new_empty(b, c, nx, 1)
        py = x.new_empty(b, c, ny, 1)
        s_mean, s_max = x.new_empty(b, 1, nx, ny), x.new_empty(b, 1, nx, ny)
        if lib.scaf_sca_pool(x.data_ptr(), b, c, nx, ny, threads, px.data_ptr(),
                             py.data_ptr(), s_mean.data_ptr(), s_max.data_ptr()) != 0:
            raise MemoryError('SCA: out of memory in the pooling pass')
        a_x, a_y = self.ca.gates(px, py)
        a_s = torch.sigmoid(self.conv(torch.cat([s_mean, s_max], dim=1))).contiguous()
        a_x, a_y = a_x.contiguous(), a_y.contiguous()
        y = torch.empty_like(x)
        lib.scaf_sca_apply(x.data_ptr(), a_x.data_ptr(), a_y.data_ptr(), a_s.data_ptr(),
                           b, c, nx, ny, threads, y.data_ptr())
        return y

    def forward(self, x: torch.Tensor, return_gates: bool = False
                ) -> Union[torch.Tensor, Tuple[torch.Tensor, Dict[str, torch.Tensor]]]:
        """Apply SCA.

        Args:
            x: ``(B, C, X, Y)``.
            return_gates: also return ``{'a_x', 'a_y', 'a_s'}``.

        Returns:
            ``(B, C, X, Y)`` (and the gates dict).
        """
        lib = None if return_gates else self._native_lib(x)
        if lib is not None:
            return self._forward_native(x, lib)
        a_x, a_y = self.ca(x)
        if self.cfg.mode == 'parallel':
            a_s = torch.sigmoid(self._spatial(x))
            if torch.is_grad_enabled():
                y = x * a_x * a_y * a_s
            else:       # same products in the same order, one output buffer instead of three
                y = x * a_x
                y.mul_(a_y).mul_(a_s)
        else:
            y = x * a_x * a_y
            a_s = h_swish(self._spatial(y))
            y = y * a_s
        if return_gates:
            return y, {'a_x': a_x, 'a_y': a_y, 'a_s': a_s}
        return y
