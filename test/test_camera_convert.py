"""Swin checkpoint converters: Microsoft and mmdet layouts land bit-exact, keys are reported."""
from collections import OrderedDict

import torch
import torch.nn.functional as F

from scafusion_core.convert.swin import convert_swin_state_dict, load_swin_checkpoint
from scafusion_core.models.backbone import (relative_position_index, shifted_window_mask,
                                            SwinConfig, SwinTransformer)


def _cfg(**kw):
    base = dict(embed_dim=16, depths=(2, 2, 2), num_heads=(1, 2, 4), out_indices=(1, 2))
    base.update(kw)
    return SwinConfig(**base)


def _source_model(seed=0):
    torch.manual_seed(seed)
    model = SwinTransformer(_cfg()).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_()
    return model


def _microsoft_imagenet(model):
    """What a Microsoft ImageNet file holds: no norm{i}, a final norm, a head, buffers."""
    sd = OrderedDict((k, v.clone()) for k, v in model.state_dict().items()
                     if not k.startswith(('norm1.', 'norm2.')))
    for i, layer in enumerate(model.layers):
        for j, _ in enumerate(layer.blocks):
            sd[f'layers.{i}.blocks.{j}.attn.relative_position_index'] = relative_position_index(7)
            if j % 2:
                sd[f'layers.{i}.blocks.{j}.attn_mask'] = shifted_window_mask(56, 56, 7, 3)
    sd['norm.weight'] = torch.ones(64)
    sd['norm.bias'] = torch.zeros(64)
    sd['head.weight'] = torch.randn(10, 64)
    sd['head.bias'] = torch.randn(10)
    return sd


def _mmdet_forward_converter(ckpt):
    """Test-side re-implementation of mmdet's ``swin_converter`` (original -> mmdet names)."""
    new = OrderedDict()
    for k, v in ckpt.items():
        if k.startswith('head'):
            continue
        new_v, new_k = v, k
        if k.startswith('layers'):
            if 'attn.' in k:
                new_k = k.replace('attn.', 'attn.w_msa.')
            elif 'mlp.fc1.' in k:
                new_k = k.replace('mlp.fc1.', 'ffn.layers.0.0.')
            elif 'mlp.fc2.' in k:
                new_k = k.replace('mlp.fc2.', 'ffn.layers.1.')
            elif 'downsample' in k and 'reduction.' in k:
                o, i = v.shape
                new_v = v.reshape(o, 4, i // 4)[:, [0, 2, 1, 3], :].transpose(1, 2).reshape(o, i)
            elif 'downsample' in k and 'norm.' in k:
                i = v.shape[0]
                new_v = v.reshape(4, i // 4)[[0, 2, 1, 3], :].transpose(0, 1).reshape(i)
            new_k = new_k.replace('layers', 'stages', 1)
        elif k.startswith('patch_embed') and 'proj' in k:
            new_k = k.replace('proj', 'projection')
        new['backbone.' + new_k] = new_v
    return new


def _assert_bit_exact(dst, src, skip=()):
    s = src.state_dict()
    for k, v in dst.state_dict().items():
        if k.startswith(skip):
            continue
        assert torch.equal(v, s[k]), k


def test_microsoft_layout_loads_bit_exact():
    src = _source_model()
    sd = _microsoft_imagenet(src)
    dst = SwinTransformer(_cfg()).eval()
    report = load_swin_checkpoint(dst, {'model': sd})
    assert report['layout'] == 'microsoft'
    assert report['dropped'] == ['head.bias', 'head.weight']
    assert 'norm.weight' in report['ignored'] and 'norm.bias' in report['ignored']
    assert 'layers.0.blocks.1.attn_mask' in report['ignored']
    assert 'layers.2.blocks.0.attn.relative_position_index' in report['ignored']
    assert report['missing'] == ['norm1.bias', 'norm1.weight', 'norm2.bias', 'norm2.weight']
    assert report['unexpected'] == []
    _assert_bit_exact(dst, src, skip=('norm1.', 'norm2.'))


def test_mmdet_layout_loads_bit_exact_and_forward_matches():
    src = _source_model(1)
    mm = _mmdet_forward_converter(src.state_dict())
    assert 'backbone.stages.1.downsample.reduction.weight' in mm
    assert 'backbone.stages.0.blocks.0.ffn.layers.0.0.weight' in mm
    assert 'backbone.patch_embed.projection.weight' in mm
    assert 'backbone.norm2.weight' in mm
    mm['neck.lateral.weight'] = torch.zeros(1)  # a detector file holds other modules too
    dst = SwinTransformer(_cfg()).eval()
    report = load_swin_checkpoint(dst, {'state_dict': mm}, strict=False)
    assert report['layout'] == 'mmdet'
    assert report['missing'] == [] and report['unexpected'] == []
    assert report['not_backbone'] == ['neck.lateral.weight']
    _assert_bit_exact(dst, src)
    x = torch.randn(2, 3, 40, 72)
    with torch.no_grad():
        for a, b in zip(dst(x), src(x)):
            assert torch.equal(a, b)


def test_mmdet_unfold_merging_matches_concat_merging():
    """The mmdet-layout weights, used mmdet's way (nn.Unfold), give our merge output."""
    src = _source_model(2)
    mm = _mmdet_forward_converter(src.state_dict())
    merge = src.layers[0].downsample
    x = torch.randn(2, 6 * 10, 16)
    with torch.no_grad():
        ours, _ = merge(x, (6, 10))
        grid = x.view(2, 6, 10, 16).permute(0, 3, 1, 2)
        unf = F.unfold(grid, kernel_size=2, stride=2).transpose(1, 2)  # (B, L, 4C) c-major
        unf = F.layer_norm(unf, (64,), mm['backbone.stages.0.downsample.norm.weight'],
                           mm['backbone.stages.0.downsample.norm.bias'])
        theirs = unf @ mm['backbone.stages.0.downsample.reduction.weight'].t()
    assert torch.allclose(ours, theirs, atol=1e-4)


def test_missing_and_unexpected_are_named():
    src = _source_model()
    sd = _microsoft_imagenet(src)
    del sd['layers.1.blocks.0.mlp.fc2.weight']
    sd['layers.0.blocks.0.attn.foo'] = torch.zeros(3)
    dst = SwinTransformer(_cfg(mona=True))
    report = load_swin_checkpoint(dst, sd)
    assert 'layers.1.blocks.0.mlp.fc2.weight' in report['missing']
    assert 'layers.0.blocks.0.mona1.project1.weight' in report['missing']
    assert report['unexpected'] == ['layers.0.blocks.0.attn.foo']
    try:
        load_swin_checkpoint(SwinTransformer(_cfg()), sd, strict=True)
    except RuntimeError as exc:
        assert 'layers.0.blocks.0.attn.foo' in str(exc)
    else:
        raise AssertionError('strict load should fail')
    conv, rep = convert_swin_state_dict({'backbone.patch_embed.proj.weight': torch.ones(1)})
    assert list(conv) == ['patch_embed.proj.weight'] and rep['layout'] == 'microsoft'
