"""``tools/ground_rows.py``: image rows of the ground ahead, from a dataroot's calibration."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

import ground_rows  # noqa: E402

# a level camera 1 m above the ground looking along +x: optical z = x, optical y = -z (down)
LEVEL = [0.5, -0.5, 0.5, -0.5]


def _dataroot(tmp_path):
    v = tmp_path / 'v1.0-test'
    v.mkdir()
    (v / 'sensor.json').write_text(json.dumps([
        {'token': 's_l', 'channel': 'LIDAR_TOP', 'modality': 'lidar'},
        {'token': 's_c', 'channel': 'CAM_FRONT', 'modality': 'camera'}]))
    (v / 'calibrated_sensor.json').write_text(json.dumps([
        {'token': 'c0', 'sensor_token': 's_l', 'translation': [0, 0, 1.6],
         'rotation': [1, 0, 0, 0], 'camera_intrinsic': []},
        {'token': 'c1', 'sensor_token': 's_c', 'translation': [0, 0, 1.0], 'rotation': LEVEL,
         'camera_intrinsic': [[100, 0, 64], [0, 100, 50], [0, 0, 1]]}]))
    return str(tmp_path)


def test_rows_follow_the_pinhole_model_and_the_cli_reads_the_tables(tmp_path, capsys):
    K, R, t = ground_rows.read_camera(_dataroot(tmp_path), 'v1.0-test', 'CAM_FRONT')
    res = ground_rows.ground_rows(K, R, t, [2.0, 10.0], 0.5, [45.0], 0.0)
    # a point h below the camera at distance d is fy * h / d below the principal row
    assert res['ground'] == pytest.approx([50 + 100 * 1.0 / 2, 50 + 100 * 1.0 / 10], abs=0.1)
    assert res['rock_top'] == pytest.approx([50 + 100 * 0.5 / 2, 50 + 100 * 0.5 / 10], abs=0.1)
    assert res['horizon'] == pytest.approx(50 + 100 * 1.0 / 1000, abs=0.1)
    # a 45 degree rise from 0 m: the ground at d is d above the rover's ground
    assert res['slopes']['45.0'] == pytest.approx([50 - 100 * 1.0 / 2, 50 - 100 * 9.0 / 10],
                                                  abs=0.1)
    assert ground_rows.main(['--dataroot', str(tmp_path), '--version', 'v1.0-test',
                             '--distances', '10', '--slopes', '']) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out['ground'] == pytest.approx([60.0], abs=0.1)
    with pytest.raises(SystemExit, match='no calibrated camera'):
        ground_rows.read_camera(str(tmp_path), 'v1.0-test', 'CAM_BACK')
