"""The linear layers' library (MKL or oneDNN): same outputs, reversible swap, safe fallbacks."""
import pytest
import torch
from torch import nn

from scafusion_core.models import linear_backend as lb
from scafusion_ros import params as P

needs_onednn = pytest.mark.skipif(not lb.onednn_linear_available(),
                                  reason='this torch build has no oneDNN fp32 linear')


class _Block(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(24, 40)
        self.inner = nn.Sequential(nn.GELU(), nn.Linear(40, 16, bias=False))
        self.attn = nn.MultiheadAttention(16, 2, batch_first=True)

    def forward(self, x):
        y = self.inner(self.fc1(x))
        return self.attn(y, y, y, need_weights=False)[0]


def _block():
    torch.manual_seed(0)
    return _Block().eval().requires_grad_(False)


@needs_onednn
def test_onednn_linear_matches_f_linear_on_batched_tokens():
    torch.manual_seed(1)
    lin = nn.Linear(96, 288)
    x = torch.randn(2, 310, 96)
    with torch.inference_mode():
        ref = lin(x)
        got = lb.OneDNNLinear(lin)(x)
    assert got.shape == ref.shape == (2, 310, 288)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    # a non-contiguous input (a transposed view) gives the same
    xt = torch.randn(96, 50).t()
    with torch.inference_mode():
        torch.testing.assert_close(lb.OneDNNLinear(lin)(xt), lin(xt), rtol=1e-5, atol=1e-5)


@needs_onednn
def test_swap_covers_plain_linears_keeps_the_state_dict_and_undoes():
    m = _block()
    keys = list(m.state_dict())
    x = torch.randn(3, 7, 24)
    with torch.inference_mode():
        ref = m(x)
    assert lb.apply_linear_backend(m, 'onednn') == 'onednn'
    assert isinstance(m.fc1, lb.OneDNNLinear) and isinstance(m.inner[1], lb.OneDNNLinear)
    # MultiheadAttention reads out_proj's weight itself: its subclass of nn.Linear stays
    assert type(m.attn.out_proj) is not lb.OneDNNLinear
    assert list(m.state_dict()) == keys
    with torch.inference_mode():
        torch.testing.assert_close(m(x), ref, rtol=1e-5, atol=1e-5)
    w = m.fc1.weight
    assert lb.apply_linear_backend(m, 'torch') == 'torch'
    assert type(m.fc1) is nn.Linear and m.fc1.weight is w
    assert type(m.inner[1]) is nn.Linear and m.inner[1].bias is None
    with torch.inference_mode():
        torch.testing.assert_close(m(x), ref, rtol=0, atol=0)


@needs_onednn
def test_training_falls_back_to_f_linear_with_gradients():
    torch.manual_seed(2)
    lin = nn.Linear(8, 4)
    wrapped = lb.OneDNNLinear(lin)
    x = torch.randn(5, 8, requires_grad=True)
    wrapped(x).sum().backward()
    assert x.grad is not None and lin.weight.grad is not None
    ref_x = x.detach().clone().requires_grad_(True)
    nn.functional.linear(ref_x, lin.weight, lin.bias).sum().backward()
    torch.testing.assert_close(x.grad, ref_x.grad)


def test_auto_chooses_a_known_backend_from_both_timings():
    m = _block()
    choice, ms = lb.choose_linear_backend(m, rows=64)
    assert choice in ('torch', 'onednn')
    if lb.onednn_linear_available():
        assert set(ms) == {'torch', 'onednn'} and all(v > 0 for v in ms.values())
        assert (choice == 'onednn') == (ms['onednn'] <= (1 - lb.MIN_GAIN) * ms['torch'])
    assert lb.apply_linear_backend(m, 'auto') in ('torch', 'onednn')
    assert sorted(lb.layer_shapes(m)) == [(24, 40), (40, 16)]


def test_bad_backend_names_the_choices():
    with pytest.raises(ValueError, match="auto.*torch.*onednn.*'mkl'"):
        lb.apply_linear_backend(_block(), 'mkl')
    p = P.load(overrides={'linear_backend': 'mkl'})
    with pytest.raises(ValueError, match='linear_backend'):
        P.validate(p)


@needs_onednn
def test_shipped_model_detections_agree_across_backends():
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))
    from model import preset_batch
    from scafusion_ros.runtime import load_model
    logs = []
    model = load_model('', linear_backend='onednn', log=logs.append)
    assert model.linear_backend == 'onednn'
    assert any('linear layers on onednn' in t for t in logs)
    n_swapped = sum(isinstance(m, lb.OneDNNLinear) for m in model.modules())
    assert n_swapped > 50        # the Swin's and Mona's layers and the head's
    batch = preset_batch(model.cfg)
    with torch.inference_mode():
        fast = model(batch)[0]
        lb.apply_linear_backend(model, 'torch')
        ref = model(batch)[0]
    assert len(fast.scores) == len(ref.scores)
    assert abs(fast.scores - ref.scores).max() < 1e-4
    assert abs(fast.boxes - ref.boxes).max() < 1e-3
