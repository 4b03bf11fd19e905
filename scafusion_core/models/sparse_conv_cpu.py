"""CPU sparse 3-D convolution over real (input, output) pairs, and its pure-torch fallback.

The CPU compute path of the :class:`~scafusion_core.models.lidar_encoder.SparseEncoder`
(spconv 2.3.8's CPU kernels race with more than one torch thread; see
:mod:`scafusion_core.testing.sparse_reference`, the slow, obviously-correct oracle this
module is tested against).

Rulebook: for every output site and kernel offset, the index of the input site it reads (or
``N``, none), an ``(M, K)`` :class:`NeighbourTable`, built once per indice key and frame and
shared by every layer with that key. With the C kernels of :mod:`.sparse_native` (the default
on CPU) the table comes from a hash table of the input sites, and the convolution visits only
the real pairs: ``out[i] = sum_k x[table[i, k]] @ W_k`` with the accumulator in registers,
rows split over threads, empty neighbours skipped rather than multiplied by zero. Its backward
is the transposed convolution over the inverse table and a per-offset sum for the weight
gradient, again over real pairs only.

Fallback (no compiler, ``SCAFUSION_NATIVE=0``, a dtype other than float32): the table from a
vectorised ``searchsorted``, and ``feats_padded[table].view(M, K * C_in) @ W`` (one gather of
every neighbour, empty ones as zero rows, and one GEMM). Both paths give the same table.
"""
import ctypes
import itertools
from typing import Optional, Sequence, Tuple

import torch

from . import sparse_native


class NeighbourTable:
    """Rulebook of one sparse convolution in table form.

    Attributes:
        out_coords: ``(M, 4)`` int32 ``(b, d0, d1, d2)`` output sites.
        out_shape: output grid ``(D0, D1, D2)``.
        table: ``(M, K)`` int64, the input row read by (output, offset); ``N`` = none.
        n_in: ``N``, the number of input sites.
    """

    __slots__ = ('out_coords', 'out_shape', 'table', 'n_in', '_inverse', '_pairs',
                 '_inverse_pairs')

    def __init__(self, out_coords: torch.Tensor, out_shape: Tuple[int, int, int],
                 table: torch.Tensor, n_in: int):
        self.out_coords = out_coords
        self.out_shape = out_shape
        self.table = table
        self.n_in = int(n_in)
        self._inverse = None
        self._pairs = None
        self._inverse_pairs = None

    def pairs(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return the real pairs, compacted per output row (C kernels' layout, built once).

        Returns:
            ``row_ptr (M + 1,)`` int64 and ``pairs (P, 2)`` int32 ``(offset k, input row j)``;
            output row ``i``'s pairs are ``pairs[row_ptr[i]:row_ptr[i + 1]]``.
        """
        if self._pairs is None:
            self._pairs = _compact(self.table, self.n_in)
        return self._pairs

    def inverse_pairs(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pairs` of the inverse table (for the input gradient)."""
        if self._inverse_pairs is None:
            self._inverse_pairs = _compact(self.inverse(), self.table.shape[0])
        return self._inverse_pairs

    def inverse(self) -> torch.Tensor:
        """``(N, K)`` int64: the output row that reads input ``j`` at offset ``k``, or ``M``.

        Built once (on the first backward) and kept with the rulebook.
        """
        if self._inverse is None:
            m, k = self.table.shape
            lib = sparse_native.load()
            if lib is not None and not self.table.is_cuda:
                inv = torch.empty((self.n_in, k), dtype=torch.long)
                lib.scaf_invert_table(_ptr(self.table), m, k, self.n_in, _ptr(inv))
            else:
                inv = torch.full((self.n_in * k + 1,), m, dtype=torch.long,
                                 device=self.table.device)
                rows = torch.arange(m, device=self.table.device)[:, None].expand(m, k)
                offs = torch.arange(k, device=self.table.device)[None].expand(m, k)
                flat = torch.where(self.table < self.n_in, self.table * k + offs,
                                   torch.full_like(self.table, self.n_in * k))
                inv[flat.reshape(-1)] = rows.reshape(-1)
                inv = inv[:-1].view(self.n_in, k)
            self._inverse = inv
        return self._inverse


def _compact(table: torch.Tensor, n_in: int) -> Tuple[torch.Tensor, torch.Tensor]:
    lib = sparse_native.load()
    m, k = table.shape
    row_ptr = torch.empty(m + 1, dtype=torch.long)
    lib.scaf_compact(_ptr(table), m, k, n_in, _ptr(row_ptr), None, _threads())
    pairs = torch.empty((int(row_ptr[-1]), 2), dtype=torch.int32)
    lib.scaf_compact(_ptr(table), m, k, n_in, _ptr(row_ptr), _ptr(pairs), _threads())
    return row_ptr, pairs


def _i64(values) -> 'ctypes.Array':
    """Return a small int64 array for the C kernels (no tensor allocated)."""
    return (ctypes.c_int64 * len(values))(*values)


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _threads() -> int:
    return max(1, torch.get_num_threads())


def _linear_keys(c: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    return ((c[..., 0] * shape[0] + c[..., 1]) * shape[1] + c[..., 2]) * shape[2] + c[..., 3]


def _offsets(kernel_size: Sequence[int], device) -> torch.Tensor:
    """``(K, 3)`` kernel offsets in spconv's weight order (k0 slowest, k2 fastest)."""
    offs = list(itertools.product(*(range(int(k)) for k in kernel_size)))
    return torch.tensor(offs, dtype=torch.long, device=device)


def _decode_keys(keys: torch.Tensor, out_shape) -> torch.Tensor:
    """Linear keys -> ``(M, 4)`` int64 ``(b, d0, d1, d2)``."""
    vol = out_shape[0] * out_shape[1] * out_shape[2]
    b, r = keys // vol, keys % vol
    return torch.stack([b, r // (out_shape[1] * out_shape[2]),
                        (r // out_shape[2]) % out_shape[1], r % out_shape[2]], 1)


def _native_strided(lib, c: torch.Tensor, ks, stride, padding, out_shape) -> NeighbourTable:
    """Regular convolution's rulebook from its (input, offset) candidates (C kernels)."""
    n = c.shape[0]
    k_total = ks[0] * ks[1] * ks[2]
    c32 = c.int().contiguous()
    cand = torch.empty((n, k_total), dtype=torch.long)
    uniq = torch.empty(max(1, n * k_total), dtype=torch.long)
    shp, k_, s_, p_ = (_i64(v) for v in (out_shape, ks, stride, padding))
    m = lib.scaf_strided_outputs(_ptr(c32), n, shp, k_, s_, p_, _ptr(cand), _ptr(uniq))
    if m < 0:
        raise MemoryError('sparse conv: out of memory building the rulebook hash table')
    keys, order = torch.sort(uniq[:m])
    rank = torch.empty(m, dtype=torch.long)
    rank[order] = torch.arange(m)
    table = torch.empty((m, k_total), dtype=torch.long)
    lib.scaf_strided_table(_ptr(cand), n, k_total, _ptr(rank), m, _ptr(table))
    return NeighbourTable(_decode_keys(keys, out_shape).int(), out_shape, table, n)


def build_table(coords: torch.Tensor, spatial_shape: Sequence[int],
                kernel_size: Sequence[int], stride: Sequence[int] = (1, 1, 1),
                padding: Sequence[int] = (0, 0, 0), subm: bool = False,
                native: bool = True) -> NeighbourTable:
    """Neighbour table of a sparse convolution (dilation 1).

    Args:
        coords: ``(N, 4)`` int ``(b, d0, d1, d2)``, unique.
        spatial_shape: input grid ``(D0, D1, D2)``.
        kernel_size, stride, padding: per axis; ``subm`` forces stride 1 and a centred kernel.
        subm: submanifold convolution (output sites = input sites, same order).
        native: use the C kernels (hash table) when loaded and ``coords`` is on the CPU;
            ``False`` forces the vectorised ``searchsorted`` path (same result).

    Returns:
        :class:`NeighbourTable`; a regular convolution's outputs are sorted by linear key,
        matching :func:`scafusion_core.testing.sparse_reference.sparse_conv_pairs`.
    """
    ks = tuple(int(k) for k in kernel_size)
    in_shape = tuple(int(s) for s in spatial_shape)
    c = coords.long()
    n = c.shape[0]
    lib = sparse_native.load() if native and not c.is_cuda else None
    if subm:
        stride, padding = (1, 1, 1), tuple(k // 2 for k in ks)
        out_shape = in_shape
        out_c = c
        if lib is not None:
            c32 = c.int().contiguous()
            table = torch.empty((n, ks[0] * ks[1] * ks[2]), dtype=torch.long)
            shp, k_, s_, p_ = (_i64(v) for v in (in_shape, ks, stride, padding))
            if all(k % 2 for k in ks):      # point-symmetric kernel: half the lookups
                rc = lib.scaf_build_table_subm(_ptr(c32), n, shp, k_, _ptr(table), _threads())
            else:
                rc = lib.scaf_build_table(_ptr(c32), n, shp, _ptr(c32), n, k_, s_, p_,
                                          _ptr(table), _threads())
            if rc:
                raise MemoryError('sparse conv: out of memory building the rulebook hash table')
            return NeighbourTable(c32, out_shape, table, n)
    else:
        stride = tuple(int(s) for s in stride)
        padding = tuple(int(p) for p in padding)
        out_shape = tuple((in_shape[a] + 2 * padding[a] - ks[a]) // stride[a] + 1
                          for a in range(3))
        if lib is not None:
            return _native_strided(lib, c, ks, stride, padding, out_shape)
        offs = _offsets(ks, c.device)                                # (K, 3)
        # every (input, offset) that hits an output site: out * s = in + p - off
        num = c[:, None, 1:] + torch.tensor(padding, device=c.device) - offs[None]  # (N,K,3)
        s = torch.tensor(stride, device=c.device)
        o = torch.div(num, s, rounding_mode='floor')
        ok = ((num - o * s) == 0).all(-1) & (o >= 0).all(-1) & \
            (o < torch.tensor(out_shape, device=c.device)).all(-1)
        cand = torch.cat([c[:, None, :1].expand(-1, offs.shape[0], 1), o], -1)[ok]
        out_c = _decode_keys(torch.unique(_linear_keys(cand, out_shape)), out_shape)
    offs = _offsets(ks, c.device)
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
    return NeighbourTable(out_c.int(), out_shape, table, n)


def _weight_kio(weight: torch.Tensor) -> torch.Tensor:
    """Reorder a spconv weight ``(C_out, k0, k1, k2, C_in)`` to ``(K, C_in, C_out)``."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    return weight.reshape(c_out, -1, c_in).permute(1, 2, 0).contiguous()


def _native_conv(lib, x: torch.Tensor, w_kio: torch.Tensor,
                 pairs: Tuple[torch.Tensor, torch.Tensor], bias: Optional[torch.Tensor] = None,
                 residual: Optional[torch.Tensor] = None, relu: bool = False) -> torch.Tensor:
    """Convolve ``(N, C_i)`` -> ``(M, C_o)`` over the compacted real pairs (C kernel).

    The fused epilogue ``relu?(out + bias + residual)`` is applied in the same pass
    (inference only: no autograd through it).
    """
    x = x.contiguous()
    _, ci, co = w_kio.shape
    row_ptr, pr = pairs
    m = row_ptr.shape[0] - 1
    out = torch.empty((m, co), dtype=x.dtype)
    if bias is not None:
        bias = bias.detach().to(torch.float32).contiguous()
    if residual is not None:
        residual = residual.detach().contiguous()
        if residual.shape != (m, co) or residual.dtype != torch.float32:
            raise ValueError(f'sparse conv residual must be ({m}, {co}) float32, got '
                             f'{tuple(residual.shape)} {residual.dtype}')
    lib.scaf_conv_forward(_ptr(x), ci, _ptr(w_kio), co, _ptr(row_ptr), _ptr(pr), m, _ptr(out),
                          None if bias is None else _ptr(bias),
                          None if residual is None else _ptr(residual), int(relu), _threads())
    return out


def epilogue(out: torch.Tensor, bias: Optional[torch.Tensor] = None,
             residual: Optional[torch.Tensor] = None, relu: bool = False) -> torch.Tensor:
    """``relu?(out + bias + residual)`` in torch (differentiable; the unfused form)."""
    if bias is not None:
        out = out + bias
    if residual is not None:
        out = out + residual
    return torch.relu(out) if relu else out


class _NativeSparseConv(torch.autograd.Function):
    """Sparse conv over real pairs, differentiable.

    The backward is the transposed conv (inverse table) and a per-offset weight-gradient
    sum, both over real pairs.
    """

    @staticmethod
    def forward(ctx, feats, weight, rules, lib):
        ctx.save_for_backward(feats, weight)
        ctx.rules, ctx.lib = rules, lib
        return _native_conv(lib, feats, _weight_kio(weight), rules.pairs())

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        rules, lib = ctx.rules, ctx.lib
        grad_out = grad_out.contiguous()
        c_out, c_in = weight.shape[0], weight.shape[-1]
        k = rules.table.shape[1]
        g_feats = g_weight = None
        if ctx.needs_input_grad[0]:
            w_koi = weight.reshape(c_out, k, c_in).permute(1, 0, 2).contiguous()  # (K, Co, Ci)
            g_feats = _native_conv(lib, grad_out, w_koi, rules.inverse_pairs())
        if ctx.needs_input_grad[1]:
            gw = torch.empty((k, c_in, c_out), dtype=feats.dtype)
            x = feats.contiguous()
            row_ptr, pr = rules.pairs()
            if lib.scaf_conv_weight_grad(_ptr(x), c_in, _ptr(grad_out), c_out, k, _ptr(row_ptr),
                                         _ptr(pr), row_ptr.shape[0] - 1, _ptr(gw), _threads()):
                raise MemoryError('sparse conv: out of memory for the weight gradient')
            g_weight = gw.permute(2, 0, 1).reshape(weight.shape)
        return g_feats, g_weight, None, None


def apply_table(feats: torch.Tensor, weight: torch.Tensor, rules: NeighbourTable,
                native: bool = True, bias: Optional[torch.Tensor] = None,
                residual: Optional[torch.Tensor] = None, relu: bool = False) -> torch.Tensor:
    """Compute ``relu?(conv(feats) + bias + residual)``: ``(N, C_in)`` -> ``(M, C_out)``.

    Weight ``(C_out, k0, k1, k2, C_in)``, ``bias (C_out,)``, ``residual (M, C_out)``.

    float32 CPU tensors go through the C kernels (real pairs only) when they are loaded and
    ``native`` (in one pass with the epilogue when no gradient is needed); anything else
    through one gather and one GEMM over the whole table.
    """
    lib = sparse_native.load() if native else None
    if (lib is not None and feats.dtype == torch.float32 and weight.dtype == torch.float32
            and not feats.is_cuda and not weight.is_cuda):
        if feats.shape[0] != rules.n_in:
            raise ValueError(f'sparse conv: {feats.shape[0]} feature rows for a rulebook of '
                             f'{rules.n_in} input sites')
        grads = torch.is_grad_enabled() and any(
            t is not None and t.requires_grad for t in (feats, weight, bias, residual))
        if not grads:
            return _native_conv(lib, feats, _weight_kio(weight), rules.pairs(), bias,
                                residual, relu)
        return epilogue(_NativeSparseConv.apply(feats, weight, rules, lib), bias, residual,
                        relu)
    c_out, c_in = weight.shape[0], weight.shape[-1]
    padded = torch.cat([feats, feats.new_zeros((1, c_in))], 0)
    cols = padded[rules.table].reshape(rules.table.shape[0], -1)    # (M, K * C_in)
    w = weight.reshape(c_out, -1, c_in).permute(1, 2, 0).reshape(-1, c_out)
    return epilogue(cols @ w, bias, residual, relu)
