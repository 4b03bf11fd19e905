"""Hard voxelization in plain PyTorch (spec §3.5, §5), BEVFusion semantics.

BEVFusion's voxelizer (``mmdet3d/ops/voxel``) walks the points in order; each point goes to the
voxel ``floor((p - range_min) / voxel_size)``. A voxel is created when its first point arrives,
as long as fewer than ``max_voxels`` exist, and it keeps at most ``max_num_points`` points
(first-come). Coordinates come out in **(x, y, z)** order (unlike stock mmcv's z, y, x). This
module reproduces that without a compiled kernel: the voxels are ordered by the index of their
first point, which is exactly the order in which the sequential kernel creates them.
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
from torch import nn


@dataclass
class VoxelizationConfig:
    """Voxel grid and caps; defaults are the nuScenes BEVFusion values (spec §3.5)."""

    voxel_size: Tuple[float, float, float] = (0.075, 0.075, 0.2)
    point_cloud_range: Tuple[float, float, float, float, float, float] = (
        -54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    max_num_points: int = 10
    max_voxels: Tuple[int, int] = (120000, 160000)  # (train, test)
    reduce: bool = True  # mean over the points of a voxel (BEVFusion ``voxelize_reduce``)


def grid_size(cfg: VoxelizationConfig) -> Tuple[int, int, int]:
    """Return the voxel grid ``(nx, ny, nz)`` = round((max - min) / voxel_size), as mmcv does."""
    r, v = cfg.point_cloud_range, cfg.voxel_size
    return tuple(int(round((r[i + 3] - r[i]) / v[i])) for i in range(3))


def voxelize_single(points: torch.Tensor, voxel_size: Sequence[float],
                    point_cloud_range: Sequence[float], max_num_points: int,
                    max_voxels: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxelize one point cloud.

    Args:
        points: ``(P, C)`` float, the first three columns are x, y, z.
        voxel_size: ``(vx, vy, vz)``.
        point_cloud_range: ``(x0, y0, z0, x1, y1, z1)``; a point is kept when its voxel index
            lies in ``[0, grid)`` on every axis.
        max_num_points: cap of points per voxel (first-come).
        max_voxels: cap of voxels (first-come by the first point of each voxel).

    Returns:
        voxels ``(M, max_num_points, C)`` zero-padded, coords ``(M, 3)`` int32 ``(x, y, z)``,
        num_points ``(M,)`` int32. Voxels are in creation order.
    """
    device, dtype = points.device, points.dtype
    n_ch = points.shape[1]
    cfg = VoxelizationConfig(voxel_size=tuple(voxel_size),
                             point_cloud_range=tuple(point_cloud_range))
    grid = torch.tensor(grid_size(cfg), device=device)
    vmin = torch.tensor(point_cloud_range[:3], dtype=torch.float32, device=device)
    vsz = torch.tensor(voxel_size, dtype=torch.float32, device=device)
    # Same float32 formula as the reference kernel.
    c = torch.floor((points[:, :3].float() - vmin) / vsz).long()
    valid = ((c >= 0) & (c < grid)).all(dim=1)
    idx = torch.nonzero(valid, as_tuple=False).squeeze(1)  # ascending point order
    empty = (points.new_zeros((0, max_num_points, n_ch)),
             torch.zeros((0, 3), dtype=torch.int32, device=device),
             torch.zeros((0,), dtype=torch.int32, device=device))
    if idx.numel() == 0 or max_voxels <= 0 or max_num_points <= 0:
        return empty
    c = c[idx]
    key = (c[:, 0] * grid[1] + c[:, 1]) * grid[2] + c[:, 2]
    uniq, inv = torch.unique(key, return_inverse=True)
    pos = torch.arange(idx.numel(), device=device)
    first = torch.full((uniq.numel(),), idx.numel(), dtype=torch.long, device=device)
    first = first.scatter_reduce(0, inv, pos, reduce='amin')
    order = torch.argsort(first)  # voxel creation order
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)
    vid = rank[inv]  # voxel id of each valid point, in creation order
    keep = vid < max_voxels
    vid, pos = vid[keep], pos[keep]
    # Slot of each point inside its voxel: stable sort keeps point order within a voxel.
    sorted_vid, perm = torch.sort(vid, stable=True)
    n_vox = int(min(max_voxels, uniq.numel()))
    counts = torch.bincount(sorted_vid, minlength=n_vox)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(sorted_vid.numel(), device=device) - starts[sorted_vid]
    ok = slot < max_num_points
    sel_vid, sel_slot = sorted_vid[ok], slot[ok]
    sel_pt = idx[pos[perm[ok]]]
    voxels = points.new_zeros((n_vox, max_num_points, n_ch))
    voxels[sel_vid, sel_slot] = points[sel_pt].to(dtype)
    num = torch.clamp(counts, max=max_num_points).to(torch.int32)
    coords = c[first[order[:n_vox]]].to(torch.int32)
    return voxels, coords, num


class Voxelization(nn.Module):
    """Hard voxelization of a batch of point clouds (spec §3.5).

    ``max_voxels[0]`` is used in training mode, ``max_voxels[1]`` in eval mode.
    """

    def __init__(self, cfg: VoxelizationConfig = None):
        super().__init__()
        self.cfg = cfg or VoxelizationConfig()

    @property
    def grid_size(self) -> Tuple[int, int, int]:
        """Voxel grid ``(nx, ny, nz)``."""
        return grid_size(self.cfg)

    @torch.no_grad()
    def forward(self, points: List[torch.Tensor]
                ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Voxelize a list of B clouds.

        Args:
            points: list of B ``(P_b, C)`` tensors ``[x, y, z, ...]``.

        Returns:
            feats ``(M, C)`` (mean of the points; ``(M, T, C)`` zero-padded when
            ``cfg.reduce`` is False), coords ``(M, 4)`` int32 ``(b, x, y, z)``,
            num_points ``(M,)`` int32.
        """
        cfg = self.cfg
        max_voxels = cfg.max_voxels[0] if self.training else cfg.max_voxels[1]
        feats, coords, nums = [], [], []
        for b, pts in enumerate(points):
            v, c, n = voxelize_single(pts, cfg.voxel_size, cfg.point_cloud_range,
                                      cfg.max_num_points, max_voxels)
            feats.append(v)
            coords.append(nn.functional.pad(c, (1, 0), value=b))
            nums.append(n)
        feats = torch.cat(feats, 0)
        coords = torch.cat(coords, 0)
        nums = torch.cat(nums, 0)
        if cfg.reduce:
            feats = feats.sum(dim=1) / nums.clamp(min=1).to(feats.dtype).view(-1, 1)
        return feats, coords, nums
