"""Per-band metrics (distance to the ego, object size) and hazard recall.

A band ``[lo, hi)`` keeps the GT boxes *and* the predictions whose own attribute falls in it
(each box by its own BEV distance to the ego, or by its own largest horizontal side), the
way the devkit's class range filter treats both sides; then the usual metrics run on what is
left. A prediction just across a band edge from its GT is a false positive in one band and a
miss in the other, so bands are for comparing models on the same bands, not for adding up.

Hazard recall is the share of GT boxes that some prediction matches (greedy devkit matching
by centre distance, at ``dist_th``): over all predictions (the model's recall ceiling) and
over those at or above a score threshold (what the node publishes as hazards). It is asked
for both with the devkit's LiDAR-point filter and without it (a rock that only the camera
sees is still a hazard), and the two are always reported as separate tables.
"""
import dataclasses
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from .metrics import compute_metrics, ego_dist, EvalConfig, match_class

Boxes = Dict[str, List[dict]]


def box_extent(box: dict) -> float:
    """Return the largest horizontal side of a box (m); results-format size is ``[w, l, h]``."""
    return float(max(box['size'][0], box['size'][1]))


def parse_edges(text: str) -> List[float]:
    """Parse ascending band edges ``'0,10,20,25.6'``; ValueError if not ascending."""
    edges = [float(v) for v in text.split(',') if v.strip()]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f'band edges must be >= 2 ascending numbers, got {text!r}')
    return edges


def _select(boxes: Boxes, keep: Callable[[dict], bool]) -> Boxes:
    return {t: [b for b in lst if keep(b)] for t, lst in boxes.items()}


def band_metrics(gt: Boxes, pred: Boxes, cfg: EvalConfig, edges: Sequence[float],
                 key: Callable[[dict], float] = ego_dist,
                 classes: Optional[Sequence[str]] = None) -> List[dict]:
    """Return one row per band ``[edges[i], edges[i+1])`` of already-filtered boxes.

    Args:
        gt, pred: filtered boxes (``DetectionMetrics.gt_boxes`` / ``pred_boxes``).
        cfg: the evaluation config; ``classes`` (default: all of ``cfg``) restricts the rows
            to those classes (e.g. size bands of meteors only).
        key: the banded attribute of a box (default: BEV distance to the ego).

    Returns:
        ``[{'band': [lo, hi], 'n_gt': {class: count}, 'ap': {class: AP}, 'mAP': float,
        'recall': {class: share of GT matched at cfg.dist_th_tp}}]``.
    """
    classes = list(classes or cfg.class_names)
    sub = dataclasses.replace(cfg, class_range={c: cfg.class_range[c] for c in classes})
    rows = []
    for lo, hi in zip(edges, edges[1:]):
        def inside(b, lo=lo, hi=hi):
            return b['detection_name'] in classes and lo <= key(b) < hi
        g, p = _select(gt, inside), _select(pred, inside)
        m = compute_metrics(g, p, sub)
        n_gt = {c: sum(b['detection_name'] == c for lst in g.values() for b in lst)
                for c in classes}
        rec = hazard_recall(g, p, sub)
        rows.append({'band': [float(lo), float(hi)], 'n_gt': n_gt, 'ap': m.mean_dist_aps,
                     'mAP': m.mean_ap,
                     'recall': {c: rec[c]['recall_all'] for c in classes}})
    return rows


def hazard_recall(gt: Boxes, pred: Boxes, cfg: EvalConfig,
                  score_threshold: Optional[Dict[str, float]] = None,
                  dist_th: Optional[float] = None) -> Dict[str, dict]:
    """Return ``{class: {'n_gt', 'recall_all', 'recall_at_threshold', 'threshold'}}``.

    Greedy matching runs in descending score, so the matches of the predictions at or above
    a threshold are exactly those of matching only them. ``recall_*`` is NaN without GT.
    """
    dist_th = cfg.dist_th_tp if dist_th is None else float(dist_th)
    out = {}
    for c in cfg.class_names:
        m = match_class(gt, pred, c, dist_th, cfg.yaw_period(c))
        npos = int(m['npos'])
        thr = None if score_threshold is None else float(score_threshold.get(c, 0.0))
        tp_all = int(np.sum(m['is_tp']))
        tp_thr = tp_all if thr is None else int(np.sum(m['is_tp'] & (m['score'] >= thr)))
        out[c] = {'n_gt': npos, 'threshold': thr,
                  'recall_all': tp_all / npos if npos else float('nan'),
                  'recall_at_threshold': tp_thr / npos if npos else float('nan')}
    return out


def _pct(v: float) -> str:
    return 'n/a' if v != v else f'{100 * v:.1f}'


def bands_markdown(title: str, rows: List[dict], unit: str = 'm') -> str:
    """Markdown table of :func:`band_metrics` rows (AP and recall in percent)."""
    classes = list(rows[0]['ap']) if rows else []
    head = ['band'] + [f'{c} GT' for c in classes] + [f'{c} AP' for c in classes] + \
        [f'{c} recall' for c in classes]
    if len(classes) > 1:
        head.insert(1 + 2 * len(classes), 'mAP')
    lines = [f'### {title}', '', '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        lo, hi = r['band']
        cells = [f'{lo:g}-{hi:g} {unit}'] + [str(r['n_gt'][c]) for c in classes] + \
            [_pct(r['ap'][c]) for c in classes]
        if len(classes) > 1:
            cells.append(_pct(r['mAP']))
        cells += [_pct(r['recall'][c]) for c in classes]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def recall_markdown(title: str, rec: Dict[str, dict]) -> str:
    """Markdown table of :func:`hazard_recall`."""
    lines = [f'### {title}', '', '| class | GT | recall (all predictions) | '
             'recall (score >= threshold) | threshold |', '|---|---|---|---|---|']
    for c, r in rec.items():
        thr = '-' if r['threshold'] is None else f'{r["threshold"]:g}'
        lines.append(f'| {c} | {r["n_gt"]} | {_pct(r["recall_all"])} | '
                     f'{_pct(r["recall_at_threshold"])} | {thr} |')
    return '\n'.join(lines) + '\n'
