"""tools/fp_probe.py: the LiDAR description around a box and the summary by kind and band."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tools'))
import fp_probe  # noqa: E402


def _ground(rng, n=400, slope=0.0):
    xy = rng.uniform(-1.5, 1.5, size=(n, 2)) + [10.0, 0.0]
    z = slope * (xy[:, 0] - 10.0) + rng.normal(0, 0.005, n)
    return np.c_[xy, z]


def test_a_rock_on_flat_ground_has_relief_and_points():
    rng = np.random.default_rng(0)
    rock = np.c_[rng.uniform(9.9, 10.1, 30), rng.uniform(-0.1, 0.1, 30), rng.uniform(0.0, 0.3, 30)]
    pts = np.r_[_ground(rng), rock]
    d = fp_probe.describe(pts, np.array([10.0, 0.0, 0.15]), (0.3, 0.3, 0.3), 0.0, 0.1, 1.5)
    assert d['pts_box'] >= 30
    assert 0.2 < d['relief_m'] < 0.35
    assert d['slope_deg'] < 3.0


def test_empty_ground_has_no_relief_and_a_slope_is_measured():
    rng = np.random.default_rng(1)
    pts = _ground(rng, slope=np.tan(np.radians(10.0)))
    d = fp_probe.describe(pts, np.array([10.0, 0.0, 2.0]), (0.3, 0.3, 0.3), 0.0, 0.1, 1.5)
    assert d['pts_box'] == 0 and d['relief_m'] == 0.0
    assert abs(d['slope_deg'] - 10.0) < 0.5
    far = fp_probe.describe(pts, np.array([30.0, 0.0, 0.0]), (0.3, 0.3, 0.3), 0.0, 0.1, 1.5)
    assert far['pts_disk'] == 0 and far['rough_m'] is None


def test_summary_splits_kinds_and_bands_and_puts_far_false_positives_last():
    rows = [{'kind': 'tp', 'dist_m': 3.0, 'score': 0.5, 'pts_box': 4, 'relief_m': 0.2,
             'rough_m': 0.1, 'slope_deg': 2.0, 'pts_disk': 100, 'nearest_gt_m': 0.1,
             'bearing_deg': -30.0},
            {'kind': 'fp', 'dist_m': 15.5, 'score': 0.2, 'pts_box': 0, 'relief_m': 0.0,
             'rough_m': 0.1, 'slope_deg': 5.0, 'pts_disk': 50, 'nearest_gt_m': 2.0,
             'bearing_deg': -10.0}]
    s = fp_probe.summary(rows)
    assert s['tp_0-5']['n'] == 1 and s['tp_0-5']['bearing_deg'] == 30.0
    assert s['fp_10-15']['n'] == 1 and s['fp_10-15']['share_no_box_points'] == 1.0
    assert s['fp_0-5']['n'] == 0 and s['fp_0-5']['score'] is None
    assert s['tp_0-5']['n_in_camera_view'] == 1 and s['tp_0-5']['share_gt_within_1p5_m'] == 1.0
    assert s['fp_10-15']['share_gt_within_1p5_m'] == 0.0
    assert fp_probe.summary(rows, view_half_angle=20.0)['tp_0-5']['n_in_camera_view'] == 0
