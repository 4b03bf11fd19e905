"""Camera BEV pooling: sum the lifted frustum features into BEV cells (spec §3.3, §5).

Two equivalent routes:

* :func:`bev_pool_reference` materialises the ``(B, N, D, fH, fW, C)`` outer product of depth
  and context and scatters it with ``index_add_`` (BEVFusion's semantics, CPU-friendly).
* :func:`bev_pool_lean` is BEVPoolv2-style: it precomputes, once per geometry, the voxel rank
  of every kept ``(camera, depth bin, pixel)`` plus the indices of its depth probability and
  its context vector, and accumulates ``depth * context`` per BEV cell chunk by chunk.  A
  custom autograd function recomputes chunks in backward, so neither pass ever holds the
  outer product.

Voxel index: ``idx = ((geom - (bx - dx / 2)) / dx).long()`` (truncation toward zero, as in
BEVFusion), kept when ``0 <= idx < nx``; output ``(B, Z*C, X, Y)`` = ``cat(unbind(Z), 1)`` of
``(B, C, Z, X, Y)``.
"""
from typing import NamedTuple

import torch

DEFAULT_CHUNK_ELEMS = 1 << 20  # floats per chunk of gathered context (4 MiB fp32)


class PoolRanks(NamedTuple):
    """Per kept frustum point: BEV cell, depth element and context row (all ``(K,)`` int64)."""

    ranks_bev: torch.Tensor
    ranks_depth: torch.Tensor
    ranks_feat: torch.Tensor
    batch_size: int
    nx: tuple  # (X, Y, Z) as python ints


def _voxel_index(geom: torch.Tensor, bx: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    return ((geom - (bx - dx / 2.0)) / dx).long()


def _nx_tuple(nx) -> tuple:
    return tuple(int(v) for v in (nx.tolist() if torch.is_tensor(nx) else nx))


def compute_ranks(geom: torch.Tensor, bx: torch.Tensor, dx: torch.Tensor, nx) -> PoolRanks:
    """Precompute pooling indices from ``geom (B, N, D, fH, fW, 3)`` (LiDAR-frame points).

    ``ranks_bev = ((b * Z + z) * X + x) * Y + y``; ``ranks_depth`` indexes the flattened
    ``(B, N, D, fH, fW)`` depth; ``ranks_feat`` indexes the flattened ``(B, N, fH, fW)``.
    """
    b, n, d, h, w, _ = geom.shape
    nxx, nyy, nzz = _nx_tuple(nx)
    with torch.no_grad():
        idx = _voxel_index(geom.detach(), bx.to(geom), dx.to(geom)).view(-1, 3)
        kept = ((idx[:, 0] >= 0) & (idx[:, 0] < nxx) & (idx[:, 1] >= 0) & (idx[:, 1] < nyy)
                & (idx[:, 2] >= 0) & (idx[:, 2] < nzz))
        ranks_depth = kept.nonzero().squeeze(1)
        idx = idx[ranks_depth]
        per_b = n * d * h * w
        bi = ranks_depth // per_b
        ni = (ranks_depth // (d * h * w)) % n
        pix = ranks_depth % (h * w)
        ranks_feat = (bi * n + ni) * (h * w) + pix
        ranks_bev = ((bi * nzz + idx[:, 2]) * nxx + idx[:, 0]) * nyy + idx[:, 1]
    return PoolRanks(ranks_bev, ranks_depth, ranks_feat, b, (nxx, nyy, nzz))


def _to_bev(flat: torch.Tensor, batch: int, nx: tuple) -> torch.Tensor:
    """``(B*Z*X*Y, C)`` -> ``(B, Z*C, X, Y)`` (z-major channel blocks)."""
    nxx, nyy, nzz = nx
    c = flat.shape[-1]
    out = flat.view(batch, nzz, nxx, nyy, c).permute(0, 4, 1, 2, 3)  # (B, C, Z, X, Y)
    return torch.cat(out.unbind(dim=2), 1)


def empty_bev(batch: int, nx, channels: int, dtype: torch.dtype = torch.float32,
              device=None) -> torch.Tensor:
    """All-zero pooled BEV ``(B, Z*C, X, Y)`` in the memory layout both pools return.

    The layout matters to what follows: the convolutions choose their algorithm by the input's
    strides, and a different algorithm rounds differently.
    """
    nxt = _nx_tuple(nx)
    flat = torch.zeros(batch * nxt[0] * nxt[1] * nxt[2], channels, dtype=dtype, device=device)
    return _to_bev(flat, batch, nxt)


def bev_pool_reference(geom: torch.Tensor, x: torch.Tensor, bx: torch.Tensor,
                       dx: torch.Tensor, nx) -> torch.Tensor:
    """Straightforward pooling of the materialised ``x (B, N, D, fH, fW, C)``.

    ``geom (B, N, D, fH, fW, 3)`` -> ``(B, Z*C, X, Y)``.
    """
    b = x.shape[0]
    c = x.shape[-1]
    nxt = _nx_tuple(nx)
    nxx, nyy, nzz = nxt
    x = x.reshape(-1, c)
    idx = _voxel_index(geom, bx.to(geom), dx.to(geom)).view(-1, 3)
    per_b = idx.shape[0] // b
    bi = torch.arange(b, device=x.device).repeat_interleave(per_b)
    kept = ((idx[:, 0] >= 0) & (idx[:, 0] < nxx) & (idx[:, 1] >= 0) & (idx[:, 1] < nyy)
            & (idx[:, 2] >= 0) & (idx[:, 2] < nzz))
    x, idx, bi = x[kept], idx[kept], bi[kept]
    flat = ((bi * nzz + idx[:, 2]) * nxx + idx[:, 0]) * nyy + idx[:, 1]
    out = x.new_zeros(b * nzz * nxx * nyy, c).index_add_(0, flat, x)
    return _to_bev(out, b, nxt)


def _chunk_len(c: int, chunk_elems: int) -> int:
    return max(1, chunk_elems // max(1, c))


class _LeanPool(torch.autograd.Function):
    """Sum ``depth[rd] * feat[rf]`` into rows ``rb`` of a ``(n_out, C)`` buffer, chunk-wise."""

    @staticmethod
    def forward(ctx, depth, feat, rb, rd, rf, n_out, chunk_elems):
        c = feat.shape[1]
        out = feat.new_zeros(n_out, c)
        step = _chunk_len(c, chunk_elems)
        for s in range(0, rb.numel(), step):
            e = s + step
            out.index_add_(0, rb[s:e], feat[rf[s:e]] * depth[rd[s:e]].unsqueeze(1))
        ctx.save_for_backward(depth, feat, rb, rd, rf)
        ctx.chunk_elems = chunk_elems
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        depth, feat, rb, rd, rf = ctx.saved_tensors
        c = feat.shape[1]
        step = _chunk_len(c, ctx.chunk_elems)
        need_d, need_f = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gd = torch.zeros_like(depth) if need_d else None
        gf = torch.zeros_like(feat) if need_f else None
        for s in range(0, rb.numel(), step):
            e = s + step
            g = grad_out[rb[s:e]]
            if need_d:
                gd.index_add_(0, rd[s:e], (g * feat[rf[s:e]]).sum(1))
            if need_f:
                gf.index_add_(0, rf[s:e], g * depth[rd[s:e]].unsqueeze(1))
        return gd, gf, None, None, None, None, None


def bev_pool_lean(depth: torch.Tensor, feat: torch.Tensor, ranks: PoolRanks,
                  chunk_elems: int = DEFAULT_CHUNK_ELEMS) -> torch.Tensor:
    """Pool without the outer product.

    ``depth (B, N, D, fH, fW)`` probabilities, ``feat (B, N, fH, fW, C)`` context,
    ``ranks`` from :func:`compute_ranks` -> ``(B, Z*C, X, Y)``.
    """
    c = feat.shape[-1]
    nxx, nyy, nzz = ranks.nx
    n_out = ranks.batch_size * nzz * nxx * nyy
    out = _LeanPool.apply(depth.reshape(-1), feat.reshape(-1, c), ranks.ranks_bev,
                          ranks.ranks_depth, ranks.ranks_feat, n_out, chunk_elems)
    return _to_bev(out, ranks.batch_size, ranks.nx)


__all__ = ['PoolRanks', 'compute_ranks', 'bev_pool_reference', 'bev_pool_lean']
