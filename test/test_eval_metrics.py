"""Pure tests of scafusion_core.eval.metrics (no devkit needed)."""
import math

import numpy as np
import pytest

from scafusion_core.eval.metrics import (accumulate, angle_diff, calc_ap, calc_tp, cummean,
                                         EvalConfig, evaluate, MetricData, quaternion_yaw,
                                         TP_METRICS)

CUSTOM = {'meteor': 50.0, 'platform': 40.0}


def quat(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def box(x, y, name='meteor', score=0.9, yaw=0.0, size=(1.0, 2.0, 1.0), attr='', **kw):
    b = dict(translation=(x, y, 0.0), size=size, rotation=quat(yaw), velocity=(0.0, 0.0),
             detection_name=name, detection_score=score, attribute_name=attr)
    b.update(kw)
    return b


def scene():
    return {'s1': [box(10, 0), box(-5, 5, 'platform', yaw=0.4)],
            's2': [box(0, 20), box(30, -3, 'platform')]}


def cfg(**kw):
    return EvalConfig(class_range=dict(CUSTOM), **kw)


def test_perfect_predictions():
    gt = scene()
    m = evaluate(gt, gt, cfg(ignore_tp={'meteor': ('attr_err',), 'platform': ('attr_err',)}))
    assert m.mean_ap == pytest.approx(1.0)
    for metric in ('trans_err', 'scale_err', 'orient_err', 'vel_err'):
        assert m.tp_errors[metric] == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(m.tp_errors['attr_err'])
    # The devkit: an all-NaN metric still enters NDS with score 0 -> NDS 0.9.
    assert m.nd_score == pytest.approx(0.9)
    m2 = evaluate(gt, gt, cfg(ignore_tp={'meteor': ('attr_err',), 'platform': ('attr_err',)},
                              nds_tp_metrics=('trans_err', 'scale_err', 'orient_err',
                                              'vel_err')))
    assert m2.nd_score == pytest.approx(1.0)


def test_no_attributes_gives_aae_one_like_devkit():
    gt = scene()
    m = evaluate(gt, gt, cfg())
    assert m.tp_errors['attr_err'] == 1.0
    assert m.nd_score == pytest.approx(0.9)


def test_shift_1_5m():
    gt = scene()
    pred = {t: [dict(b, translation=(b['translation'][0] + 1.5, b['translation'][1], 0.0))
                for b in lst] for t, lst in gt.items()}
    m = evaluate(pred, gt, cfg())
    for c in CUSTOM:
        assert m.label_aps[c][0.5] == 0.0 and m.label_aps[c][1.0] == 0.0
        assert m.label_aps[c][2.0] == pytest.approx(1.0)
        assert m.label_tp_errors[c]['trans_err'] == pytest.approx(1.5)
    assert m.mean_ap == pytest.approx(0.5)


def test_strict_threshold():
    gt = {'s': [box(0, 10)]}
    m = evaluate({'s': [box(2.0, 10)]}, gt, cfg(dist_ths=(2.0,)))
    assert m.label_aps['meteor'][2.0] == 0.0


def test_missing_and_fp_and_absent_class():
    gt = {'s1': [box(10, 0), box(20, 0)]}
    m = evaluate({'s1': [box(10, 0)]}, gt, cfg())
    assert m.label_aps['meteor'][2.0] == pytest.approx(0.4 / 0.9)
    # platform has no GT: AP 0 and every TP error 1, still averaged (devkit).
    assert m.mean_dist_aps['platform'] == 0.0
    assert all(m.label_tp_errors['platform'][k] == 1.0 for k in TP_METRICS)
    assert m.mean_ap == pytest.approx(0.4 / 0.9 / 2)
    # FP(0.99) then 3 TPs: no precision envelope (devkit AP 0.517747).
    gt = {'s1': [box(0, 0), box(0, 10), box(0, 20)]}
    pred = {'s1': [box(30, 30, score=0.99), box(0, 0, score=0.9), box(0, 10, score=0.8),
                   box(0, 20, score=0.7)]}
    md = accumulate(gt, pred, 'meteor', 2.0)
    assert calc_ap(md, 0.1, 0.1) == pytest.approx(0.517747, abs=1e-6)


def test_range_and_num_pts_filter():
    gt = {'s': [box(49.99, 0), box(50.0, 0), box(5, 5, num_pts=0),
                box(1, 1, ego_translation=(60.0, 0.0, 0.0))]}
    m = evaluate({'s': []}, gt, cfg())
    assert m.filter_stats['gt']['range'] == 2 and m.filter_stats['gt']['num_pts'] == 1
    assert len(m.gt_boxes['s']) == 1


def test_yaw_period_and_ignore():
    gt = {'s': [box(0, 5, 'platform', yaw=0.3)]}
    pred = {'s': [box(0, 5, 'platform', yaw=0.3 + math.pi)]}
    m = evaluate(pred, gt, cfg())
    assert m.label_tp_errors['platform']['orient_err'] == pytest.approx(math.pi)
    m = evaluate(pred, gt, cfg(yaw_period_pi=('platform',)))
    assert m.label_tp_errors['platform']['orient_err'] == pytest.approx(0.0, abs=1e-9)
    m = evaluate(pred, gt, cfg(ignore_tp={'platform': ('vel_err',)}))
    assert math.isnan(m.label_tp_errors['platform']['vel_err'])


def test_devkit_nuscenes_exceptions():
    c = EvalConfig()
    assert c.yaw_period('barrier') == np.pi and c.yaw_period('car') == 2 * np.pi
    assert c.tp_ignored('traffic_cone', 'orient_err') and c.tp_ignored('barrier', 'vel_err')
    assert not c.tp_ignored('barrier', 'orient_err')
    assert len(c.class_names) == 10


def test_tie_break_later_box_first():
    gt = {'a': [box(0, 5)], 'b': [box(0, 5)]}
    # Same score: the later prediction (sample b) is processed first.
    pred = {'a': [box(0, 5.5, score=0.5)], 'b': [box(30, 30, score=0.5)]}
    md = accumulate(gt, pred, 'meteor', 2.0)
    # Order FP then TP: precision rises linearly from (0, 0) to (0.5, 0.5); TP first would
    # give precision 1 below recall 0.5.
    assert md.precision[25] == pytest.approx(0.25)


def test_elementary():
    assert quaternion_yaw(quat(0.7)) == pytest.approx(0.7)
    assert abs(angle_diff(0.1, 2 * np.pi - 0.1, 2 * np.pi)) == pytest.approx(0.2)
    assert abs(angle_diff(0.0, np.pi, np.pi)) == pytest.approx(0.0)
    np.testing.assert_allclose(cummean(np.array([1.0, np.nan, 3.0])), [1, 1, 2])
    np.testing.assert_array_equal(cummean(np.array([np.nan, np.nan])), [1, 1])
    md = MetricData.no_predictions()
    assert calc_ap(md, 0.1, 0.1) == 0.0 and calc_tp(md, 0.1, 'trans_err') == 1.0


def test_validation():
    with pytest.raises(ValueError):
        evaluate({'zz': []}, scene(), cfg())
    with pytest.raises(ValueError):
        EvalConfig(dist_ths=(0.5, 1.0), dist_th_tp=2.0)
    with pytest.raises(ValueError):
        EvalConfig(ignore_tp={'car': ('foo',)})
