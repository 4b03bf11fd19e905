"""Per-band metrics (distance to the ego, object size) and hazard recall.

A band ``[lo, hi)`` of an attribute (BEV distance to the ego, or the largest horizontal side)
is scored after one matching on the whole set: its positives are its own GT boxes, its TPs the
predictions matched to them, its FPs the unmatched predictions whose own attribute lies in
the band; a prediction matched to a GT box of another band is ignored (COCO's area ranges).

Hazard recall is the share of GT boxes that some prediction matches (greedy devkit matching
by centre distance, at ``dist_th``): over all predictions (the model's recall ceiling) and
over those at or above a score threshold (what the node publishes as hazards). It is asked
for both with the devkit's LiDAR-point filter and without it (a rock that only the camera
sees is still a hazard), and the two are always reported as separate tables.
"""
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from .metrics import calc_ap, curves, ego_dist, EvalConfig, match_class, TP_METRICS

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


def band_metrics(gt: Boxes, pred: Boxes, cfg: EvalConfig, edges: Sequence[float],
                 key: Callable[[dict], float] = ego_dist,
                 classes: Optional[Sequence[str]] = None) -> List[dict]:
    """Return one row per band ``[edges[i], edges[i+1])`` of already-filtered boxes.

    Matching runs once on the whole set (at every distance threshold); a band then counts its
    own GT boxes as positives, the predictions matched to them as TPs, and the unmatched
    predictions whose own attribute lies in the band as FPs. Predictions matched to GT of
    another band are ignored (COCO's area ranges work the same way), so a model that predicts
    one typical size is not punished in the size bands for its size error.

    Args:
        gt, pred: filtered boxes (``DetectionMetrics.gt_boxes`` / ``pred_boxes``).
        cfg: the evaluation config; ``classes`` (default: all of ``cfg``) restricts the rows
            to those classes (e.g. size bands of meteors only).
        key: the banded attribute of a box (default: BEV distance to the ego).

    Returns:
        ``[{'band': [lo, hi], 'n_gt': {class: count}, 'ap': {class: AP}, 'mAP': float,
        'recall': {class: share of the band's GT matched at cfg.dist_th_tp}}]``.
    """
    classes = list(classes or cfg.class_names)
    edges = [float(e) for e in edges]
    rows = [{'band': [lo, hi], 'n_gt': {}, 'ap': {}, 'recall': {}}
            for lo, hi in zip(edges, edges[1:])]

    def band_of(values):
        v = np.asarray(values, float)
        b = np.searchsorted(edges, v, side='right') - 1
        return np.where((v >= edges[0]) & (v < edges[-1]), b, -1)

    for c in classes:
        gt_band = {t: band_of([key(b) for b in lst]) for t, lst in gt.items()}
        aps = {i: [] for i in range(len(rows))}
        for d in cfg.dist_ths:
            m = match_class(gt, pred, c, d, cfg.yaw_period(c))
            own = band_of([key(pred[t][i]) for t, i in m['pred']])
            matched = np.array([gt_band[t][g] if g >= 0 else -1
                                for (t, _), g in zip(m['pred'], m['gt_index'])], int)
            where = np.where(m['is_tp'], matched, own)
            tp_band = matched[m['is_tp']]
            for i, row in enumerate(rows):
                npos = int(sum(int(np.sum((gt_band[t] == i) & np.array(
                    [b['detection_name'] == c for b in gt[t]], bool))) for t in gt))
                sel = where == i
                tps = tp_band == i
                tp = {k: m[k][tps] for k in TP_METRICS + ('conf',)}
                md = curves(m['is_tp'][sel], m['score'][sel], npos, tp)
                aps[i].append(calc_ap(md, cfg.min_recall, cfg.min_precision))
                row['n_gt'][c] = npos
                if d == cfg.dist_th_tp:
                    row['recall'][c] = int(tps.sum()) / npos if npos else float('nan')
        for i, row in enumerate(rows):
            row['ap'][c] = float(np.mean(aps[i]))
    for row in rows:
        row['mAP'] = float(np.mean([row['ap'][c] for c in classes]))
    return rows


def hazard_recall(gt: Boxes, pred: Boxes, cfg: EvalConfig,
                  score_threshold: Optional[Dict[str, float]] = None,
                  dist_th: Optional[float] = None) -> Dict[str, dict]:
    """Return per class the recall of the GT and the operating point of best F1.

    ``{class: {'n_gt', 'recall_all', 'recall_at_threshold', 'precision_at_threshold',
    'threshold', 'f1_threshold', 'f1', 'precision_at_f1', 'recall_at_f1'}}``. Greedy matching
    runs in descending score, so the matches of the predictions at or above a threshold are
    exactly those of matching only them; the curve over all thresholds comes from one
    matching. ``f1_threshold`` is the lowest score of the best-F1 prefix (choose thresholds on
    validation scenes, never on the benchmark). Ratios are NaN without GT / predictions.
    """
    dist_th = cfg.dist_th_tp if dist_th is None else float(dist_th)
    nan = float('nan')
    out = {}
    for c in cfg.class_names:
        m = match_class(gt, pred, c, dist_th, cfg.yaw_period(c))
        npos = int(m['npos'])
        thr = None if score_threshold is None else float(score_threshold.get(c, 0.0))
        is_tp, score = m['is_tp'], m['score']
        tp_cum = np.cumsum(is_tp)
        n_pred = np.arange(1, len(is_tp) + 1)
        keep = is_tp if thr is None else is_tp & (score >= thr)
        n_thr = len(is_tp) if thr is None else int(np.sum(score >= thr))
        r = {'n_gt': npos, 'threshold': thr,
             'recall_all': int(is_tp.sum()) / npos if npos else nan,
             'recall_at_threshold': int(keep.sum()) / npos if npos else nan,
             'precision_at_threshold': int(keep.sum()) / n_thr if n_thr else nan,
             'f1_threshold': nan, 'f1': nan, 'precision_at_f1': nan, 'recall_at_f1': nan}
        if npos and len(is_tp):
            # only prefixes that end before a score change are reachable by a threshold
            last = np.append(score[1:] != score[:-1], True)
            prec, rec = tp_cum / n_pred, tp_cum / npos
            f1 = np.where(tp_cum > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
            k = int(np.argmax(np.where(last, f1, -1.0)))
            r.update(f1_threshold=float(score[k]), f1=float(f1[k]),
                     precision_at_f1=float(prec[k]), recall_at_f1=float(rec[k]))
        out[c] = r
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
             'recall / precision at the threshold | threshold | best F1 (P / R) at score |',
             '|---|---|---|---|---|---|']
    for c, r in rec.items():
        thr = '-' if r['threshold'] is None else f'{r["threshold"]:g}'
        best = 'n/a' if r['f1'] != r['f1'] else \
            f'{_pct(r["f1"])} ({_pct(r["precision_at_f1"])} / {_pct(r["recall_at_f1"])}) ' \
            f'at {r["f1_threshold"]:.3f}'
        lines.append(f'| {c} | {r["n_gt"]} | {_pct(r["recall_all"])} | '
                     f'{_pct(r["recall_at_threshold"])} / {_pct(r["precision_at_threshold"])} | '
                     f'{thr} | {best} |')
    return '\n'.join(lines) + '\n'
