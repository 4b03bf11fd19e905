"""Hard voxelization in plain PyTorch (spec §3.5, §5), BEVFusion semantics.

BEVFusion's voxelizer (``mmdet3d/ops/voxel``) walks the points in order; each point goes to the
voxel ``floor((p - range_min) / voxel_size)``. A voxel is created when its first point arrives,
as long as fewer than ``max_voxels`` exist, and it keeps at most ``max_num_points`` points
(first-come). Coordinates come out in **(x, y, z)** order (unlike stock mmcv's z, y, x). This
module reproduces that without a compiled kernel: the voxels are ordered by the index of their
first point, which is exactly the order in which the sequential kernel creates them.

On CPU with float32 points the same rules run as one sequential pass in C
(``csrc/voxelize.c``, built with the sparse-conv kernels by :mod:`.sparse_native`), with the
same results; this torch code is the specification and the fallback.
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import ctypes

import torch
from torch import nn

from . import sparse_native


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
    lib = _native_lib(points, max_num_points, max_voxels)
    if lib is not None:
        return _voxelize_native(lib, points.contiguous(), voxel_size, point_cloud_range,
                                max_num_points, max_voxels)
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


def _native_lib(points: torch.Tensor, max_num_points: int, max_voxels: int):
    """Return the C kernels when they take this cloud (float32 on the CPU), else ``None``."""
    if (points.device.type != 'cpu' or points.dtype != torch.float32 or points.dim() != 2
            or points.shape[1] < 3 or max_voxels <= 0 or max_num_points <= 0):
        return None
    return sparse_native.load()


def _assign_native(lib, points, voxel_size, point_cloud_range, max_num_points, max_voxels):
    n, n_ch = points.shape
    cfg = VoxelizationConfig(voxel_size=tuple(voxel_size),
                             point_cloud_range=tuple(point_cloud_range))
    vmin = (ctypes.c_float * 3)(*[float(v) for v in point_cloud_range[:3]])
    vsz = (ctypes.c_float * 3)(*[float(v) for v in voxel_size])
    grid = (ctypes.c_int64 * 3)(*grid_size(cfg))
    room = max(1, min(n, max_voxels))
    vid = torch.empty(n, dtype=torch.int32)
    slot = torch.empty(n, dtype=torch.int32)
    coords = torch.empty((room, 3), dtype=torch.int32)
    num = torch.empty(room, dtype=torch.int32)
    m = lib.scaf_voxel_assign(points.data_ptr(), n, n_ch, vmin, vsz, grid, max_num_points,
                              max_voxels, vid.data_ptr(), slot.data_ptr(), coords.data_ptr(),
                              num.data_ptr())
    if m < 0:
        raise MemoryError('voxelization: out of memory for the voxel hash table')
    return m, vid, slot, coords[:m].clone(), num[:m].clone()


def _voxelize_native(lib, points: torch.Tensor, voxel_size, point_cloud_range,
                     max_num_points: int, max_voxels: int):
    """:func:`voxelize_single` in C (float32 CPU points; same rules, same results)."""
    n, n_ch = points.shape
    m, vid, slot, coords, num = _assign_native(lib, points, voxel_size, point_cloud_range,
                                               max_num_points, max_voxels)
    voxels = points.new_zeros((m, max_num_points, n_ch))
    lib.scaf_voxel_scatter(points.data_ptr(), n, n_ch, vid.data_ptr(), slot.data_ptr(),
                           max_num_points, voxels.data_ptr())
    return voxels, coords, num


def voxelize_mean_single(points: torch.Tensor, voxel_size: Sequence[float],
                         point_cloud_range: Sequence[float], max_num_points: int,
                         max_voxels: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`voxelize_single` reduced to the mean of each voxel's points.

    Returns:
        feats ``(M, C)``, coords ``(M, 3)`` int32 ``(x, y, z)``, num_points ``(M,)`` int32.
        In C (no padded array) when the kernels take the cloud, else the padded array's mean.
    """
    lib = _native_lib(points, max_num_points, max_voxels)
    if lib is None:
        v, c, n = voxelize_single(points, voxel_size, point_cloud_range, max_num_points,
                                  max_voxels)
        return v.sum(dim=1) / n.clamp(min=1).to(v.dtype).view(-1, 1), c, n
    points = points.contiguous()
    m, vid, _, coords, num = _assign_native(lib, points, voxel_size, point_cloud_range,
                                            max_num_points, max_voxels)
    mean = torch.empty((m, points.shape[1]), dtype=points.dtype)
    lib.scaf_voxel_mean(points.data_ptr(), points.shape[0], points.shape[1], vid.data_ptr(),
                        num.data_ptr(), m, mean.data_ptr())
    return mean, coords, num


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
        single = voxelize_mean_single if cfg.reduce else voxelize_single
        for b, pts in enumerate(points):
            v, c, n = single(pts, cfg.voxel_size, cfg.point_cloud_range, cfg.max_num_points,
                             max_voxels)
            feats.append(v)
            coords.append(nn.functional.pad(c, (1, 0), value=b))
            nums.append(n)
        return torch.cat(feats, 0), torch.cat(coords, 0), torch.cat(nums, 0)
