"""Bag2nuS on the synthetic fixture bags: table consistency, determinism, atomicity, devkit."""
import json
from pathlib import Path
import subprocess

import numpy as np
import pytest

from scafusion_core.data import bag2nus as nus
from scafusion_ros import bag2nus
from test_bag2nus_fixture import boxes_lidar, CAM_XYZ, K, LIDAR_XYZ, make_bag, T0_NS

TABLES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
          'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')
REFS = {'log_token': 'log', 'first_sample_token': 'sample', 'last_sample_token': 'sample',
        'scene_token': 'scene', 'sample_token': 'sample', 'ego_pose_token': 'ego_pose',
        'calibrated_sensor_token': 'calibrated_sensor', 'sensor_token': 'sensor',
        'instance_token': 'instance', 'category_token': 'category',
        'first_annotation_token': 'sample_annotation',
        'last_annotation_token': 'sample_annotation'}
DEVKIT_PY = Path(__file__).resolve().parents[1] / '.venv-devkit' / 'bin' / 'python'


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    make_bag(d / 'bagA')
    make_bag(d / 'run_seed9003', compressed=True, storage='mcap', seed=1)
    return [d / 'bagA', d / 'run_seed9003']


@pytest.fixture(scope='module')
def dataset(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp('out') / 'lunar'
    assert bag2nus.main([str(b) for b in bags] + ['--out', str(out)]) == 0
    return out


def load(out, version='v1.0-lunar'):
    return {n: json.loads((out / version / f'{n}.json').read_text()) for n in TABLES}


def test_tables_consistent(dataset):
    t = load(dataset)
    idx = {n: {r['token']: r for r in rows} for n, rows in t.items()}
    for n, rows in t.items():
        assert len(idx[n]) == len(rows), f'duplicate tokens in {n}'
        for r in rows:
            for key, target in REFS.items():
                if key in r:
                    assert r[key] in idx[target], f'{n}.{key} dangling'
            for key in ('prev', 'next'):
                if r.get(key):
                    assert r[key] in idx[n]
                    back = 'next' if key == 'prev' else 'prev'
                    assert idx[n][r[key]][back] == r['token']
    assert {m for r in t['map'] for m in r['log_tokens']} == set(idx['log'])
    assert (dataset / t['map'][0]['filename']).exists()
    assert len(t['scene']) == 2 and len(t['sample']) == 10
    for sc in t['scene']:  # 2 Hz keyframes, linked list from first to last
        s, stamps = idx['sample'][sc['first_sample_token']], []
        while True:
            stamps.append(s['timestamp'])
            if not s['next']:
                break
            s = idx['sample'][s['next']]
        assert s['token'] == sc['last_sample_token'] and len(stamps) == sc['nbr_samples'] == 5
        assert stamps[0] == T0_NS // 1000 and set(np.diff(stamps)) == {500_000}
    chans = {r['token']: idx['sensor'][idx['calibrated_sensor'][r['calibrated_sensor_token']][
        'sensor_token']]['channel'] for r in t['sample_data']}
    for s in t['sample']:
        keys = [chans[sd['token']] for sd in t['sample_data']
                if sd['sample_token'] == s['token'] and sd['is_key_frame']]
        assert sorted(keys) == ['CAM_FRONT', 'LIDAR_TOP']
    for sd in t['sample_data']:
        assert isinstance(sd['timestamp'], int) and (dataset / sd['filename']).exists()
        assert sd['filename'].startswith('samples/' if sd['is_key_frame'] else 'sweeps/')
        if chans[sd['token']] == 'LIDAR_TOP':
            pts = np.fromfile(dataset / sd['filename'], np.float32).reshape(-1, 5)
            assert pts.shape[0] == 230
        else:
            assert (sd['width'], sd['height']) == (64, 48)
    # per bag: 21 scans + 20 images (one dropped)
    assert len(t['sample_data']) == 2 * (21 + 20) == len(t['ego_pose'])
    cam_key = [sd for sd in t['sample_data'] if chans[sd['token']] == 'CAM_FRONT'
               and sd['is_key_frame']]
    for sd in cam_key:  # nearest image = +30 ms after the LiDAR keyframe
        assert sd['timestamp'] - idx['sample'][sd['sample_token']]['timestamp'] == 30_000
    assert len(t['sample_annotation']) == 20 and len(t['instance']) == 4
    assert all(a['num_lidar_pts'] > 0 and len(a['attribute_tokens']) == 1
               for a in t['sample_annotation'])
    assert sorted(c['name'] for c in t['category']) == ['meteor', 'platform']
    splits = json.loads((dataset / 'v1.0-lunar' / 'splits.json').read_text())
    assert splits['lunar_benchmark'] == ['run_seed9003']
    assert ['bagA'] in (splits.get('lunar_train'), splits.get('lunar_val'))


def test_calibration_and_poses(dataset):
    t = load(dataset)
    cs = {tuple(np.round(c['translation'], 6)): c for c in t['calibrated_sensor']}
    lid, cam = cs[tuple(np.round(LIDAR_XYZ, 6))], cs[tuple(np.round(CAM_XYZ, 6))]
    np.testing.assert_allclose(lid['rotation'], [np.cos(0.05), 0, 0, np.sin(0.05)], atol=1e-9)
    np.testing.assert_allclose(cam['rotation'], [0.5, -0.5, 0.5, -0.5], atol=1e-9)
    np.testing.assert_allclose(cam['camera_intrinsic'], K)
    assert lid['camera_intrinsic'] == []
    for ep in t['ego_pose']:  # true pose: straight line, constant yaw rate
        s = (ep['timestamp'] * 1000 - T0_NS) * 1e-9
        np.testing.assert_allclose(ep['translation'], [s, 0.5 * s, 0], atol=1e-6)
        yaw = 0.2 + 0.3 * s
        np.testing.assert_allclose(ep['rotation'], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)],
                                   atol=1e-6)
    ann = [a for a in t['sample_annotation'] if abs(a['size'][2] - 0.6) < 1e-9]
    s0 = min(ann, key=lambda a: next(s['timestamp'] for s in t['sample']
                                     if s['token'] == a['sample_token']))
    np.testing.assert_allclose(s0['translation'], [8.0, 3.0, 0.5], atol=1e-6)  # meteor at t=0
    np.testing.assert_allclose(s0['size'], [0.8, 1.0, 0.6])
    np.testing.assert_allclose(s0['rotation'], [np.cos(0.25), 0, 0, np.sin(0.25)], atol=1e-6)


def test_reader_round_trip(dataset):
    from scafusion_core.data.nuscenes import NuScenesDataset
    ds = NuScenesDataset(dataset, 'v1.0-lunar', split='lunar_benchmark', sweeps=2)
    assert len(ds) == 5 and ds.class_names == ('meteor', 'platform')
    for i in range(5):
        item = ds[i]
        truth = {b['class']: b for b in boxes_lidar(i * 0.5)}
        assert sorted(item['gt_names']) == sorted(truth)
        truth = [truth[n] for n in item['gt_names']]
        for b, g in zip(item['gt_boxes'], truth):
            np.testing.assert_allclose(b[:3], g['center'], atol=1e-4)
            np.testing.assert_allclose(b[3:6], g['size'], atol=1e-6)
            assert abs((b[6] - g['yaw'] + np.pi) % (2 * np.pi) - np.pi) < 1e-5
            np.testing.assert_allclose(b[7:9], g['velocity'], atol=1e-4)
        lags = np.unique(item['points'][:, 4])
        np.testing.assert_allclose(lags, [0.0, 0.1, 0.2][:len(lags)], atol=1e-6)
        assert len(lags) == (1 if i == 0 else 3)
        # the meteor projects through the lidar2image chain to where K says
        l2c = item['lidar2camera'][0]
        pc = l2c[:3, :3] @ item['gt_boxes'][0, :3] + l2c[:3, 3]
        h = item['lidar2image'][0] @ np.array([*item['gt_boxes'][0, :3], 1.0])
        np.testing.assert_allclose(h[:2] / h[2], (K @ pc)[:2] / pc[2], atol=1e-6)


def test_deterministic(bags, dataset, tmp_path):
    out2 = tmp_path / 'again'
    bag2nus.convert(bags, out2)
    files = sorted(p.relative_to(dataset) for p in dataset.rglob('*') if p.is_file())
    assert files == sorted(p.relative_to(out2) for p in out2.rglob('*') if p.is_file())
    for f in files:
        assert (dataset / f).read_bytes() == (out2 / f).read_bytes(), f


def test_interrupted_conversion_leaves_nothing(bags, tmp_path, monkeypatch):
    calls = []

    def boom(path, obj):
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt
        real(path, obj)
    real = nus._write_json
    monkeypatch.setattr(nus, '_write_json', boom)
    with pytest.raises(KeyboardInterrupt):
        bag2nus.convert(bags, tmp_path / 'ds')
    assert list(tmp_path.iterdir()) == []
    assert bag2nus.main([str(bags[0]), '--out', str(tmp_path / 'ds2'), '--split', 'x']) == 0
    assert bag2nus.main([str(bags[0]), '--out', str(tmp_path / 'ds2')]) == 1  # exists


def test_cli_verb(bags, tmp_path):
    from scafusion_core import cli
    assert 'bag2nus' in cli.VERBS, 'the bag2nus verb is not registered in scafusion_core.cli'
    assert cli.main(['bag2nus', str(bags[0]), '--out', str(tmp_path / 'd')]) == 0


DEVKIT_SCRIPT = r'''
import json, sys
import numpy as np
from nuscenes.nuscenes import NuScenes
n = NuScenes(version='v1.0-lunar', dataroot=sys.argv[1], verbose=False,
             colormap={'meteor': (255, 80, 0), 'platform': (0, 120, 255)})
s = n.sample[1]
_, boxes, k = n.get_sample_data(s['data']['LIDAR_TOP'])
cam_path, cam_boxes, cam_k = n.get_sample_data(s['data']['CAM_FRONT'])
vel = [n.box_velocity(a).tolist() for a in s['anns']]
print(json.dumps({'scene': len(n.scene), 'sample': len(n.sample), 'ann': len(n.sample_annotation),
                  'sd': len(n.sample_data), 'centers': [b.center.tolist() for b in boxes],
                  'names': [b.name for b in boxes], 'vel': vel, 'k': cam_k.tolist()}))
'''


@pytest.mark.skipif(not DEVKIT_PY.exists(), reason='nuscenes-devkit env .venv-devkit absent')
def test_devkit_loads_conversion(dataset):
    r = subprocess.run([str(DEVKIT_PY), '-c', DEVKIT_SCRIPT, str(dataset)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert (res['scene'], res['sample'], res['ann'], res['sd']) == (2, 10, 20, 82)
    np.testing.assert_allclose(res['k'], K)
    truth = {b['class']: b for b in boxes_lidar(0.5)}
    for c, name in zip(res['centers'], res['names']):
        np.testing.assert_allclose(c, truth[name]['center'], atol=1e-4)
    speeds = sorted(np.hypot(v[0], v[1]) for v in res['vel'])
    np.testing.assert_allclose(speeds, [0.0, 2.0], atol=1e-4)
