"""Tests of ``scafusion eval``: loaders (GT JSON, nuScenes dataroot), report, figures."""
import json
import math
import os

import numpy as np
import pytest

from scafusion_core.eval import cli, figures, loaders


def quat(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def box(x, y, name, score=0.8, yaw=0.0, **kw):
    b = dict(translation=[x, y, 1.0], size=[1.0, 2.0, 1.0], rotation=quat(yaw),
             velocity=[0.0, 0.0], detection_name=name, detection_score=score,
             attribute_name='')
    b.update(kw)
    return b


def write(path, obj):
    with open(path, 'w') as f:
        json.dump(obj, f)
    return str(path)


def test_cli_gt_json(tmp_path):
    gt = {'meta': {}, 'results': {'s1': [box(10, 0, 'meteor'), box(5, 5, 'platform')],
                                  's2': [box(0, 20, 'meteor')]}}
    pred = {'meta': {'use_lidar': True},
            'results': {'s1': [box(10.2, 0, 'meteor'), box(5, 5, 'platform', yaw=3.1)],
                        's2': [box(0, 20.3, 'meteor', 0.5), box(30, 30, 'meteor', 0.9)]}}
    out = tmp_path / 'out'
    rc = cli.main(['--results', write(tmp_path / 'p.json', pred), '--gt-json',
                   write(tmp_path / 'g.json', gt), '--classes', 'meteor:50,platform:40',
                   '--yaw-period-pi', 'platform', '--ignore-tp', 'meteor=attr',
                   '--ignore-tp', 'platform=attr_err', '--out', str(out), '--plots',
                   '--method-name', 'Ours'])
    assert rc == 0
    s = json.loads((out / 'metrics_summary.json').read_text())
    for k in ('mean_ap', 'nd_score', 'tp_errors', 'label_aps', 'label_tp_errors',
              'mean_dist_aps', 'eval_time', 'tp_scores', 'meta', 'cfg'):
        assert k in s
    assert set(s['label_aps']['meteor']) == {'0.5', '1.0', '2.0', '4.0'}
    assert s['label_tp_errors']['platform']['orient_err'] < 0.05
    assert s['meta'] == {'use_lidar': True}
    table = (out / 'metrics_table.md').read_text()
    assert table.startswith('| Method | mAP | NDS | mATE | mASE | mAOE |')
    assert '| Ours |' in table
    for name in ('pr_curves.png', 'tp_curves.png', 'summary_pr_er.png', 'bev_s1.png'):
        assert (out / 'plots' / name).stat().st_size > 1000


def test_cli_errors(tmp_path):
    gt = write(tmp_path / 'g.json', {'meta': {}, 'results': {'s1': []}})
    pred = write(tmp_path / 'p.json', {'meta': {}, 'results': {'zz': []}})
    assert cli.main(['--results', pred, '--gt-json', gt, '--out', str(tmp_path / 'o')]) == 1
    with pytest.raises(SystemExit):
        cli.main(['--results', pred, '--gt-json', gt, '--out', str(tmp_path / 'o'),
                  '--ignore-tp', 'nosuch=attr'])


def test_cli_bad_files_name_the_file(tmp_path, capsys):
    gt = write(tmp_path / 'g.json', {'meta': {}, 'results': {'s1': []}})
    bad = tmp_path / 'bad.json'
    bad.write_text('{"results": ')
    missing = str(tmp_path / 'missing.json')
    for results in (str(bad), missing):
        assert cli.main(['--results', results, '--gt-json', gt, '--out',
                         str(tmp_path / 'o')]) == 1
        err = capsys.readouterr().err
        assert results in err and 'Traceback' not in err
    assert cli.main(['--results', gt, '--gt-json', str(bad), '--out', str(tmp_path / 'o')]) == 1
    assert f'{bad} is not valid JSON' in capsys.readouterr().err


def make_dataroot(root, version='v1.0-lunar'):
    d = root / version
    d.mkdir(parents=True)
    tables = {
        'category': [{'token': 'c1', 'name': 'meteor'}, {'token': 'c2', 'name': 'platform'},
                     {'token': 'c3', 'name': 'rock'}],
        'attribute': [{'token': 'a1', 'name': 'meteor.moving'}],
        'instance': [{'token': 'i1', 'category_token': 'c1'},
                     {'token': 'i2', 'category_token': 'c2'},
                     {'token': 'i3', 'category_token': 'c3'}],
        'sensor': [{'token': 'se1', 'channel': 'LIDAR_TOP', 'modality': 'lidar'},
                   {'token': 'se2', 'channel': 'CAM_FRONT', 'modality': 'camera'}],
        'calibrated_sensor': [{'token': 'cs1', 'sensor_token': 'se1'},
                              {'token': 'cs2', 'sensor_token': 'se2'}],
        'ego_pose': [{'token': 'e1', 'translation': [100.0, 50.0, 0.0]},
                     {'token': 'e2', 'translation': [101.0, 50.0, 0.0]},
                     {'token': 'e3', 'translation': [0.0, 0.0, 0.0]}],
        'scene': [{'token': 'sc1', 'name': 'lunar-0001'}, {'token': 'sc2', 'name': 'other'}],
        'sample': [{'token': 's1', 'timestamp': 1000000, 'scene_token': 'sc1'},
                   {'token': 's2', 'timestamp': 1500000, 'scene_token': 'sc1'},
                   {'token': 's3', 'timestamp': 9000000, 'scene_token': 'sc2'}],
        'sample_data': [
            {'token': 'd1', 'sample_token': 's1', 'calibrated_sensor_token': 'cs1',
             'ego_pose_token': 'e1', 'is_key_frame': True},
            {'token': 'd1c', 'sample_token': 's1', 'calibrated_sensor_token': 'cs2',
             'ego_pose_token': 'e3', 'is_key_frame': True},
            {'token': 'd2', 'sample_token': 's2', 'calibrated_sensor_token': 'cs1',
             'ego_pose_token': 'e2', 'is_key_frame': True},
            {'token': 'd3', 'sample_token': 's3', 'calibrated_sensor_token': 'cs1',
             'ego_pose_token': 'e3', 'is_key_frame': True}],
        'sample_annotation': [
            {'token': 'an1', 'sample_token': 's1', 'instance_token': 'i1',
             'attribute_tokens': ['a1'], 'translation': [110.0, 50.0, 1.0],
             'size': [1.0, 1.0, 1.0], 'rotation': [1, 0, 0, 0], 'num_lidar_pts': 25,
             'num_radar_pts': 0, 'prev': '', 'next': 'an2'},
            {'token': 'an2', 'sample_token': 's2', 'instance_token': 'i1',
             'attribute_tokens': ['a1'], 'translation': [111.0, 50.5, 1.0],
             'size': [1.0, 1.0, 1.0], 'rotation': [1, 0, 0, 0], 'num_lidar_pts': 25,
             'num_radar_pts': 0, 'prev': 'an1', 'next': ''},
            {'token': 'an3', 'sample_token': 's1', 'instance_token': 'i2',
             'attribute_tokens': [], 'translation': [100.0, 80.0, 0.0],
             'size': [3.0, 6.0, 0.5], 'rotation': [1, 0, 0, 0], 'num_lidar_pts': 0,
             'num_radar_pts': 0, 'prev': '', 'next': ''},
            {'token': 'an4', 'sample_token': 's2', 'instance_token': 'i2',
             'attribute_tokens': [], 'translation': [90.0, 60.0, 0.0],
             'size': [3.0, 6.0, 0.5], 'rotation': [1, 0, 0, 0], 'num_lidar_pts': -1,
             'num_radar_pts': 0, 'prev': '', 'next': ''},
            {'token': 'an5', 'sample_token': 's1', 'instance_token': 'i3',
             'attribute_tokens': [], 'translation': [101.0, 50.0, 0.0],
             'size': [1.0, 1.0, 1.0], 'rotation': [1, 0, 0, 0], 'num_lidar_pts': 3,
             'num_radar_pts': 0, 'prev': '', 'next': ''}],
    }
    for name, rows in tables.items():
        write(d / f'{name}.json', rows)
    write(d / 'splits.json', {'lunar_val': ['lunar-0001']})
    return str(root)


def test_nuscenes_dataroot_loader(tmp_path):
    root = make_dataroot(tmp_path / 'data')
    gt = loaders.NuScenesGT(root, 'v1.0-lunar', 'lunar_val', ['meteor', 'platform'])
    assert list(gt.boxes) == ['s1', 's2']
    b = gt.boxes['s1'][0]
    assert b['detection_name'] == 'meteor' and b['attribute_name'] == 'meteor.moving'
    np.testing.assert_allclose(b['velocity'], [2.0, 1.0])
    np.testing.assert_allclose(b['ego_translation'], [10.0, 0.0, 1.0])
    assert gt.boxes['s1'][1]['num_pts'] == 0
    assert all(math.isnan(v) for v in gt.boxes['s2'][1]['velocity'])
    assert len(gt.boxes['s1']) == 2  # 'rock' is not an evaluated class
    with pytest.raises(ValueError):
        loaders.NuScenesGT(root, 'v1.0-lunar', 'nosuch', ['meteor'])
    assert len(loaders.NuScenesGT(root, 'v1.0-lunar', None, ['meteor']).boxes) == 3


def test_cli_dataroot(tmp_path):
    root = make_dataroot(tmp_path / 'data')
    pred = {'meta': {}, 'results': {
        's1': [box(110.1, 50.0, 'meteor', velocity=[2.0, 1.0], attribute_name='meteor.moving'),
               box(100.0, 90.0, 'platform', 0.9)],
        's2': [box(111.0, 50.5, 'meteor', velocity=[2.0, 1.0],
                   attribute_name='meteor.moving'), box(90.0, 60.0, 'platform', 0.7)]}}
    out = tmp_path / 'out'
    rc = cli.main(['--results', write(tmp_path / 'p.json', pred), '--dataroot', root,
                   '--version', 'v1.0-lunar', '--split', 'lunar_val',
                   '--classes', 'meteor:50,platform:40', '--out', str(out)])
    assert rc == 0
    s = json.loads((out / 'metrics_summary.json').read_text())
    assert s['mean_dist_aps']['meteor'] == pytest.approx(1.0)
    # platform: the 0-point GT is dropped; the prediction at 40 m is out of range (strict).
    assert s['filter_stats']['gt']['num_pts'] == 1
    assert s['filter_stats']['pred']['range'] == 1
    assert s['label_tp_errors']['meteor']['attr_err'] == 0.0
    assert s['label_tp_errors']['meteor']['vel_err'] == pytest.approx(0.0)


def test_overlays(tmp_path):
    gt = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3], [20.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    pred = np.array([[10.3, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3], [20.0, 9.0, 0.0, 4.0, 2.0, 1.5, 0.0],
                     [20.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    ok = figures.classify_predictions(gt, ['car', 'car'], pred, ['car', 'car', 'truck'],
                                      [0.9, 0.8, 0.7])
    assert ok.tolist() == [True, False, False]
    p = figures.overlay_bev(gt, pred, ok, str(tmp_path / 'bev.png'))
    assert os.path.getsize(p) > 1000
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    lidar2cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    uvd = figures.project_points(np.array([[10.0, 0.0, 0.0]]), k, lidar2cam)
    np.testing.assert_allclose(uvd[0], [320, 240, 10])
    img = np.zeros((480, 640, 3), np.uint8)
    p = figures.overlay_camera(img, k, lidar2cam, gt, pred, ok, str(tmp_path / 'cam.png'))
    assert os.path.getsize(p) > 1000
    assert figures.overlay_bev(np.zeros((0, 7)), [], None) is not None


def test_cli_bands_recall_and_lidar_point_switch(tmp_path):
    root = make_dataroot(tmp_path / 'data')
    pred = {'meta': {}, 'results': {
        's1': [box(110.1, 50.0, 'meteor', velocity=[2.0, 1.0], attribute_name='meteor.moving'),
               box(100.0, 80.0, 'platform', 0.9)],
        's2': [box(90.0, 60.0, 'platform', 0.7)]}}
    common = ['--results', write(tmp_path / 'p.json', pred), '--dataroot', root,
              '--version', 'v1.0-lunar', '--split', 'lunar_val',
              '--classes', 'meteor:50,platform:40']
    dev, every = tmp_path / 'dev', tmp_path / 'all'
    assert cli.main(common + ['--out', str(dev), '--distance-bands', '0,20,40',
                              '--size-bands', 'meteor:0,2,10', '--hazard-recall',
                              '--bootstrap', '20']) == 0
    assert cli.main(common + ['--out', str(every), '--min-lidar-points', '0']) == 0
    s_dev = json.loads((dev / 'metrics_summary.json').read_text())
    s_all = json.loads((every / 'metrics_summary.json').read_text())
    # the 0-point platform GT (s1, 100/80) is dropped by the devkit rule only
    assert s_dev['filter_stats']['gt']['num_pts'] == 1
    assert s_all['filter_stats']['gt']['num_pts'] == 0
    assert s_all['cfg']['min_lidar_points'] == 0
    assert 'not the devkit semantics' in (every / 'metrics_table.md').read_text()
    assert 'not the devkit semantics' not in (dev / 'metrics_table.md').read_text()
    rec = json.loads((dev / 'hazard_recall.json').read_text())
    assert rec['min_lidar_points=1']['platform']['n_gt'] + 1 == \
        rec['min_lidar_points=0']['platform']['n_gt']
    b = json.loads((dev / 'bands.json').read_text())
    assert [r['band'] for r in b['distance']] == [[0, 20], [20, 40]]
    assert sum(r['n_gt']['meteor'] for r in b['size:meteor']) == \
        sum(r['n_gt']['meteor'] for r in b['distance'])
    boot = json.loads((dev / 'bootstrap.json').read_text())
    assert boot['unit'] == 'scene' and boot['units'] == 1
    assert cli.main(common + ['--out', str(dev), '--size-bands', 'rock:0,1']) == 1
