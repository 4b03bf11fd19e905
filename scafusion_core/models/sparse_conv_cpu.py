"""CPU sparse 3-D convolution over real (input, output) pairs, and its pure-torch fallback.

The CPU compute path of the :class:`~scafusion_core.models.lidar_encoder.SparseEncoder`
(spconv 2.3.8's CPU kernels race with more than one torch thread; see
:mod:`scafusion_core.testing.sparse_reference`, the slow, obviously-correct oracle this
module is tested against).

Rulebook (:class:`NeighbourTable`): for every output site its real (offset, input) pairs, built
once per indice key and frame and shared by every layer with that key. With the C kernels of
:mod:`.sparse_native` (the default on CPU) the pairs come straight from a column index of the
input sites (sites grouped by BEV column, z ascending: one short contiguous scan per
neighbouring column, no hash probes, no dense table), and the convolution visits only the real
pairs: ``out[i] = sum_k x[j_k] @ W_k`` with the accumulator in registers, rows split over
threads. Its backward is the transposed convolution over the transposed pairs and a per-offset
sum for the weight gradient, again over real pairs only. The dense ``(M, K)`` table is derived
only when asked for.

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
    """Rulebook of one sparse convolution.

    Attributes:
        out_coords: ``(M, 4)`` int32 ``(b, d0, d1, d2)`` output sites.
        out_shape: output grid ``(D0, D1, D2)``.
        n_in: ``N``, the number of input sites.
        kernel_volume: ``K``.

    Holds the real pairs (:meth:`pairs`), the dense table (:attr:`table`) or both; each is
    derived from the other on first use.
    """

    __slots__ = ('out_coords', 'out_shape', 'n_in', 'kernel_volume', '_table', '_inverse',
                 '_pairs', '_inverse_pairs', '_kmajor')

    def __init__(self, out_coords: torch.Tensor, out_shape: Tuple[int, int, int],
                 table: Optional[torch.Tensor], n_in: int,
                 pairs: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                 kernel_volume: Optional[int] = None):
        if table is None and (pairs is None or kernel_volume is None):
            raise ValueError('NeighbourTable needs a table, or pairs and kernel_volume')
        self.out_coords = out_coords
        self.out_shape = out_shape
        self.n_in = int(n_in)
        self.kernel_volume = int(table.shape[1] if table is not None else kernel_volume)
        self._table = table
        self._inverse = None
        self._pairs = pairs
        self._inverse_pairs = None
        self._kmajor = {}

    def kmajor(self, inverse: bool = False) -> Tuple[int, torch.Tensor, torch.Tensor]:
        """Return the (inverse) pairs grouped by offset within chunks of output rows (C kernels).

        Returns:
            ``nchunks``, ``kptr (nchunks * (K + 1),)`` int64 and ``kpairs (P, 2)`` int32
            ``(output row i, input row j)``; chunk ``c`` owns rows ``[M c / n, M (c + 1) / n)``
            and its offset-``k`` pairs are ``kpairs[kptr[c (K + 1) + k]:kptr[c (K + 1) + k +
            1]]``. The chunking depends only on ``M``, never on the thread count.
        """
        if inverse not in self._kmajor:
            row_ptr, pairs = self.inverse_pairs() if inverse else self.pairs()
            m, k = row_ptr.shape[0] - 1, self.kernel_volume
            nchunks = max(1, min(64, m // 128))
            kptr = torch.empty(nchunks * (k + 1), dtype=torch.long)
            kpairs = torch.empty_like(pairs)
            lib = sparse_native.load()
            if lib.scaf_kmajor(_ptr(row_ptr), _ptr(pairs), m, k, nchunks, _ptr(kptr),
                               _ptr(kpairs), _threads()):
                raise ValueError(f'sparse conv: kernel volume {k} too large for the C kernels')
            self._kmajor[inverse] = nchunks, kptr, kpairs
        return self._kmajor[inverse]

    @property
    def table(self) -> torch.Tensor:
        """``(M, K)`` int64, the input row read by (output, offset); ``N`` = none."""
        if self._table is None:
            row_ptr, pairs = self._pairs
            m, k = row_ptr.shape[0] - 1, self.kernel_volume
            lib = sparse_native.load()
            if lib is not None:
                table = torch.empty((m, k), dtype=torch.long)
                lib.scaf_pairs_to_table(_ptr(row_ptr), _ptr(pairs), m, k, self.n_in,
                                        _ptr(table))
            else:
                table = torch.full((m * k,), self.n_in, dtype=torch.long)
                rows = torch.repeat_interleave(torch.arange(m), row_ptr.diff())
                table[rows * k + pairs[:, 0].long()] = pairs[:, 1].long()
                table = table.view(m, k)
            self._table = table
        return self._table

    def pairs(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return the real pairs, compacted per output row (C kernels' layout, built once).

        Returns:
            ``row_ptr (M + 1,)`` int64 and ``pairs (P, 2)`` int32 ``(offset k, input row j)``;
            output row ``i``'s pairs are ``pairs[row_ptr[i]:row_ptr[i + 1]]``, offset order.
        """
        if self._pairs is None:
            self._pairs = _compact(self._table, self.n_in)
        return self._pairs

    def inverse_pairs(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pairs` of the transposed rulebook, ``(k, output row i)`` per input row."""
        if self._inverse_pairs is None:
            lib = sparse_native.load()
            if lib is not None:
                row_ptr, pairs = self.pairs()
                inv_ptr = torch.empty(self.n_in + 1, dtype=torch.long)
                inv = torch.empty_like(pairs)
                if lib.scaf_transpose_pairs(_ptr(row_ptr), _ptr(pairs), row_ptr.shape[0] - 1,
                                            self.n_in, _ptr(inv_ptr), _ptr(inv)):
                    raise MemoryError('sparse conv: out of memory transposing the rulebook')
                self._inverse_pairs = inv_ptr, inv
            else:
                self._inverse_pairs = _compact(self.inverse(), self.table.shape[0])
        return self._inverse_pairs

    def inverse(self) -> torch.Tensor:
        """``(N, K)`` int64: the output row that reads input ``j`` at offset ``k``, or ``M``.

        Built once and kept with the rulebook.
        """
        if self._inverse is None:
            table = self.table
            m, k = table.shape
            inv = torch.full((self.n_in * k + 1,), m, dtype=torch.long, device=table.device)
            rows = torch.arange(m, device=table.device)[:, None].expand(m, k)
            offs = torch.arange(k, device=table.device)[None].expand(m, k)
            flat = torch.where(table < self.n_in, table * k + offs,
                               torch.full_like(table, self.n_in * k))
            inv[flat.reshape(-1)] = rows.reshape(-1)
            self._inverse = inv[:-1].view(self.n_in, k)
        return self._inverse


def _compact(table: torch.Tensor, n_in: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Dense ``(M, K)`` table -> ``row_ptr (M + 1,)``, ``pairs (P, 2)`` int32, offset order."""
    m, k = table.shape
    valid = table < n_in
    row_ptr = torch.zeros(m + 1, dtype=torch.long, device=table.device)
    row_ptr[1:] = valid.sum(1).cumsum(0)
    offs = torch.arange(k, device=table.device).expand(m, k)
    pairs = torch.stack([offs[valid], table[valid]], 1).int()
    return row_ptr, pairs.contiguous()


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


def _native_rulebook(lib, c32: torch.Tensor, in_shape, out_c: torch.Tensor, out_shape,
                     ks, stride, padding) -> NeighbourTable:
    """Rulebook of outputs ``out_c`` over inputs ``c32`` from the C column index."""
    n, m = c32.shape[0], out_c.shape[0]
    k_total = ks[0] * ks[1] * ks[2]
    row_ptr = torch.empty(m + 1, dtype=torch.long)
    pairs = torch.empty((max(1, m * k_total), 2), dtype=torch.int32)   # room for all
    shp, k_, s_, p_ = (_i64(v) for v in (in_shape, ks, stride, padding))
    total = lib.scaf_rulebook(_ptr(c32), n, shp, _ptr(out_c), m, k_, s_, p_, _ptr(row_ptr),
                              _ptr(pairs), _threads())
    if total < 0:
        raise MemoryError('sparse conv: out of memory building the rulebook')
    # a copy of the real pairs: the room for M * K of them is given back at once
    return NeighbourTable(out_c, tuple(out_shape), None, n,
                          pairs=(row_ptr, pairs[:total].clone()), kernel_volume=k_total)


def _native_strided_sites(lib, c32: torch.Tensor, ks, stride, padding,
                          out_shape) -> Optional[torch.Tensor]:
    """Output sites ``(M, 4)`` int32 of a regular convolution, in linear-key order."""
    n = c32.shape[0]
    batch = int(c32[:, 0].max()) + 1 if n else 1
    words = (out_shape[2] + 63) // 64
    mask = torch.zeros(batch * out_shape[0] * out_shape[1] * words, dtype=torch.long)
    shp, k_, s_, p_ = (_i64(v) for v in (out_shape, ks, stride, padding))
    m = lib.scaf_strided_mask(_ptr(c32), n, shp, k_, s_, p_, _ptr(mask), words, batch)
    if m < 0:
        return None     # kernel wider than the C path handles (or no memory): torch path
    out_c = torch.empty((m, 4), dtype=torch.int32)
    lib.scaf_mask_sites(_ptr(mask), words, batch, shp, _ptr(out_c))
    return out_c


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
        native: use the C kernels (column index) when loaded and ``coords`` is on the CPU;
            ``False`` forces the vectorised ``searchsorted`` path (same result).

    Returns:
        :class:`NeighbourTable`; a regular convolution's outputs are sorted by linear key,
        matching :func:`scafusion_core.testing.sparse_reference.sparse_conv_pairs`.
    """
    ks = tuple(int(k) for k in kernel_size)
    in_shape = tuple(int(s) for s in spatial_shape)
    n = coords.shape[0]
    lib = sparse_native.load() if native and not coords.is_cuda else None
    # the C kernels read int32 coordinates: the encoder's own (no copy) where they are that
    c32 = (coords if coords.dtype == torch.int32 and coords.is_contiguous()
           else coords.int().contiguous()) if lib is not None else None
    if subm:
        stride, padding = (1, 1, 1), tuple(k // 2 for k in ks)
        out_shape = in_shape
        if lib is not None:
            return _native_rulebook(lib, c32, in_shape, c32, out_shape, ks, stride, padding)
    else:
        stride = tuple(int(s) for s in stride)
        padding = tuple(int(p) for p in padding)
        out_shape = tuple((in_shape[a] + 2 * padding[a] - ks[a]) // stride[a] + 1
                          for a in range(3))
        if lib is not None:
            out_c = _native_strided_sites(lib, c32, ks, stride, padding, out_shape)
            if out_c is not None:
                return _native_rulebook(lib, c32, in_shape, out_c, out_shape, ks, stride,
                                        padding)
    c = coords.long()
    if subm:
        out_c = c
    else:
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


def _native_conv(lib, x: torch.Tensor, w_kio: torch.Tensor, rules: NeighbourTable,
                 inverse: bool = False, bias: Optional[torch.Tensor] = None,
                 residual: Optional[torch.Tensor] = None, relu: bool = False) -> torch.Tensor:
    """Convolve ``(N, C_i)`` -> ``(M, C_o)`` over the rulebook's real pairs (C kernel).

    ``inverse``: over the transposed pairs (the input gradient; ``w_kio`` then ``(K, Co, Ci)``
    of the forward). Widths the offset-major kernel takes (``scaf_kmajor_width``: 16, 32, 64, 128,
    ... on AVX-512) go through it, narrower ones through the row-major kernel. The fused
    epilogue ``relu?(out + bias + residual)`` is applied in the same pass (inference only: no
    autograd through it).
    """
    x = x.contiguous()
    _, ci, co = w_kio.shape
    row_ptr, pr = rules.inverse_pairs() if inverse else rules.pairs()
    m = row_ptr.shape[0] - 1
    out = torch.empty((m, co), dtype=x.dtype)
    if bias is not None:
        bias = bias.detach().to(torch.float32).contiguous()
    if residual is not None:
        residual = residual.detach().contiguous()
        if residual.shape != (m, co) or residual.dtype != torch.float32:
            raise ValueError(f'sparse conv residual must be ({m}, {co}) float32, got '
                             f'{tuple(residual.shape)} {residual.dtype}')
    b_ptr = None if bias is None else _ptr(bias)
    r_ptr = None if residual is None else _ptr(residual)
    if lib.scaf_kmajor_width(co):
        nchunks, kptr, kpairs = rules.kmajor(inverse)
        lib.scaf_conv_kmajor(_ptr(x), ci, _ptr(w_kio), co, _ptr(kptr), _ptr(kpairs),
                             w_kio.shape[0], nchunks, m, _ptr(out), b_ptr, r_ptr, int(relu),
                             _threads())
    else:
        lib.scaf_conv_forward(_ptr(x), ci, _ptr(w_kio), co, _ptr(row_ptr), _ptr(pr), m,
                              _ptr(out), b_ptr, r_ptr, int(relu), _threads())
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
        return _native_conv(lib, feats, _weight_kio(weight), rules)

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
            g_feats = _native_conv(lib, grad_out, w_koi, rules, inverse=True)
        if ctx.needs_input_grad[1]:
            gw = torch.empty((k, c_in, c_out), dtype=feats.dtype)
            x = feats.contiguous()
            if lib.scaf_kmajor_width(c_out):     # offset-major, register-tiled
                nchunks, kptr, kpairs = rules.kmajor()
                rc = lib.scaf_conv_weight_grad_kmajor(_ptr(x), c_in, _ptr(grad_out), c_out, k,
                                                      _ptr(kptr), _ptr(kpairs), nchunks,
                                                      _ptr(gw), _threads())
            else:
                row_ptr, pr = rules.pairs()
                rc = lib.scaf_conv_weight_grad(_ptr(x), c_in, _ptr(grad_out), c_out, k,
                                               _ptr(row_ptr), _ptr(pr), row_ptr.shape[0] - 1,
                                               _ptr(gw), _threads())
            if rc:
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
            return _native_conv(lib, feats, _weight_kio(weight), rules, bias=bias,
                                residual=residual, relu=relu)
        return epilogue(_NativeSparseConv.apply(feats, weight, rules, lib), bias, residual,
                        relu)
    c_out, c_in = weight.shape[0], weight.shape[-1]
    padded = torch.cat([feats, feats.new_zeros((1, c_in))], 0)
    cols = padded[rules.table].reshape(rules.table.shape[0], -1)    # (M, K * C_in)
    w = weight.reshape(c_out, -1, c_in).permute(1, 2, 0).reshape(-1, c_out)
    return epilogue(cols @ w, bias, residual, relu)
