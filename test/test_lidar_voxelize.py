"""Hard voxelization vs a slow per-point reference of BEVFusion's sequential kernel."""
import numpy as np
import pytest
import torch

from scafusion_core.models.voxelize import grid_size, Voxelization, VoxelizationConfig


def reference_voxelize(points, voxel_size, pc_range, max_points, max_voxels):
    """Walk the points in order, like ``voxelization_cpu.cpp`` (coords in x, y, z order)."""
    pts = points.numpy()
    vmin = np.asarray(pc_range[:3], np.float32)
    vs = np.asarray(voxel_size, np.float32)
    grid = [int(round((pc_range[i + 3] - pc_range[i]) / voxel_size[i])) for i in range(3)]
    table, voxels, coords = {}, [], []
    for p in pts:
        c = np.floor((p[:3].astype(np.float32) - vmin) / vs).astype(np.int64)
        if any(c[i] < 0 or c[i] >= grid[i] for i in range(3)):
            continue
        key = tuple(int(v) for v in c)
        if key not in table:
            if len(voxels) >= max_voxels:
                continue
            table[key] = len(voxels)
            voxels.append([])
            coords.append(key)
        vox = voxels[table[key]]
        if len(vox) < max_points:
            vox.append(p)
    return voxels, coords


def _cloud(n, seed):
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(n, 3, generator=g) * torch.tensor([5.0, 5.0, 3.0])
           - torch.tensor([2.5, 2.5, 1.5]))
    # Snap some points onto voxel faces and the range boundaries (exact in binary).
    xyz[: n // 4] = torch.round(xyz[: n // 4] * 2) / 2
    return torch.cat([xyz, torch.rand(n, 2, generator=g)], 1)


@pytest.mark.parametrize('max_points,max_voxels', [(3, 1000), (2, 25), (5, 7)])
def test_voxelize_matches_reference(max_points, max_voxels):
    cfg = VoxelizationConfig(voxel_size=(0.5, 0.5, 0.5),
                             point_cloud_range=(-2.0, -2.0, -1.0, 2.0, 2.0, 1.0),
                             max_num_points=max_points, max_voxels=(max_voxels, max_voxels))
    clouds = [_cloud(400, 0), _cloud(300, 1)]
    # Hand-placed boundary points: min is inside, max is outside.
    clouds[0][:4, :3] = torch.tensor([[-2.0, -2.0, -1.0], [2.0, 0.0, 0.0],
                                      [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
    vox = Voxelization(cfg).eval()
    feats, coords, num = vox(clouds)
    assert coords.dtype == torch.int32 and coords.shape[1] == 4
    off = 0
    for b, pts in enumerate(clouds):
        ref_vox, ref_coords = reference_voxelize(pts, cfg.voxel_size, cfg.point_cloud_range,
                                                 max_points, max_voxels)
        m = len(ref_vox)
        sel = slice(off, off + m)
        assert (coords[sel, 0] == b).all()
        assert coords[sel, 1:].tolist() == [list(c) for c in ref_coords]
        assert num[sel].tolist() == [len(v) for v in ref_vox]
        ref_mean = torch.tensor(np.stack([np.mean(v, 0) for v in ref_vox]))
        torch.testing.assert_close(feats[sel], ref_mean, rtol=1e-5, atol=1e-6)
        off += m
        if b == 0:
            assert [0, 0, 0] in coords[sel, 1:].tolist()  # the min corner is kept
    assert off == feats.shape[0]


def test_voxelize_train_eval_caps_and_padded_output():
    cfg = VoxelizationConfig(voxel_size=(0.5, 0.5, 0.5),
                             point_cloud_range=(-2.0, -2.0, -1.0, 2.0, 2.0, 1.0),
                             max_num_points=4, max_voxels=(5, 9), reduce=False)
    vox = Voxelization(cfg)
    pts = [_cloud(200, 3)]
    feats, coords, num = vox.train()(pts)
    assert feats.shape == (5, 4, 5) and coords.shape == (5, 4)
    feats, coords, num = vox.eval()(pts)
    assert feats.shape == (9, 4, 5)
    # Padded slots are zero.
    for i, n in enumerate(num.tolist()):
        assert (feats[i, n:] == 0).all()
    assert grid_size(VoxelizationConfig()) == (1440, 1440, 40)


def test_voxelize_empty_cloud():
    vox = Voxelization(VoxelizationConfig()).eval()
    far = torch.full((3, 5), 100.0)
    feats, coords, num = vox([far, torch.zeros((0, 5))])
    assert feats.shape == (0, 5) and coords.shape == (0, 4) and num.shape == (0,)


@pytest.mark.parametrize('max_points,max_voxels', [(10, 60000), (3, 1000), (2, 25), (1, 1)])
def test_native_voxelizer_equals_torch_path(monkeypatch, max_points, max_voxels):
    """The C pass (float32 CPU) gives the torch specification's voxels bit for bit."""
    from scafusion_core.models import sparse_native
    from scafusion_core.models import voxelize as vox
    if not sparse_native.available():
        pytest.skip(f'C kernels unavailable: {sparse_native.load_error()}')
    pts = _cloud(4000, 11)
    pts[::97, 0] = float('nan')               # NaN, inf, huge and out-of-range points drop
    pts[5::89, 1] = float('inf')
    pts[7::83, 2] = -float('inf')
    pts[9::79, 0] = 3e38
    pts[11::73, 1] = -1e20
    args = ((0.25, 0.25, 0.5), (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), max_points, max_voxels)
    native = vox.voxelize_single(pts, *args)
    monkeypatch.setattr(vox.sparse_native, 'load', lambda: None)
    torch_path = vox.voxelize_single(pts, *args)
    for a, b in zip(native, torch_path):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert native[0].shape[0] == min(max_voxels, native[0].shape[0]) > 0


def test_native_mean_equals_the_padded_arrays_mean(monkeypatch):
    """BEVFusion's voxelize_reduce: the C mean (no padded array) is the torch path's mean."""
    from scafusion_core.models import sparse_native
    from scafusion_core.models import voxelize as vox
    if not sparse_native.available():
        pytest.skip(f'C kernels unavailable: {sparse_native.load_error()}')
    pts = _cloud(6000, 12) * 3.0
    args = ((0.25, 0.25, 0.5), (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), 10, 60000)
    native = vox.voxelize_mean_single(pts, *args)
    monkeypatch.setattr(vox.sparse_native, 'load', lambda: None)
    torch_path = vox.voxelize_mean_single(pts, *args)
    assert int(native[2].max()) > 1
    for a, b in zip(native, torch_path):
        assert a.dtype == b.dtype and torch.equal(a, b)
