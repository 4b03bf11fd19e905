"""Block bootstrap over scenes, the LiDAR-point filter switch, distance / size bands, recall."""
import math

import numpy as np
import pytest

from scafusion_core.eval import bands, bootstrap
from scafusion_core.eval.metrics import EvalConfig, evaluate, filter_boxes

CLASSES = {'meteor': 30.0, 'platform': 30.0}


def _box(name, xy, size=(0.5, 0.5, 0.3), score=0.0, yaw=0.0, num_pts=None):
    b = {'translation': [float(xy[0]), float(xy[1]), 0.0], 'size': list(size),
         'rotation': [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], 'velocity': [0.0, 0.0],
         'detection_name': name, 'detection_score': float(score), 'attribute_name': ''}
    if num_pts is not None:
        b['num_pts'] = num_pts
    return b


def test_min_lidar_points_filter():
    gt = {'a': [_box('meteor', (1, 0), num_pts=0), _box('meteor', (2, 0), num_pts=3),
                _box('meteor', (3, 0))]}
    assert len(filter_boxes(gt, CLASSES)[0]['a']) == 2             # devkit: drop num_pts 0
    assert len(filter_boxes(gt, CLASSES, 0)[0]['a']) == 3
    assert len(filter_boxes(gt, CLASSES, 5)[0]['a']) == 1          # missing num_pts is kept
    pred = {'a': [_box('meteor', (1, 0), score=0.9)]}
    dev = evaluate(pred, gt, EvalConfig(class_range=dict(CLASSES)))
    every = evaluate(pred, gt, EvalConfig(class_range=dict(CLASSES), min_lidar_points=0))
    # the camera-only rock at x=1 is a false positive under the devkit rule, a hit otherwise
    assert dev.mean_dist_aps['meteor'] < every.mean_dist_aps['meteor']
    assert every.serialize()['cfg']['min_lidar_points'] == 0
    with pytest.raises(ValueError, match='min_lidar_points'):
        EvalConfig(min_lidar_points=-1)


def test_hazard_recall_counts_matches_and_threshold():
    gt = {'a': [_box('meteor', (5, 0)), _box('meteor', (10, 0)), _box('platform', (0, 8))],
          'b': [_box('meteor', (3, 3))]}
    pred = {'a': [_box('meteor', (5.3, 0), score=0.9), _box('meteor', (10.4, 0), score=0.2),
                  _box('meteor', (20, 0), score=0.95)],
            'b': []}
    cfg = EvalConfig(class_range=dict(CLASSES))
    r = bands.hazard_recall(gt, pred, cfg, {'meteor': 0.3, 'platform': 0.3})
    assert r['meteor']['n_gt'] == 3
    assert r['meteor']['recall_all'] == pytest.approx(2 / 3)
    assert r['meteor']['recall_at_threshold'] == pytest.approx(1 / 3)
    assert r['platform']['recall_all'] == 0.0
    assert math.isnan(bands.hazard_recall({'a': []}, {'a': []}, cfg)['meteor']['recall_all'])


def test_distance_and_size_bands_split_boxes_by_their_own_attribute():
    gt = {'a': [_box('meteor', (5, 0), size=(0.3, 0.3, 0.2)),
                _box('meteor', (15, 0), size=(1.0, 0.9, 0.5)),
                _box('platform', (22, 0), size=(3, 3, 1))]}
    pred = {'a': [_box('meteor', (5.1, 0), (0.3, 0.3, 0.2), 0.8),
                  _box('platform', (22.2, 0), (3, 3, 1), 0.7)]}
    cfg = EvalConfig(class_range=dict(CLASSES))
    m = evaluate(pred, gt, cfg)
    rows = bands.band_metrics(m.gt_boxes, m.pred_boxes, cfg, [0, 10, 20, 25.6])
    assert [r['n_gt'] for r in rows] == [{'meteor': 1, 'platform': 0},
                                         {'meteor': 1, 'platform': 0},
                                         {'meteor': 0, 'platform': 1}]
    assert rows[0]['ap']['meteor'] > 0.9 and rows[1]['ap']['meteor'] == 0.0
    assert rows[0]['recall']['meteor'] == 1.0 and rows[1]['recall']['meteor'] == 0.0
    assert rows[2]['ap']['platform'] > 0.9
    size = bands.band_metrics(m.gt_boxes, m.pred_boxes, cfg, [0, 0.5, 2.0],
                              key=bands.box_extent, classes=['meteor'])
    assert [r['n_gt'] for r in size] == [{'meteor': 1}, {'meteor': 1}]
    assert size[0]['recall']['meteor'] == 1.0 and size[1]['recall']['meteor'] == 0.0
    assert 'meteor recall' in bands.bands_markdown('t', size)
    with pytest.raises(ValueError):
        bands.parse_edges('0,10,5')


def test_block_bootstrap_resamples_whole_scenes():
    rng = np.random.default_rng(0)
    gt, pred, groups = {}, {}, {}
    # scene 0: the method finds everything; scene 1: nothing. Key-frame resampling mixes
    # them frame by frame; the block bootstrap draws whole scenes, so its spread is wider.
    for s in range(2):
        for k in range(10):
            tok = f's{s}_{k}'
            xy = rng.uniform(-20, 20, (3, 2))
            gt[tok] = [_box('meteor', p) for p in xy]
            pred[tok] = [_box('meteor', p, score=float(rng.random())) for p in xy] if s == 0 \
                else [_box('meteor', p + 8, score=float(rng.random())) for p in xy]
            groups[tok] = f'scene-{s}'
    cfg = EvalConfig(class_range={'meteor': 30.0})
    m = evaluate(pred, gt, cfg)
    flat = bootstrap.paired_bootstrap(m.gt_boxes, {'x': m.pred_boxes}, cfg, n=300)
    block = bootstrap.paired_bootstrap(m.gt_boxes, {'x': m.pred_boxes}, cfg, n=300,
                                       groups=groups)
    assert flat['unit'] == 'sample' and flat['units'] == 20
    assert block['unit'] == 'scene' and block['units'] == 2
    w = {k: r['methods']['x']['mAP']['hi'] - r['methods']['x']['mAP']['lo']
         for k, r in (('flat', flat), ('block', block))}
    assert w['block'] > 2 * w['flat']
    # with 2 scenes a draw is {0,0}, {0,1} or {1,1}: the extremes are all-found / none found
    assert block['methods']['x']['mAP']['lo'] == 0.0
    with pytest.raises(ValueError, match='no scene'):
        bootstrap.paired_bootstrap(m.gt_boxes, {'x': m.pred_boxes}, cfg, n=5,
                                   groups={'s0_0': 'a'})


def test_size_bands_ignore_predictions_matched_to_another_band():
    # the model predicts one typical size (0.4 m) for every rock: the 1 m rock it finds is a
    # TP of the 0.7-2 m band, and that prediction is not an FP of the 0.3-0.7 m band
    gt = {'a': [_box('meteor', (5, 0), size=(1.0, 1.0, 0.5)),
                _box('meteor', (12, 0), size=(0.4, 0.4, 0.2))]}
    pred = {'a': [_box('meteor', (5.1, 0), (0.4, 0.4, 0.2), 0.9),
                  _box('meteor', (12.1, 0), (0.4, 0.4, 0.2), 0.8),
                  _box('meteor', (-9, 3), (0.4, 0.4, 0.2), 0.95)]}  # an FP of the small band
    cfg = EvalConfig(class_range=dict(CLASSES))
    m = evaluate(pred, gt, cfg)
    small, large = bands.band_metrics(m.gt_boxes, m.pred_boxes, cfg, [0.3, 0.7, 2.0],
                                      key=bands.box_extent, classes=['meteor'])
    assert large['n_gt'] == {'meteor': 1} and large['recall']['meteor'] == 1.0
    assert large['ap']['meteor'] > 0.9                 # no FP counted in the large band
    assert small['recall']['meteor'] == 1.0
    assert small['ap']['meteor'] < 0.9                 # the FP at (-9, 3) costs precision


def test_hazard_recall_best_f1_operating_point():
    gt = {'a': [_box('meteor', (x, 0)) for x in (2, 4, 6, 8)]}
    # scores: TP 0.9, TP 0.8, FP 0.7, TP 0.6, FP 0.5, FP 0.4
    pred = {'a': [_box('meteor', (2.1, 0), score=0.9), _box('meteor', (4.1, 0), score=0.8),
                  _box('meteor', (-5, 5), score=0.7), _box('meteor', (6.1, 0), score=0.6),
                  _box('meteor', (-7, 5), score=0.5), _box('meteor', (-9, 5), score=0.4)]}
    cfg = EvalConfig(class_range={'meteor': 30.0})
    r = bands.hazard_recall(gt, pred, cfg, {'meteor': 0.65})['meteor']
    # prefixes: (P, R) = (1, .25) (1, .5) (.67, .5) (.75, .75) (.6, .75) (.5, .75)
    assert r['f1_threshold'] == pytest.approx(0.6)
    assert r['precision_at_f1'] == pytest.approx(0.75) and r['recall_at_f1'] == 0.75
    assert r['recall_at_threshold'] == 0.5
    assert r['precision_at_threshold'] == pytest.approx(2 / 3)
    assert 'best F1' in bands.recall_markdown('t', {'meteor': r})
