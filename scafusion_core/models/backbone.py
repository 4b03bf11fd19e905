"""Swin-T camera backbone with mmdet block semantics and optional Mona adapters (spec §3.1).

Block semantics follow mmdet's ``ShiftWindowMSA``: pad right/bottom to a multiple of the
window, roll by ``-shift`` (odd blocks), build the shifted-window mask on the *padded* map
(value -100), window attention with a relative position bias, reverse roll, crop, DropPath.
PatchMerging uses the original Microsoft concat order ``[x0, x1, x2, x3]`` and parameter
names follow the original Microsoft checkpoint, so an ImageNet Swin-T state dict loads as-is
(``scafusion_core.convert.swin`` handles mmdet-layout files).
"""
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import torch
from torch import nn
import torch.nn.functional as F

from scafusion_core.models.mona import Mona, MonaConfig


@dataclass
class SwinConfig:
    """Swin settings; defaults are BEVFusion's Swin-T (nuScenes)."""

    in_channels: int = 3
    embed_dim: int = 96
    depths: Sequence[int] = (2, 2, 6, 2)
    num_heads: Sequence[int] = (3, 6, 12, 24)
    patch_size: int = 4
    window_size: int = 7
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    qk_scale: Optional[float] = None
    drop_rate: float = 0.0
    attn_drop_rate: float = 0.0
    drop_path_rate: float = 0.2
    patch_norm: bool = True
    out_indices: Sequence[int] = (1, 2, 3)
    mona: bool = False
    mona_cfg: MonaConfig = field(default_factory=MonaConfig)
    freeze_non_mona: bool = False


def drop_path(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Per-sample stochastic depth on ``(B, ...)``, rescaled by ``1 / (1 - p)``."""
    if p == 0.0 or not training:
        return x
    keep = 1.0 - p
    shape = (x.shape[0],) + (1,) * (x.dim() - 1)
    mask = x.new_empty(shape).bernoulli_(keep)
    return x * mask / keep


class DropPath(nn.Module):
    """Stochastic depth module wrapper around :func:`drop_path`."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return drop_path(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f'p={self.p}'


def relative_position_index(window: int) -> torch.Tensor:
    """Return ``(w*w, w*w)`` long index into the ``(2w-1)^2`` bias table."""
    coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window),
                                        indexing='ij')).flatten(1)  # (2, w*w)
    rel = coords[:, :, None] - coords[:, None, :] + (window - 1)  # (2, L, L)
    return rel[0] * (2 * window - 1) + rel[1]


def window_partition(x: torch.Tensor, window: int) -> torch.Tensor:
    """``(B, H, W, C)`` with H, W multiples of ``window`` -> ``(B*nW, window*window, C)``."""
    b, h, w, c = x.shape
    x = x.view(b, h // window, window, w // window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window * window, c)


def window_reverse(windows: torch.Tensor, window: int, h: int, w: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: ``(B*nW, window*window, C)`` -> ``(B, H, W, C)``."""
    c = windows.shape[-1]
    b = windows.shape[0] // ((h // window) * (w // window))
    x = windows.view(b, h // window, w // window, window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)


def shifted_window_mask(hp: int, wp: int, window: int, shift: int,
                        device=None) -> torch.Tensor:
    """Return the SW-MSA mask ``(nW, L, L)`` on the padded ``hp x wp`` map (0 or -100)."""
    img = torch.zeros(1, hp, wp, 1, device=device)
    slices = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    cnt = 0
    for hs in slices:
        for ws in slices:
            img[:, hs, ws, :] = cnt
            cnt += 1
    mw = window_partition(img, window).squeeze(-1)  # (nW, L)
    diff = mw[:, None, :] - mw[:, :, None]
    return torch.zeros_like(diff).masked_fill(diff != 0, -100.0)


class WindowAttention(nn.Module):
    """Multi-head self-attention in a window with relative position bias.

    ``(B*nW, L, C)`` (+ optional mask ``(nW, L, L)``) -> ``(B*nW, L, C)``.
    """

    def __init__(self, dim: int, heads: int, window: int, qkv_bias: bool = True,
                 qk_scale: Optional[float] = None, attn_drop: float = 0.0,
                 proj_drop: float = 0.0):
        super().__init__()
        self.dim = dim
        self.heads = heads
        self.window = window
        self.scale = qk_scale or (dim // heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(
            torch.zeros((2 * window - 1) ** 2, heads))
        self.register_buffer('relative_position_index', relative_position_index(window),
                             persistent=False)
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(proj_drop)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def _inference_bias(self, n: int, mask: Optional[torch.Tensor],
                        dtype: torch.dtype) -> torch.Tensor:
        """Relative position bias (+ shift mask) ``(1 or nW, heads, L, L)``, kept per shape.

        The mask's -100 becomes -inf here: the same softmax in float32 (e^-100 is below its
        resolution beside the unmasked weights), but no denormal weights, which made the
        shifted blocks' attention and projection 3-10x slower on CPU. Rebuilt when the bias
        table changes (its version counter moves on every in-place update, e.g. a load).
        """
        table = self.relative_position_bias_table
        # not cached: an inference tensor (made under inference_mode, no version counter), or
        # a trace / export (fake tensors; the graph computes the bias itself)
        cacheable = not table.is_inference() and not torch.compiler.is_compiling()
        key = None
        if cacheable:
            # the mask by identity: the cache holds a reference, so its id cannot be reused
            key = (n, table._version, table.data_ptr(), dtype, table.device)
            cached = self.__dict__.get('_bias_cache')
            if cached is not None and cached[0] == key and cached[1] is mask:
                return cached[2]
        bias = table[self.relative_position_index.reshape(-1)]
        bias = bias.reshape(n, n, -1).permute(2, 0, 1).unsqueeze(0).to(dtype)
        if mask is not None:
            bias = bias + mask[:, None].to(dtype).masked_fill(mask[:, None] < 0, float('-inf'))
        bias = bias.contiguous()
        if cacheable:
            self.__dict__['_bias_cache'] = (key, mask, bias)
        return bias

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        bw, n, c = x.shape
        qkv = self.qkv(x).reshape(bw, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        if not self.training and not torch.is_grad_enabled():
            # inference: one fused attention kernel, bias (+ shift mask) as its additive mask
            bias = self._inference_bias(n, mask, q.dtype)
            if mask is not None:
                bias = bias.repeat(bw // mask.shape[0], 1, 1, 1)
            x = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=self.scale)
            return self.proj(x.transpose(1, 2).reshape(bw, n, c))
        attn = (q * self.scale) @ k.transpose(-2, -1)  # (bw, heads, n, n)
        bias = self.relative_position_bias_table[self.relative_position_index.reshape(-1)]
        bias = bias.reshape(n, n, -1).permute(2, 0, 1)
        attn = attn + bias.unsqueeze(0)
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.view(bw // nw, nw, self.heads, n, n) + mask[None, :, None]
            attn = attn.view(-1, self.heads, n, n)
        attn = self.attn_drop(attn.softmax(dim=-1))
        x = (attn @ v).transpose(1, 2).reshape(bw, n, c)
        return self.proj_drop(self.proj(x))


class Mlp(nn.Module):
    """``Linear(C, hidden) -> GELU -> Linear(hidden, C)``, dropout after each linear."""

    def __init__(self, dim: int, hidden: int, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class SwinBlock(nn.Module):
    """One Swin block (W-MSA if ``shift == 0`` else SW-MSA), optional Mona after attn and FFN.

    ``(B, H*W, C)`` on grid ``hw_shape`` -> same.
    """

    def __init__(self, dim: int, heads: int, window: int, shift: int, mlp_ratio: float,
                 qkv_bias: bool, qk_scale: Optional[float], drop: float, attn_drop: float,
                 drop_path_p: float, mona: bool, mona_cfg: MonaConfig):
        super().__init__()
        self.window = window
        self.shift = shift
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads, window, qkv_bias, qk_scale, attn_drop, drop)
        self.drop_path = DropPath(drop_path_p)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), drop)
        self.use_mona = mona
        if mona:
            self.mona1 = Mona(dim, mona_cfg)
            self.mona2 = Mona(dim, mona_cfg)

    def _shift_mask(self, hp: int, wp: int, x: torch.Tensor) -> torch.Tensor:
        """SW-MSA mask for the padded map, built once per (shape, device, dtype)."""
        if torch.compiler.is_compiling():       # a trace / export builds it in the graph
            return shifted_window_mask(hp, wp, self.window, self.shift,
                                       device=x.device).to(x.dtype)
        key = (hp, wp, x.device, x.dtype)
        cached = self.__dict__.get('_mask_cache')
        if cached is None or cached[0] != key:
            mask = shifted_window_mask(hp, wp, self.window, self.shift, device=x.device)
            self.__dict__['_mask_cache'] = cached = (key, mask.to(x.dtype))
        return cached[1]

    def _attention(self, x: torch.Tensor, hw_shape: Tuple[int, int]) -> torch.Tensor:
        b, _, c = x.shape
        h, w = hw_shape
        ws = self.window
        x = x.view(b, h, w, c)
        pad_r = (ws - w % ws) % ws
        pad_b = (ws - h % ws) % ws
        x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
        hp, wp = h + pad_b, w + pad_r
        mask = None
        if self.shift > 0:
            x = torch.roll(x, shifts=(-self.shift, -self.shift), dims=(1, 2))
            mask = self._shift_mask(hp, wp, x)
        win = self.attn(window_partition(x, ws), mask)
        x = window_reverse(win, ws, hp, wp)
        if self.shift > 0:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        return x[:, :h, :w, :].reshape(b, h * w, c)

    def forward(self, x: torch.Tensor, hw_shape: Tuple[int, int]) -> torch.Tensor:
        x = x + self.drop_path(self._attention(self.norm1(x), hw_shape))
        if self.use_mona:
            x = self.mona1(x, hw_shape)
        x = x + self.drop_path(self.mlp(self.norm2(x)))
        if self.use_mona:
            x = self.mona2(x, hw_shape)
        return x


class PatchMerging(nn.Module):
    """2x2 merge, original concat order ``[x0, x1, x2, x3]`` -> LN(4C) -> Linear(4C, 2C).

    ``(B, H*W, C)`` -> ``(B, ceil(H/2)*ceil(W/2), 2C)`` (odd maps are zero-padded).
    """

    def __init__(self, dim: int):
        super().__init__()
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)
        self.norm = nn.LayerNorm(4 * dim)

    def forward(self, x: torch.Tensor, hw_shape: Tuple[int, int]):
        b, _, c = x.shape
        h, w = hw_shape
        x = x.view(b, h, w, c)
        if h % 2 or w % 2:
            x = F.pad(x, (0, 0, 0, w % 2, 0, h % 2))
        x0 = x[:, 0::2, 0::2]
        x1 = x[:, 1::2, 0::2]
        x2 = x[:, 0::2, 1::2]
        x3 = x[:, 1::2, 1::2]
        x = torch.cat([x0, x1, x2, x3], dim=-1)
        nh, nw = x.shape[1], x.shape[2]
        x = self.reduction(self.norm(x.reshape(b, nh * nw, 4 * c)))
        return x, (nh, nw)


class PatchEmbed(nn.Module):
    """Conv ``patch x patch`` stride ``patch`` + optional LN: ``(B, 3, H, W)`` -> tokens."""

    def __init__(self, in_ch: int, dim: int, patch: int, norm: bool):
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_ch, dim, patch, stride=patch)
        self.norm = nn.LayerNorm(dim) if norm else None

    def forward(self, x: torch.Tensor):
        h, w = x.shape[-2:]
        p = self.patch
        if h % p or w % p:
            x = F.pad(x, (0, (p - w % p) % p, 0, (p - h % p) % p))
        x = self.proj(x)
        hw = (x.shape[2], x.shape[3])
        x = x.flatten(2).transpose(1, 2)
        if self.norm is not None:
            x = self.norm(x)
        return x, hw


class SwinStage(nn.Module):
    """``depth`` blocks (alternating shift) then an optional PatchMerging."""

    def __init__(self, dim: int, depth: int, heads: int, cfg: SwinConfig,
                 dpr: List[float], downsample: bool):
        super().__init__()
        ws = cfg.window_size
        self.blocks = nn.ModuleList([
            SwinBlock(dim, heads, ws, 0 if j % 2 == 0 else ws // 2, cfg.mlp_ratio, cfg.qkv_bias,
                      cfg.qk_scale, cfg.drop_rate, cfg.attn_drop_rate, dpr[j], cfg.mona,
                      cfg.mona_cfg)
            for j in range(depth)])
        self.downsample = PatchMerging(dim) if downsample else None

    def forward(self, x: torch.Tensor, hw_shape: Tuple[int, int]):
        for blk in self.blocks:
            x = blk(x, hw_shape)
        out, out_hw = x, hw_shape
        if self.downsample is not None:
            x, hw_shape = self.downsample(x, hw_shape)
        return x, hw_shape, out, out_hw


class SwinTransformer(nn.Module):
    """Swin-T image backbone: ``(BN, 3, H, W)`` -> list of ``(BN, C_i, H_i, W_i)``.

    ``C_i = embed_dim * 2**i``, ``H_i = H / (4 * 2**i)`` for ``i`` in ``out_indices``.
    nuScenes (256x704): (BN,192,32,88), (BN,384,16,44), (BN,768,8,22).
    """

    def __init__(self, cfg: SwinConfig = None):
        super().__init__()
        cfg = cfg or SwinConfig()
        self.cfg = cfg
        self.patch_embed = PatchEmbed(cfg.in_channels, cfg.embed_dim, cfg.patch_size,
                                      cfg.patch_norm)
        self.pos_drop = nn.Dropout(cfg.drop_rate)
        total = sum(cfg.depths)
        dpr = torch.linspace(0, cfg.drop_path_rate, total).tolist() if total > 1 else [
            cfg.drop_path_rate] * total
        self.layers = nn.ModuleList()
        start = 0
        n = len(cfg.depths)
        self.num_features = [int(cfg.embed_dim * 2 ** i) for i in range(n)]
        for i in range(n):
            d = cfg.depths[i]
            self.layers.append(SwinStage(self.num_features[i], d, cfg.num_heads[i], cfg,
                                         dpr[start:start + d], downsample=i < n - 1))
            start += d
        for i in cfg.out_indices:
            self.add_module(f'norm{i}', nn.LayerNorm(self.num_features[i]))
        self._init_linear()
        if cfg.freeze_non_mona:
            self.freeze_non_mona()

    def _init_linear(self):
        """Init every Linear with trunc_normal(0.02) / zero bias and LayerNorms with 1 / 0.

        Mona's Linear layers keep PyTorch's init when ``mona_cfg.linear_init`` is 'torch'.
        """
        keep_mona = self.cfg.mona_cfg.linear_init == 'torch'
        for name, m in self.named_modules():
            if keep_mona and isinstance(m, nn.Linear) and '.mona' in f'.{name}':
                continue
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def freeze_non_mona(self) -> int:
        """Set ``requires_grad=False`` on every parameter without 'mona' in its name.

        Returns the number of parameters (elements) left trainable.
        """
        trainable = 0
        for name, p in self.named_parameters():
            keep = 'mona' in name
            p.requires_grad_(keep)
            trainable += p.numel() if keep else 0
        return trainable

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        x, hw = self.patch_embed(x)
        x = self.pos_drop(x)
        outs = []
        for i, stage in enumerate(self.layers):
            x, hw, out, out_hw = stage(x, hw)
            if i in self.cfg.out_indices:
                out = getattr(self, f'norm{i}')(out)
                outs.append(out.view(-1, out_hw[0], out_hw[1], out.shape[-1])
                            .permute(0, 3, 1, 2).contiguous())
        return outs
