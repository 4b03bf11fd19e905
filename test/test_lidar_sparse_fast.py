"""The fast CPU sparse convolution equals the gather-GEMM-scatter reference exactly."""
import pytest
import torch

from scafusion_core.models.sparse_conv_cpu import apply_table, build_table
from scafusion_core.testing.sparse_reference import sparse_conv3d_reference

CASES = [
    (True, (3, 3, 3), (1, 1, 1), (1, 1, 1)),     # SubM 3x3x3
    (False, (3, 3, 3), (2, 2, 2), (1, 1, 1)),    # strided encoder conv
    (False, (3, 3, 3), (2, 2, 2), (1, 1, 0)),    # stage-3 padding [1, 1, 0]
    (False, (1, 1, 3), (1, 1, 2), (0, 0, 0)),    # conv_out
]


def _coords(n, shape, seed):
    g = torch.Generator().manual_seed(seed)
    c = torch.stack([torch.randint(0, 2, (n,), generator=g)]
                    + [torch.randint(0, s, (n,), generator=g) for s in shape], 1)
    return torch.unique(c, dim=0).int()


@pytest.mark.parametrize('subm,ks,stride,pad', CASES)
def test_fast_equals_reference_forward_and_backward(subm, ks, stride, pad):
    shape = (24, 20, 11)
    coords = _coords(1500, shape, 3)
    g = torch.Generator().manual_seed(4)
    feats = torch.randn(len(coords), 6, dtype=torch.float64, generator=g, requires_grad=True)
    weight = torch.randn(5, *ks, 6, dtype=torch.float64, generator=g, requires_grad=True)
    ref, ref_coords = sparse_conv3d_reference(feats, coords, shape, weight, stride, pad, subm)
    table = build_table(coords, shape, ks, stride, pad, subm)
    out = apply_table(feats, weight, table)
    assert torch.equal(ref_coords, table.out_coords)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    up = torch.randn_like(ref)
    g_ref = torch.autograd.grad((ref * up).sum(), [feats, weight])
    g_out = torch.autograd.grad((out * up).sum(), [feats, weight])
    for a, b in zip(g_out, g_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_empty_neighbourhoods_read_the_zero_row():
    coords = torch.tensor([[0, 0, 0, 0], [0, 5, 5, 5]], dtype=torch.int32)
    table = build_table(coords, (8, 8, 8), (3, 3, 3), subm=True)
    # isolated sites see only themselves (centre offset 13); all else points at row N = 2
    assert table.table.shape == (2, 27)
    assert (table.table[:, 13] == torch.tensor([0, 1])).all()
    assert ((table.table == 2).sum(1) == torch.tensor([26, 26])).all()
