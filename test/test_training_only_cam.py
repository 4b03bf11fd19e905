"""Tests of the Contrastive Alignment Module (training only)."""
import math

import torch

from scafusion_core.training_only.cam import CAMConfig, ContrastiveAlignment, symmetric_info_nce


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_cam_params_nuscenes():
    assert _count(ContrastiveAlignment(CAMConfig())) == 369_792


def test_info_nce_hand_computed():
    # identity pairs: logits = I, every row/column CE = log(1 + e^-1)
    eye = torch.eye(2)
    assert math.isclose(symmetric_info_nce(eye, eye).item(), math.log(1 + math.exp(-1)),
                        rel_tol=1e-6)
    # a = [[1, 0], [1, 1]] -> normalised rows [1, 0], [s, s]; b = I; tau = 0.5
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    s = 1 / math.sqrt(2)
    logits = [[1 / 0.5, 0.0], [s / 0.5, s / 0.5]]

    def ce(rows):
        return sum(math.log(sum(math.exp(v) for v in r)) - r[i]
                   for i, r in enumerate(rows)) / len(rows)

    cols = [list(c) for c in zip(*logits)]
    expect = 0.5 * (ce(logits) + ce(cols))
    got = symmetric_info_nce(a, eye, tau=0.5).item()
    assert math.isclose(got, expect, rel_tol=1e-6)


def test_info_nce_symmetric_and_scale_invariant():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    ab, ba = symmetric_info_nce(a, b), symmetric_info_nce(b, a)
    assert torch.allclose(ab, ba, atol=1e-6)
    assert torch.allclose(symmetric_info_nce(3 * a, 0.1 * b), ab, atol=1e-6)


def test_cam_forward_matches_definition_and_backward():
    cfg = CAMConfig(depth_channels=8, mid_channels=12, img_channels=16, tau=1.0)
    cam = ContrastiveAlignment(cfg)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 16, 5, 6, generator=g, requires_grad=True)
    d = torch.randn(4, 8, 5, 6, generator=g, requires_grad=True)
    loss = cam(x, d)
    assert loss.dim() == 0 and torch.isfinite(loss)
    cam.eval()
    with torch.no_grad():
        ref = symmetric_info_nce(cam.dtransform1(d).flatten(1), x.flatten(1))
        assert torch.allclose(cam(x, d), ref)
    cam.train()
    loss.backward()
    assert x.grad is not None and d.grad is not None
    assert all(p.grad is not None for p in cam.parameters())
    assert cam.cfg.weight == 0.2 and CAMConfig().weight == 0.2


def test_aligned_lower_than_shuffled():
    cfg = CAMConfig(depth_channels=8, mid_channels=12, img_channels=16)
    cam = ContrastiveAlignment(cfg).eval()
    g = torch.Generator().manual_seed(2)
    d = torch.randn(6, 8, 4, 4, generator=g)
    with torch.no_grad():
        aligned = cam.dtransform1(d)
        shuffled = aligned[torch.tensor([1, 2, 3, 4, 5, 0])]
        assert cam(aligned, d) < cam(shuffled, d)


def test_single_image_loss_is_zero():
    cam = ContrastiveAlignment(CAMConfig(depth_channels=4, mid_channels=4, img_channels=8))
    cam.eval()
    loss = cam(torch.randn(1, 8, 3, 3), torch.randn(1, 4, 3, 3))
    assert loss.item() == 0.0
