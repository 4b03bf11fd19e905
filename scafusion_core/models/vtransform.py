"""DepthLSSTransform: lift camera features to a BEV map with LiDAR-depth guidance (spec §3.3).

Follows BEVFusion ``vtransforms/depth_lss.py`` + ``base.py`` (BaseDepthTransform), with two
deliberate differences: the LiDAR points are cloned before the inverse aug (the reference
shifts them in place, mit-han-lab/bevfusion #419) and "last write wins" in the depth image is
made deterministic (the highest point index landing on a pixel wins, on CPU and CUDA).
"""
from dataclasses import dataclass
from typing import List, Optional, Sequence

import torch
from torch import nn

from scafusion_core.models.bev_pool import (bev_pool_lean, bev_pool_reference, compute_ranks,
                                            empty_bev, PoolRanks)


@dataclass
class DepthLSSConfig:
    """View-transform settings; defaults are BEVFusion nuScenes (Swin-T, 0.075 voxel)."""

    in_channels: int = 256
    out_channels: int = 80
    image_size: Sequence[int] = (256, 704)
    feature_size: Sequence[int] = (32, 88)
    xbound: Sequence[float] = (-54.0, 54.0, 0.3)
    ybound: Sequence[float] = (-54.0, 54.0, 0.3)
    zbound: Sequence[float] = (-10.0, 10.0, 20.0)
    dbound: Sequence[float] = (1.0, 60.0, 0.5)
    downsample: int = 2
    depth_channels: int = 64  # dtransform output
    lean_pool: bool = True
    pool_chunk_elems: int = 1 << 20
    bn_eps: float = 1e-5
    bn_momentum: float = 0.1


def _value_bytes(t: torch.Tensor) -> bytes:
    """Return the exact values of a CPU tensor as bytes (any dtype)."""
    return t.detach().contiguous().view(-1).view(torch.uint8).numpy().tobytes()


def _bn(c: int, cfg: DepthLSSConfig) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=cfg.bn_eps, momentum=cfg.bn_momentum)


class DepthLSSTransform(nn.Module):
    """Camera features + LiDAR depth -> camera BEV ``(B, C_out, X/ds, Y/ds)``.

    ``D = len(arange(*dbound))``; ``(X, Y, Z) = nx`` from x/y/zbound.  Frozen
    ``nn.Parameter``s ``frustum (D, fH, fW, 3)``, ``dx``, ``bx``, ``nx`` are kept so that
    parameter counts match BEVFusion's.
    """

    def __init__(self, cfg: DepthLSSConfig = None):
        super().__init__()
        cfg = cfg or DepthLSSConfig()
        self.cfg = cfg
        self.image_size = tuple(int(v) for v in cfg.image_size)
        self.feature_size = tuple(int(v) for v in cfg.feature_size)
        bounds = [cfg.xbound, cfg.ybound, cfg.zbound]
        self.dx = nn.Parameter(torch.tensor([r[2] for r in bounds], dtype=torch.float32),
                               requires_grad=False)
        self.bx = nn.Parameter(torch.tensor([r[0] + r[2] / 2.0 for r in bounds],
                                            dtype=torch.float32), requires_grad=False)
        self.nx = nn.Parameter(torch.tensor([int((r[1] - r[0]) / r[2]) for r in bounds],
                                            dtype=torch.long), requires_grad=False)
        self.frustum = self.create_frustum()
        self._ranks_cache = None     # (key, PoolRanks): see pool_geometry
        self.D = self.frustum.shape[0]
        self.C = cfg.out_channels
        dc = cfg.depth_channels
        self.dtransform = nn.Sequential(
            nn.Conv2d(1, 8, 1), _bn(8, cfg), nn.ReLU(True),
            nn.Conv2d(8, 32, 5, stride=4, padding=2), _bn(32, cfg), nn.ReLU(True),
            nn.Conv2d(32, dc, 5, stride=2, padding=2), _bn(dc, cfg), nn.ReLU(True))
        cin = cfg.in_channels
        self.depthnet = nn.Sequential(
            nn.Conv2d(cin + dc, cin, 3, padding=1), _bn(cin, cfg), nn.ReLU(True),
            nn.Conv2d(cin, cin, 3, padding=1), _bn(cin, cfg), nn.ReLU(True),
            nn.Conv2d(cin, self.D + self.C, 1))
        c = self.C
        if cfg.downsample > 1:
            assert cfg.downsample == 2, cfg.downsample
            self.downsample = nn.Sequential(
                nn.Conv2d(c, c, 3, padding=1, bias=False), _bn(c, cfg), nn.ReLU(True),
                nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), _bn(c, cfg), nn.ReLU(True),
                nn.Conv2d(c, c, 3, padding=1, bias=False), _bn(c, cfg), nn.ReLU(True))
        else:
            self.downsample = nn.Identity()

    def create_frustum(self) -> nn.Parameter:
        """Return frozen ``(D, fH, fW, 3)`` of ``(u, v, d)`` in augmented-image pixels."""
        ih, iw = self.image_size
        fh, fw = self.feature_size
        ds = torch.arange(*self.cfg.dbound, dtype=torch.float32).view(-1, 1, 1).expand(-1, fh, fw)
        d = ds.shape[0]
        xs = torch.linspace(0, iw - 1, fw, dtype=torch.float32).view(1, 1, fw).expand(d, fh, fw)
        ys = torch.linspace(0, ih - 1, fh, dtype=torch.float32).view(1, fh, 1).expand(d, fh, fw)
        return nn.Parameter(torch.stack((xs, ys, ds), -1), requires_grad=False)

    # ------------------------------------------------------------------ geometry
    def get_geometry(self, camera2lidar: torch.Tensor, camera_intrinsics: torch.Tensor,
                     img_aug_matrix: torch.Tensor,
                     lidar_aug_matrix: Optional[torch.Tensor]) -> torch.Tensor:
        """Frustum -> LiDAR (augmented) frame: ``(B, N, D, fH, fW, 3)``.

        Matrices are ``(B, N, 4, 4)``; ``lidar_aug_matrix`` is ``(B, 4, 4)`` or None.
        """
        b, n = camera2lidar.shape[:2]
        post_rots = img_aug_matrix[..., :3, :3]
        post_trans = img_aug_matrix[..., :3, 3]
        pts = self.frustum - post_trans.view(b, n, 1, 1, 1, 3)
        pts = torch.inverse(post_rots).view(b, n, 1, 1, 1, 3, 3).matmul(pts.unsqueeze(-1))
        pts = torch.cat((pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:3, :]), -2)
        combine = camera2lidar[..., :3, :3].matmul(torch.inverse(camera_intrinsics[..., :3, :3]))
        pts = combine.view(b, n, 1, 1, 1, 3, 3).matmul(pts).squeeze(-1)
        pts = pts + camera2lidar[..., :3, 3].view(b, n, 1, 1, 1, 3)
        if lidar_aug_matrix is not None:
            rot = lidar_aug_matrix[..., :3, :3].view(b, 1, 1, 1, 1, 3, 3)
            pts = rot.matmul(pts.unsqueeze(-1)).squeeze(-1)
            pts = pts + lidar_aug_matrix[..., :3, 3].view(b, 1, 1, 1, 1, 3)
        return pts

    def depth_image(self, points: List[torch.Tensor], lidar2image: torch.Tensor,
                    img_aug_matrix: torch.Tensor,
                    lidar_aug_matrix: Optional[torch.Tensor]) -> torch.Tensor:
        """Sparse LiDAR depth image ``(B, N, 1, H, W)`` (camera-frame z, 0 = no point).

        ``points`` is a list of B ``(P_b, >=3)`` tensors in the augmented LiDAR frame; they
        are not modified.  A point is kept if its augmented pixel is inside the image; among
        points on the same pixel the last one (highest index) wins.  As in BEVFusion, z is
        clamped to ``[1e-5, 1e5]`` before the perspective divide and the clamped z is written.
        """
        b, n = lidar2image.shape[:2]
        ih, iw = self.image_size
        dev = lidar2image.device
        depth = torch.zeros(b, n, 1, ih, iw, device=dev, dtype=lidar2image.dtype)
        for bi in range(b):
            coords = points[bi][:, :3].clone().to(lidar2image.dtype)  # (P, 3), never in place
            p = coords.shape[0]
            if p == 0:
                continue
            if lidar_aug_matrix is not None:
                la = lidar_aug_matrix[bi]
                coords = torch.inverse(la[:3, :3]).matmul((coords - la[:3, 3]).t())  # (3, P)
            else:
                coords = coords.t()
            l2i = lidar2image[bi]
            cam = l2i[:, :3, :3].matmul(coords) + l2i[:, :3, 3].reshape(-1, 3, 1)  # (N, 3, P)
            z = cam[:, 2, :].clamp(1e-5, 1e5)
            uv = torch.stack((cam[:, 0, :] / z, cam[:, 1, :] / z, z), 1)
            ia = img_aug_matrix[bi]
            uv = ia[:, :3, :3].matmul(uv) + ia[:, :3, 3].reshape(-1, 3, 1)
            u, v = uv[:, 0, :], uv[:, 1, :]  # u: column (W), v: row (H)
            on = (v < ih) & (v >= 0) & (u < iw) & (u >= 0)
            cidx, pidx = on.nonzero(as_tuple=True)
            if cidx.numel() == 0:
                continue
            row = v[cidx, pidx].long()
            col = u[cidx, pidx].long()
            flat = (cidx * ih + row) * iw + col
            winner = torch.full((n * ih * iw,), -1, dtype=torch.long, device=dev)
            winner.scatter_reduce_(0, flat, pidx, reduce='amax')
            hit = (winner >= 0).nonzero().squeeze(1)
            hit_cam = hit // (ih * iw)
            vals = z[hit_cam, winner[hit]]
            depth[bi].view(-1)[hit] = vals
        return depth

    # ------------------------------------------------------------------ lift + pool
    def get_cam_feats(self, x: torch.Tensor, d: torch.Tensor):
        """``x (B, N, C_in, fH, fW)``, ``d (B, N, 1, H, W)`` -> depth, context, depth_feat.

        depth ``(B, N, D, fH, fW)`` softmax; context ``(B, N, fH, fW, C)``;
        depth_feat ``(BN, 64, fH, fW)`` (dtransform output).
        """
        b, n, c, fh, fw = x.shape
        d = d.view(b * n, *d.shape[2:])
        x = x.view(b * n, c, fh, fw)
        dfeat = self.dtransform(d)
        if dfeat.shape[-2:] != (fh, fw):
            raise ValueError(f'dtransform gives {tuple(dfeat.shape[-2:])}, features are '
                             f'{(fh, fw)}: image_size must be 8x feature_size')
        y = self.depthnet(torch.cat([dfeat, x], dim=1))
        depth = y[:, :self.D].softmax(dim=1).view(b, n, self.D, fh, fw)
        ctx = y[:, self.D:self.D + self.C].permute(0, 2, 3, 1).reshape(b, n, fh, fw, self.C)
        return depth, ctx, dfeat

    def bev_pool(self, geom: torch.Tensor, depth: torch.Tensor, ctx: torch.Tensor,
                 lean: Optional[bool] = None) -> torch.Tensor:
        """Pool ``depth (B,N,D,fH,fW)`` x ``ctx (B,N,fH,fW,C)`` at ``geom`` -> ``(B,Z*C,X,Y)``."""
        lean = self.cfg.lean_pool if lean is None else lean
        if not lean and isinstance(geom, PoolRanks):
            raise TypeError('bev_pool(lean=False) needs the geometry, not PoolRanks')
        if lean:
            ranks = geom if isinstance(geom, PoolRanks) else compute_ranks(
                geom, self.bx, self.dx, self.nx)
            return bev_pool_lean(depth, ctx, ranks, self.cfg.pool_chunk_elems)
        x = depth.unsqueeze(-1) * ctx.unsqueeze(2)  # (B, N, D, fH, fW, C)
        return bev_pool_reference(geom, x, self.bx, self.dx, self.nx)

    def _geometry_key(self, matrices) -> Optional[tuple]:
        """Key of the pooling geometry: the matrices' values and the frozen grid tensors.

        ``None`` (no caching) for CUDA tensors, where reading the values would synchronise.
        """
        grid = (self.frustum, self.bx, self.dx, self.nx)
        if any(t is not None and t.is_cuda for t in matrices + grid):
            return None
        return tuple((t.data_ptr(), t._version, t.dtype) for t in grid) + tuple(
            None if t is None else (tuple(t.shape), t.dtype, _value_bytes(t)) for t in matrices)

    def pool_geometry(self, camera2lidar: torch.Tensor, camera_intrinsics: torch.Tensor,
                      img_aug_matrix: torch.Tensor,
                      lidar_aug_matrix: Optional[torch.Tensor]):
        """Return what :meth:`bev_pool` needs from the camera matrices.

        That is :class:`PoolRanks` (lean pool) or the frustum geometry (:meth:`get_geometry`,
        reference pool). The camera matrices rarely change between frames, so on the CPU the
        lean pool's ranks are kept with the exact values of the four matrices they came from
        (and the frozen frustum / grid tensors) and reused while those stay equal: the same
        tensors :func:`compute_ranks` would return. Any change of a value recomputes them
        (on a moving rover the node's ``camera2lidar`` carries the ego motion between the
        image and cloud stamps, so it changes every frame and the cache misses).
        """
        matrices = (camera2lidar, camera_intrinsics, img_aug_matrix, lidar_aug_matrix)
        if not self.cfg.lean_pool:
            return self.get_geometry(*matrices)
        key = self._geometry_key(matrices)
        cached = self._ranks_cache
        if key is not None and cached is not None and cached[0] == key:
            return cached[1]
        ranks = compute_ranks(self.get_geometry(*matrices), self.bx, self.dx, self.nx)
        self._ranks_cache = None if key is None else (key, ranks)
        return ranks

    def clear_geometry_cache(self) -> None:
        """Forget the pooling ranks of the last geometry (the next frame recomputes them)."""
        self._ranks_cache = None

    def masked_bev(self, batch_size: int, dtype: torch.dtype,
                   device: torch.device) -> torch.Tensor:
        """Camera BEV ``(B, C_out, X/ds, Y/ds)`` of cameras that are all masked.

        :meth:`forward` zeroes a masked camera's context before pooling, so its pooled BEV
        ``(B, Z*C, X, Y)`` is all zero (:func:`~.bev_pool.empty_bev`, in the pools' memory
        layout) and the result is :attr:`downsample` of it.
        """
        return self.downsample(empty_bev(batch_size, self.nx, self.C, dtype, device))

    def forward(self, img_feat: torch.Tensor, points: List[torch.Tensor],
                camera2lidar: torch.Tensor, camera_intrinsics: torch.Tensor,
                img_aug_matrix: torch.Tensor, lidar_aug_matrix: Optional[torch.Tensor],
                lidar2image: torch.Tensor, camera_mask: Optional[torch.Tensor] = None,
                return_intermediates: bool = False,
                depth_input_keep: Optional[torch.Tensor] = None):
        """Lift and splat.

        Args:
            img_feat: ``(B, N, C_in, fH, fW)`` neck features.
            points: list of B ``(P_b, >=3)`` LiDAR points (augmented frame); not modified.
            camera2lidar, camera_intrinsics, img_aug_matrix, lidar2image: ``(B, N, 4, 4)``.
            lidar_aug_matrix: ``(B, 4, 4)`` or None (identity).
            camera_mask: ``(B, N)``, 1 = use, 0 = drop that camera's lifted features.
            return_intermediates: also return ``{'img_feat': (BN, C_in, fH, fW),
                'depth_feat': (BN, 64, fH, fW), 'depth': (B, N, D, fH, fW),
                'depth_image': (B, N, 1, H, W)}`` (the LiDAR depth image).
            depth_input_keep: ``(B, N, 1, fH, fW)`` 1 = the depth net sees that feature cell's
                LiDAR depth, 0 = it does not (training-only input dropout,
                :func:`~scafusion_core.training_only.depth_supervision.depth_input_keep`); the
                returned ``depth_image`` stays whole. None: every cell.

        Returns:
            cam BEV ``(B, C_out, X/ds, Y/ds)`` (and the dict when asked).
        """
        b, n, c, fh, fw = img_feat.shape
        dimg = self.depth_image(points, lidar2image, img_aug_matrix, lidar_aug_matrix)
        geom = self.pool_geometry(camera2lidar, camera_intrinsics, img_aug_matrix,
                                  lidar_aug_matrix)
        dimg_in = dimg
        if depth_input_keep is not None:
            s = dimg.shape[-2] // fh
            keep = depth_input_keep.to(dimg.dtype).repeat_interleave(s, -2)
            dimg_in = dimg * keep.repeat_interleave(s, -1)
        depth, ctx, dfeat = self.get_cam_feats(img_feat, dimg_in)
        if camera_mask is not None:
            ctx = ctx * camera_mask.to(ctx.dtype).view(b, n, 1, 1, 1)
        bev = self.downsample(self.bev_pool(geom, depth, ctx))
        if return_intermediates:
            return bev, {'img_feat': img_feat.reshape(b * n, c, fh, fw),
                         'depth_feat': dfeat, 'depth': depth, 'depth_image': dimg}
        return bev
