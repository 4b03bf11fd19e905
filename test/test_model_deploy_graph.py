"""The lean deploy graph (BatchNorms folded at load) computes what the trained graph does."""
import pytest
import torch

from scafusion_core.checkpoint import CheckpointError
from scafusion_core.config import get_preset
from scafusion_core.model import SCAFusion
from scafusion_core.models.fuse import fold_batchnorm
from scafusion_core.testing.fixtures import synthetic_batch


def _randomise_bn(model):
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)


def test_prepared_model_equals_eval_model_and_has_no_batchnorm():
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).eval()
    _randomise_bn(model)
    batch = synthetic_batch(cfg, batch_size=1, n_points=6000)
    seen = {}

    def keep(name):
        def hook(_m, _a, out):
            seen.setdefault(name, []).append(out)
        return hook
    for name in ('vtransform', 'lidar_encoder', 'attention', 'bev_neck'):
        getattr(model, name).register_forward_hook(keep(name))
    with torch.inference_mode():
        ref = model(batch)[0]
    n_bn = sum(isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d))
               for m in model.modules())
    model.prepare_for_inference()
    assert model.folded_batchnorms == n_bn > 0
    assert not any(isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d))
                   for m in model.modules())
    with torch.inference_mode():
        got = model(batch)[0]
    # every stage agrees to float rounding (measured ~5e-7 relative); a wrong fold is O(1)
    for name, (a, b) in seen.items():
        err = float((a - b).abs().max() / a.abs().max())
        assert err < 1e-5, (name, err)
    # the decoded boxes: same count, and the best-scoring ones agree (near-tied proposals of
    # this random-weight model may swap order)
    assert len(got.boxes) == len(ref.boxes)
    torch.testing.assert_close(torch.as_tensor(got.scores[:5]), torch.as_tensor(ref.scores[:5]),
                               rtol=1e-3, atol=5e-4)


def test_prepared_model_refuses_training_and_export(tmp_path):
    from scafusion_core.deploy import export_deploy
    model = SCAFusion(get_preset('lunar-lite'), build_training_branches=False)
    model.prepare_for_inference()
    with pytest.raises(RuntimeError, match='prepared for inference'):
        model.train()
    with pytest.raises(CheckpointError, match='prepared for inference'):
        export_deploy(model, str(tmp_path / 'x.safetensors'))


def test_fold_needs_eval_mode_and_folds_conv_transpose_and_linear():
    seq = torch.nn.Sequential(torch.nn.ConvTranspose2d(3, 4, 2, stride=2),
                              torch.nn.BatchNorm2d(4), torch.nn.ReLU(),
                              torch.nn.Conv1d(4, 5, 1), torch.nn.BatchNorm1d(5))
    with pytest.raises(RuntimeError, match='eval-mode'):
        fold_batchnorm(seq)
    lin = torch.nn.Sequential(torch.nn.Linear(6, 4), torch.nn.BatchNorm1d(4)).eval()
    _randomise_bn(lin)
    x = torch.randn(8, 6)
    ref = lin(x)
    assert fold_batchnorm(lin) == 1
    torch.testing.assert_close(lin(x), ref, rtol=1e-5, atol=1e-6)
    seq = torch.nn.Sequential(torch.nn.ConvTranspose2d(3, 4, 2, stride=2),
                              torch.nn.BatchNorm2d(4)).eval()
    _randomise_bn(seq)
    x = torch.randn(2, 3, 5, 5)
    ref = seq(x)
    assert fold_batchnorm(seq) == 1
    torch.testing.assert_close(seq(x), ref, rtol=1e-5, atol=1e-5)


def test_window_attention_fused_inference_path_equals_training_math():
    from scafusion_core.models.backbone import shifted_window_mask, WindowAttention
    torch.manual_seed(0)
    att = WindowAttention(48, 3, 7).eval()
    torch.nn.init.normal_(att.relative_position_bias_table, std=0.5)
    x = torch.randn(2 * 4, 49, 48)
    mask = shifted_window_mask(14, 14, 7, 3)
    for m in (None, mask):
        with torch.enable_grad():
            ref = att(x, m)            # explicit softmax(q k^T + bias) v
        with torch.no_grad():
            got = att(x, m)            # fused scaled_dot_product_attention
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
