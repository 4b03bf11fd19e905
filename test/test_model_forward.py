"""Whole-model behaviour: Table II rows train, eval gives gravity-centre boxes, Mona trains
alone, ``scafusion export`` / ``load_deploy`` round trip and key-naming errors."""
import dataclasses
import math

import pytest
import torch

from scafusion_core.testing.fixtures import synthetic_batch
from scafusion_core import deploy
from scafusion_core.checkpoint import CheckpointError, read_safetensors, save_safetensors
from scafusion_core.cli import main as cli_main
from scafusion_core.config import lunar_lite, TABLE2_ROWS, table2_row
from scafusion_core.model import SCAFusion

HEAD_LOSSES = {'loss/object/heatmap', 'loss/object/cls', 'loss/object/bbox'}


def shrink(cfg, half=8.0, image=(32, 64)):
    """A lunar-lite config on a +-``half`` m range and tiny images (fast on CPU)."""
    pcr = (-half, -half, -5.0, half, half, 3.0)
    post = (-half - 2, -half - 2, -10.0, half + 2, half + 2, 10.0)
    return dataclasses.replace(
        cfg, geometry=dataclasses.replace(cfg.geometry, point_cloud_range=pcr),
        data=dataclasses.replace(cfg.data, image_size=image),
        vtransform=dataclasses.replace(
            cfg.vtransform, image_size=image, feature_size=(image[0] // 8, image[1] // 8),
            dbound=(1.0, 9.0, 1.0)),
        voxelize=dataclasses.replace(cfg.voxelize, max_voxels=(4000, 4000)),
        head=dataclasses.replace(cfg.head, num_proposals=16, post_center_range=post))


def small_row(row):
    return shrink(table2_row('lunar-lite', row))


@pytest.mark.parametrize('row', sorted(TABLE2_ROWS))
def test_train_mode_returns_named_losses_per_table2_row(row):
    torch.manual_seed(0)
    cfg = small_row(row)
    model = SCAFusion(cfg).train()
    batch = synthetic_batch(cfg, batch_size=2, n_points=1500, n_boxes=2)
    out = model(batch)
    expect = set(HEAD_LOSSES)
    if cfg.use_cam:
        expect.add('loss/cam/align')
    if cfg.use_catb:
        expect |= {f'loss/catb/{kind}_task{t}' for kind in ('heatmap', 'bbox')
                   for t in range(len(cfg.catb.tasks))}
    assert set(out.losses) == expect, row
    assert set(out.stats) == {'object/matched_ious'}
    assert not out.stats['object/matched_ious'].requires_grad
    losses = out.losses
    for k in expect:
        assert losses[k].dim() == 0 and math.isfinite(float(losses[k])), k
        assert losses[k].requires_grad, k
    torch.testing.assert_close(out.total(), sum(losses.values()))
    assert (model.attention is not None) == cfg.use_sca
    assert any('mona' in n for n, _ in model.backbone.named_parameters()) == cfg.use_mona
    if cfg.use_cam:
        assert float(losses['loss/cam/align']) > 0  # 2 images: a real contrastive term


def test_eval_returns_gravity_centre_detections():
    torch.manual_seed(0)
    cfg = small_row('07')
    model = SCAFusion(cfg).eval()
    captured = {}
    get_bboxes = model.head.get_bboxes

    def spy(preds):
        captured['decoded'] = get_bboxes(preds)
        return captured['decoded']
    model.head.get_bboxes = spy
    batch = synthetic_batch(cfg, batch_size=2, n_points=1500)
    with torch.no_grad():
        dets = model(batch)
    assert len(dets) == 2
    for det, (boxes, scores, labels) in zip(dets, captured['decoded']):
        assert det.boxes.shape == (cfg.head.num_proposals, 9)
        bottom = boxes.numpy()
        torch.testing.assert_close(torch.from_numpy(det.boxes[:, 2]),
                                   torch.from_numpy(bottom[:, 2] + bottom[:, 5] / 2))
        torch.testing.assert_close(torch.from_numpy(det.boxes[:, [0, 1, 3, 4, 5, 6]]),
                                   torch.from_numpy(bottom[:, [0, 1, 3, 4, 5, 6]]))
        assert (det.boxes[:, 5] > 0).all()
        torch.testing.assert_close(torch.from_numpy(det.scores), scores)
        assert det.class_names == cfg.class_names and det.stamp_ns in (1000, 1001)


def test_one_step_with_mona_trains_mona_only():
    torch.manual_seed(0)
    cfg = small_row('07')
    model = SCAFusion(cfg).train()
    frozen = {n: p.detach().clone() for n, p in model.backbone.named_parameters()
              if 'mona' not in n}
    mona = {n: p.detach().clone() for n, p in model.backbone.named_parameters() if 'mona' in n}
    assert frozen and mona
    assert all(not p.requires_grad for n, p in model.backbone.named_parameters()
               if n in frozen)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3,
                            weight_decay=0.01)
    total = model(synthetic_batch(cfg, batch_size=2, n_points=1500, n_boxes=2)).total()
    total.backward()
    opt.step()
    after = dict(model.backbone.named_parameters())
    for n, v in frozen.items():
        assert after[n].grad is None, n
        assert torch.equal(after[n].detach(), v), n
    changed = [n for n, v in mona.items() if not torch.equal(after[n].detach(), v)]
    assert len(changed) == len(mona), sorted(set(mona) - set(changed))[:5]


@pytest.fixture(scope='module')
def trained_checkpoint(tmp_path_factory):
    """A ``scafusion train``-style checkpoint of the (real) lunar-lite preset."""
    torch.manual_seed(0)
    cfg = lunar_lite()
    model = SCAFusion(cfg, build_training_branches=True)
    with torch.no_grad():  # non-trivial BN statistics
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    path = tmp_path_factory.mktemp('ckpt') / 'epoch_1.pt'
    torch.save({'model': model.state_dict(), 'meta': deploy.config_metadata(cfg),
                'epoch': 1}, path)
    return path, model


def test_export_then_load_deploy_matches_original(trained_checkpoint, tmp_path, capsys):
    path, model = trained_checkpoint
    out = tmp_path / 'deploy.safetensors'
    assert cli_main(['export', str(path), '--out', str(out)]) == 0
    assert 'no training-only modules' in capsys.readouterr().out
    state, meta = read_safetensors(str(out))
    assert not any(k.startswith('training_branches.') for k in state)
    assert meta['preset'] == 'lunar-lite'
    loaded = deploy.load_deploy(str(out), prepare=False)
    assert loaded.training_branches is None and not loaded.training
    assert not any(p.requires_grad for p in loaded.parameters())
    assert set(loaded.state_dict()) == set(state)
    cfg = model.cfg
    batch = synthetic_batch(cfg, batch_size=1, n_points=4000)
    model.eval()
    with torch.no_grad():
        ref = model(batch)[0]
        got = loaded(batch)[0]
    torch.testing.assert_close(torch.from_numpy(got.boxes), torch.from_numpy(ref.boxes))
    torch.testing.assert_close(torch.from_numpy(got.scores), torch.from_numpy(ref.scores))
    assert (got.labels == ref.labels).all()


def test_mismatched_checkpoints_name_the_keys(trained_checkpoint, tmp_path, capsys):
    path, model = trained_checkpoint
    ckpt = torch.load(path, weights_only=True)
    del ckpt['model']['fuser.0.weight']
    ckpt['model']['head.extra_conv.weight'] = torch.zeros(1)
    bad = tmp_path / 'bad.pt'
    torch.save(ckpt, bad)
    assert cli_main(['export', str(bad), '--out', str(tmp_path / 'x.safetensors')]) == 2
    err = capsys.readouterr().err
    assert 'fuser.0.weight' in err and 'head.extra_conv.weight' in err
    assert 'missing' in err and 'unexpected' in err
    with pytest.raises(CheckpointError, match=r'fuser\.0\.weight'):
        deploy.load_deploy(str(bad))
    # a deploy file for another switch set (no SCA tensors expected, but present)
    state = {k: v for k, v in model.state_dict().items()
             if not k.startswith('training_branches.')}
    meta = deploy.config_metadata(dataclasses.replace(model.cfg, use_sca=False))
    other = tmp_path / 'other.safetensors'
    save_safetensors(str(other), state, meta)
    with pytest.raises(CheckpointError, match=r'unexpected keys .*attention\.ca\.conv1'):
        deploy.load_deploy(str(other))
    trunc = tmp_path / 'trunc.safetensors'
    trunc.write_bytes(other.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match='not a readable safetensors'):
        deploy.load_deploy(str(trunc))


def test_half_precision_export_round_trips(tmp_path):
    """``export --half`` stores float16 (geometry float32) and loads back into float32."""
    import torch

    from scafusion_core.checkpoint import read_safetensors
    from scafusion_core.config import get_preset
    from scafusion_core.deploy import export_deploy, load_deploy
    from scafusion_core.model import SCAFusion
    torch.manual_seed(0)
    model = SCAFusion(get_preset('lunar-lite'), build_training_branches=False).eval()
    path = str(tmp_path / 'half.safetensors')
    export_deploy(model, path, half=True)
    state, meta = read_safetensors(path)
    assert meta['stored_dtype'] == 'float16'
    assert state['vtransform.frustum'].dtype == torch.float32
    assert state['head.shared_conv.weight'].dtype == torch.float16
    loaded = load_deploy(path, prepare=False)
    w0 = model.state_dict()['head.shared_conv.weight']
    w1 = loaded.state_dict()['head.shared_conv.weight']
    assert w1.dtype == torch.float32
    torch.testing.assert_close(w1, w0.half().float(), rtol=0, atol=0)
