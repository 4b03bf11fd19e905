"""Depth supervision of the view transform from the LiDAR depth image (training only).

Not part of the spec's SCAFusion or BEVFusion (whose DepthLSS learns depth only through the
detection loss); it is BEVDepth's explicit depth loss (Li et al., 2022), added because the
lunar-lite view transform never learned depth that way: on the boulder-field validation frames
its depth distributions are nearly flat (normalised entropy about 0.9, the most likely bin a
median 6 m from the LiDAR depth), so every pixel's features are spread along its whole ray and
the camera BEV cannot place a rock (``docs/detection_quality.md``). The loss has no parameters
and the deploy model carries nothing of it.

Target per feature cell: the nearest LiDAR depth (camera-frame z, as the depth image holds)
among the cell's ``stride x stride`` pixels, as a one-hot over the depth bins of
``vtransform.dbound``; cells without a point, or with the depth outside the bins, are left
out. Loss: binary cross-entropy of the predicted per-bin probabilities against it, summed over
the bins and averaged over the supervised cells (BEVDepth's form), times ``weight``.
"""
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F


@dataclass
class DepthSupervisionConfig:
    """``weight``: scale of the loss (0 = off, the spec's recipe; BEVDepth uses 3).

    ``input_dropout``: in training, the probability that a feature cell's LiDAR depth is
    hidden from the depth net's input (the loss still uses it). DepthLSS reads the LiDAR depth
    image as an input, so where the loss has a target the input already holds the answer, and
    depth supervised only there teaches the net to copy it; a rock the LiDAR missed has no
    depth input at all. Hiding cells makes the net infer their depth from the image.
    """

    weight: float = 0.0
    input_dropout: float = 0.0


def depth_input_keep(batch: int, cameras: int, feature_size: Sequence[int], p: float,
                     device=None) -> torch.Tensor:
    """Random keep mask ``(B, N, 1, fH, fW)`` of the depth net's LiDAR input (1 = keep)."""
    fh, fw = int(feature_size[0]), int(feature_size[1])
    return (torch.rand(batch, cameras, 1, fh, fw, device=device) >= p).float()


def nearest_depth(depth_image: torch.Tensor, feature_size: Sequence[int]) -> torch.Tensor:
    """Nearest LiDAR depth per feature cell ``(B*N, fH, fW)`` (``inf`` where no point fell).

    Args:
        depth_image: ``(B, N, 1, H, W)`` camera-frame depth of the projected points, 0 where no
            point fell.
        feature_size: ``(fH, fW)``, with ``H = s * fH`` and ``W = s * fW``.
    """
    b, n, _, h, w = depth_image.shape
    fh, fw = int(feature_size[0]), int(feature_size[1])
    if h % fh or w % fw or h // fh != w // fw:
        raise ValueError(f'depth image {h}x{w} is not a whole stride of the features {fh}x{fw}')
    s = h // fh
    d = depth_image.reshape(b * n, fh, s, fw, s).permute(0, 1, 3, 2, 4).reshape(b * n, fh, fw, -1)
    return torch.where(d > 0, d, torch.full_like(d, float('inf'))).min(-1).values


def depth_targets(depth_image: torch.Tensor, feature_size: Sequence[int],
                  dbound: Sequence[float]):
    """One-hot depth bins per feature cell from the LiDAR depth image.

    Bin ``k`` holds depths in ``[d_min + k * step, d_min + (k + 1) * step)``; the frustum
    samples it at its near edge ``d_min + k * step``.

    Args:
        depth_image: ``(B, N, 1, H, W)``, as :func:`nearest_depth`.
        feature_size: ``(fH, fW)``.
        dbound: ``(d_min, d_max, step)`` of the view transform's depth bins.

    Returns:
        ``(targets (B*N, D, fH, fW) float, valid (B*N, fH, fW) bool)``.
    """
    d = nearest_depth(depth_image, feature_size)
    lo, hi, step = (float(v) for v in dbound)
    n_bins = int(round((hi - lo) / step))
    idx = torch.floor((d - lo) / step)
    valid = torch.isfinite(d) & (idx >= 0) & (idx < n_bins)
    idx = torch.where(valid, idx, torch.zeros_like(idx)).long()
    targets = F.one_hot(idx, n_bins).permute(0, 3, 1, 2).to(depth_image.dtype)
    return targets, valid


def depth_loss(depth: torch.Tensor, depth_image: torch.Tensor, dbound: Sequence[float]
               ) -> torch.Tensor:
    """Unweighted loss of the predicted depth ``(B, N, D, fH, fW)`` (softmax over ``D``)."""
    b, n, n_bins, fh, fw = depth.shape
    targets, valid = depth_targets(depth_image, (fh, fw), dbound)
    if targets.shape[1] != n_bins:
        raise ValueError(f'{n_bins} predicted depth bins, dbound {tuple(dbound)} gives '
                         f'{targets.shape[1]}')
    p = depth.reshape(b * n, n_bins, fh, fw).permute(0, 2, 3, 1)[valid]     # (V, D)
    t = targets.permute(0, 2, 3, 1)[valid]
    if p.numel() == 0:
        return depth.sum() * 0.0
    p = p.float().clamp(1e-6, 1.0 - 1e-6)
    return F.binary_cross_entropy(p, t.float(), reduction='sum') / p.shape[0]
