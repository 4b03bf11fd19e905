"""Pure-torch gather-GEMM-scatter 3-D sparse convolution (spec §5).

The slow, obviously-correct test oracle for spconv and for the fast CPU path in
:mod:`scafusion_core.models.sparse_conv_cpu` (which the SparseEncoder uses on CPU): spconv
2.3.8's CPU kernels race when torch runs more than one intra-op thread (measured: SubM 16->16
on ~2k sites gives errors of ~0.3 in the forward output and the input gradient with
``torch.set_num_threads(2)``, exact with 1 thread), so on CPU the encoder computes its
convolutions in pure torch and uses spconv only for the module/weight layout. Test support:
nothing in the model imports it.

Algorithm: for every kernel offset, find the (input, output) site pairs by hashing the linear
site keys (``searchsorted`` on sorted keys), gather the input rows, multiply by that offset's
``(in, out)`` weight slice and ``index_add`` into the outputs. Weight layout is spconv 2.x's
``(out, k0, k1, k2, in)``; spatial dims follow the coords ``(b, d0, d1, d2)``.
"""
import itertools
from typing import List, NamedTuple, Sequence, Tuple

import torch


class SparsePairs(NamedTuple):
    """Rulebook of one sparse convolution."""

    out_coords: torch.Tensor  # (M, 4) int32 (b, d0, d1, d2)
    out_shape: Tuple[int, int, int]
    pairs: List[Tuple[Tuple[int, int, int], torch.Tensor, torch.Tensor]]  # (off, in, out)


def _keys(coords: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    c = coords.long()
    return ((c[:, 0] * shape[0] + c[:, 1]) * shape[1] + c[:, 2]) * shape[2] + c[:, 3]


def _lookup(sorted_keys: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Index of each query in ``sorted_keys`` or -1."""
    if sorted_keys.numel() == 0:
        return torch.full_like(query, -1)
    pos = torch.searchsorted(sorted_keys, query).clamp(max=sorted_keys.numel() - 1)
    return torch.where(sorted_keys[pos] == query, pos, torch.full_like(pos, -1))


def sparse_conv_pairs(coords: torch.Tensor, spatial_shape: Sequence[int],
                      kernel_size: Sequence[int], stride: Sequence[int] = (1, 1, 1),
                      padding: Sequence[int] = (0, 0, 0), subm: bool = False) -> SparsePairs:
    """Build the rulebook of a sparse convolution (dilation 1).

    Args:
        coords: ``(N, 4)`` int ``(b, d0, d1, d2)``, unique.
        spatial_shape: input grid ``(D0, D1, D2)``.
        kernel_size, stride, padding: per axis (``subm`` forces stride 1, centred kernel).
        subm: submanifold convolution (output sites = input sites, same order).

    Returns:
        :class:`SparsePairs`; for a regular conv the output sites are sorted by linear key.
    """
    ks = tuple(int(k) for k in kernel_size)
    if subm:
        stride, padding = (1, 1, 1), tuple(k // 2 for k in ks)
        out_shape = tuple(int(s) for s in spatial_shape)
    else:
        out_shape = tuple((int(spatial_shape[a]) + 2 * padding[a] - ks[a]) // stride[a] + 1
                          for a in range(3))
    c = coords.long()
    cand = []
    for off in itertools.product(*(range(k) for k in ks)):
        ok = torch.ones(c.shape[0], dtype=torch.bool, device=c.device)
        outc = [c[:, 0]]
        for a in range(3):
            num = c[:, a + 1] + padding[a] - off[a]  # out * s - p + k = in
            o = torch.div(num, stride[a], rounding_mode='floor')
            ok &= (num - o * stride[a] == 0) & (o >= 0) & (o < out_shape[a])
            outc.append(o)
        in_idx = torch.nonzero(ok).squeeze(1)
        cand.append((off, in_idx, torch.stack(outc, 1)[in_idx]))
    if subm:
        out_coords = c
        out_keys = _keys(c, out_shape)
        sk, order = torch.sort(out_keys)
    else:
        all_oc = torch.cat([oc for _, _, oc in cand], 0)
        sk = torch.unique(_keys(all_oc, out_shape))
        order = None
        sh = out_shape
        b = sk // (sh[0] * sh[1] * sh[2])
        r = sk % (sh[0] * sh[1] * sh[2])
        out_coords = torch.stack([b, r // (sh[1] * sh[2]), (r // sh[2]) % sh[1], r % sh[2]], 1)
    pairs = []
    for off, in_idx, oc in cand:
        pos = _lookup(sk, _keys(oc, out_shape))
        m = pos >= 0
        out_idx = pos[m] if order is None else order[pos[m]]
        pairs.append((off, in_idx[m], out_idx))
    return SparsePairs(out_coords.int(), out_shape, pairs)


def apply_sparse_conv(feats: torch.Tensor, weight: torch.Tensor, rules: SparsePairs
                      ) -> torch.Tensor:
    """Gather-GEMM-scatter: ``(N, C_in)`` -> ``(M, C_out)``; differentiable in both inputs."""
    out = feats.new_zeros((rules.out_coords.shape[0], weight.shape[0]))
    for off, in_idx, out_idx in rules.pairs:
        if in_idx.numel() == 0:
            continue
        w = weight[:, off[0], off[1], off[2], :]  # (C_out, C_in)
        out = out.index_add(0, out_idx, feats[in_idx] @ w.t())
    return out


def sparse_conv3d_reference(feats: torch.Tensor, coords: torch.Tensor,
                            spatial_shape: Sequence[int], weight: torch.Tensor,
                            stride: Sequence[int] = (1, 1, 1),
                            padding: Sequence[int] = (0, 0, 0),
                            subm: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """Sparse 3-D convolution (cross-correlation, dilation 1, no bias).

    Args:
        feats: ``(N, C_in)``.
        coords: ``(N, 4)`` int ``(b, d0, d1, d2)``, unique.
        spatial_shape: input grid ``(D0, D1, D2)``.
        weight: ``(C_out, k0, k1, k2, C_in)``.
        stride, padding: per axis (ignored for ``subm``).
        subm: submanifold convolution.

    Returns:
        out_feats ``(M, C_out)``, out_coords ``(M, 4)`` int32 (input order for ``subm``,
        sorted by linear key otherwise).
    """
    rules = sparse_conv_pairs(coords, spatial_shape, weight.shape[1:4], stride, padding, subm)
    return apply_sparse_conv(feats, weight, rules), rules.out_coords
