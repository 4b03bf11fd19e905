#!/usr/bin/env python3
"""What the hazard metric's false positives fire on: the LiDAR scene around each one.

A diagnostic, not a shipped step. For one or more results files on the same split it matches
the published predictions to the hazards as ``scafusion eval --hazards`` does
(:mod:`scafusion_core.eval.hazards`, the node's thresholds or ``--score-threshold``), then
describes each true positive and each false positive by the merged LiDAR sweeps around its
centre (in the key LiDAR frame):

- ``pts_box``: points inside the predicted box grown by ``--margin`` m on each side;
- ``relief_m``: the 95th percentile of those points' height over the local ground (the 20th
  percentile of the points within ``--ground-radius`` m), 0 without points;
- ``rough_m``: the standard deviation of the heights within ``--ground-radius`` m;
- ``slope_deg``: the slope of a plane fitted to those points;
- ``pts_disk``: points within ``--ground-radius`` m (the LiDAR's coverage there);
- ``nearest_gt_m``: BEV distance to the nearest GT box of any class, height or visibility;
- ``bearing_deg``: azimuth from the LiDAR's +x axis (the camera looks along +x).

Prints one JSON line per results file with the medians by kind (``tp``/``fp``) and distance
band, and with ``--out`` writes every described prediction::

    python tools/fp_probe.py --dataroot data/lunar_val_b --version v1.0-lunar \\
        --split lunar_val --sweeps 3 --results A=work/ev/a/results_nusc.json \\
        --results B=work/ev/b/results_nusc.json --out fp_probe.json

``--random-points N`` prints the chance level of being near a GT box. ``--new-against A``
also splits B's false positives into those with an A false positive
within ``--same-radius`` m in the same key frame and the new ones.
"""
import argparse
import json
from typing import Dict, List

import numpy as np

from scafusion_core import geometry as geo
from scafusion_core.data.gt_filter import DEFAULT_MIN_VISIBLE_PIXELS, GTFilter
from scafusion_core.data.nuscenes import NuScenesDataset
from scafusion_core.eval import hazards, loaders
from scafusion_core.eval.cli import node_thresholds


def describe(points: np.ndarray, center: np.ndarray, lwh, yaw: float, margin: float,
             radius: float) -> dict:
    """Describe the LiDAR scene around one box.

    Args:
        points: merged sweeps ``(P, >= 3)`` in the key LiDAR frame.
        center: box gravity centre ``(3,)`` in that frame.
        lwh: ``(3,)`` box length, width, height.
        yaw: box heading (rad).
        margin: growth of the box on each side for ``pts_box`` (m).
        radius: the ground disk's radius (m).
    """
    d2 = (points[:, 0] - center[0]) ** 2 + (points[:, 1] - center[1]) ** 2
    disk = points[d2 <= radius * radius]
    inside = points[geo.points_in_box(points, center, np.asarray(lwh, float) + 2 * margin, yaw)]
    out = {'pts_box': int(len(inside)), 'pts_disk': int(len(disk)), 'relief_m': 0.0,
           'rough_m': None, 'slope_deg': None}
    if len(disk) >= 3:
        ground = float(np.percentile(disk[:, 2], 20))
        out['rough_m'] = float(np.std(disk[:, 2]))
        a = np.c_[disk[:, 0] - center[0], disk[:, 1] - center[1], np.ones(len(disk))]
        coef, *_ = np.linalg.lstsq(a, disk[:, 2], rcond=None)
        out['slope_deg'] = float(np.degrees(np.arctan(np.hypot(coef[0], coef[1]))))
        if len(inside):
            out['relief_m'] = float(np.percentile(inside[:, 2], 95) - ground)
    return out


def to_lidar(box: dict, g2l: np.ndarray):
    """Return ``(center (3,), lwh (3,), yaw)`` of a global-frame result box in the LiDAR frame."""
    center = g2l[:3, :3] @ np.asarray(box['translation'], float) + g2l[:3, 3]
    yaw = geo.rot_to_yaw(g2l[:3, :3] @ geo.quat_to_rot(box['rotation']))
    w, length, h = box['size']
    return center, (length, w, h), yaw


def probe(ds: NuScenesDataset, gt: Dict[str, List[dict]], lidar_xyz, pred: Dict[str, list],
          cfg: hazards.HazardConfig, margin: float, radius: float) -> List[dict]:
    """Describe every TP and FP of ``pred`` (one dict per prediction)."""
    frames = hazards.match_samples(gt, {t: pred.get(t, []) for t in gt}, cfg, lidar_xyz)
    rows = []
    for index, tok in enumerate(ds.tokens):
        fm = frames.get(tok)
        if fm is None or not len(fm.pred_index):
            continue
        lidar_sd = ds.key_sd[tok]['LIDAR_TOP']
        points = ds.load_points(lidar_sd)
        item = ds.get_raw(index)
        g2l = geo.inv_transform(item['ego2global'] @ item['lidar2ego'])
        gxy = np.array([to_lidar(b, g2l)[0][:2] for b in gt[tok]]).reshape(-1, 2)
        for k, status in zip(fm.pred_index, fm.pred_status):
            if status not in ('tp', 'fp'):
                continue
            box = pred[tok][k]
            center, lwh, yaw = to_lidar(box, g2l)
            row = {'sample': tok, 'kind': status, 'score': float(box['detection_score']),
                   'dist_m': float(np.hypot(center[0], center[1])),
                   'bearing_deg': float(np.degrees(np.arctan2(center[1], center[0]))),
                   'xy': [float(center[0]), float(center[1])],
                   'nearest_gt_m': float(np.min(np.hypot(*(gxy - center[:2]).T)))
                   if len(gxy) else None}
            row.update(describe(points, center, lwh, yaw, margin, radius))
            rows.append(row)
    return rows


def random_baseline(ds: NuScenesDataset, gt: Dict[str, List[dict]], n: int, seed: int = 0,
                    max_range: float = 15.0) -> dict:
    """Share of random points near a GT box, the chance level of ``share_gt_within_1p5_m``.

    ``n`` points per key frame, uniform in area between 1 m and ``max_range`` of the LiDAR;
    those within 1 m of a GT box (which the hazard metric would not call false positives) are
    left out, and of the rest the share within 1.5 m of one is returned.
    """
    rng = np.random.default_rng(seed)
    near, kept = 0, 0
    for index, tok in enumerate(ds.tokens):
        item = ds.get_raw(index)
        g2l = geo.inv_transform(item['ego2global'] @ item['lidar2ego'])
        gxy = np.array([to_lidar(b, g2l)[0][:2] for b in gt.get(tok, [])]).reshape(-1, 2)
        if not len(gxy):
            continue
        r = np.sqrt(rng.uniform(1.0, max_range ** 2, n))
        a = rng.uniform(-np.pi, np.pi, n)
        p = np.c_[r * np.cos(a), r * np.sin(a)]
        d = np.min(np.hypot(p[:, None, 0] - gxy[None, :, 0], p[:, None, 1] - gxy[None, :, 1]),
                   axis=1)
        d = d[d > 1.0]
        near += int(np.sum(d < 1.5))
        kept += len(d)
    return {'points': kept, 'share_gt_within_1p5_m': round(near / kept, 3) if kept else None}


def summary(rows: List[dict], edges=(0.0, 5.0, 10.0, 15.0 + 1e-6),
            view_half_angle: float = 45.0) -> dict:
    """Medians of each description by kind and distance band, with the counts.

    Also per band: ``n_in_camera_view`` (``|bearing| <= view_half_angle``) and the share of
    rows within 1.5 m of a GT box.
    """
    keys = ('score', 'pts_box', 'relief_m', 'rough_m', 'slope_deg', 'pts_disk',
            'nearest_gt_m', 'bearing_deg')
    out = {}
    for kind in ('tp', 'fp'):
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = [r for r in rows if r['kind'] == kind and lo <= r['dist_m'] < hi]
            if kind == 'fp' and hi == edges[-1]:
                sel += [r for r in rows if r['kind'] == kind and r['dist_m'] >= hi]
            e = {'n': len(sel)}
            for k in keys:
                v = [r[k] for r in sel if r[k] is not None]
                e[k] = round(float(np.median(np.abs(v) if k == 'bearing_deg' else v)), 3) \
                    if v else None
            e['share_no_box_points'] = round(float(np.mean([r['pts_box'] == 0 for r in sel])),
                                             3) if sel else None
            e['n_in_camera_view'] = sum(abs(r['bearing_deg']) <= view_half_angle for r in sel)
            e['share_gt_within_1p5_m'] = round(float(np.mean(
                [r['nearest_gt_m'] is not None and r['nearest_gt_m'] < 1.5 for r in sel])),
                3) if sel else None
            out[f'{kind}_{lo:g}-{min(hi, edges[-1]):.0f}'] = e
    return out


def main(argv=None) -> int:
    """Run the tool."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--results', action='append', required=True, help='NAME=results_nusc.json')
    p.add_argument('--dataroot', required=True)
    p.add_argument('--version', required=True)
    p.add_argument('--split', required=True)
    p.add_argument('--classes', default='meteor,platform')
    p.add_argument('--hazard-classes', default='meteor')
    p.add_argument('--score-threshold', action='append', default=[],
                   help='CLS:V (default: the node parameter file)')
    p.add_argument('--sweeps', type=int, default=3, help='past sweeps merged (the model\'s)')
    p.add_argument('--margin', type=float, default=0.1)
    p.add_argument('--ground-radius', type=float, default=1.5)
    p.add_argument('--min-visible-pixels', type=int, default=DEFAULT_MIN_VISIBLE_PIXELS)
    p.add_argument('--new-against', default=None, help='NAME of the results to compare with')
    p.add_argument('--same-radius', type=float, default=0.5)
    p.add_argument('--random-points', type=int, default=0,
                   help='also print the chance level of share_gt_within_1p5_m from N random '
                   'points per key frame (random_baseline)')
    p.add_argument('--out', default=None)
    args = p.parse_args(argv)
    classes = [c for c in args.classes.split(',') if c]
    named = dict(r.split('=', 1) for r in args.results)
    thr = node_thresholds(argparse.Namespace(score_threshold=args.score_threshold,
                                             thresholds_from=None,
                                             hazard_classes=args.hazard_classes),
                          classes)['thresholds']
    cfg = hazards.HazardConfig(
        thresholds=thr, classes=tuple(args.hazard_classes.split(',')), min_height=0.15,
        max_range=15.0, stopping_distance=3.0, match_radius=1.0,
        gt_filter=GTFilter('seen', args.min_visible_pixels, args.sweeps + 1))
    nus = loaders.NuScenesGT(args.dataroot, args.version, args.split, classes)
    ds = NuScenesDataset(args.dataroot, args.version, args.split, sweeps=args.sweeps,
                         class_names=classes, load_images=False)
    described = {}
    for name, path in named.items():
        pred, _ = loaders.load_results(path)
        rows = probe(ds, nus.boxes, nus.lidar_xyz, pred, cfg, args.margin, args.ground_radius)
        described[name] = rows
        print(json.dumps({'results': name, 'thresholds': thr, **summary(rows)}))
    if args.random_points:
        print(json.dumps({'random_baseline': random_baseline(ds, nus.boxes,
                                                             args.random_points)}))
    if args.new_against:
        base = described[args.new_against]
        for name, rows in described.items():
            if name == args.new_against:
                continue
            for r in rows:
                if r['kind'] != 'fp':
                    continue
                same = [b for b in base if b['kind'] == 'fp' and b['sample'] == r['sample']
                        and np.hypot(b['xy'][0] - r['xy'][0], b['xy'][1] - r['xy'][1])
                        <= args.same_radius]
                r['kind'] = 'fp' if same else 'fp_new'
            new = [dict(r, kind='fp') for r in rows if r['kind'] == 'fp_new']
            old = [r for r in rows if r['kind'] == 'fp']
            print(json.dumps({'results': name, 'against': args.new_against,
                              'fp_kept': len(old), 'fp_new': len(new),
                              'new': {k: v for k, v in summary(new).items()
                                      if k.startswith('fp')}}))
            for r in rows:
                if r['kind'] == 'fp_new':
                    r['kind'] = 'fp'
    if args.out:
        with open(args.out, 'w') as f:
            json.dump(described, f)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
