"""BEVFusion / SCAFusion-fork checkpoint loading: every reference tensor lands, by value.

The BEVFusion layout is fixed by ``test/data/bevfusion_nuscenes_det_keys.txt``: the key names
and shapes of mit-han-lab/bevfusion's released nuScenes detector (sources cited in the file),
written without this project's model; :func:`test_released_bevfusion_layout_loads` loads a
checkpoint of exactly those keys into the nuScenes BEVFusion baseline and checks that
:func:`reference_name` reproduces them. The fork's extras (Mona, SCA, CAM, CATB) have no
released checkpoint; their reference names are derived here from our module names with the
renaming documented by the public code (mit-han-lab/bevfusion ``fusion_models/bevfusion.py``:
``encoders.camera.*``, ``encoders.lidar.backbone``, ``fuser``, ``decoder.*``, ``heads.object``;
mmdet Swin ``stages`` / ``attn.w_msa`` / ``ffn.layers`` and its unfold-order PatchMerging; mmcv
``ConvModule`` ``conv`` / ``bn``; spconv 1.x ``(k0, k1, k2, in, out)`` weights; the authors'
fork: ``attention.ca.*``, ``aux_decoder``, ``aux_heads``, ``vtransform.dtransform1``).
This mapping is written independently of ``scafusion_core.convert.bevfusion``.
"""
from pathlib import Path
import re

import pytest
import torch

from scafusion_core.checkpoint import CheckpointError
from scafusion_core.config import baseline, lunar_lite
from scafusion_core.convert.bevfusion import load_bevfusion_checkpoint, spconv_layout
from scafusion_core.model import SCAFusion


def _ref_swin(k):
    k = re.sub(r'^layers\.', 'stages.', k)
    k = re.sub(r'\.attn\.(qkv|proj|relative_position_bias_table)', r'.attn.w_msa.\1', k)
    k = k.replace('.mlp.fc1.', '.ffn.layers.0.0.').replace('.mlp.fc2.', '.ffn.layers.1.')
    return k.replace('patch_embed.proj.', 'patch_embed.projection.')


def reference_name(k):
    """Our state-dict key -> the key in a BEVFusion / SCAFusion-fork checkpoint."""
    head, rest = k.split('.', 1)
    if head == 'backbone':
        return 'encoders.camera.backbone.' + _ref_swin(rest)
    if head == 'neck':
        return 'encoders.camera.neck.' + re.sub(
            r'^(\w+\.\d+)\.([01])\.', lambda m: f"{m[1]}.{'conv' if m[2] == '0' else 'bn'}.",
            rest)
    simple = {'vtransform': 'encoders.camera.vtransform.', 'lidar_encoder':
              'encoders.lidar.backbone.', 'fuser': 'fuser.', 'attention': 'attention.',
              'bev_backbone': 'decoder.backbone.', 'bev_neck': 'decoder.neck.',
              'head': 'heads.object.'}
    if head in simple:
        return simple[head] + rest
    assert head == 'training_branches', k
    branch, rest = rest.split('.', 1)
    if branch == 'cam':
        return 'encoders.camera.vtransform.' + rest  # dtransform1.*
    part, rest = rest.split('.', 1)
    if part == 'resnet':
        return 'aux_decoder.backbone.' + rest
    if part == 'fpn':
        m = re.match(r'upsample_conv\.(\d+)\.(.*)', rest)
        return 'aux_decoder.neck.' + (f'upsample.{int(m[1]) + 1}.{m[2]}' if m else rest)
    assert part == 'head', k
    m = re.match(r'shared_conv\.([01])\.(.*)', rest)
    if m:
        return f"aux_heads.object.shared_conv.{'conv' if m[1] == '0' else 'bn'}.{m[2]}"
    m = re.match(r'task_heads\.(\d+)\.heads\.(\w+)\.(\d+)\.([01])\.(.*)', rest)
    if m:
        return (f"aux_heads.object.task_heads.{m[1]}.{m[2]}.{m[3]}."
                f"{'conv' if m[4] == '0' else 'bn'}.{m[5]}")
    m = re.match(r'task_heads\.(\d+)\.heads\.(\w+)\.(\d+)\.(weight|bias)$', rest)
    assert m, k
    return f'aux_heads.object.task_heads.{m[1]}.{m[2]}.{m[3]}.{m[4]}'


def to_unfold_reduction(w):
    """Original concat order -> mmdet unfold order (mmdet ``swin_converter``)."""
    o, i = w.shape
    return w.reshape(o, 4, i // 4)[:, [0, 2, 1, 3], :].transpose(1, 2).reshape(o, i)


def to_unfold_norm(v):
    i = v.shape[0]
    return v.reshape(4, i // 4)[[0, 2, 1, 3], :].transpose(0, 1).reshape(i)


def reference_checkpoint(model, seed=0):
    """Random tensors under reference names; returns (reference sd, expected ours sd)."""
    g = torch.Generator().manual_seed(seed)
    ref, expected = {}, {}
    for k, v in model.state_dict().items():
        if v.dtype.is_floating_point:
            val = torch.randn(v.shape, generator=g)
        else:
            val = torch.randint(1, 50, v.shape, generator=g).to(v.dtype)
        expected[k] = val
        r = reference_name(k)
        if k.startswith('lidar_encoder.') and val.dim() == 5:
            val = val.permute(1, 2, 3, 4, 0).contiguous()  # spconv 2.x -> 1.x layout
        elif k.endswith('.downsample.reduction.weight'):
            val = to_unfold_reduction(val)
        elif re.search(r'\.downsample\.norm\.(weight|bias)$', k):
            val = to_unfold_norm(val)
        ref[r] = val
    # buffers mmdet's Swin carries and we recompute
    for i, d in enumerate(model.cfg.backbone.depths):
        for j in range(d):
            ref[f'encoders.camera.backbone.stages.{i}.blocks.{j}.attn.w_msa.'
                'relative_position_index'] = torch.zeros(1, 49 * 49, dtype=torch.long)
    return ref, expected


@pytest.fixture(scope='module')
def full_model():
    torch.manual_seed(0)
    return SCAFusion(lunar_lite(), build_training_branches=True)


def _assert_all_landed(model, expected):
    own = model.state_dict()
    assert set(own) == set(expected)
    for k, v in expected.items():
        assert torch.equal(own[k], v), k


def test_every_reference_tensor_lands(full_model, tmp_path):
    ref, expected = reference_checkpoint(full_model)
    assert any(k.startswith('encoders.camera.backbone.stages.') for k in ref)
    assert any('.mona1.' in k for k in ref) and 'attention.ca.conv1.weight' in ref
    path = tmp_path / 'bevfusion.pth'
    torch.save({'state_dict': ref, 'meta': {'epoch': 6}}, path)
    rep = load_bevfusion_checkpoint(full_model, path, strict=True)
    assert rep['missing'] == [] and rep['unexpected'] == [] and rep['shape_mismatch'] == []
    assert rep['loaded'] == len(expected)
    assert len(rep['spconv_permuted']) == sum(
        1 for k, v in expected.items() if k.startswith('lidar_encoder.') and v.dim() == 5)
    assert rep['spconv_ambiguous'] == []
    assert all(k.endswith('relative_position_index') for k in rep['ignored'])
    _assert_all_landed(full_model, expected)


def test_model_wrapper_and_spconv2_layout(full_model):
    ref, expected = reference_checkpoint(full_model, seed=1)
    for k in list(ref):  # an already-converted (spconv 2.x) LiDAR backbone
        if k.startswith('encoders.lidar.backbone.') and ref[k].dim() == 5:
            ref[k] = ref[k].permute(4, 0, 1, 2, 3).contiguous()
    rep = load_bevfusion_checkpoint(full_model, {'model': ref}, strict=True)
    assert rep['spconv_permuted'] == []
    _assert_all_landed(full_model, expected)


def test_spconv_layout_by_shape():
    assert spconv_layout((3, 3, 3, 5, 16)) == '1.x'
    assert spconv_layout((16, 3, 3, 3, 5)) == '2.x'
    assert spconv_layout((1, 1, 3, 128, 128)) == '1.x'
    assert spconv_layout((128, 1, 1, 3, 128), target=(128, 1, 1, 3, 128)) == '2.x'
    assert spconv_layout((3, 3, 3, 3, 3)) == 'unknown'


def test_deploy_model_skips_training_keys_and_bare_ca_maps():
    torch.manual_seed(0)
    model = SCAFusion(lunar_lite(), build_training_branches=False)
    full = SCAFusion(lunar_lite(), build_training_branches=True)
    ref, expected = reference_checkpoint(full, seed=2)
    # the fork's registered ``CA`` (no spatial gate): keys without the ``ca.`` level
    for k in [k for k in ref if k.startswith('attention.')]:
        v = ref.pop(k)
        if k.startswith('attention.ca.'):
            ref['attention.' + k[len('attention.ca.'):]] = v
    rep = load_bevfusion_checkpoint(model, ref)
    assert rep['missing'] == ['attention.conv.bias', 'attention.conv.weight']
    assert rep['unexpected'] == []
    assert rep['skipped_training_only'] and all(
        k.startswith(('aux_decoder.', 'aux_heads.', 'encoders.camera.vtransform.dtransform1.'))
        for k in rep['skipped_training_only'])
    own = model.state_dict()
    for k in own:
        if k.startswith('attention.conv.'):
            continue
        assert torch.equal(own[k], expected[k]), k


def test_plain_bevfusion_and_corrupt_files_report_keys_by_name(full_model, tmp_path):
    ref, _ = reference_checkpoint(full_model, seed=3)
    plain = {k: v for k, v in ref.items() if '.mona' not in k and not k.startswith(
        ('attention.', 'aux_', 'encoders.camera.vtransform.dtransform1.'))}
    plain['heads.object.bogus.weight'] = torch.zeros(1)
    plain['radar_encoder.x'] = torch.zeros(1)
    rep = load_bevfusion_checkpoint(full_model, plain)
    assert 'backbone.layers.0.blocks.0.mona1.gamma' in rep['missing']
    assert 'attention.ca.conv1.weight' in rep['missing']
    assert rep['unexpected'] == ['heads.object.bogus.weight', 'radar_encoder.x']
    with pytest.raises(CheckpointError, match='radar_encoder.x'):
        load_bevfusion_checkpoint(full_model, plain, strict=True)
    bad = dict(ref)
    bad['fuser.0.weight'] = torch.zeros(3, 3)
    with pytest.raises(CheckpointError, match=r'fuser\.0\.weight'):
        load_bevfusion_checkpoint(full_model, bad)
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(b'not a checkpoint')
    with pytest.raises(CheckpointError, match='could not be loaded safely'):
        load_bevfusion_checkpoint(full_model, junk)


RELEASED_LAYOUT = Path(__file__).resolve().parent / 'data' / 'bevfusion_nuscenes_det_keys.txt'
_INTEGER = ('num_batches_tracked', 'relative_position_index', 'vtransform.nx')


def released_layout():
    """``{key: shape}`` of the released BEVFusion nuScenes checkpoint (the fixture file)."""
    out = {}
    for line in RELEASED_LAYOUT.read_text().splitlines():
        if line.strip() and not line.startswith('#'):
            key, shape = line.split()
            out[key] = () if shape == '-' else tuple(int(v) for v in shape.split('x'))
    return out


def test_released_bevfusion_layout_loads():
    layout = released_layout()
    assert len(layout) == 582
    torch.manual_seed(0)
    model = SCAFusion(baseline('nuscenes'), build_training_branches=False)
    own = model.state_dict()
    # our independent renaming gives exactly the released names (plus mmdet's Swin index buffers)
    names = {reference_name(k) for k in own}
    assert names == {k for k in layout if not k.endswith('relative_position_index')}
    g = torch.Generator().manual_seed(4)
    ckpt = {k: (torch.randint(1, 50, shape, generator=g) if k.endswith(_INTEGER) else
                torch.randn(shape, generator=g)) for k, shape in layout.items()}
    rep = load_bevfusion_checkpoint(model, {'state_dict': ckpt, 'meta': {}}, strict=True)
    assert rep['missing'] == [] and rep['unexpected'] == [] and rep['shape_mismatch'] == []
    assert rep['loaded'] == len(own)
    assert sorted(rep['ignored']) == sorted(k for k in layout
                                            if k.endswith('relative_position_index'))
    spconv = [k for k, s in layout.items() if k.startswith('encoders.lidar.') and len(s) == 5]
    assert sorted(rep['spconv_permuted']) == sorted(spconv) and len(spconv) == 21
    own = model.state_dict()
    for k, v in own.items():
        src = ckpt[reference_name(k)]
        if k.startswith('lidar_encoder.') and v.dim() == 5:
            src = src.permute(4, 0, 1, 2, 3)          # spconv 1.x -> 2.x
        elif k.endswith('.downsample.reduction.weight'):
            v = to_unfold_reduction(v)
        elif re.search(r'\.downsample\.norm\.(weight|bias)$', k):
            v = to_unfold_norm(v)
        assert torch.equal(v, src.to(v.dtype)), k
