"""Deploy-graph rewrites applied at load: BatchNorm folded into the preceding conv / linear.

In eval mode a BatchNorm is the affine map ``y = (x - mean) * g / sqrt(var + eps) + b``, so
after a convolution (dense, transposed or sparse) or a linear layer it folds into that layer's
weight (scaled per output channel) and bias, and the BatchNorm becomes ``nn.Identity``. Output
equality is to float rounding (tested).

Pairs folded: adjacent ``(layer, BatchNorm)`` children of every ``nn.Sequential`` (spconv's
``SparseSequential`` included), and the attribute pairs ``conv``/``bn``, ``conv1``/``bn1``,
``conv2``/``bn2`` of the blocks whose forward applies that BatchNorm straight to that conv's
output (:class:`~.heads.transfusion.ConvBNReLU`, :class:`~.attention.CoordAttention`,
:class:`~.lidar_encoder.SparseBasicBlock`; the classes are listed explicitly so a new block
is folded only after someone checked its forward).
"""
from typing import Optional

import spconv.pytorch as spconv
import torch
from torch import nn

_BN = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


def _is_sparse_conv(m: nn.Module) -> bool:
    return isinstance(m, spconv.conv.SparseConvolution)


def _out_axis(layer: nn.Module) -> Optional[int]:
    """Axis of the output channels in ``layer.weight``, or None if not foldable."""
    if _is_sparse_conv(layer):
        return 0                                  # (out, k0, k1, k2, in)
    if isinstance(layer, (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
        return 1 if layer.groups == 1 else None   # (in, out / groups, *k)
    if isinstance(layer, (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.Linear)):
        return 0
    return None


@torch.no_grad()
def fold_bn_into(layer: nn.Module, bn: nn.Module) -> bool:
    """Fold eval-mode ``bn`` into ``layer`` in place; return False if not foldable."""
    axis = _out_axis(layer)
    if axis is None or not isinstance(bn, _BN) or bn.running_var is None:
        return False
    w = layer.weight
    if w.shape[axis] != bn.num_features:
        return False
    scale = (bn.weight if bn.affine else torch.ones_like(bn.running_var)) / torch.sqrt(
        bn.running_var + bn.eps)
    shift = (bn.bias if bn.affine else torch.zeros_like(bn.running_mean)) - \
        bn.running_mean * scale
    shape = [1] * w.dim()
    shape[axis] = -1
    w.mul_(scale.view(shape).to(w.dtype))
    bias = layer.bias
    if bias is None:
        layer.bias = nn.Parameter(shift.to(w.dtype), requires_grad=False)
    else:
        bias.mul_(scale.to(bias.dtype)).add_(shift.to(bias.dtype))
    return True


def _fold_attr_pairs(model: nn.Module) -> int:
    from .attention import CoordAttention
    from .heads.transfusion import ConvBNReLU
    from .lidar_encoder import SparseBasicBlock
    pairs = {ConvBNReLU: (('conv', 'bn'),), CoordAttention: (('conv1', 'bn1'),),
             SparseBasicBlock: (('conv1', 'bn1'), ('conv2', 'bn2'))}
    n = 0
    for m in model.modules():
        for cls, names in pairs.items():
            if type(m) is cls:
                for conv_name, bn_name in names:
                    if fold_bn_into(getattr(m, conv_name), getattr(m, bn_name)):
                        setattr(m, bn_name, nn.Identity())
                        n += 1
    return n


def fuse_sparse_relu(model: nn.Module) -> int:
    """Move the SparseEncoder's ReLUs and residual adds into its convolutions' epilogue.

    Run after :func:`fold_batchnorm`; returns the count. Patterns:
    ``SparseSequential(conv, Identity, ReLU)`` (conv modules) and
    :class:`~.lidar_encoder.SparseBasicBlock` with both BatchNorms folded.
    """
    from .lidar_encoder import _TorchOnCPU, SparseBasicBlock
    n = 0
    for m in model.modules():
        if isinstance(m, spconv.SparseSequential):
            names = list(m._modules.keys())
            if len(names) == 3:
                conv, mid, act = (m._modules[k] for k in names)
                if isinstance(conv, _TorchOnCPU) and isinstance(mid, nn.Identity) and \
                        isinstance(act, nn.ReLU):
                    conv.fused_relu = True
                    m._modules[names[2]] = nn.Identity()
                    n += 1
        elif isinstance(m, SparseBasicBlock) and isinstance(m.bn1, nn.Identity) and \
                isinstance(m.bn2, nn.Identity) and not m.fused:
            m.conv1.fused_relu = True
            m.conv2.fused_relu = True
            m.fused = True
            n += 1
    return n


def fold_batchnorm(model: nn.Module) -> int:
    """Fold every eval-mode BatchNorm that follows a conv / linear into it; return the count.

    The model must be in eval mode (training BatchNorms normalise with batch statistics and
    cannot be folded). Parameters of folded layers keep ``requires_grad=False``.
    """
    if any(m.training for m in model.modules() if isinstance(m, _BN)):
        raise RuntimeError('fold_batchnorm needs an eval-mode model (call model.eval() first)')
    n = _fold_attr_pairs(model)
    for seq in model.modules():
        if not isinstance(seq, (nn.Sequential, spconv.SparseSequential)):
            continue
        names = list(seq._modules.keys())
        for a, b in zip(names, names[1:]):
            layer, bn = seq._modules[a], seq._modules[b]
            if isinstance(bn, _BN) and fold_bn_into(layer, bn):
                seq._modules[b] = nn.Identity()
                n += 1
    return n


__all__ = ['fold_batchnorm', 'fold_bn_into', 'fuse_sparse_relu']
