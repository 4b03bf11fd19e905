"""ConvFuser, SCA, SECOND and SECONDFPN: parameter counts, shapes, gates, gradients."""
import pytest
import torch

from scafusion_core.models.attention import SCAConfig, SectionAwareCoordAttention
from scafusion_core.models.bev_backbone import (SECOND, SECONDConfig, SECONDFPN,
                                                SECONDFPNConfig)
from scafusion_core.models.fuser import ConvFuser, ConvFuserConfig


def _n(m):
    return sum(p.numel() for p in m.parameters())


def test_param_counts_nuscenes():
    assert _n(ConvFuser()) == 774656
    assert _n(SECOND()) == 4280832
    assert _n(SECONDFPN()) == 295936
    sca = SectionAwareCoordAttention()
    assert _n(sca) == 6683 and _n(sca.ca) == 6680
    assert _n(SectionAwareCoordAttention(SCAConfig(mode='sequential'))) == 6683


def test_fuser_camera_first():
    f = ConvFuser(ConvFuserConfig(in_channels=(3, 5), out_channels=4)).eval()
    cam, lidar = torch.randn(2, 3, 6, 7), torch.randn(2, 5, 6, 7)
    out = f([cam, lidar])
    assert out.shape == (2, 4, 6, 7)
    w = f[0].weight.clone()
    with torch.no_grad():
        f[0].weight[:, 3:] = 0  # kill the LiDAR input channels
    torch.testing.assert_close(f([cam, torch.randn_like(lidar)]), f([cam, lidar]))
    with torch.no_grad():
        f[0].weight.copy_(w)
    assert set(f.state_dict()) >= {'0.weight', '1.weight', '1.running_mean'}


@pytest.mark.parametrize('mode', ['parallel', 'sequential'])
def test_sca_shapes_gates_grad(mode):
    torch.manual_seed(0)
    sca = SectionAwareCoordAttention(SCAConfig(channels=64, mode=mode))
    x = torch.randn(2, 64, 12, 9, requires_grad=True)  # X != Y catches axis mix-ups
    y, g = sca(x, return_gates=True)
    assert y.shape == x.shape
    assert g['a_x'].shape == (2, 64, 12, 1) and g['a_y'].shape == (2, 64, 1, 9)
    assert g['a_s'].shape == (2, 1, 12, 9)
    for k in ('a_x', 'a_y') + (('a_s',) if mode == 'parallel' else ()):
        assert (g[k] > 0).all() and (g[k] < 1).all(), k
    y.sum().backward()
    assert x.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sca.parameters())


@pytest.mark.parametrize('mode', ['parallel', 'sequential'])
def test_sca_output_is_x_times_the_three_gates(mode):
    """Paper eq. 6, ``y = x * a_x * a_y * a_s``, with every gate recomputed from its definition."""
    torch.manual_seed(1)
    sca = SectionAwareCoordAttention(SCAConfig(channels=32, mode=mode)).eval()
    for p in sca.parameters():
        p.data.normal_(0.0, 0.3)
    sca.ca.bn1.running_mean.normal_()
    sca.ca.bn1.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 32, 10, 7)
    with torch.no_grad():
        y, g = sca(x, return_gates=True)
        ca = sca.ca

        def squeeze(pooled):   # shared 1x1 conv + BN (eval: per position) + h_swish
            z = ca.bn1(ca.conv1(pooled))
            return z * torch.nn.functional.relu6(z + 3) / 6

        a_x = torch.sigmoid(ca.conv2(squeeze(x.mean(3, keepdim=True))))        # (B, C, X, 1)
        a_y = torch.sigmoid(ca.conv3(squeeze(x.mean(2, keepdim=True))))        # (B, C, 1, Y)
        gated = x * a_x * a_y
        src = x if mode == 'parallel' else gated
        pre = sca.conv(torch.cat([src.mean(1, keepdim=True), src.amax(1, keepdim=True)], 1))
        a_s = torch.sigmoid(pre) if mode == 'parallel' else pre * torch.nn.functional.relu6(
            pre + 3) / 6
    torch.testing.assert_close(g['a_x'], a_x, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g['a_y'], a_y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g['a_s'], a_s, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(y, x * g['a_x'] * g['a_y'] * g['a_s'], rtol=1e-6, atol=1e-7)
    assert not torch.allclose(y, x * g['a_x'] * g['a_y'], atol=1e-3)   # a_s is applied


@pytest.mark.parametrize('kernel', [1, 7])
def test_sca_native_inference_equals_torch_form(kernel):
    """The two C passes (csrc/sca.c) give the torch form's output, gates and NaNs included."""
    from scafusion_core.models import sparse_native
    if sparse_native.load() is None:
        pytest.skip(f'C kernels unavailable: {sparse_native.load_error()}')
    torch.manual_seed(2)
    sca = SectionAwareCoordAttention(SCAConfig(channels=48, spatial_kernel=kernel)).eval()
    for p in sca.parameters():
        p.data.normal_(0.0, 0.3)
    sca.ca.bn1.running_var.uniform_(0.5, 2.0)
    calls = []
    for shape in [(1, 48, 33, 29), (3, 48, 17, 40), (2, 48, 1, 5)]:
        x = torch.randn(*shape) * 3
        x[0, 5, 0, 0] = float('nan')        # one NaN: its row, column and pixel go NaN
        with torch.inference_mode():
            sca.native = False
            ref = sca(x)
            sca.native = True
            lib = sparse_native.load()
            real = lib.scaf_sca_apply
            lib.scaf_sca_apply = lambda *a: calls.append(1) or real(*a)
            try:
                out = sca(x)
            finally:
                lib.scaf_sca_apply = real
        assert torch.equal(torch.isnan(out), torch.isnan(ref))
        assert torch.isnan(out).sum() > 0
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert len(calls) == 3                   # the C form ran, not the fallback
    with torch.no_grad():                    # with gradients enabled the torch form runs
        x = torch.randn(1, 48, 6, 6, requires_grad=True)
    y = sca(x)
    y.sum().backward()
    assert x.grad is not None


def test_sca_parallel_vs_sequential_and_axes():
    torch.manual_seed(0)
    par = SectionAwareCoordAttention(SCAConfig(channels=32))
    seq = SectionAwareCoordAttention(SCAConfig(channels=32, mode='sequential'))
    seq.load_state_dict(par.state_dict())
    x = torch.randn(1, 32, 10, 6)
    assert not torch.allclose(par(x), seq(x))
    # a_x depends only on per-x means (pooled over y): permuting y leaves it unchanged.
    _, g = par.eval()(x, return_gates=True)
    _, g2 = par(x[:, :, :, torch.randperm(6)], return_gates=True)
    torch.testing.assert_close(g['a_x'], g2['a_x'])
    with pytest.raises(ValueError):
        SectionAwareCoordAttention(SCAConfig(mode='other'))


def test_second_fpn_shapes_small():
    second = SECOND(SECONDConfig(in_channels=16, out_channels=(8, 16), layer_nums=(1, 1)))
    fpn = SECONDFPN(SECONDFPNConfig(in_channels=(8, 16), out_channels=(12, 12)))
    outs = second(torch.randn(2, 16, 20, 18))
    assert [o.shape for o in outs] == [(2, 8, 20, 18), (2, 16, 10, 9)]
    y = fpn(outs)
    assert y.shape == (2, 24, 20, 18)
    y.mean().backward()
    # Keys match mmdet3d naming.
    assert 'blocks.0.0.weight' in second.state_dict()
    assert 'deblocks.1.0.weight' in fpn.state_dict()
    assert isinstance(fpn.deblocks[1][0], torch.nn.ConvTranspose2d)
    down = SECONDFPN(SECONDFPNConfig(in_channels=(8,), out_channels=(4,),
                                     upsample_strides=(0.5,)))
    assert down([torch.randn(1, 8, 8, 8)]).shape == (1, 4, 4, 4)
