"""Sweep a hazard class's score threshold on a validation split: the planner's metric per value.

For each threshold, the per-frame hazard recall and precision, camera-only recall and the
share of rocks caught before the stopping distance (``scafusion eval --hazards``, the same
code and definitions: ``docs/hazard_metric.md``), on results already computed by ``scafusion
eval --checkpoint`` (``OUT/results_nusc.json``). Prints one JSON line per threshold, then the
highest-recall threshold whose precision reaches ``--min-precision`` (the node's operating
point; choose it on validation, never on the benchmark)::

    python tools/hazard_thresholds.py --results OUT/results_nusc.json \
        --dataroot data/lunar_val --version v1.0-lunar --split lunar_val --gt-sweeps 2

Repeat ``--results R --dataroot D`` to pool several sets (the counts of every key frame
summed; the rocks of each set kept apart).
"""
import argparse
import json

import numpy as np

from scafusion_core.data.gt_filter import DEFAULT_MIN_VISIBLE_PIXELS, GTFilter
from scafusion_core.eval import hazards, loaders


def sweep(gt, pred, lidar_xyz, groups, cls, values, fixed, args):
    """Yield one summary dict per threshold of ``cls`` (others at ``fixed``)."""
    for v in values:
        thr = dict(fixed, **{cls: float(v)})
        cfg = hazards.HazardConfig(
            thresholds=thr, classes=(cls,), min_height=args.hazard_height,
            max_range=args.hazard_range, stopping_distance=args.stopping_distance,
            match_radius=args.hazard_match_radius,
            gt_filter=GTFilter('seen', args.min_visible_pixels, args.gt_sweeps))
        frames = hazards.match_samples(gt, {t: pred.get(t, []) for t in gt}, cfg, lidar_xyz)
        res = hazards.summarize(frames, cfg, groups, rounds=0)
        pf, pr = res['per_frame'], res.get('per_rock') or {}

        def val(e):
            return None if e is None or e['value'] is None or not np.isfinite(e['value']) \
                else round(float(e['value']), 4)
        yield {'threshold': float(v), 'recall': val(pf['recall']),
               'precision': val(pf['precision']),
               'recall_lidar_hit': val(pf['recall_lidar_hit']),
               'recall_camera_only': val(pf['recall_camera_only']),
               'rocks_caught': val(pr.get('caught')) if pr else None,
               'published': res['counts']['published']}


def main(argv=None) -> int:
    """Run the tool."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--results', required=True, action='append',
                   help='results_nusc.json; repeat with --dataroot to pool sets (counts summed)')
    p.add_argument('--dataroot', required=True, action='append',
                   help='one per --results, in the same order')
    p.add_argument('--version', required=True)
    p.add_argument('--split', required=True)
    p.add_argument('--classes', default='meteor,platform', help='classes of the results')
    p.add_argument('--hazard-class', default='meteor')
    p.add_argument('--fixed', default='platform:0.1', help='other thresholds, cls:v,...')
    p.add_argument('--values', default='0.05,0.1,0.15,0.2,0.25,0.3,0.35,0.4,0.5')
    p.add_argument('--min-precision', type=float, default=0.9)
    p.add_argument('--gt-sweeps', type=int, default=1,
                   help="sweeps the model merges (key included): the 'seen' rule's LiDAR part")
    p.add_argument('--min-visible-pixels', type=int, default=DEFAULT_MIN_VISIBLE_PIXELS)
    p.add_argument('--hazard-height', type=float, default=0.15)
    p.add_argument('--hazard-range', type=float, default=15.0)
    p.add_argument('--stopping-distance', type=float, default=3.0)
    p.add_argument('--hazard-match-radius', type=float, default=1.0)
    args = p.parse_args(argv)
    classes = [c for c in args.classes.split(',') if c]
    if len(args.results) != len(args.dataroot):
        p.error(f'{len(args.results)} --results for {len(args.dataroot)} --dataroot: give one '
                'results file per dataroot')
    gt, pred, lidar_xyz, scene_of = {}, {}, {}, {}
    for i, (root, path) in enumerate(zip(args.dataroot, args.results)):
        nus = loaders.NuScenesGT(root, args.version, args.split, classes)
        res, _ = loaders.load_results(path)
        # tokens and scene names repeat across conversions (bag2nus derives them from the bag
        # names): key each set's samples and rocks apart
        key = (lambda t, i=i: f'{i}:{t}') if len(args.dataroot) > 1 else (lambda t: t)
        gt.update({key(t): b for t, b in nus.boxes.items()})
        pred.update({key(t): res.get(t, []) for t in nus.boxes})
        lidar_xyz.update({key(t): v for t, v in nus.lidar_xyz.items()})
        scene_of.update({key(t): key(s) for t, s in nus.scene_of.items()})
    fixed = {k: float(v) for k, v in (kv.split(':') for kv in args.fixed.split(',') if kv)}
    values = [float(v) for v in args.values.split(',')]
    rows = list(sweep(gt, pred, lidar_xyz, scene_of, args.hazard_class, values, fixed, args))
    for r in rows:
        print(json.dumps(r))
    ok = [r for r in rows if r['precision'] is not None and r['precision'] >= args.min_precision]
    best = max(ok, key=lambda r: (r['recall'] or 0.0, -r['threshold'])) if ok else None
    print(json.dumps({'chosen': best, 'min_precision': args.min_precision}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
