"""DepthLSSTransform: parameter counts, depth image, geometry, masking, lean == reference."""
import math

import torch

from scafusion_core.models.vtransform import DepthLSSConfig, DepthLSSTransform

H, W = 64, 176


def _small_cfg(**kw):
    base = dict(in_channels=32, out_channels=16, image_size=(H, W), feature_size=(8, 22),
                xbound=(-16.0, 16.0, 1.0), ybound=(-16.0, 16.0, 1.0), zbound=(-10.0, 10.0, 20.0),
                dbound=(1.0, 20.0, 1.0))
    base.update(kw)
    return DepthLSSConfig(**base)


def _rt(yaw=0.0, t=(0.0, 0.0, 0.0)):
    m = torch.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]])
    m[:3, 3] = torch.tensor(t)
    return m


def _cameras(yaws=(0.0, math.pi / 2)):
    """Pinhole cameras at (0.5, 0, 1) looking along LiDAR yaw; returns (1, N, 4, 4) each."""
    k = torch.eye(4)
    k[:3, :3] = torch.tensor([[100.0, 0, 88.5], [0, 100.0, 32.5], [0, 0, 1]])
    axes = torch.eye(4)
    axes[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # cam x,y,z in LiDAR
    c2l = torch.stack([_rt(y, (0.5, 0.0, 1.0)) @ axes for y in yaws])
    l2c = torch.inverse(c2l)
    ks = k.expand(len(yaws), 4, 4)
    return (c2l[None], ks[None].clone(), l2c[None], (ks @ l2c)[None])


def _img_aug(scale=1.0, shift=(0.0, 0.0), n=2):
    m = torch.eye(4)
    m[0, 0] = m[1, 1] = scale
    m[:2, 3] = torch.tensor(shift)
    return m.expand(1, n, 4, 4).clone()


def test_parameter_counts_nuscenes():
    vt = DepthLSSTransform(DepthLSSConfig())
    learn = sum(p.numel() for p in vt.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in vt.parameters() if not p.requires_grad)
    assert learn == 1_610_726
    assert frozen == 996_873
    assert sum(p.numel() for p in vt.dtransform.parameters()) == 57_920
    assert sum(p.numel() for p in vt.depthnet.parameters()) == 1_379_526
    assert sum(p.numel() for p in vt.downsample.parameters()) == 173_280
    assert vt.frustum.shape == (118, 32, 88, 3) and vt.nx.tolist() == [360, 360, 1]


def test_depth_image_hand_camera():
    vt = DepthLSSTransform(_small_cfg())
    c2l, k, _, l2i = _cameras(yaws=(0.0,))
    pts = torch.tensor([[10.5, 0.0, 1.0, 0.1, 0.0],     # -> (u 88.5, v 32.5), z 10
                        [5.5, -1.0, 0.5, 0.2, 0.0],     # -> (108.5, 42.5), z 5
                        [-5.0, -1.0, 1.0, 0.0, 0.0],    # behind the camera: off image
                        [2.5, 30.0, 1.0, 0.0, 0.0],     # far left: off image
                        [20.5, 0.0, 1.0, 0.3, 0.0]])    # same pixel as #0: last wins, z 20
    for la, ia, px in ((None, _img_aug(n=1), [(32, 88), (42, 108)]),
                       (_rt(0.7, (1.0, 2.0, 0.3))[None], _img_aug(0.5, (-10.0, -4.0), n=1),
                        [(12, 34), (17, 44)])):
        p_in = pts.clone()
        if la is not None:
            p_in[:, :3] = p_in[:, :3] @ la[0, :3, :3].T + la[0, :3, 3]
        keep = p_in.clone()
        depth = vt.depth_image([p_in], l2i, ia, la)
        assert torch.equal(p_in, keep)  # the points are never shifted in place
        assert depth.shape == (1, 1, 1, H, W)
        nz = depth[0, 0, 0].nonzero().tolist()
        assert sorted(map(tuple, nz)) == sorted(px)
        assert math.isclose(depth[0, 0, 0][px[0]].item(), 20.0, rel_tol=1e-5)
        assert math.isclose(depth[0, 0, 0][px[1]].item(), 5.0, rel_tol=1e-5)
    # Reversed order: the nearer point is written last and wins.
    depth = vt.depth_image([pts.flip(0)], l2i, _img_aug(n=1), None)
    assert math.isclose(depth[0, 0, 0, 32, 88].item(), 10.0, rel_tol=1e-5)


def test_geometry_round_trip():
    vt = DepthLSSTransform(_small_cfg())
    c2l, k, _, l2i = _cameras()
    ia = _img_aug(0.8, (-5.0, -3.0))
    ia[0, 1, :2, :2] = torch.tensor([[0.7, -0.1], [0.1, 0.7]])
    la = _rt(-0.4, (0.5, -1.0, 0.2))[None]
    geom = vt.get_geometry(c2l, k, ia, la)  # (1, 2, D, fH, fW, 3)
    assert geom.shape == (1, 2, 19, 8, 22, 3)
    p = geom.reshape(1, 2, -1, 3)
    p = (p - la[0, :3, 3]) @ torch.inverse(la[0, :3, :3]).T
    cam = p @ l2i[0, :, :3, :3].transpose(1, 2) + l2i[0, :, None, :3, 3]
    z = cam[..., 2:3]
    uvz = torch.cat([cam[..., :2] / z, z], -1)
    uv = uvz @ ia[0, :, :3, :3].transpose(1, 2) + ia[0, :, None, :3, 3]
    fr = vt.frustum.reshape(-1, 3)
    assert torch.allclose(uv[0, :, :, :2], fr[None, :, :2].expand(2, -1, -1), atol=1e-2)
    assert torch.allclose(z[0, :, :, 0], fr[None, :, 2].expand(2, -1), atol=1e-4)


def _forward_inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    c2l, k, _, l2i = _cameras()
    img_feat = torch.randn(1, 2, 32, 8, 22, generator=g)
    pts = torch.cat([torch.rand(400, 3, generator=g) * torch.tensor([30.0, 30.0, 3.0])
                     - torch.tensor([15.0, 15.0, 1.0]), torch.rand(400, 2, generator=g)], 1)
    lidar_aug = _rt(0.3, (0.5, 0.2, 0.0))[None]
    return img_feat, [pts], c2l, k, _img_aug(0.9, (-4.0, -2.0)), lidar_aug, l2i


def test_forward_shapes_lean_equals_reference():
    torch.manual_seed(0)
    lean = DepthLSSTransform(_small_cfg()).eval()
    ref = DepthLSSTransform(_small_cfg(lean_pool=False)).eval()
    ref.load_state_dict(lean.state_dict())
    feat, pts, c2l, k, ia, la, l2i = _forward_inputs()
    keep = pts[0].clone()
    with torch.no_grad():
        out, inter = lean(feat, pts, c2l, k, ia, la, l2i, return_intermediates=True)
        out_ref = ref(feat, pts, c2l, k, ia, la, l2i)
    assert torch.equal(pts[0], keep)
    assert out.shape == (1, 16, 16, 16)
    assert inter['img_feat'].shape == (2, 32, 8, 22)
    assert inter['depth_feat'].shape == (2, 64, 8, 22)
    assert torch.allclose(out, out_ref, atol=1e-5)
    # Pre-downsample pooled maps agree too and are non-trivial.
    geom = lean.get_geometry(c2l, k, ia, la)
    depth, ctx, _ = lean.get_cam_feats(feat, lean.depth_image(pts, l2i, ia, la))
    a = lean.bev_pool(geom, depth, ctx, lean=True)
    b = lean.bev_pool(geom, depth, ctx, lean=False)
    assert a.abs().sum() > 0 and torch.allclose(a, b, atol=1e-5)


def test_camera_mask_zeroes_a_camera():
    torch.manual_seed(0)
    vt = DepthLSSTransform(_small_cfg()).eval()
    feat, pts, c2l, k, ia, la, l2i = _forward_inputs()
    feat2 = feat.clone()
    feat2[:, 1] = torch.randn_like(feat2[:, 1]) * 3
    mask = torch.tensor([[1.0, 0.0]])
    with torch.no_grad():
        a = vt(feat, pts, c2l, k, ia, la, l2i, camera_mask=mask)
        b = vt(feat2, pts, c2l, k, ia, la, l2i, camera_mask=mask)
        c = vt(feat2, pts, c2l, k, ia, la, l2i, camera_mask=torch.ones(1, 2))
        d = vt(feat, pts, c2l, k, ia, la, l2i)
        geom = vt.get_geometry(c2l, k, ia, la)
        depth, ctx, _ = vt.get_cam_feats(feat, vt.depth_image(pts, l2i, ia, la))
        pooled = vt.bev_pool(geom, depth, ctx * torch.tensor([0.0, 0.0]).view(1, 2, 1, 1, 1))
    assert torch.equal(a, b)
    assert not torch.allclose(b, c)
    assert torch.allclose(c, vt(feat2, pts, c2l, k, ia, la, l2i), atol=0)
    assert not torch.allclose(a, d)
    assert pooled.abs().sum() == 0


def test_backward_runs_through_lean_pool():
    vt = DepthLSSTransform(_small_cfg()).train()
    feat, pts, c2l, k, ia, la, l2i = _forward_inputs()
    feat.requires_grad_(True)
    out = vt(feat, pts, c2l, k, ia, la, l2i)
    out.square().mean().backward()
    assert feat.grad is not None and feat.grad.abs().sum() > 0
    assert vt.depthnet[0].weight.grad.abs().sum() > 0
    assert vt.frustum.grad is None


def test_pool_geometry_cache_reuses_equal_matrices_and_follows_changes():
    """The lean pool's ranks are kept per matrix values: equal values reuse them (the same
    tensors compute_ranks gives), a changed value or the frozen grid rebuilds them, and the
    forward is bit for bit the uncached one."""
    from scafusion_core.models.bev_pool import compute_ranks
    torch.manual_seed(0)
    vt = DepthLSSTransform(_small_cfg()).eval()
    feat, pts, c2l, k, ia, la, l2i = _forward_inputs()

    def fresh(c2l_, k_, ia_, la_):
        return compute_ranks(vt.get_geometry(c2l_, k_, ia_, la_), vt.bx, vt.dx, vt.nx)

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a[:3], b[:3])) and a[3:] == b[3:]
    first = vt.pool_geometry(c2l, k, ia, la)
    assert same(first, fresh(c2l, k, ia, la))
    # equal values in other tensors: the kept ranks
    assert vt.pool_geometry(c2l.clone(), k.clone(), ia.clone(), la.clone()) is first
    # every matrix (and None for the LiDAR augmentation) is part of the key
    for i in range(4):
        args = [c2l.clone(), k.clone(), ia.clone(), la.clone()]
        args[i][..., 0, 3] += 0.25
        got = vt.pool_geometry(*args)
        assert got is not first and same(got, fresh(*args))
        assert vt.pool_geometry(c2l, k, ia, la) is not got
    got = vt.pool_geometry(c2l, k, ia, None)
    assert same(got, fresh(c2l, k, ia, None))
    # an in-place change of the frozen grid rebuilds them
    vt.pool_geometry(c2l, k, ia, la)
    with torch.no_grad():
        vt.dx.mul_(2.0)
    assert same(vt.pool_geometry(c2l, k, ia, la), fresh(c2l, k, ia, la))
    with torch.no_grad():
        vt.dx.div_(2.0)
    # the forward with the kept ranks equals the forward that computes them
    with torch.no_grad():
        a = vt(feat, pts, c2l, k, ia, la, l2i)
        b = vt(feat, pts, c2l, k, ia, la, l2i)         # from the cache
        vt._ranks_cache = None
        c = vt(feat, pts, c2l, k, ia, la, l2i)
    assert torch.equal(a, b) and torch.equal(a, c)
