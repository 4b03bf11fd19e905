"""Fast pure-torch sparse 3-D convolution: neighbour table + one gather + one GEMM.

The CPU compute path of the :class:`~scafusion_core.models.lidar_encoder.SparseEncoder`
(spconv 2.3.8's CPU kernels race with more than one torch thread; see
:mod:`.sparse_reference`, which holds the slow, obviously-correct oracle this module is tested
against).

For every output site and kernel offset the rulebook stores the index of the input site it
reads (or ``N``, a zero row), an ``(M, K)`` table built with one vectorised ``searchsorted``.
The convolution is then ``feats_padded[table].view(M, K * C_in) @ W.view(K * C_in, C_out)``:
one gather and one matrix product, both differentiable, whose backward is one ``index_add``
and one GEMM. This replaces the per-offset gather / GEMM / scatter loop, which spends its time
in 27 small kernels per convolution.
"""
import itertools
from typing import NamedTuple, Sequence, Tuple

import torch


class NeighbourTable(NamedTuple):
    """Rulebook of one sparse convolution in table form."""

    out_coords: torch.Tensor   # (M, 4) int32 (b, d0, d1, d2)
    out_shape: Tuple[int, int, int]
    table: torch.Tensor        # (M, K) int64 input row per (output, offset); N = none


def _linear_keys(c: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    return ((c[..., 0] * shape[0] + c[..., 1]) * shape[1] + c[..., 2]) * shape[2] + c[..., 3]


def _offsets(kernel_size: Sequence[int], device) -> torch.Tensor:
    """``(K, 3)`` kernel offsets in spconv's weight order (k0 slowest, k2 fastest)."""
    offs = list(itertools.product(*(range(int(k)) for k in kernel_size)))
    return torch.tensor(offs, dtype=torch.long, device=device)


def build_table(coords: torch.Tensor, spatial_shape: Sequence[int],
                kernel_size: Sequence[int], stride: Sequence[int] = (1, 1, 1),
                padding: Sequence[int] = (0, 0, 0), subm: bool = False) -> NeighbourTable:
    """Neighbour table of a sparse convolution (dilation 1).

    Args:
        coords: ``(N, 4)`` int ``(b, d0, d1, d2)``, unique.
        spatial_shape: input grid ``(D0, D1, D2)``.
        kernel_size, stride, padding: per axis; ``subm`` forces stride 1 and a centred kernel.
        subm: submanifold convolution (output sites = input sites, same order).

    Returns:
        :class:`NeighbourTable`; a regular convolution's outputs are sorted by linear key,
        matching :func:`.sparse_reference.sparse_conv_pairs`.
    """
    ks = tuple(int(k) for k in kernel_size)
    in_shape = tuple(int(s) for s in spatial_shape)
    c = coords.long()
    n = c.shape[0]
    offs = _offsets(ks, c.device)                                    # (K, 3)
    if subm:
        stride, padding = (1, 1, 1), tuple(k // 2 for k in ks)
        out_shape = in_shape
        out_c = c
    else:
        stride = tuple(int(s) for s in stride)
        padding = tuple(int(p) for p in padding)
        out_shape = tuple((in_shape[a] + 2 * padding[a] - ks[a]) // stride[a] + 1
                          for a in range(3))
        # every (input, offset) that hits an output site: out * s = in + p - off
        num = c[:, None, 1:] + torch.tensor(padding, device=c.device) - offs[None]   # (N,K,3)
        s = torch.tensor(stride, device=c.device)
        o = torch.div(num, s, rounding_mode='floor')
        ok = ((num - o * s) == 0).all(-1) & (o >= 0).all(-1) & \
            (o < torch.tensor(out_shape, device=c.device)).all(-1)
        cand = torch.cat([c[:, None, :1].expand(-1, offs.shape[0], 1), o], -1)[ok]
        keys = torch.unique(_linear_keys(cand, out_shape))
        vol = out_shape[0] * out_shape[1] * out_shape[2]
        b, r = keys // vol, keys % vol
        out_c = torch.stack([b, r // (out_shape[1] * out_shape[2]),
                             (r // out_shape[2]) % out_shape[1], r % out_shape[2]], 1)
    # input site read by (output, offset): in = out * s - p + off
    s = torch.tensor(stride, device=c.device)
    p = torch.tensor(padding, device=c.device)
    inc = out_c[:, None, 1:] * s - p + offs[None]                   # (M, K, 3)
    valid = (inc >= 0).all(-1) & (inc < torch.tensor(in_shape, device=c.device)).all(-1)
    q = torch.cat([out_c[:, None, :1].expand(-1, offs.shape[0], 1), inc], -1)
    qkeys = _linear_keys(q, in_shape)
    in_keys, order = torch.sort(_linear_keys(c, in_shape))
    if n:
        pos = torch.searchsorted(in_keys, qkeys).clamp_(max=n - 1)
        hit = valid & (in_keys[pos] == qkeys)
        table = torch.where(hit, order[pos], torch.full_like(pos, n))
    else:
        table = torch.full(qkeys.shape, 0, dtype=torch.long, device=c.device)
    return NeighbourTable(out_c.int(), out_shape, table)


def apply_table(feats: torch.Tensor, weight: torch.Tensor, rules: NeighbourTable
                ) -> torch.Tensor:
    """``(N, C_in)`` features -> ``(M, C_out)``; weight ``(C_out, k0, k1, k2, C_in)``."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    padded = torch.cat([feats, feats.new_zeros((1, c_in))], 0)
    cols = padded[rules.table].reshape(rules.table.shape[0], -1)    # (M, K * C_in)
    w = weight.reshape(c_out, -1, c_in).permute(1, 2, 0).reshape(-1, c_out)
    return cols @ w
