"""Paired bootstrap of the evaluator: the fast resampling equals evaluating the drawn set."""
import json
import math

import numpy as np
import pytest

from scafusion_core.eval import bootstrap
from scafusion_core.eval import cli as eval_cli
from scafusion_core.eval.metrics import compute_metrics, EvalConfig, evaluate

CLASSES = {'meteor': 30.0, 'platform': 30.0}


def _quat(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _box(rng, name, xy, score=None, jitter=0.0):
    return {'translation': [float(xy[0] + rng.normal(0, jitter)),
                            float(xy[1] + rng.normal(0, jitter)), 0.0],
            'size': [float(v) for v in rng.uniform(0.5, 3.0, 3)],
            'rotation': _quat(float(rng.uniform(-3, 3))),
            'velocity': [float(v) for v in rng.normal(0, 0.2, 2)], 'detection_name': name,
            'detection_score': float(rng.random() if score is None else score),
            'attribute_name': ''}


def _world(seed=0, n_samples=12):
    """GT with 0-4 boxes per sample; two methods: a good one (small jitter + a few FPs) and a
    worse one (larger jitter, more FPs); scores are distinct floats (no ties)."""
    rng = np.random.default_rng(seed)
    gt, good, bad = {}, {}, {}
    for i in range(n_samples):
        tok = f's{i:02d}'
        objs = [(str(rng.choice(['meteor', 'platform'])), rng.uniform(-25, 25, 2))
                for _ in range(int(rng.integers(0, 5)))]
        gt[tok] = [_box(rng, c, xy, score=0.0) for c, xy in objs]
        good[tok] = [_box(rng, c, xy, jitter=0.3) for c, xy in objs] + \
            [_box(rng, 'meteor', rng.uniform(-25, 25, 2)) for _ in range(int(rng.integers(0, 3)))]
        bad[tok] = [_box(rng, c, xy, jitter=1.5) for c, xy in objs if rng.random() < 0.8] + \
            [_box(rng, 'platform', rng.uniform(-25, 25, 2))
             for _ in range(int(rng.integers(1, 4)))]
    return gt, good, bad


def _summary(m):
    return [m.mean_ap, m.nd_score] + [m.mean_dist_aps[c] for c in CLASSES] + \
        list(m.tp_errors.values())


def test_resampled_matches_equal_evaluating_the_drawn_set():
    gt, good, _ = _world()
    cfg = EvalConfig(class_range=dict(CLASSES), yaw_period_pi=('meteor',))
    full = evaluate(good, gt, cfg)
    tokens = sorted(full.gt_boxes)
    matched = bootstrap._Matched(full.gt_boxes, full.pred_boxes, tokens, cfg)
    np.testing.assert_allclose(_summary(matched.metrics(np.ones(len(tokens), int))),
                               _summary(full), rtol=0, atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(5):
        draw = rng.integers(0, len(tokens), len(tokens))
        counts = np.bincount(draw, minlength=len(tokens))
        drawn = [tokens[i] for i in draw]
        slow = compute_metrics({f'{t}#{k}': full.gt_boxes[t] for k, t in enumerate(drawn)},
                               {f'{t}#{k}': full.pred_boxes[t] for k, t in enumerate(drawn)},
                               cfg)
        np.testing.assert_allclose(_summary(matched.metrics(counts)), _summary(slow),
                                   rtol=0, atol=1e-12)


def test_paired_bootstrap_orders_a_clearly_better_method():
    gt, good, bad = _world(seed=1, n_samples=40)
    cfg = EvalConfig(class_range=dict(CLASSES))
    g, b = evaluate(good, gt, cfg), evaluate(bad, gt, cfg)
    res = bootstrap.paired_bootstrap(g.gt_boxes, {'bad': b.pred_boxes, 'good': g.pred_boxes},
                                     cfg, n=200, seed=0)
    assert res['reference'] == 'bad' and res['samples'] == 40
    assert res['point']['good']['mAP'] == pytest.approx(g.mean_ap, abs=1e-12)
    d = res['delta']['good']['mAP']
    assert d['point'] == pytest.approx(g.mean_ap - b.mean_ap, abs=1e-12)
    assert d['lo'] > 0 and d['p_better'] > 0.97
    iv = res['methods']['good']['mAP']
    assert iv['lo'] <= g.mean_ap <= iv['hi']
    same = bootstrap.paired_bootstrap(g.gt_boxes, {'a': g.pred_boxes, 'b': g.pred_boxes}, cfg,
                                      n=50)
    assert same['delta']['b']['mAP']['lo'] == same['delta']['b']['mAP']['hi'] == 0.0
    with pytest.raises(ValueError, match='rounds'):
        bootstrap.paired_bootstrap(g.gt_boxes, {'a': g.pred_boxes}, cfg, n=0)
    with pytest.raises(ValueError, match='reference'):
        bootstrap.paired_bootstrap(g.gt_boxes, {'a': g.pred_boxes}, cfg, reference='x')


def test_eval_cli_bootstrap_against_a_baseline(tmp_path):
    gt, good, bad = _world(seed=2, n_samples=20)

    def dump(name, boxes):
        path = tmp_path / f'{name}.json'
        path.write_text(json.dumps({'meta': {}, 'results': boxes}))
        return str(path)

    out = tmp_path / 'out'
    argv = ['--results', dump('good', good), '--gt-json', dump('gt', gt), '--classes',
            'meteor:30,platform:30', '--out', str(out), '--method-name', 'Good',
            '--bootstrap', '100', '--baseline', 'Bad=' + dump('bad', bad)]
    assert eval_cli.main(argv) == 0
    res = json.loads((out / 'bootstrap.json').read_text())
    assert res['reference'] == 'Bad' and set(res['delta']) == {'Good'}
    summary = json.loads((out / 'metrics_summary.json').read_text())
    assert res['point']['Good']['mAP'] == pytest.approx(summary['mean_ap'], abs=1e-12)
    md = (out / 'bootstrap.md').read_text()
    assert '| Good |' in md and 'mAP - Bad [95% CI]' in md
    with pytest.raises(SystemExit):
        eval_cli.main(argv[:-4] + ['--baseline', dump('bad2', bad)])   # needs --bootstrap
