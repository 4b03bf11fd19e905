"""``tools/strip_object_points.py``: a dataroot copy whose LiDAR never hit a rock."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

import strip_object_points  # noqa: E402

IDENT = [1.0, 0.0, 0.0, 0.0]
# a quarter turn about z (w, x, y, z): the rock's length runs along the global y axis
QUARTER = [float(np.cos(np.pi / 4)), 0.0, 0.0, float(np.sin(np.pi / 4))]


def _write(v, name, rows):
    (v / f'{name}.json').write_text(json.dumps(rows))


def _dataroot(tmp_path):
    """One scene, key frames at 0 and 0.5 s and a sweep at 0.1 s; the rover at x = 0, 0.1, 0.5.

    The rock (1.0 x 0.4 x 0.3 m, turned a quarter) is annotated at global (5, 0) in the first
    key frame and at (5, 0.2) in the second (the odometry drifted); a platform stands at
    (0, 6). The LiDAR sits 1 m above the ego origin.
    """
    root = tmp_path / 'src'
    v = root / 'v1.0-t'
    v.mkdir(parents=True)
    (root / 'samples' / 'LIDAR_TOP').mkdir(parents=True)
    _write(v, 'category', [{'token': 'cm', 'name': 'meteor'}, {'token': 'cp', 'name': 'platform'}])
    _write(v, 'instance', [{'token': 'rock', 'category_token': 'cm'},
                           {'token': 'plat', 'category_token': 'cp'}])
    _write(v, 'sample', [{'token': 'k0', 'scene_token': 'sc', 'timestamp': 0},
                         {'token': 'k1', 'scene_token': 'sc', 'timestamp': 500_000}])
    _write(v, 'sensor', [{'token': 'sl', 'channel': 'LIDAR_TOP', 'modality': 'lidar'},
                         {'token': 'scam', 'channel': 'CAM_FRONT', 'modality': 'camera'}])
    _write(v, 'calibrated_sensor', [
        {'token': 'cl', 'sensor_token': 'sl', 'translation': [0, 0, 1.0], 'rotation': IDENT},
        {'token': 'cc', 'sensor_token': 'scam', 'translation': [0, 0, 1.0], 'rotation': IDENT}])
    rover_x = {'k0': 0.0, 'sw': 0.1, 'k1': 0.5}
    _write(v, 'ego_pose', [{'token': f'p_{k}', 'translation': [x, 0, 0], 'rotation': IDENT}
                           for k, x in rover_x.items()])
    sd = [{'token': 'd_k0', 'sample_token': 'k0', 'timestamp': 0, 'is_key_frame': True},
          {'token': 'd_sw', 'sample_token': 'k1', 'timestamp': 100_000, 'is_key_frame': False},
          {'token': 'd_k1', 'sample_token': 'k1', 'timestamp': 500_000, 'is_key_frame': True}]
    for d in sd:
        k = d['token'][2:]
        d.update(ego_pose_token=f'p_{k}', calibrated_sensor_token='cl',
                 filename=f'samples/LIDAR_TOP/{k}.pcd.bin')
    sd.append({'token': 'd_cam', 'sample_token': 'k0', 'timestamp': 0, 'is_key_frame': True,
               'ego_pose_token': 'p_k0', 'calibrated_sensor_token': 'cc',
               'filename': 'samples/CAM_FRONT/none.jpg'})
    _write(v, 'sample_data', sd)

    def ann(tok, smp, inst, xyz, size, rot):
        return {'token': tok, 'sample_token': smp, 'instance_token': inst, 'translation': xyz,
                'size': size, 'rotation': rot, 'num_lidar_pts': 7, 'num_radar_pts': 0,
                'num_lidar_pts_sweeps': [7, 5], 'camera_visible_pixels': {'CAM_FRONT': 40}}
    _write(v, 'sample_annotation', [
        ann('a0', 'k0', 'rock', [5.0, 0.0, 0.15], [0.4, 1.0, 0.3], QUARTER),
        ann('a1', 'k1', 'rock', [5.0, 0.2, 0.15], [0.4, 1.0, 0.3], QUARTER),
        ann('a2', 'k0', 'plat', [0.0, 6.0, 0.5], [2.0, 2.0, 1.0], IDENT),
        ann('a3', 'k1', 'plat', [0.0, 6.0, 0.5], [2.0, 2.0, 1.0], IDENT)])
    # global points per file: index 0 inside the rock's k0 box, 1 inside its k1 box only, 2 in
    # the platform, 3 on open ground, 4 beside the rock: inside the box unturned, outside it
    # turned (0.4 m from the centre along x, where the turned box is 0.2 m wide)
    glob = np.array([[5.0, -0.4, 0.2], [5.0, 0.6, 0.2], [0.0, 6.0, 0.5], [8.0, 3.0, 0.0],
                     [5.4, 0.0, 0.2]])
    for k, x in rover_x.items():
        local = glob - [x, 0.0, 1.0]
        pts = np.concatenate([local, np.ones((5, 1)), np.arange(5)[:, None]], 1)
        pts.astype(np.float32).tofile(root / 'samples' / 'LIDAR_TOP' / f'{k}.pcd.bin')
    return root, v


def _ids(path):
    return np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, 4].astype(int).tolist()


def test_each_file_loses_the_points_of_the_rock_boxes_of_its_nearest_key_frame(tmp_path, capsys):
    src, v = _dataroot(tmp_path)
    out = tmp_path / 'out'
    assert strip_object_points.main([str(src), str(out), '--margin', '0.0']) == 0
    lid = out / 'samples' / 'LIDAR_TOP'
    # k0 and the sweep (0.1 s: nearer k0) are cut with k0's box: point 0 goes, point 1 stays;
    # k1 with its own box (drifted 0.2 m): point 1 goes, point 0 stays
    assert _ids(lid / 'k0.pcd.bin') == [1, 2, 3, 4]
    assert _ids(lid / 'sw.pcd.bin') == [1, 2, 3, 4]
    assert _ids(lid / 'k1.pcd.bin') == [0, 2, 3, 4]
    # the source is untouched
    assert _ids(src / 'samples' / 'LIDAR_TOP' / 'k0.pcd.bin') == [0, 1, 2, 3, 4]
    anns = {a['token']: a for a in json.loads((out / 'v1.0-t' / 'sample_annotation.json')
                                              .read_text())}
    assert [anns[t]['num_lidar_pts'] for t in ('a0', 'a1', 'a2')] == [0, 0, 7]
    assert anns['a1']['num_lidar_pts_sweeps'] == [0, 0]
    assert anns['a2']['num_lidar_pts_sweeps'] == [7, 5]
    assert anns['a0']['camera_visible_pixels'] == {'CAM_FRONT': 40}
    assert 'stripped 2 meteor annotations: removed 3 of 15 points' in capsys.readouterr().out


def test_the_margin_grows_every_box_and_other_classes_can_be_named(tmp_path):
    src, _ = _dataroot(tmp_path)
    out = tmp_path / 'out'
    # 0.25 m grows the turned rock's 0.2 m half width past point 4 (0.4 m out along x) and
    # its 0.5 m half length past point 1 (0.6 m out along y)
    assert strip_object_points.main([str(src), str(out), '--margin', '0.25',
                                     '--classes', 'meteor,platform']) == 0
    assert _ids(out / 'samples' / 'LIDAR_TOP' / 'k0.pcd.bin') == [3]
    out2 = tmp_path / 'out2'
    assert strip_object_points.main([str(src), str(out2), '--margin', '0.25']) == 0
    assert _ids(out2 / 'samples' / 'LIDAR_TOP' / 'k0.pcd.bin') == [2, 3]
    with pytest.raises(SystemExit):
        strip_object_points.main([str(src), str(out2)])      # exists: refused
