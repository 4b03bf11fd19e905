"""Swin-T backbone, Mona, GeneralizedLSSFPN: parameter counts, shapes, SW-MSA mask, freezing."""
import math

import pytest
import torch
import torch.nn.functional as F

from scafusion_core.models import backbone as bb
from scafusion_core.models.backbone import SwinBlock, SwinConfig, SwinTransformer
from scafusion_core.models.mona import Mona, MonaConfig
from scafusion_core.models.neck import GeneralizedLSSFPN, GeneralizedLSSFPNConfig


def _count(module, pred=lambda name: True):
    return sum(p.numel() for n, p in module.named_parameters() if pred(n))


def _tiny_cfg(**kw):
    base = dict(embed_dim=16, depths=(2, 2, 2), num_heads=(1, 2, 4), out_indices=(1, 2))
    base.update(kw)
    return SwinConfig(**base)


def test_swin_t_parameter_counts():
    plain = SwinTransformer(SwinConfig())
    assert _count(plain) == 27_520_506
    assert _count(plain.patch_embed) == 4_896
    assert [_count(plain.layers[i].blocks) for i in range(4)] == [
        224_694, 891_756, 10_658_952, 14_183_856]
    assert [_count(plain.layers[i].downsample) for i in range(3)] == [74_496, 296_448, 1_182_720]
    assert plain.layers[3].downsample is None
    mona = SwinTransformer(SwinConfig(mona=True))
    assert _count(mona) - _count(plain) == 1_408_128
    assert [_count(mona.layers[i], lambda n: 'mona' in n) for i in range(4)] == [
        89_984, 141_056, 729_600, 447_488]
    names = {n for n, _ in plain.named_parameters()}
    for key in ('patch_embed.proj.weight', 'patch_embed.norm.bias',
                'layers.0.blocks.1.attn.relative_position_bias_table',
                'layers.2.blocks.5.attn.qkv.weight', 'layers.1.blocks.0.attn.proj.bias',
                'layers.3.blocks.1.mlp.fc1.weight', 'layers.3.blocks.1.mlp.fc2.bias',
                'layers.0.blocks.0.norm1.weight', 'layers.0.blocks.0.norm2.weight',
                'layers.2.downsample.reduction.weight', 'layers.2.downsample.norm.weight',
                'norm1.weight', 'norm2.weight', 'norm3.bias'):
        assert key in names, key
    assert 'norm0.weight' not in names and 'norm.weight' not in names
    dps = [blk.drop_path.p for layer in plain.layers for blk in layer.blocks]
    assert dps[0] == 0.0 and math.isclose(dps[-1], 0.2, rel_tol=1e-6) and len(dps) == 12


def test_neck_parameter_count_and_shapes():
    assert _count(GeneralizedLSSFPN(GeneralizedLSSFPNConfig())) == 1_591_296
    neck = GeneralizedLSSFPN(GeneralizedLSSFPNConfig(in_channels=(8, 16, 32), out_channels=12))
    feats = [torch.randn(2, 8, 8, 22), torch.randn(2, 16, 4, 11), torch.randn(2, 32, 2, 6)]
    outs = neck(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 12, 8, 22), (2, 12, 4, 11)]


def test_mona_shapes_and_count():
    for c in (96, 192, 384, 768):
        assert _count(Mona(c)) == 133 * c + 9728
    m = Mona(24, MonaConfig())
    x = torch.randn(2, 5 * 7, 24)
    y = m(x, (5, 7))
    assert y.shape == x.shape
    assert torch.allclose(m.gamma, torch.full((24,), 1e-6))
    with pytest.raises(ValueError):
        m(x, (6, 7))


def test_mona_inference_form_equals_training_form():
    """Without gradients Mona folds gamma into the LayerNorm affine and adds in place: the
    same outputs as the written form, the input left untouched, the fold rebuilt after an
    in-place weight change and absent from the state dict."""
    torch.manual_seed(0)
    m = Mona(24, MonaConfig()).double()
    for p in m.parameters():
        torch.nn.init.normal_(p, std=0.3)
    x = torch.randn(2, 5 * 7, 24, dtype=torch.float64)

    def reference(x):
        xn = m.norm(x) * m.gamma + x * m.gammax
        p = m.project1(xn).reshape(2, 5, 7, -1).permute(0, 3, 1, 2)
        p = m.adapter_conv(p).permute(0, 2, 3, 1).reshape(2, 35, -1)
        return x + m.project2(F.gelu(p))

    m.eval()
    keys = set(m.state_dict())
    with torch.enable_grad():
        want = reference(x).detach()
    x0 = x.clone()
    with torch.inference_mode():
        assert torch.allclose(m(x, (5, 7)), want, atol=1e-12)
        assert torch.equal(x, x0)
        first = m.fused_norm()[0]
        m.gamma.mul_(-3.0)
        assert m.fused_norm()[0] is not first
    with torch.enable_grad():
        want = reference(x).detach()
    with torch.no_grad():
        assert torch.allclose(m(x, (5, 7)), want, atol=1e-12)
    assert set(m.state_dict()) == keys
    out = m(x, (5, 7))                           # grad enabled: the written form, trainable
    out.sum().backward()
    assert m.gamma.grad is not None and m.gamma.grad.abs().sum() > 0


def test_mona_op_fused_eval_equals_training_form():
    """Eval mode runs the re-parameterised 7x7 + 1x1 form: same outputs as the three convs,
    rebuilt after an in-place weight change, never in the state dict, and the training form
    whenever gradients must reach the weights."""
    from scafusion_core.models.mona import MonaOp
    torch.manual_seed(0)
    op = MonaOp(16)
    for p in op.parameters():
        torch.nn.init.normal_(p, std=0.2)
    x = torch.randn(2, 16, 9, 13, dtype=torch.float64)
    op = op.double()

    def reference(x):
        y = (op.conv1(x) + op.conv2(x) + op.conv3(x)) / 3.0 + x
        return y + op.projector(y)

    keys = set(op.state_dict())
    with torch.no_grad():
        op.eval()
        assert torch.allclose(op(x), reference(x), atol=1e-12)
        first = op.fused_weights()[0]
        op.conv2.weight.mul_(-2.0)                   # an optimiser step would do the same
        assert op.fused_weights()[0] is not first
        assert torch.allclose(op(x), reference(x), atol=1e-12)
    assert set(op.state_dict()) == keys
    with torch.inference_mode():
        op.conv1.bias.add_(0.5)
        y_inf = op(x)
    assert torch.allclose(y_inf, reference(x).detach(), atol=1e-12)
    out = op(x)                                  # eval mode, grad enabled, weights trainable
    out.sum().backward()
    assert op.conv1.weight.grad is not None and op.conv2.weight.grad.abs().sum() > 0


def test_mona_linear_init_options():
    """Inside the Swin, Mona's Linear layers get trunc_normal(0.02) / zero bias like every
    other Linear (the Mona reference; default) or keep PyTorch's init ('torch', SCAFusion's
    code); anything else is refused by name."""
    from scafusion_core.models.mona import MonaConfig as MC

    def mona_linears(init):
        torch.manual_seed(0)
        swin = SwinTransformer(_tiny_cfg(mona=True, mona_cfg=MC(linear_init=init)))
        return [m for n, m in swin.named_modules()
                if isinstance(m, torch.nn.Linear) and 'mona' in n], swin

    ref, swin = mona_linears('trunc_normal')
    assert ref and all(float(m.bias.abs().max()) == 0.0 for m in ref)
    w = torch.cat([m.weight.reshape(-1) for m in ref])
    assert abs(float(w.std()) - 0.02) < 0.002
    kept, swin_t = mona_linears('torch')
    assert all(float(m.bias.abs().max()) > 0.0 for m in kept)     # PyTorch's uniform bias
    assert float(torch.cat([m.weight.reshape(-1) for m in kept]).std()) > 0.04
    qkv = [m for n, m in swin_t.named_modules() if n.endswith('attn.qkv')]
    assert qkv and all(float(m.bias.abs().max()) == 0.0 for m in qkv)   # the rest unchanged
    with pytest.raises(ValueError, match='linear_init'):
        MonaConfig(linear_init='zeros')
    from scafusion_core.training import train
    args = train.make_parser().parse_args(['--preset', 'lunar-lite', '--dataroot', 'x',
                                           '--version', 'v', '--work-dir', 'w', '--row', '07',
                                           '--mona-init', 'torch'])
    assert train.config_from_args(args).backbone.mona_cfg.linear_init == 'torch'


def test_swin_output_shapes_full_and_tiny():
    model = SwinTransformer(SwinConfig(mona=True)).eval()
    with torch.no_grad():
        outs = model(torch.randn(1, 3, 64, 176))
    assert [tuple(o.shape) for o in outs] == [(1, 192, 8, 22), (1, 384, 4, 11), (1, 768, 2, 6)]
    tiny = SwinTransformer(_tiny_cfg()).eval()
    with torch.no_grad():
        outs = tiny(torch.randn(3, 3, 48, 80))
    assert [tuple(o.shape) for o in outs] == [(3, 32, 6, 10), (3, 64, 3, 5)]


def _naive_window_attention(block, x, hw):
    """Dense attention over the padded, rolled map, allowed only within window and region."""
    attn = block.attn
    ws, shift = block.window, block.shift
    b, _, c = x.shape
    h, w = hw
    hp, wp = math.ceil(h / ws) * ws, math.ceil(w / ws) * ws
    grid = torch.zeros(b, hp, wp, c)
    grid[:, :h, :w] = x.view(b, h, w, c)
    grid = torch.roll(grid, (-shift, -shift), (1, 2))
    ii, jj = torch.meshgrid(torch.arange(hp), torch.arange(wp), indexing='ij')
    ii, jj = ii.reshape(-1), jj.reshape(-1)

    def region(v, n):
        if shift == 0:
            return torch.zeros_like(v)
        return (v >= n - ws).long() + (v >= n - shift).long()

    win = (ii // ws) * (wp // ws) + jj // ws
    lab = region(ii, hp) * 3 + region(jj, wp)
    allowed = (win[:, None] == win[None, :]) & (lab[:, None] == lab[None, :])
    heads = attn.heads
    tok = grid.reshape(b, hp * wp, c)
    q, k, v = attn.qkv(tok).reshape(b, -1, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
    logits = (q * attn.scale) @ k.transpose(-2, -1)
    di = (ii % ws)[:, None] - (ii % ws)[None, :] + ws - 1
    dj = (jj % ws)[:, None] - (jj % ws)[None, :] + ws - 1
    bias = attn.relative_position_bias_table[di * (2 * ws - 1) + dj].permute(2, 0, 1)
    logits = (logits + bias).masked_fill(~allowed, float('-inf'))
    out = (logits.softmax(-1) @ v).transpose(1, 2).reshape(b, hp * wp, c)
    out = attn.proj(out).reshape(b, hp, wp, c)
    out = torch.roll(out, (shift, shift), (1, 2))[:, :h, :w]
    return out.reshape(b, h * w, c)


@pytest.mark.parametrize('hw', [(9, 17), (14, 14), (8, 22)])
@pytest.mark.parametrize('shift', [0, 3])
def test_window_attention_matches_naive(hw, shift):
    torch.manual_seed(0)
    block = SwinBlock(16, 2, 7, shift, 4.0, True, None, 0.0, 0.0, 0.0, False, MonaConfig())
    with torch.no_grad():
        block.attn.relative_position_bias_table.normal_()
        x = torch.randn(2, hw[0] * hw[1], 16)
        got = block._attention(x, hw)
        want = _naive_window_attention(block, x, hw)
    assert torch.allclose(got, want, atol=1e-5), (got - want).abs().max()


def test_no_leak_across_roll_seam(monkeypatch):
    torch.manual_seed(0)
    block = SwinBlock(8, 1, 7, 3, 4.0, True, None, 0.0, 0.0, 0.0, False, MonaConfig())
    x = torch.randn(1, 14, 14, 8)
    x2 = x.clone()
    x2[0, 0, 0] += 5.0  # top-left token; after the roll it shares a window with (13, 13)
    with torch.no_grad():
        a = block._attention(x.view(1, -1, 8), (14, 14)).view(1, 14, 14, 8)
        b = block._attention(x2.view(1, -1, 8), (14, 14)).view(1, 14, 14, 8)
        assert torch.equal(a[0, 13, 13], b[0, 13, 13])
        assert not torch.allclose(a[0, 0, 1], b[0, 0, 1])
        # Without the mask, the seam would leak: the test above is meaningful.
        monkeypatch.setattr(bb, 'shifted_window_mask',
                            lambda hp, wp, ws, s, device=None: torch.zeros(
                                (hp // ws) * (wp // ws), ws * ws, ws * ws))
        # a fresh block (the first one keeps the mask it built)
        unmasked = SwinBlock(8, 1, 7, 3, 4.0, True, None, 0.0, 0.0, 0.0, False, MonaConfig())
        unmasked.load_state_dict(block.state_dict())
        c = unmasked._attention(x.view(1, -1, 8), (14, 14)).view(1, 14, 14, 8)
        d = unmasked._attention(x2.view(1, -1, 8), (14, 14)).view(1, 14, 14, 8)
        assert not torch.allclose(c[0, 13, 13], d[0, 13, 13])


def test_mona_freeze_one_step():
    torch.manual_seed(0)
    model = SwinTransformer(_tiny_cfg(mona=True, freeze_non_mona=True)).train()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all('mona' in n for n in trainable)
    assert trainable == {n for n, _ in model.named_parameters() if 'mona' in n}
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    outs = model(torch.randn(2, 3, 32, 48))
    loss = sum((o ** 2).mean() for o in outs)
    loss.backward()
    opt.step()
    for n, p in model.named_parameters():
        if 'mona' in n:
            assert not torch.equal(p, before[n]), n
        else:
            assert p.grad is None, n
            assert torch.equal(p, before[n]), n
    # The method form returns the trainable element count.
    plain = SwinTransformer(_tiny_cfg(mona=True))
    assert plain.freeze_non_mona() == _count(plain, lambda n: 'mona' in n)


def test_inference_bias_cache_follows_the_weights():
    """The inference path's cached bias + mask is rebuilt when the bias table changes."""
    torch.manual_seed(0)
    block = SwinBlock(16, 2, 7, 3, 4.0, True, None, 0.0, 0.0, 0.0, False, MonaConfig()).eval()
    x = torch.randn(1, 14 * 14, 16)
    with torch.no_grad():
        first = block._attention(x, (14, 14))
        block.attn.relative_position_bias_table.normal_()
        changed = block._attention(x, (14, 14))
        want = _naive_window_attention(block, x, (14, 14))
    assert not torch.allclose(first, changed)
    assert torch.allclose(changed, want, atol=1e-5)


def test_inference_bias_follows_the_padded_grid():
    """Two grids with the same number of windows but different masks give different biases."""
    torch.manual_seed(0)
    block = SwinBlock(16, 2, 7, 3, 4.0, True, None, 0.0, 0.0, 0.0, False, MonaConfig()).eval()
    with torch.no_grad():
        for hw in ((14, 28), (28, 14), (14, 28)):
            x = torch.randn(1, hw[0] * hw[1], 16)
            got = block._attention(x, hw)
            want = _naive_window_attention(block, x, hw)
            assert torch.allclose(got, want, atol=1e-5), hw
