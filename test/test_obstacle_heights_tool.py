"""``tools/obstacle_heights.py``: returns' heights above the map's ground model and a plane."""
from pathlib import Path
import sys
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

import obstacle_heights  # noqa: E402

from msg_adapters.hazards import HazardGridConfig  # noqa: E402
from scafusion_core.testing.lunar_scan import pose, scan  # noqa: E402


def test_on_a_slope_the_ground_model_reads_terrain_high_and_the_plane_does_not():
    """A 20 deg slope (the rover tilted with it) and a 0.3 m rock 5 m ahead on it: against the
    ground model (slope limit 15 deg) a large share of the terrain's returns read 0.15 m
    high, against the local plane almost none; the rock's keyframes are counted."""
    a = np.deg2rad(20.0)
    R = np.eye(4)
    R[:3, :3] = [[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]
    rock = (5.0, 0.0, 0.5, 0.5, 0.3)
    frames = []
    for k, x in enumerate(np.arange(0.0, 1.0, 0.25)):
        T = pose(x, 0.0)
        box = {'class': 'meteor', 'size': [0.5, 0.5, 0.3], 'yaw': 0.0,
               'center': [rock[0] - x, 0.0, 0.15 - 1.6]}        # the LiDAR frame
        frames.append((k * 100_000_000, R @ T, scan(T, [rock], n_azimuth=900), box))
    gt = {'keyframes': [{'stamp_ns': s, 'boxes': [b]} for s, _, _, b in frames]}
    probe = obstacle_heights.HeightProbe(gt, SimpleNamespace(hazard=HazardGridConfig()),
                                         0.15, 1.0, 10.0)
    for stamp, T, pts, _ in frames:
        probe.on_frame(SimpleNamespace(pose=T, T_base_lidar=np.eye(4), points=pts, blind=False,
                                       stamp_ns=stamp))
    out = obstacle_heights.summary([probe], 0.15)
    assert out['ground']['terrain_returns'] > 1000
    assert out['ground']['terrain_share_high'] > 0.2
    assert out['plane']['terrain_share_high'] < 0.01
    assert out['ground']['rock_keyframes'] == out['plane']['rock_keyframes'] >= 3
    assert out['ground']['rock_keyframes_high'] >= max(3, out['plane']['rock_keyframes_high'])
