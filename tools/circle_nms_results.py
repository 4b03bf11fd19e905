"""Apply class-wise circle NMS to a nuScenes results JSON (a decoding experiment).

Greedy by score within each class: a box whose BEV centre lies closer than the class's radius
to a kept box is dropped (CenterPoint's circle NMS). Score the output with ``scafusion eval
--results``; ``docs/detection_quality.md`` gives what it did on validation::

    python tools/circle_nms_results.py val_b/results_nusc.json val_b_nms.json meteor=0.5
"""
import argparse
import json

import numpy as np


def circle_nms(xy: np.ndarray, scores: np.ndarray, radius: float) -> np.ndarray:
    """Return the sorted indices kept from ``xy`` ``(N, 2)`` / ``scores`` ``(N,)``."""
    suppressed = np.zeros(len(xy), bool)
    keep = []
    for i in np.argsort(-scores, kind='stable'):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= np.hypot(*(xy - xy[i]).T) < radius
    return np.array(sorted(keep), int)


def apply(results: dict, radii: dict) -> int:
    """Suppress in place per sample and class; return the number of boxes dropped."""
    dropped = 0
    for tok, boxes in results.items():
        out = []
        for cls in sorted({b['detection_name'] for b in boxes}):
            bs = [b for b in boxes if b['detection_name'] == cls]
            if radii.get(cls, 0.0) > 0:
                xy = np.array([b['translation'][:2] for b in bs], float)
                sc = np.array([b['detection_score'] for b in bs], float)
                bs = [bs[i] for i in circle_nms(xy, sc, radii[cls])]
            out += bs
        dropped += len(boxes) - len(out)
        results[tok] = sorted(out, key=lambda b: -b['detection_score'])
    return dropped


def main(argv=None) -> int:
    """Run the tool."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('results')
    p.add_argument('out')
    p.add_argument('radii', nargs='+', metavar='CLASS=M', help='suppression radius per class')
    args = p.parse_args(argv)
    try:
        radii = {k: float(v) for k, v in (r.split('=', 1) for r in args.radii)}
    except ValueError:
        p.error(f'radii must be CLASS=METRES, got {args.radii}')
    with open(args.results) as f:
        data = json.load(f)
    n = sum(len(v) for v in data['results'].values())
    dropped = apply(data['results'], radii)
    with open(args.out, 'w') as f:
        json.dump(data, f)
    print(f'{n} boxes, {dropped} suppressed, {n - dropped} written to {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
