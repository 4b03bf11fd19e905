"""Copy a nuScenes-format dataroot with every rock's LiDAR points removed (a LiDAR blind to rocks).

What is left for the detector to find a rock with is the camera (and the hole, the LiDAR
shadow, the rock leaves in the ground returns). It measures what the camera path alone
catches: on a normal scene most hazards are LiDAR-hit, so blanking the images moves the hazard
recall by less than the scenes' noise; on a stripped copy every hazard is camera-only, and the
same copy with the images blanked as well (``tools/blank_camera.py``) gives what the shadows
alone catch. Score both with ``scafusion eval --checkpoint ... --hazards``::

    python tools/strip_object_points.py data/lunar_val_b data/lunar_val_b_nolidar
    python tools/blank_camera.py data/lunar_val_b_nolidar data/lunar_val_b_nolidar_blank

Every LiDAR file (key frames and sweeps) loses the points inside the boxes of ``--classes``
(default ``meteor``), each box grown by ``--margin`` (0.1 m) on every side, so the past sweeps
a model merges are stripped too. A file takes the boxes of the key frame nearest to it in
time, in the global frame of the tables: a rock's annotated box moves there between key
frames (a median 0.3 m over a 10 s scene of the boulder-field validation set; the tool prints
it), so each file is
cut with the boxes of its own moment, not one box per rock. The
stripped annotations get ``num_lidar_pts`` 0 and ``num_lidar_pts_sweeps`` all 0, so the
``seen`` rule keeps them only where a camera shows them (``camera_visible_pixels``) and
``scafusion eval --hazards`` counts each as camera-only.
"""
import argparse
import json
from pathlib import Path
import shutil

import numpy as np
from scipy.spatial import cKDTree

from scafusion_core import geometry as geo
from scafusion_core.data.nuscenes import detection_name


def _table(vdir, name):
    return json.loads((vdir / f'{name}.json').read_text())


def sample_boxes(vdir, classes, anns):
    """Global boxes of detection classes ``classes`` per key frame, and the stripped annotations.

    ``anns``: the ``sample_annotation`` table. Returns ``{sample_token: (centres (K, 3),
    half_sizes (K, 3) along the box axes (length, width, height), global_to_box rotations
    (K, 3, 3))}`` and the set of annotation tokens.
    """
    category = {c['token']: c['name'] for c in _table(vdir, 'category')}
    wanted = {i['token'] for i in _table(vdir, 'instance')
              if detection_name(category.get(i['category_token'], '')) in classes}
    per_sample, tokens = {}, set()
    for a in anns:
        if a['instance_token'] not in wanted:
            continue
        tokens.add(a['token'])
        w, length, h = a['size']
        per_sample.setdefault(a['sample_token'], []).append(
            (a['translation'], (length / 2, w / 2, h / 2), geo.quat_to_rot(a['rotation']).T))
    out = {}
    for t, rows in per_sample.items():
        out[t] = (np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float),
                  np.array([r[2] for r in rows], float))
    return out, tokens


def nearest_sample(samples, scene_token, timestamp):
    """Token of the key frame of ``scene_token`` nearest in time to ``timestamp``."""
    rows = samples[scene_token]
    i = int(np.argmin([abs(ts - timestamp) for ts, _ in rows]))
    return rows[i][1]


def inside_any(points_global, centres, half, rot_t, margin):
    """``(P,)`` bools: the point lies in some box grown by ``margin`` on every side."""
    hit = np.zeros(len(points_global), bool)
    if not len(centres) or not len(points_global):
        return hit
    tree = cKDTree(points_global)
    radius = np.linalg.norm(half, axis=1) + margin
    for k, idx in enumerate(tree.query_ball_point(centres, radius)):
        if not idx:
            continue
        idx = np.asarray(idx)
        local = (points_global[idx] - centres[k]) @ rot_t[k].T
        hit[idx[np.all(np.abs(local) <= half[k] + margin, axis=1)]] = True
    return hit


def main(argv=None) -> int:
    """Run the tool."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('dataroot')
    p.add_argument('out')
    p.add_argument('--classes', default='meteor', help='comma list of static classes to strip')
    p.add_argument('--margin', type=float, default=0.1, help='metres added to each box side')
    args = p.parse_args(argv)
    src, out = Path(args.dataroot), Path(args.out)
    if out.exists():
        p.error(f'{out} exists')
    vdirs = [d for d in src.iterdir() if (d / 'sample_annotation.json').exists()]
    if len(vdirs) != 1:
        p.error(f'{src}: expected one table folder with sample_annotation.json, '
                f'found {len(vdirs)}')
    shutil.copytree(src, out)
    vdir = out / vdirs[0].name
    classes = [c for c in args.classes.split(',') if c]
    anns = _table(vdir, 'sample_annotation')
    boxes, stripped = sample_boxes(vdir, classes, anns)
    samples, scene_of = {}, {}
    for smp in _table(vdir, 'sample'):
        samples.setdefault(smp['scene_token'], []).append((smp['timestamp'], smp['token']))
        scene_of[smp['token']] = smp['scene_token']
    calib = {c['token']: c for c in _table(vdir, 'calibrated_sensor')}
    sensor = {s['token']: s for s in _table(vdir, 'sensor')}
    pose = {e['token']: e for e in _table(vdir, 'ego_pose')}
    n_files = n_removed = n_points = 0
    for sd in _table(vdir, 'sample_data'):
        cs = calib[sd['calibrated_sensor_token']]
        if sensor[cs['sensor_token']]['modality'] != 'lidar':
            continue
        path = out / sd['filename']
        if not path.exists():
            continue
        # the boxes of the key frame nearest in time (a sweep lies within half a key-frame
        # interval of it): a rock's annotated box moves between key frames (drift below)
        key = nearest_sample(samples, scene_of[sd['sample_token']], sd['timestamp'])
        if key not in boxes:
            continue
        pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        ep = pose[sd['ego_pose_token']]
        m = geo.transform_matrix(ep['translation'], ep['rotation']) @ \
            geo.transform_matrix(cs['translation'], cs['rotation'])
        glob = pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        hit = inside_any(glob, *boxes[key], args.margin)
        pts[~hit].tofile(path)
        n_files += 1
        n_removed += int(hit.sum())
        n_points += len(pts)
    where = {}
    for a in anns:
        if a['token'] in stripped:
            a['num_lidar_pts'] = 0
            if 'num_lidar_pts_sweeps' in a:
                a['num_lidar_pts_sweeps'] = [0] * len(a['num_lidar_pts_sweeps'])
            where.setdefault(a['instance_token'], []).append(a['translation'])
    (vdir / 'sample_annotation.json').write_text(json.dumps(anns))
    # how far an instance's annotated centre moves over its key frames (the tables' frame)
    drift = [float(np.linalg.norm(np.ptp(np.asarray(v, float), axis=0)))
             for v in where.values() if len(v) > 1]
    print(f'stripped {len(stripped)} {"/".join(classes)} annotations: removed {n_removed} of '
          f'{n_points} points from {n_files} LiDAR files in {out}; annotated centres move by '
          f'a median {np.median(drift) if drift else 0.0:.2f} m across key frames')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
