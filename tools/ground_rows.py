#!/usr/bin/env python3
"""Where the ground ahead falls in a camera image: the rows a camera input crop keeps or cuts.

Usage::

    python tools/ground_rows.py --dataroot data/lunar18_val --version v1.0-lunar \\
        [--camera CAM_FRONT] [--distances 2,3,5,10,15] [--height 0.3] [--slopes 0,5,10,15,20]

Reads the camera's calibration (the first ``calibrated_sensor`` entry of ``--camera``: its
intrinsics and its pose on the rover, ``base_link`` at the ground) and prints, for points
straight ahead, the image row (0 = top, in the calibrated image's pixels) of

- the flat ground at each distance, and a rock top ``--height`` above it;
- the horizon (a point 1 km ahead at ground level);
- the ground on a rising slope of each ``--slopes`` degrees that starts ``--slope-start`` m
  ahead (3 m, the LiDAR's near edge).

A crop that keeps the rows from ``y0`` down shows a point when its row is ``>= y0``
(``scafusion train --image-size H W --resize R`` keeps the source's rows from
``H_src - H / R``). The last line is one JSON object with every row.
"""
import argparse
import json
import os
import sys

import numpy as np


def quat_matrix(q):
    """``(3, 3)`` rotation of the nuScenes quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def camera_rows(K, R, t, points):
    """Image rows of ``points (N, 3)`` in the rover frame; NaN behind the camera."""
    cam = (np.asarray(points, float) - np.asarray(t, float)) @ np.asarray(R, float)
    uvw = cam @ np.asarray(K, float).T
    with np.errstate(divide='ignore', invalid='ignore'):
        return np.where(cam[:, 2] > 0, uvw[:, 1] / uvw[:, 2], np.nan)


def read_camera(dataroot, version, camera):
    """Return ``(K (3, 3), R (3, 3), t (3,))`` of ``camera`` in a nuScenes-format dataroot."""
    folder = os.path.join(dataroot, version)
    try:
        with open(os.path.join(folder, 'sensor.json')) as f:
            sensors = {s['token']: s['channel'] for s in json.load(f)}
        with open(os.path.join(folder, 'calibrated_sensor.json')) as f:
            calib = json.load(f)
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f'ground_rows: cannot read the tables of {folder}: {exc}')
    for c in calib:
        if sensors.get(c.get('sensor_token')) == camera and c.get('camera_intrinsic'):
            return (np.asarray(c['camera_intrinsic'], float), quat_matrix(c['rotation']),
                    np.asarray(c['translation'], float))
    raise SystemExit(f'ground_rows: no calibrated camera {camera!r} in {folder}')


def ground_rows(K, R, t, distances, height, slopes, slope_start):
    """Return the rows of the module docstring as a dict."""
    d = np.asarray(distances, float)
    flat = camera_rows(K, R, t, np.c_[d, np.zeros_like(d), np.zeros_like(d)])
    top = camera_rows(K, R, t, np.c_[d, np.zeros_like(d), np.full_like(d, height)])
    out = {'distances_m': d.tolist(), 'ground': np.round(flat, 1).tolist(),
           'rock_top': np.round(top, 1).tolist(), 'rock_height_m': height,
           'horizon': round(float(camera_rows(K, R, t, [[1000.0, 0.0, 0.0]])[0]), 1),
           'slopes': {}}
    for s in slopes:
        z = np.maximum(d - slope_start, 0.0) * np.tan(np.deg2rad(s))
        rows = camera_rows(K, R, t, np.c_[d, np.zeros_like(d), z])
        out['slopes'][str(s)] = np.round(rows, 1).tolist()
    out['slope_start_m'] = slope_start
    return out


def _floats(text):
    return [float(v) for v in text.split(',') if v.strip()]


def main(argv=None):
    """Print the table and the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--dataroot', required=True)
    ap.add_argument('--version', required=True)
    ap.add_argument('--camera', default='CAM_FRONT')
    ap.add_argument('--distances', type=_floats, default=[2, 3, 5, 7, 10, 12, 15, 20])
    ap.add_argument('--height', type=float, default=0.3, help='rock top above ground (m)')
    ap.add_argument('--slopes', type=_floats, default=[5, 10, 15, 20], help='degrees')
    ap.add_argument('--slope-start', type=float, default=3.0, help='m ahead')
    args = ap.parse_args(argv)
    K, R, t = read_camera(args.dataroot, args.version, args.camera)
    res = ground_rows(K, R, t, args.distances, args.height, args.slopes, args.slope_start)
    print(f'{args.camera}: horizon at row {res["horizon"]}')
    print('| m ahead | ground | rock top | ' + ' | '.join(f'{s:g} deg rise' for s in args.slopes)
          + ' |')
    print('|---' * (3 + len(args.slopes)) + '|')
    for i, dist in enumerate(res['distances_m']):
        cells = [res['ground'][i], res['rock_top'][i]] + [res['slopes'][str(s)][i]
                                                          for s in args.slopes]
        print(f'| {dist:g} | ' + ' | '.join(f'{c:.0f}' for c in cells) + ' |')
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
