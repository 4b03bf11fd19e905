"""The hazard map's outputs on a fixed frame sequence equal the recorded ones (speed work guard).

A rover drives through a rock field (``scafusion_core.testing.lunar_scan``: 32-beam scans,
three merged sweeps, one front camera) with jittered detections, a false positive that the
LiDAR clears, missed detections, a platform, NaN / inf returns, a LiDAR timeout and a
``range``-mode map beside it. Every output of every frame (odom and LiDAR-frame grids, track
ids / numbers / confidence, the tracks) is compared with ``test/data/hazard_map_frozen.npz``,
recorded from the implementation before the per-frame cost work: a faster map must give the
same maps.

The scene's points are rounded to 1/1024 m so that the inputs are the same bits on any host.
A deliberate change of the map's rules re-records the file (say so in the commit)::

    PYTHONPATH=$PWD python test/test_hazard_map_frozen.py --record
"""
from pathlib import Path
import sys

import numpy as np

from scafusion_core.structures import Detections
from scafusion_core.testing.lunar_scan import front_camera, pose, scan
from scafusion_ros.coverage import CoverageConfig
from scafusion_ros.hazard_map import CameraView, HazardMap, HazardMapConfig

DATA = Path(__file__).parent / 'data' / 'hazard_map_frozen.npz'
CLASSES = ('meteor', 'platform')
N_FRAMES = 14
TIMEOUT_AFTER = 9          # a LiDAR timeout after this frame


def _q(a):
    """Round to 1/1024 (exact in binary): host-independent inputs."""
    return np.round(np.asarray(a, np.float64) * 1024.0) / 1024.0


def scene():
    """``[(stamp_ns, T_odom_lidar, points (N, 3) float32, Detections)]`` and the camera."""
    rng = np.random.default_rng(26)
    rocks = [(float(_q(rng.uniform(-4, 22))), float(_q(rng.uniform(-12, 12))), s, s, 0.6 * s)
             for s in _q(rng.uniform(0.3, 0.6, 16))]
    platform = (14.0, 6.0, 3.0, 2.0, 0.8)
    fp = (9.0, -2.0)                     # a false positive on open ground
    sweeps, frames = [], []
    for k in range(N_FRAMES + 2):
        T = pose(_q(0.25 * k), _q(0.02 * k), yaw=float(_q(0.01 * k)))
        sweeps.append((T, _q(scan(T, rocks + [platform], n_azimuth=700, noise=0.01,
                                  rng=rng))))
        if k < 2:
            continue
        inv = np.linalg.inv(T)
        pts = np.concatenate([(inv @ Tp)[:3, :3] @ p.T + (inv @ Tp)[:3, 3:4]
                              for Tp, p in sweeps[-3:]], axis=1).T
        boxes, names = [], []
        for r, (x, y, sx, sy, h) in enumerate(rocks):
            if (r + k) % 5 == 0:         # missed now and then
                continue
            c = inv @ np.array([x + rng.normal(0, 0.08), y + rng.normal(0, 0.08), h / 2, 1.0])
            boxes.append([c[0], c[1], c[2], sx, sy, h, rng.normal(0, 0.2), 0.0, 0.0])
            names.append('meteor')
        c = inv @ np.array([platform[0], platform[1], 0.4, 1.0])
        boxes.append([c[0], c[1], c[2], 3.0, 2.0, 0.8, -T[1, 0], 0.0, 0.0])
        names.append('platform')
        if k < 7:
            c = inv @ np.array([fp[0], fp[1], 0.15, 1.0])
            boxes.append([c[0], c[1], c[2], 0.4, 0.4, 0.3, 0.0, 0.0, 0.0])
            names.append('meteor')
        boxes = _q(np.array(boxes))
        scores = _q(rng.uniform(0.25, 0.95, len(boxes)))
        dets = Detections(boxes, scores, [CLASSES.index(n) for n in names], CLASSES)
        pts = pts.astype(np.float32)
        if k % 4 == 0:                   # a driver's NaN / inf returns
            pts[rng.integers(0, len(pts), 50), rng.integers(0, 3, 50)] = np.nan
            pts[rng.integers(0, len(pts), 5), 2] = np.inf
        frames.append((k * 100_000_000, T, pts, dets))
    return frames, CameraView(*front_camera())


def run():
    """Every output of both maps over the scene: ``{name: array}``."""
    frames, cam = scene()
    out = {}
    for mode in ('sensors', 'range'):
        hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(mode=mode)))
        for f, (stamp, T, pts, dets) in enumerate(frames):
            o = hm.on_frame(stamp, T, pts, dets, [cam])
            _put(out, f'{mode}/{f}', o)
            if f == TIMEOUT_AFTER:
                _put(out, f'{mode}/{f}/timeout', hm.on_timeout(stamp + 50_000_000))
    return out


def _put(out, key, o):
    out[f'{key}/grid'] = o.grid
    out[f'{key}/lidar_grid'] = o.lidar_grid
    out[f'{key}/origin'] = np.array(o.origin + o.lidar_origin + (o.resolution,))
    out[f'{key}/ids'] = np.array(o.track_ids, dtype='U12')
    out[f'{key}/numbers'] = o.track_numbers
    out[f'{key}/confidence'] = o.track_confidence
    ts = o.tracks
    out[f'{key}/tracks/ids'] = np.array(ts.ids, dtype='U12')
    out[f'{key}/tracks/names'] = np.array(ts.names, dtype='U12')
    for k in ('numbers', 'boxes', 'confidence', 'lethal', 'hits'):
        out[f'{key}/tracks/{k}'] = getattr(ts, k)


def test_the_map_and_tracks_equal_the_recorded_outputs():
    got = run()
    with np.load(DATA) as ref:
        assert sorted(got) == sorted(ref.files)
        lethal = sum(int((ref[k] == 100).sum()) for k in ref.files if k.endswith('/grid'))
        free = sum(int((ref[k] == 0).sum()) for k in ref.files if k.endswith('/grid'))
        assert lethal > 0 and free > 0          # the scene exercises both
        for k in ref.files:
            assert got[k].dtype == ref[k].dtype, k
            assert got[k].shape == ref[k].shape, k
            if got[k].dtype.kind == 'f':
                np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-9, err_msg=k)
            else:
                np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


if __name__ == '__main__':
    if '--record' in sys.argv[1:]:
        DATA.parent.mkdir(exist_ok=True)
        np.savez_compressed(DATA, **run())
        print(f'recorded {DATA} ({DATA.stat().st_size} bytes)')
