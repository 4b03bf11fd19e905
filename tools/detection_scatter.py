"""How far a rock's detections lie from it, and how far rocks lie from each other.

Reads the detections that ``bench/hazard_map_planner.py --cache DIR`` recorded for each bag
(the model's output before the node's thresholds; the same cache key: the checkpoint, the bag
and the model's parameters) and the bag's ``ground_truth.json``. At every keyframe, each
detection of ``--class`` scored ``--min-score`` or more is given the ground-truth object
nearest to it (any class, BEV centre distance, the LiDAR frame at the scan stamp); it counts
when that object is of ``--class`` and lies within ``--match-radius`` (1 m, the planner
bench's ``MATCH_RADIUS``). Prints one JSON line per score band (the distance's median, 90th
and 95th percentiles), one per range band (the rock's distance from the LiDAR; median and 90th
percentile), and one with the distance from each matched detection's rock to the nearest other
object (10th, 25th and 50th percentiles, one value per matched detection)::

    PYTHONPATH=$PWD python tools/detection_scatter.py --cache DIR BAG [BAG ...] \
        [--checkpoint C] [-p NAME:=VALUE]

The bags must have been replayed with that cache first (a missing file is an error that names
it).
"""
import argparse
import json
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hazard_map_planner import cache_path, KEYFRAME_TOL_NS, MATCH_RADIUS  # noqa: E402

SCORE_BANDS = ((0.05, 0.1), (0.1, 0.15), (0.15, 0.3), (0.3, 1.01))
RANGE_BANDS = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 40.0))


def matches(bag: str, cache: str, checkpoint: str, params, cls: str, min_score: float,
            radius: float):
    """``(distance, score, rock range, rock's nearest other object)`` arrays of one bag."""
    path = cache_path(cache, bag, checkpoint, params)
    if not path.exists():
        raise SystemExit(f'detection_scatter: no cached detections {path} for {bag} '
                         '(replay it with bench/hazard_map_planner.py --cache first)')
    z = np.load(path, allow_pickle=False)
    gt = json.loads((Path(bag) / 'ground_truth.json').read_text())
    names = [str(n) for n in z['class_names']]
    if cls not in names:
        raise SystemExit(f'detection_scatter: class {cls!r} not in the model\'s {names}')
    label, stamps, off = names.index(cls), z['stamp_ns'], z['offsets']
    out = []
    for kf in gt['keyframes']:
        i = int(np.argmin(np.abs(stamps - kf['stamp_ns'])))
        if abs(int(stamps[i]) - int(kf['stamp_ns'])) > KEYFRAME_TOL_NS or not kf['boxes']:
            continue
        sl = slice(off[i], off[i + 1])
        keep = (z['labels'][sl] == label) & (z['scores'][sl] >= min_score)
        xy, score = z['boxes'][sl][keep, :2], z['scores'][sl][keep]
        objects = np.array([b['center'][:2] for b in kf['boxes']], np.float64)
        if not len(xy):
            continue
        d = np.hypot(xy[:, None, 0] - objects[None, :, 0], xy[:, None, 1] - objects[None, :, 1])
        j, dist = d.argmin(axis=1), d.min(axis=1)
        between = np.hypot(objects[:, None, 0] - objects[None, :, 0],
                           objects[:, None, 1] - objects[None, :, 1])
        np.fill_diagonal(between, np.inf)
        ok = (dist <= radius) & np.array([kf['boxes'][k]['class'] == cls for k in j], bool)
        for k in np.nonzero(ok)[0]:
            out.append((dist[k], score[k], float(np.hypot(*objects[j[k]])),
                        float(between[j[k]].min()) if len(objects) > 1 else np.inf))
    return np.array(out, np.float64).reshape(-1, 4)


def _pct(a: np.ndarray, qs) -> dict:
    return {f'p{q}': round(float(np.percentile(a, q)), 3) for q in qs} if len(a) else {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('bags', nargs='+')
    ap.add_argument('--cache', required=True, help='the planner bench\'s --cache folder')
    ap.add_argument('--checkpoint', default='', help='the checkpoint the cache recorded '
                    '(default: the shipped file)')
    ap.add_argument('-p', dest='params', action='append', default=None,
                    help='the replay\'s NAME:=VALUE parameters (default: threads:=1)')
    ap.add_argument('--class', dest='cls', default='meteor')
    ap.add_argument('--min-score', type=float, default=0.05)
    ap.add_argument('--match-radius', type=float, default=MATCH_RADIUS)
    args = ap.parse_args(argv)
    params = args.params if args.params is not None else ['threads:=1']
    rows = np.concatenate([matches(b, args.cache, args.checkpoint, params, args.cls,
                                   args.min_score, args.match_radius) for b in args.bags])
    dist, score, rng, other = rows.T if len(rows) else (np.zeros(0),) * 4
    for lo, hi in SCORE_BANDS:
        k = (score >= max(lo, args.min_score)) & (score < hi)
        print(json.dumps({'score': [lo, min(hi, 1.0)], 'detections': int(k.sum()),
                          'distance_m': _pct(dist[k], (50, 90, 95))}))
    for lo, hi in RANGE_BANDS:
        k = (rng >= lo) & (rng < hi)
        print(json.dumps({'range_m': [lo, hi], 'detections': int(k.sum()),
                          'distance_m': _pct(dist[k], (50, 90))}))
    fin = other[np.isfinite(other)]
    print(json.dumps({'matched_rock_to_nearest_other_object_m': _pct(fin, (10, 25, 50)),
                      'detections': int(len(rows))}))


if __name__ == '__main__':
    main()
