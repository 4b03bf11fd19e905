"""Decoding settings in the deploy file: query count and the small-object peak rule."""
import json

import pytest
import torch

from scafusion_core.checkpoint import CheckpointError, read_safetensors
from scafusion_core.config import get_preset
from scafusion_core.deploy import (config_from_metadata, config_metadata, load_deploy,
                                   rewrite_decoding)
from scafusion_core.models.heads.transfusion import TransFusionHead
from scafusion_core.testing.bags import model_checkpoint
from scafusion_core.tools import export


def test_small_kernel_class_keeps_neighbouring_peaks():
    cfg = get_preset('lunar-lite').head
    head = TransFusionHead(cfg)
    hm = torch.zeros(1, 2, 8, 8)
    hm[0, :, 3, 3] = 0.9
    hm[0, :, 3, 4] = 0.8                    # one cell away: suppressed by the 3 x 3 rule
    kept = head.local_max(hm)
    assert kept[0, 0, 3, 4] == 0 and kept[0, 1, 3, 4] == 0
    head.cfg = type(cfg)(**{**cfg.__dict__, 'small_kernel_classes': (0,)})
    kept = head.local_max(hm)
    assert kept[0, 0, 3, 4] == pytest.approx(0.8) and kept[0, 1, 3, 4] == 0


def test_metadata_round_trip_and_errors():
    cfg = get_preset('lunar-lite')
    meta = config_metadata(cfg)
    assert json.loads(meta['head']) == {'num_proposals': cfg.head.num_proposals,
                                        'small_kernel_classes': []}
    meta['head'] = json.dumps({'num_proposals': 7, 'small_kernel_classes': ['meteor']})
    back = config_from_metadata(meta, 'x')
    assert back.head.num_proposals == 7 and back.head.small_kernel_classes == (0,)
    old = dict(meta, head=json.dumps({'num_proposals': 7}))      # written before the key
    assert config_from_metadata(old, 'x').head.small_kernel_classes == ()
    with pytest.raises(CheckpointError, match='not classes'):
        config_from_metadata(dict(meta, head='{"small_kernel_classes": ["car"]}'), 'x')
    with pytest.raises(CheckpointError, match='list of class names'):
        config_from_metadata(dict(meta, head='{"small_kernel_classes": "meteor"}'), 'x')


def test_rewrite_keeps_tensors_and_cli(tmp_path):
    src = model_checkpoint(tmp_path)
    out = str(tmp_path / 'dec.safetensors')
    head = rewrite_decoding(src, out, num_proposals=40, small_kernel_classes=['meteor'])
    assert head == {'num_proposals': 40, 'small_kernel_classes': ['meteor']}
    a, ma = read_safetensors(src)
    b, mb = read_safetensors(out)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert {k: v for k, v in ma.items() if k != 'head'} == \
        {k: v for k, v in mb.items() if k != 'head'}
    m = load_deploy(out)
    assert m.head.num_proposals == 40 and m.head.cfg.small_kernel_classes == (0,)
    cli_out = str(tmp_path / 'cli.safetensors')
    assert export.main([src, '--out', cli_out, '--small-kernel-classes', '']) == 0
    assert load_deploy(cli_out).head.cfg.small_kernel_classes == ()
    assert export.main([src, '--out', cli_out, '--small-kernel-classes', 'rover']) == 2
    with pytest.raises(SystemExit):
        export.main([src, '--out', cli_out])        # a deploy file needs a decoding flag


def test_a_deploy_copy_reads_another_camera_input_with_the_same_weights(tmp_path):
    from scafusion_core.data.input_spec import InputSpec, resize_for
    src = model_checkpoint(tmp_path)
    out = str(tmp_path / 'sky.safetensors')
    assert export.main([src, '--out', out, '--image-size', '96', '256', '--resize', '0.4']) == 0
    a, ma = read_safetensors(src)
    b, mb = read_safetensors(out)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a if k != 'vtransform.frustum')
    assert b['vtransform.frustum'].shape == (a['vtransform.frustum'].shape[0], 12, 32, 3)
    assert json.loads(mb['data']) == {'sweeps': 3, 'image_size': [96, 256], 'resize': 0.4}
    spec = InputSpec.from_metadata(mb['input_spec'])
    assert spec.image_size == (96, 256) and spec.resize == 0.4
    m = load_deploy(out)
    assert m.cfg.data.image_size == (96, 256) and m.cfg.vtransform.feature_size == (12, 32)
    # the frustum is the one a model built for that input has
    assert torch.equal(m.vtransform.frustum, b['vtransform.frustum'])
    plan = resize_for(InputSpec.from_config(m.cfg, (640, 400)), 640, 400)
    assert plan.resized == (256, 160) and plan.crop == (0, 64, 256, 160)   # the top 64 rows go
    assert export.main([src, '--out', out, '--image-size', '100', '256', '--resize', '0.4']) == 2
    for bad in (['--image-size', '96', '256'], ['--image-size', '96', '256', '--resize', '0.4',
                                                '--num-proposals', '8']):
        with pytest.raises(SystemExit):
            export.main([src, '--out', out, *bad])
