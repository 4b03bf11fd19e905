"""bev_pool: lean (BEVPoolv2-style) vs straightforward pooling, values, gradients, memory."""
import torch

from scafusion_core.models.bev_pool import bev_pool_lean, bev_pool_reference, compute_ranks
from scafusion_core.testing.pool_memory import pool_memory_benchmark


def _grid():
    dx = torch.tensor([0.5, 0.5, 2.0])
    bx = torch.tensor([-4.0 + 0.25, -3.0 + 0.25, -2.0 + 1.0])
    nx = torch.tensor([16, 12, 2])
    return bx, dx, nx


def _random_inputs(b=2, n=3, d=5, h=4, w=6, c=7, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    # Spread well beyond the grid on every axis so that many points fall out of range.
    lo = torch.tensor([-6.0, -5.0, -3.0])
    hi = torch.tensor([6.0, 5.0, 3.0])
    geom = lo + (hi - lo) * torch.rand(b, n, d, h, w, 3, generator=g)
    depth = torch.rand(b, n, d, h, w, generator=g).softmax(2).to(dtype)
    feat = torch.randn(b, n, h, w, c, generator=g).to(dtype)
    return geom, depth, feat


def test_lean_equals_reference_forward():
    bx, dx, nx = _grid()
    geom, depth, feat = _random_inputs()
    ref = bev_pool_reference(geom, depth.unsqueeze(-1) * feat.unsqueeze(2), bx, dx, nx)
    ranks = compute_ranks(geom, bx, dx, nx)
    assert 0 < ranks.ranks_bev.numel() < geom[..., 0].numel()  # some points dropped
    for chunk in (1, 50, 1 << 20):
        lean = bev_pool_lean(depth, feat, ranks, chunk_elems=chunk)
        assert lean.shape == (2, 2 * 7, 16, 12)
        assert torch.allclose(lean, ref, atol=1e-5, rtol=0), (lean - ref).abs().max()
    assert ref.abs().sum() > 0


def test_lean_equals_reference_backward():
    bx, dx, nx = _grid()
    geom, depth, feat = _random_inputs(dtype=torch.float64, seed=1)
    grads = []
    for lean in (False, True):
        d = depth.clone().requires_grad_(True)
        f = feat.clone().requires_grad_(True)
        if lean:
            out = bev_pool_lean(d, f, compute_ranks(geom, bx, dx, nx), chunk_elems=64)
        else:
            out = bev_pool_reference(geom, d.unsqueeze(-1) * f.unsqueeze(2), bx, dx, nx)
        w = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
        (out * w).sum().backward()
        grads.append((d.grad, f.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-10)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-10)


def test_lean_gradcheck():
    bx, dx, nx = _grid()
    geom, depth, feat = _random_inputs(b=1, n=1, d=3, h=2, w=3, c=2, dtype=torch.float64)
    ranks = compute_ranks(geom, bx, dx, nx)
    d = depth.requires_grad_(True)
    f = feat.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: bev_pool_lean(a, b, ranks, 4), (d, f))


def test_truncation_toward_zero_and_layout():
    bx, dx, nx = _grid()
    lo = bx - dx / 2
    # Point 1: index -0.4 in x truncates to 0 (kept), as BEVFusion's .long() does.
    # Point 2: index -1.2 in x -> -1 (dropped).  Point 3: cell (x=3, y=5, z=1).
    pts = torch.stack([lo + dx * torch.tensor([-0.4, 2.5, 0.5]),
                       lo + dx * torch.tensor([-1.2, 2.5, 0.5]),
                       lo + dx * torch.tensor([3.5, 5.5, 1.5])])
    geom = pts.view(1, 1, 3, 1, 1, 3)
    depth = torch.ones(1, 1, 3, 1, 1)
    feat = torch.arange(1.0, 3.0).view(1, 1, 1, 1, 2)
    for out in (bev_pool_lean(depth, feat, compute_ranks(geom, bx, dx, nx)),
                bev_pool_reference(geom, depth.unsqueeze(-1) * feat.unsqueeze(2), bx, dx, nx)):
        assert out.shape == (1, 4, 16, 12)  # channels: [z0 c0, z0 c1, z1 c0, z1 c1]
        assert out[0, :2, 0, 2].tolist() == [1.0, 2.0]
        assert out[0, 2:, 3, 5].tolist() == [1.0, 2.0]
        assert out.sum().item() == 6.0


def test_lean_peak_memory_at_most_half():
    # Each variant runs in a fresh interpreter; peak RSS growth on CPU.
    res = pool_memory_benchmark(batch=1, cams=2, depth_bins=30, fh=32, fw=88, channels=80,
                                grid=100)
    assert res['reference'] > 50e6, res
    assert res['ratio'] <= 0.5, res
