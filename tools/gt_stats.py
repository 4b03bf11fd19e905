#!/usr/bin/env python3
"""Look at a dataroot's ground truth as a sensor would: size, burial and LiDAR points per class.

Usage::

    python tools/gt_stats.py --dataroot data/lunar_bench --version v1.0-lunar \\
        --split lunar_benchmark --range 25.6

Prints a markdown table and a final JSON line: per class, the in-range GT count, the share
with no LiDAR point, per distance band and per size band (largest horizontal side), the
height quantiles of the visible part, and the cumulative size-frequency slope fitted over
the size bands (``N(>= D) ~ D^slope``), the figure the lunar rock literature reports.
"""
import argparse
import json
import sys

import numpy as np

from scafusion_core.eval.loaders import NuScenesGT
from scafusion_core.eval.metrics import ego_dist


def _bands(values, zero, edges):
    rows = []
    for lo, hi in zip(edges, edges[1:]):
        m = (values >= lo) & (values < hi)
        rows.append({'band': [lo, hi], 'n': int(m.sum()),
                     'no_lidar_point': float(zero[m].mean()) if m.any() else float('nan')})
    return rows


def class_stats(boxes, dist_edges, size_edges):
    """Return the statistics of one class's boxes (dicts with ``size`` ``[w, l, h]``)."""
    if not boxes:
        return {'n': 0}
    size = np.array([b['size'] for b in boxes], float)
    extent = size[:, :2].max(1)
    height = size[:, 2]
    dist = np.array([ego_dist(b) for b in boxes], float)
    zero = np.array([b.get('num_pts', -1) == 0 for b in boxes], bool)
    pts = np.array([max(b.get('num_pts', 0), 0) for b in boxes], float)
    out = {'n': len(boxes), 'no_lidar_point': float(zero.mean()),
           'lidar_points_median_when_seen': float(np.median(pts[~zero])) if (~zero).any()
           else 0.0,
           'extent_m_quantiles': dict(zip(('p10', 'p50', 'p90'),
                                          np.percentile(extent, [10, 50, 90]).round(3).tolist())),
           'visible_height_m_quantiles': dict(zip(('p10', 'p50', 'p90'), np.percentile(
               height, [10, 50, 90]).round(3).tolist())),
           'by_distance': _bands(dist, zero, dist_edges),
           'by_size': _bands(extent, zero, size_edges)}
    cum = np.array([(extent >= e).sum() for e in size_edges[:-1]], float)
    ok = cum > 0
    if ok.sum() >= 2:
        out['cumulative_slope'] = float(np.polyfit(np.log(np.asarray(size_edges[:-1])[ok]),
                                                   np.log(cum[ok]), 1)[0])
    return out


def main(argv=None) -> int:
    """Print the ground-truth statistics of a dataroot; return the exit code."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--dataroot', required=True)
    p.add_argument('--version', required=True)
    p.add_argument('--split')
    p.add_argument('--classes', default='meteor,platform')
    p.add_argument('--range', type=float, default=25.6, help='BEV range (m)')
    p.add_argument('--distance-bands', default='0,10,20,25.6')
    p.add_argument('--size-bands', default='0.2,0.3,0.45,0.7,1.0,1.5,6')
    a = p.parse_args(argv)
    classes = [c for c in a.classes.split(',') if c]
    nus = NuScenesGT(a.dataroot, a.version, a.split, classes)
    dist_edges = [float(v) for v in a.distance_bands.split(',')]
    size_edges = [float(v) for v in a.size_bands.split(',')]
    res = {'samples': len(nus.boxes), 'scenes': len(set(nus.scene_of.values())), 'classes': {}}
    for c in classes:
        boxes = [b for lst in nus.boxes.values() for b in lst
                 if b['detection_name'] == c and ego_dist(b) < a.range]
        res['classes'][c] = class_stats(boxes, dist_edges, size_edges)
    for c, s in res['classes'].items():
        if not s['n']:
            continue
        print(f'## {c}: {s["n"]} in-range GT boxes, {100 * s["no_lidar_point"]:.0f} % without '
              'a LiDAR point')
        for key, unit in (('by_distance', 'm'), ('by_size', 'm extent')):
            print(f'\n| {key} | GT | no LiDAR point |\n|---|---|---|')
            for r in s[key]:
                print(f'| {r["band"][0]:g}-{r["band"][1]:g} {unit} | {r["n"]} | '
                      f'{100 * r["no_lidar_point"]:.0f} % |')
        print()
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
