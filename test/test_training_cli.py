"""``scafusion train`` end to end on a converted fixture bag, exact resume, eval --checkpoint."""
import json
from pathlib import Path

import pytest
import torch

from scafusion_core import cli
from scafusion_core.checkpoint import read_torch
from scafusion_core.eval import cli as eval_cli
from test_training_utils import make_dataroot, tiny_preset  # noqa: F401  (fixture)


@pytest.fixture(scope='module')
def root(tmp_path_factory):
    return make_dataroot(tmp_path_factory.mktemp('train'), n_scans=11)   # 3 samples


def _argv(root, work, *extra):
    return ['train', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
            'v1.0-lunar', '--split', 'train', '--work-dir', str(work), '--threads', '1',
            '--no-progress', '--allow-random-frozen-swin', *extra]


def test_train_cli_and_eval_checkpoint(root, tmp_path, capsys, tiny_preset):  # noqa: F811
    work = tmp_path / 'w'
    assert cli.main(_argv(root, work, '--max-iters', '2', '--batch-size', '2')) == 0
    ck = read_torch(str(work / 'latest.pt'))
    assert set(ck) >= {'model', 'optimizer', 'scheduler', 'scaler', 'epoch', 'iter', 'rng',
                       'meta', 'train_cfg'}
    assert ck['iter'] == 2 and ck['epoch'] == 2 and ck['meta']['preset'] == 'tiny-test'
    assert (work / 'epoch_1.pt').exists() and (work / 'epoch_2.pt').exists()
    lines = [json.loads(s) for s in (work / 'log.jsonl').read_text().splitlines()]
    assert [r['iter'] for r in lines] == [1, 2]
    for key in ('loss', 'loss/object/heatmap', 'loss/object/cls', 'loss/object/bbox',
                'loss/cam/align', 'loss/catb/heatmap_task0', 'stat/object/matched_ious', 'lr',
                'time', 'grad_norm'):
        assert key in lines[0], key
    # the logged total is the sum of the logged losses, never of the statistics
    assert lines[0]['loss'] == pytest.approx(
        sum(v for k, v in lines[0].items() if k.startswith('loss/')), rel=1e-5)
    assert lines[0]['lr'] == pytest.approx(1e-3 / 3)      # warm-up starts at lr / 3
    out = tmp_path / 'eval'
    rc = eval_cli.main(['--checkpoint', str(work / 'latest.pt'), '--dataroot', str(root),
                        '--version', 'v1.0-lunar', '--split', 'train', '--out', str(out)])
    assert rc == 0
    summary = json.loads((out / 'metrics_summary.json').read_text())
    assert set(summary['label_aps']) == {'meteor', 'platform'}
    # no --classes: the checkpoint's classes at its range (tiny-test: +-12.8 m)
    assert summary['cfg']['class_range'] == {'meteor': 12.8, 'platform': 12.8}
    assert summary['cfg']['yaw_period_pi'] == ['meteor', 'platform']
    res = json.loads((out / 'results_nusc.json').read_text())
    assert len(res['results']) == 3
    # export with precise BN: only BatchNorm running statistics change, and they are recorded
    from scafusion_core.checkpoint import read_safetensors
    plain, pbn = str(tmp_path / 'plain.safetensors'), str(tmp_path / 'pbn.safetensors')
    assert cli.main(['export', str(work / 'latest.pt'), '--out', plain]) == 0
    assert cli.main(['export', str(work / 'latest.pt'), '--out', pbn, '--precise-bn', '3',
                     '--dataroot', str(root), '--version', 'v1.0-lunar', '--split',
                     'train']) == 0
    (a, _), (b, meta) = read_safetensors(plain), read_safetensors(pbn)
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.endswith(('running_mean', 'running_var', 'num_batches_tracked'))
                           for k in changed)
    assert meta['precise_bn'].startswith('3 samples of')
    with pytest.raises(SystemExit):
        cli.main(['export', str(work / 'latest.pt'), '--out', pbn, '--precise-bn', '3'])
    # issue 28: the training checkpoint records its input (the fixture's 64x48 images), the
    # deploy file carries it, and eval --checkpoint warns on images of another size
    import dataclasses
    from scafusion_core.checkpoint import save_safetensors
    from scafusion_core.data.input_spec import InputSpec
    spec = InputSpec.from_metadata(meta['input_spec'])
    assert spec.source_size == (64, 48) and spec.image_size == (32, 64) and spec.resize == 1.0
    assert spec == InputSpec.from_metadata(ck['meta']['input_spec'])
    tensors, meta_plain = read_safetensors(plain)
    moved = str(tmp_path / 'trained_at_128x96.safetensors')
    save_safetensors(moved, tensors, dict(meta_plain, input_spec=dataclasses.replace(
        spec, source_size=(128, 96)).to_metadata()))
    assert eval_cli.main(['--checkpoint', moved, '--dataroot', str(root), '--version',
                          'v1.0-lunar', '--split', 'train', '--out', str(out)]) == 0
    err = capsys.readouterr().err
    assert 'camera CAM_FRONT: 64x48 images, the model was trained on 128x96: resize' in err
    res = json.loads((out / 'results_nusc.json').read_text())
    assert res['meta']['input_warnings'] and res['meta']['class_names'] == ['meteor', 'platform']


def test_train_refuses_bad_input(root, tmp_path, tiny_preset):  # noqa: F811
    assert cli.main(_argv(root, tmp_path / 'a', '--split', 'lunar_benchmark')) == 1
    assert cli.main(_argv(root, tmp_path / 'a2', '--split', 'lunar_check')) == 1
    assert cli.main(_argv(root, tmp_path / 'b', '--row', '01', '--no-sca')) == 1
    assert cli.main(_argv(root, tmp_path / 'c', '--stage', 'full')) == 1


def test_resume_is_exact(root, tmp_path, tiny_preset):  # noqa: F811
    common = ('--max-iters', '4', '--batch-size', '1', '--no-catb', '--seed', '3')
    a, b = tmp_path / 'a', tmp_path / 'b'
    assert cli.main(_argv(root, a, *common)) == 0
    assert cli.main(_argv(root, b, *common, '--stop-after', '2')) == 0
    mid = read_torch(str(b / 'latest.pt'))
    assert mid['iter'] == 2 and mid['epoch'] == 0       # 3 samples per epoch: mid-epoch stop
    assert cli.main(_argv(root, b, *common, '--resume', str(b / 'latest.pt'))) == 0
    ca, cb = read_torch(str(a / 'latest.pt')), read_torch(str(b / 'latest.pt'))
    assert ca['iter'] == cb['iter'] == 4
    for k, v in ca['model'].items():
        assert torch.equal(v, cb['model'][k]), k
    for (ka, sa), (kb, sb) in zip(ca['optimizer']['state'].items(),
                                  cb['optimizer']['state'].items()):
        assert ka == kb
        for name in sa:
            assert torch.equal(torch.as_tensor(sa[name]), torch.as_tensor(sb[name]))
    assert ca['optimizer']['param_groups'][0]['lr'] == cb['optimizer']['param_groups'][0]['lr']
    assert ca['scheduler'] == cb['scheduler']
    assert torch.equal(ca['rng']['torch'], cb['rng']['torch'])
    assert torch.equal(ca['rng']['numpy']['keys'], cb['rng']['numpy']['keys'])
    assert ca['rng']['python'] == cb['rng']['python']
    la = [json.loads(s) for s in (a / 'log.jsonl').read_text().splitlines()]
    lb = [json.loads(s) for s in (b / 'log.jsonl').read_text().splitlines()]
    assert [r['loss'] for r in la] == [r['loss'] for r in lb]
    assert [r['lr'] for r in la] == [r['lr'] for r in lb]


def test_ablate_writes_table(root, tmp_path, tiny_preset, capsys):  # noqa: F811
    work = tmp_path / 'abl'
    rc = cli.main(['ablate', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
                   'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                   '--work-dir', str(work), '--rows', '01', '--max-iters', '1',
                   '--batch-size', '2', '--threads', '1', '--no-progress'])
    assert rc == 0
    table = (work / 'ablation.md').read_text()
    header = '| Row | Name | Mona | CAM | CATB | SCA | mAP | NDS | AP meteor | AP platform |'
    assert header in table
    assert '| 01 | BEVFusion |' in table
    data = json.loads((work / 'ablation.json').read_text())
    assert [r['row'] for r in data['rows']] == ['01']
    assert set(data['rows'][0]['class_ap']) == {'meteor', 'platform'}
    # a second call reuses the trained row and its evaluation: nothing is rewritten
    log = work / 'row_01' / 'log.jsonl'
    summary = work / 'row_01' / 'eval' / 'metrics_summary.json'
    stamps = (log.stat().st_mtime_ns, summary.stat().st_mtime_ns)
    assert cli.main(['ablate', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
                     'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                     '--work-dir', str(work), '--rows', '01', '--max-iters', '1',
                     '--batch-size', '2', '--threads', '1', '--no-progress']) == 0
    assert (log.stat().st_mtime_ns, summary.stat().st_mtime_ns) == stamps
    # other eval settings re-evaluate; another budget is refused, naming the field
    assert cli.main(['ablate', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
                     'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                     '--work-dir', str(work), '--rows', '01', '--max-iters', '1',
                     '--batch-size', '2', '--classes', 'meteor:10,platform:10',
                     '--yaw-period-pi', 'meteor', '--no-progress']) == 0
    assert log.stat().st_mtime_ns == stamps[0]
    assert summary.stat().st_mtime_ns > stamps[1]
    args = json.loads((work / 'row_01' / 'eval' / 'ablate_eval_args.json').read_text())
    assert args[args.index('--classes') + 1] == 'meteor:10,platform:10'
    assert cli.main(['ablate', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
                     'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                     '--work-dir', str(work), '--rows', '01', '--max-iters', '2',
                     '--no-progress']) == 1
    assert 'max_iters 1 (asked 2)' in capsys.readouterr().err


def test_ablate_parallel_rows(root, tmp_path, capsys):
    """--jobs 2 trains two rows in their own processes (a real preset: subprocesses do not see
    the test-only one), from one --load-from start, and evaluates on a separate eval dataroot."""
    work = tmp_path / 'abl'
    init = tmp_path / 'init'
    assert cli.main(['train', '--preset', 'lunar-lite', '--dataroot', str(root), '--version',
                     'v1.0-lunar', '--split', 'train', '--work-dir', str(init), '--threads',
                     '1', '--no-progress', '--max-iters', '1', '--batch-size', '1',
                     '--allow-random-frozen-swin']) == 0
    rc = cli.main(['ablate', '--preset', 'lunar-lite', '--dataroot', str(root), '--version',
                   'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                   '--eval-dataroot', str(root), '--work-dir', str(work), '--rows', '01,04',
                   '--max-iters', '1', '--batch-size', '1', '--threads', '1', '--jobs', '2',
                   '--load-from', str(init / 'latest.pt'), '--precise-bn', '2',
                   '--no-progress'])
    assert rc == 0
    for row in ('01', '04'):
        assert (work / f'row_{row}' / 'latest.pt').is_file()
        log = (work / f'row_{row}.log').read_text()
        assert 'start at 0' in log and f'--load-from {init / "latest.pt"}' in log
    data = json.loads((work / 'ablation.json').read_text())
    assert [r['row'] for r in data['rows']] == ['01', '04']
    assert data['load_from'] == str(init / 'latest.pt')
    assert [r['switches']['use_sca'] for r in data['rows']] == [False, True]
    assert data['precise_bn'] == 2 and len(data['rows_as_trained']) == 2
    for r in data['rows']:              # the table reports the recomputed-BN evaluation
        assert r['checkpoint'].endswith('precise_bn.safetensors')
        assert (Path(r['eval_dir']) / 'metrics_summary.json').is_file()
    assert 'As trained' in (work / 'ablation.md').read_text()
    boot = data['bootstrap']
    assert boot['reference'] == '01 BEVFusion' and set(boot['delta']) == {'04 +SCA'}
    assert boot['point']['04 +SCA']['mAP'] == pytest.approx(data['rows'][1]['mAP'], abs=1e-12)
    assert '04 +SCA' in (work / 'ablation.md').read_text().split('paired bootstrap')[1]
    # the same rows without the common initialisation are refused, not silently reused
    assert cli.main(['ablate', '--preset', 'lunar-lite', '--dataroot', str(root), '--version',
                     'v1.0-lunar', '--train-split', 'train', '--eval-split', 'train',
                     '--work-dir', str(work), '--rows', '01', '--max-iters', '1',
                     '--batch-size', '1', '--no-progress']) == 1
    assert 'load_from' in capsys.readouterr().err


def test_sweeps_and_yaw_ablation_flags_reach_the_config_and_the_checkpoint():
    from scafusion_core import deploy
    from scafusion_core.checkpoint import CheckpointError
    from scafusion_core.config import get_preset
    from scafusion_core.training import train
    base = ['--preset', 'lunar-lite', '--dataroot', 'x', '--version', 'v', '--work-dir', 'w']
    preset = get_preset('lunar-lite')
    cfg = train.config_from_args(train.make_parser().parse_args(base))
    assert cfg.data.sweeps == preset.data.sweeps and cfg.data.yaw_period_pi
    cfg = train.config_from_args(train.make_parser().parse_args(
        base + ['--sweeps', '3', '--no-yaw-canonical']))
    assert cfg.data.sweeps == 3 and cfg.data.yaw_period_pi == ()
    with pytest.raises(ValueError, match='--sweeps'):
        train.config_from_args(train.make_parser().parse_args(base + ['--sweeps', '-1']))
    # the sweep count travels in the metadata, so eval / export / the node read as trained
    meta = deploy.config_metadata(cfg)
    assert deploy.config_from_metadata(meta).data.sweeps == 3
    old = {k: v for k, v in meta.items() if k not in ('data', 'input_spec')}   # older files
    assert deploy.config_from_metadata(old).data.sweeps == preset.data.sweeps
    for bad in ('{"sweeps": -2}', '{"sweeps": 1.5}', 'not json', '[3]'):
        with pytest.raises(CheckpointError, match='f.pt: metadata "data"'):
            deploy.config_from_metadata(dict(meta, data=bad), 'f.pt')


def test_resume_keeps_the_runs_sweeps_and_yaw_classes(root, tmp_path, capsys,
                                                      tiny_preset):  # noqa: F811
    work = tmp_path / 'w'
    common = ('--max-iters', '2', '--batch-size', '1', '--no-catb')
    assert cli.main(_argv(root, work, *common, '--stop-after', '1', '--sweeps', '0',
                          '--no-yaw-canonical')) == 0
    mid = read_torch(str(work / 'latest.pt'))
    assert json.loads(mid['meta']['data']) == {'sweeps': 0} and mid['yaw_period_pi'] == []
    assert cli.main(_argv(root, work, *common, '--sweeps', '2', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert 'trained with 0 sweeps' in capsys.readouterr().err
    # resumed without the flags: the run's settings come from its checkpoint
    assert cli.main(_argv(root, work, *common, '--resume', str(work / 'latest.pt'))) == 0
    end = read_torch(str(work / 'latest.pt'))
    assert end['iter'] == 2
    assert json.loads(end['meta']['data']) == {'sweeps': 0} and end['yaw_period_pi'] == []


def test_a_run_on_another_camera_input_stores_it_and_seeds_a_run_of_the_presets(
        root, tmp_path, capsys, tiny_preset):  # noqa: F811
    wide, plain = tmp_path / 'wide', tmp_path / 'plain'
    common = ('--max-iters', '2', '--batch-size', '1', '--no-catb')
    assert cli.main(_argv(root, wide, *common, '--stop-after', '1', '--image-size', '32', '96',
                          '--resize', '1.0')) == 0
    ck = read_torch(str(wide / 'latest.pt'))
    assert json.loads(ck['meta']['data']) == {'sweeps': 1, 'image_size': [32, 96], 'resize': 1.0}
    assert json.loads(ck['meta']['input_spec'])['image_size'] == [32, 96]
    assert ck['model']['vtransform.frustum'].shape[1:3] == (4, 12)
    # a resume cannot change the input; a new run loads every weight but the pixel grid
    assert cli.main(_argv(root, wide, *common, '--image-size', '32', '64', '--resume',
                          str(wide / 'latest.pt'))) != 0
    assert 'trained on camera input (32, 96)' in capsys.readouterr().err
    assert cli.main(_argv(root, plain, *common, '--stop-after', '1', '--load-from',
                          str(wide / 'latest.pt'))) == 0
    assert ', 1 new so far, 0 unused' in capsys.readouterr().err
    assert read_torch(str(plain / 'latest.pt'))['model']['vtransform.frustum'].shape[1:3] == (4, 8)


def _lrs(work):
    return [json.loads(s)['lr'] for s in (work / 'log.jsonl').read_text().splitlines()]


def test_resume_with_a_longer_schedule_has_no_learning_rate_jump(root, tmp_path, capsys,
                                                                 tiny_preset):  # noqa: F811
    """Issue 28: --max-iters on --resume extends the saved schedule by the documented rule."""
    from scafusion_core.training import schedule
    work = tmp_path / 'w'
    common = ('--batch-size', '1', '--no-catb', '--no-cam')
    assert cli.main(_argv(root, work, *common, '--max-iters', '5', '--stop-after', '3')) == 0
    mid = str(work / 'latest.pt')
    # refused with the reason: nothing left to train, a different --lr
    assert cli.main(_argv(root, work, *common, '--max-iters', '3', '--resume', mid)) == 1
    assert 'already at iteration 3' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--lr', '0.01', '--resume', mid)) == 1
    assert 'was trained with lr' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--max-iters', '8', '--resume', mid)) == 0
    assert 'schedule length 5 -> 8 from iteration 3' in capsys.readouterr().err
    lrs = _lrs(work)
    assert len(lrs) == 8
    tcfg = read_torch(str(work / 'latest.pt'))['train_cfg']
    assert tcfg['schedule'] == [[0, 5], [3, 8]] and tcfg['max_iters'] == 8
    want = [tcfg['lr'] * schedule.schedule_factor(i, [(0, 5), (3, 8)], 2, 1 / 3, 1e-3)
            for i in range(8)]
    assert lrs == pytest.approx(want, rel=1e-9)
    assert lrs[:3] == pytest.approx([tcfg['lr'] * schedule.lr_factor(i, 5, 2) for i in range(3)])
    # after the warm-up the learning rate only decreases: no jump at the resume (iteration 3)
    assert all(b <= a for a, b in zip(lrs[2:], lrs[3:])), lrs
    assert lrs[-1] >= tcfg['lr'] * 1e-3
    # a second resume of the extended run keeps both segments
    end = read_torch(str(work / 'latest.pt'))
    assert end['train_cfg']['schedule'] == [[0, 5], [3, 8]]


def test_resume_refuses_a_new_length_inside_the_warm_up(root, tmp_path, capsys,
                                                        tiny_preset):  # noqa: F811
    from scafusion_core.training import schedule
    work = tmp_path / 'w'
    common = ('--batch-size', '1', '--no-catb', '--no-cam')
    assert cli.main(_argv(root, work, *common, '--max-iters', '4', '--stop-after', '1')) == 0
    assert cli.main(_argv(root, work, *common, '--max-iters', '6', '--resume',
                          str(work / 'latest.pt'))) == 1
    assert 'inside its 2-iteration warm-up' in capsys.readouterr().err
    with pytest.raises(ValueError, match='already at iteration 7'):
        schedule.extend_schedule([(0, 10)], 7, 7, 2)
    assert schedule.extend_schedule([(0, 10)], 7, 10, 2) == [(0, 10)]
    segs = schedule.extend_schedule([(0, 10)], 6, 20, 2)
    f = [schedule.schedule_factor(i, segs, 2) for i in range(21)]
    assert f[6] == pytest.approx(schedule.lr_factor(6, 10, 2))       # continuous at the resume
    assert f[20] == pytest.approx(1e-3) and all(b <= a for a, b in zip(f[2:], f[3:]))


def test_train_refuses_a_random_frozen_backbone(root, tmp_path, capsys, tiny_preset):  # noqa
    """Issue 28: Mona on without --pretrained-swin freezes a random Swin: refused, with the fix."""
    def argv_for(work, *extra):
        return ['train', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
                'v1.0-lunar', '--split', 'train', '--work-dir', str(work), '--threads', '1',
                '--no-progress', '--max-iters', '1', '--no-catb', '--no-cam', *extra]
    argv = argv_for(tmp_path / 'w')
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert 'randomly initialised' in err and '--allow-random-frozen-swin' in err
    assert '--stage full --pretrained-swin' in err and 'parameters would train' in err
    assert cli.main(argv + ['--freeze-backbone', '--no-mona']) == 1
    assert '--freeze-backbone' in capsys.readouterr().err
    # the recipe is in --help
    with pytest.raises(SystemExit):
        cli.main(['train', '--help'])
    out = capsys.readouterr().out
    assert '--stage full' in out and '--pretrained-swin work/r15/stage1/latest.pt' in out
    assert 'scafusion refine' in out
    # a Swin from --load-from (stage 1) is an initialisation: accepted
    assert cli.main(argv + ['--allow-random-frozen-swin']) == 0
    assert cli.main(argv_for(tmp_path / 'w2', '--load-from', str(tmp_path / 'w' / 'latest.pt'))
                    ) == 0


def test_train_backbone_trains_the_swin_beside_mona_and_a_resume_keeps_it(
        root, tmp_path, capsys, tiny_preset):  # noqa: F811
    common = ('--max-iters', '2', '--batch-size', '1', '--no-catb', '--no-cam')
    frozen, whole = tmp_path / 'frozen', tmp_path / 'whole'
    assert cli.main(_argv(root, frozen, *common, '--stop-after', '1')) == 0
    start = read_torch(str(frozen / 'latest.pt'))
    n_frozen = int(capsys.readouterr().err.split(' parameters trainable')[0].split()[-3]
                   .replace(',', ''))
    assert cli.main(_argv(root, whole, *common, '--stop-after', '1', '--load-from',
                          str(frozen / 'latest.pt'), '--train-backbone')) == 0
    n_whole = int(capsys.readouterr().err.split(' parameters trainable')[0].split()[-3]
                  .replace(',', ''))
    ck = read_torch(str(whole / 'latest.pt'))
    assert ck['train_cfg']['train_backbone'] is True
    swin = [k for k in ck['model'] if k.startswith('backbone.') and 'mona' not in k
            and ck['model'][k].is_floating_point() and 'weight' in k]
    mona = [k for k in ck['model'] if k.startswith('backbone.') and 'mona' in k]
    assert swin and mona and n_whole > n_frozen
    # one step from the same start moved Swin weights with the flag and none without it
    assert any(not ck['model'][k].equal(start['model'][k]) for k in swin)
    again = tmp_path / 'again'
    assert cli.main(_argv(root, again, *common, '--stop-after', '1', '--load-from',
                          str(frozen / 'latest.pt'))) == 0
    capsys.readouterr()
    still = read_torch(str(again / 'latest.pt'))['model']
    assert all(still[k].equal(start['model'][k]) for k in swin)
    assert any(not still[k].equal(start['model'][k]) for k in mona)
    # a resume must keep the setting (the optimizer holds the Swin's parameters)
    assert cli.main(_argv(root, whole, *common, '--resume', str(whole / 'latest.pt'))) != 0
    assert 'trained with it' in capsys.readouterr().err
    assert cli.main(_argv(root, whole, *common, '--resume', str(whole / 'latest.pt'),
                          '--train-backbone')) == 0
    assert cli.main(_argv(root, tmp_path / 'x', *common, '--train-backbone',
                          '--freeze-backbone')) != 0


def test_a_resume_keeps_the_runs_catb_weight_and_object_point_dropout(
        root, tmp_path, capsys, tiny_preset):  # noqa: F811
    """A resume rebuilds its config from deploy metadata without them: train_cfg holds them."""
    work = tmp_path / 'w'
    common = ('--max-iters', '2', '--batch-size', '1', '--no-cam')
    assert cli.main(_argv(root, work, *common, '--stop-after', '1', '--catb-weight', '0.5',
                          '--object-point-dropout', '0.3', '--depth-input-dropout', '0.4',
                          '--lidar-dropout', '0.2', '--camera-dropout', '0.25',
                          '--camera-dropout-targets', 'lidar')) == 0
    mid = read_torch(str(work / 'latest.pt'))['train_cfg']
    assert mid['camera_dropout'] == 0.25
    assert (mid['catb_weight'], mid['object_point_dropout'],
            mid['depth_input_dropout'], mid['lidar_dropout']) == (0.5, 0.3, 0.4, 0.2)
    assert cli.main(_argv(root, work, *common, '--depth-input-dropout', '0.1', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert 'trained with 0.4' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--catb-weight', '0.05', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert '--catb-weight 0.05' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--object-point-dropout', '0', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert 'trained with 0.3' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--resume', str(work / 'latest.pt'))) == 0
    end = read_torch(str(work / 'latest.pt'))
    assert end['iter'] == 2
    assert (end['train_cfg']['catb_weight'],
            end['train_cfg']['object_point_dropout']) == (0.5, 0.3)
    assert json.loads((work / 'config.json').read_text())['model']['catb']['weight'] == 0.5
    assert end['train_cfg']['depth_input_dropout'] == 0.4
    assert end['train_cfg']['lidar_dropout'] == 0.2
    assert end['train_cfg']['camera_dropout'] == 0.25
    assert end['train_cfg']['camera_dropout_targets'] == 'lidar'
    assert json.loads((work / 'config.json').read_text())['model']['modality_dropout'] == {
        'lidar': 0.2, 'camera': 0.25, 'camera_targets': 'lidar'}
    assert cli.main(_argv(root, work, *common, '--camera-dropout-targets', 'all', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert 'trained with lidar' in capsys.readouterr().err
    assert cli.main(_argv(root, work, *common, '--camera-dropout', '0.5', '--resume',
                          str(work / 'latest.pt'))) != 0
    assert 'trained with 0.25' in capsys.readouterr().err
    assert cli.main(_argv(root, tmp_path / 'bad4', *common, '--camera-dropout', '1')) != 0
    assert cli.main(_argv(root, tmp_path / 'bad3', *common, '--lidar-dropout', '-0.1')) != 0
    assert cli.main(_argv(root, tmp_path / 'bad2', *common, '--depth-input-dropout', '1')) != 0
    assert cli.main(_argv(root, tmp_path / 'bad', *common, '--catb-weight', '-1')) != 0
