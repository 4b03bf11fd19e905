"""Paired bootstrap confidence intervals for mAP / NDS / per-class AP.

A benchmark of 80 key frames cannot separate two detectors that differ by one mAP point; this
module says how far apart they must be. Each of ``n`` rounds draws resampling units with
replacement (a drawn-twice unit counts twice), and every method is scored on the *same* draw,
so the difference between two methods gets a paired interval.

The unit is the *scene* when ``groups`` maps samples to scenes (a block bootstrap: all key
frames of a drawn scene enter together). Consecutive key frames of one scene see the same
rocks, terrain and sun, so they are not independent; resampling single key frames then gives
intervals that are too narrow. Without ``groups`` the unit is the sample (key frame).

Cost: one matching per method, then per round only repeats, cumulative sums and the
101-point interpolation (about 10 ms per method and round on 80 samples).

Inputs are the devkit-filtered boxes (after the range and ``num_pts`` filters), i.e. the
``gt_boxes`` / ``pred_boxes`` of a :class:`~scafusion_core.eval.metrics.DetectionMetrics`.
"""
from typing import Dict, List, Optional, Sequence

import numpy as np

from .metrics import (curves, DetectionMetrics, EvalConfig, finalize, match_class,
                      prepare_class, TP_METRICS)

Boxes = Dict[str, List[dict]]


class _Matched:
    """One method's matches, computed once.

    Per (class, threshold): the predictions in processing order with their sample index, TP
    flag and TP errors. Matching is greedy *within* a sample, so a prediction's TP / FP
    outcome does not depend on the other samples; a draw only changes multiplicities.
    Repeating every prediction (and GT count) by its sample's multiplicity reproduces
    :func:`~.metrics.compute_metrics` on the drawn set exactly, up to the order of
    predictions with equal scores.
    """

    def __init__(self, gt: Boxes, pred: Boxes, tokens: Sequence[str], cfg: EvalConfig):
        index = {t: i for i, t in enumerate(tokens)}
        self.cfg = cfg
        self.npos: Dict[str, np.ndarray] = {}
        self.match: Dict[tuple, dict] = {}
        for c in cfg.class_names:
            self.npos[c] = np.array([sum(b['detection_name'] == c for b in gt.get(t, []))
                                     for t in tokens], float)
            prepared = prepare_class(gt, pred, c)
            for d in cfg.dist_ths:
                m = match_class(gt, pred, c, d, cfg.yaw_period(c), prepared)
                sample = np.array([index[t] for t, _ in m['pred']], int)
                self.match[(c, d)] = dict(m, sample=sample)

    def metrics(self, counts: np.ndarray) -> DetectionMetrics:
        """Return the metrics of the draw where sample ``i`` appears ``counts[i]`` times."""
        out = DetectionMetrics(self.cfg)
        for (c, d), m in self.match.items():
            w = counts[m['sample']]
            tp_w = w[m['is_tp']]
            tp = {k: np.repeat(m[k], tp_w) for k in TP_METRICS + ('conf',)}
            out.md[(c, d)] = curves(np.repeat(m['is_tp'], w), np.repeat(m['score'], w),
                                    int(np.dot(counts, self.npos[c])), tp)
        return finalize(out)


def _scores(metrics) -> Dict[str, float]:
    out = {'mAP': metrics.mean_ap, 'NDS': metrics.nd_score}
    out.update({f'AP {c}': v for c, v in metrics.mean_dist_aps.items()})
    return out


def _interval(values: np.ndarray, level: float) -> Dict[str, float]:
    lo, hi = np.percentile(values, [50 * (1 - level), 50 * (1 + level)])
    return {'mean': float(np.mean(values)), 'lo': float(lo), 'hi': float(hi)}


def _units(tokens: Sequence[str], groups: Optional[Dict[str, str]]):
    """Return ``(unit index per sample (N,), number of units, 'scene' | 'sample')``."""
    if groups is None:
        return np.arange(len(tokens)), len(tokens), 'sample'
    missing = [t for t in tokens if t not in groups]
    if missing:
        raise ValueError(f'{len(missing)} samples have no scene for the block bootstrap, '
                         f'e.g. {missing[0]!r}')
    names = sorted({groups[t] for t in tokens})
    index = {g: i for i, g in enumerate(names)}
    return np.array([index[groups[t]] for t in tokens], int), len(names), 'scene'


def paired_bootstrap(gt: Boxes, preds: Dict[str, Boxes], cfg: EvalConfig, n: int = 1000,
                     seed: int = 0, reference: Optional[str] = None, level: float = 0.95,
                     groups: Optional[Dict[str, str]] = None) -> dict:
    """Bootstrap every method in ``preds`` on shared draws of the GT samples.

    Args:
        gt: filtered GT boxes ``{sample_token: [box]}``; its keys are the evaluated samples.
        preds: ``{method: filtered predictions}`` (samples absent from a method = no boxes;
            samples absent from ``gt`` are ignored).
        cfg: the evaluation config the point estimates used.
        n: number of bootstrap rounds.
        seed: RNG seed of the draws (same seed, same draws).
        reference: method the others are compared with (default: the first).
        level: two-sided interval level.
        groups: optional ``{sample_token: scene}``: resample whole scenes (block bootstrap);
            every evaluated sample must have a group.

    Returns:
        ``{'n', 'seed', 'level', 'reference', 'samples', 'unit', 'units', 'point': {m:
        {metric: value}},
        'methods': {m: {metric: {mean, lo, hi}}}, 'delta': {m: {metric: {mean, lo, hi,
        p_better, point}}}}``: ``point`` is the metric on the full set, ``delta`` is ``m -
        reference`` per draw (``point``: on the full set) and ``p_better`` the share of
        draws where ``m`` is ahead.
    """
    if n < 1:
        raise ValueError(f'bootstrap rounds must be >= 1, got {n}')
    if not preds:
        raise ValueError('no methods to bootstrap')
    names = list(preds)
    reference = reference or names[0]
    if reference not in preds:
        raise ValueError(f'reference {reference!r} is not one of {names}')
    tokens = sorted(gt)
    if not tokens:
        raise ValueError('no GT samples to resample')
    matched = {m: _Matched(gt, {t: preds[m].get(t, []) for t in tokens}, tokens, cfg)
               for m in names}
    unit_of, n_units, unit = _units(tokens, groups)
    ones = np.ones(len(tokens), int)
    point = {m: _scores(matched[m].metrics(ones)) for m in names}
    rng = np.random.default_rng(seed)
    per: Dict[str, Dict[str, list]] = {m: {} for m in names}
    for _ in range(n):
        drawn = np.bincount(rng.integers(0, n_units, n_units), minlength=n_units)
        counts = drawn[unit_of]
        for m in names:
            for k, v in _scores(matched[m].metrics(counts)).items():
                per[m].setdefault(k, []).append(v)
    out = {'n': n, 'seed': seed, 'level': level, 'reference': reference,
           'samples': len(tokens), 'unit': unit, 'units': n_units, 'point': point,
           'methods': {}, 'delta': {}}
    for m in names:
        out['methods'][m] = {k: _interval(np.asarray(v), level) for k, v in per[m].items()}
        if m == reference:
            continue
        out['delta'][m] = {}
        for k, v in per[m].items():
            d = np.asarray(v) - np.asarray(per[reference][k])
            out['delta'][m][k] = dict(_interval(d, level), p_better=float(np.mean(d > 0)),
                                      point=point[m][k] - point[reference][k])
    return out


def markdown(result: dict, metrics: Sequence[str] = ('mAP', 'NDS')) -> str:
    """Table of ``delta vs reference [lo, hi]`` (percentage points) per method and metric."""
    ref = result['reference']
    pct = int(round(100 * result['level']))
    head = ['Method'] + [f'{k} - {ref} [{pct}% CI]' for k in metrics] + \
        [f'P({k} ahead)' for k in metrics]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for m, d in result['delta'].items():
        cells = [f'{100 * d[k]["point"]:+.1f} [{100 * d[k]["lo"]:+.1f}, '
                 f'{100 * d[k]["hi"]:+.1f}]' for k in metrics]
        cells += [f'{d[k]["p_better"]:.2f}' for k in metrics]
        lines.append('| ' + ' | '.join([m] + cells) + ' |')
    return '\n'.join(lines) + '\n'
