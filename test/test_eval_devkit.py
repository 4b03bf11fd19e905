"""Compare scafusion_core.eval.metrics with the official nuscenes-devkit on hand-made cases.

The devkit lives in a separate environment (``.venv-devkit``: nuscenes-devkit + numpy<2); its
``filter_eval_boxes`` / ``accumulate`` / ``calc_ap`` / ``calc_tp`` / ``DetectionMetrics`` run
in a subprocess without a database (class names patched in place, ``yaw_diff`` wrapped for
pi-periodic custom classes, NaN overrides applied like ``--ignore-tp``).
"""
import json
import math
import os
import subprocess

import numpy as np
import pytest

from scafusion_core.eval.metrics import EvalConfig, evaluate, TP_METRICS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEVKIT_PY = os.path.join(ROOT, '.venv-devkit', 'bin', 'python')

DEVKIT_SCRIPT = r'''
import json, sys
import numpy as np
import nuscenes.eval.detection.constants as C
import nuscenes.eval.detection.algo as algo
import nuscenes.eval.detection.evaluate as ev_mod
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import filter_eval_boxes
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
from nuscenes.eval.detection.evaluate import DetectionEval

NUSC_NAMES = list(C.DETECTION_NAMES)
STATE = {'cls': None, 'pi': set()}
orig_acc, orig_yaw = ev_mod.accumulate, algo.yaw_diff

def acc(gt, pred, class_name, *a, **k):
    STATE['cls'] = class_name
    return orig_acc(gt, pred, class_name, *a, **k)

def yaw(gt_box, box, period=2 * np.pi):
    if STATE['cls'] in STATE['pi']:
        period = np.pi
    return orig_yaw(gt_box, box, period=period)

ev_mod.accumulate, algo.yaw_diff = acc, yaw

class Stub:
    def get(self, table, token):
        return {'anns': []}

def boxes(d, is_gt):
    eb = EvalBoxes()
    for tok, lst in d.items():
        out = []
        for b in lst:
            out.append(DetectionBox(
                sample_token=tok, translation=tuple(b['translation']), size=tuple(b['size']),
                rotation=tuple(b['rotation']), velocity=tuple(b['velocity']),
                ego_translation=tuple(b.get('ego_translation', b['translation'])),
                num_pts=int(b.get('num_pts', -1)), detection_name=b['detection_name'],
                detection_score=-1.0 if is_gt else float(b['detection_score']),
                attribute_name=b.get('attribute_name', '')))
        eb.add_boxes(tok, out)
    return eb

results = []
for case in json.load(open(sys.argv[1])):
    names = list(case['class_range'])
    C.DETECTION_NAMES[:] = names
    for a in case.get('attributes', []):
        if a not in C.ATTRIBUTE_NAMES:
            C.ATTRIBUTE_NAMES.append(a)
    STATE['pi'] = set(case.get('yaw_pi', []))
    cfg = DetectionConfig(case['class_range'], 'center_distance', case['dist_ths'], 2.0,
                          0.1, 0.1, 500, 5)
    gt, pred = boxes(case['gt'], True), boxes(case['pred'], False)
    gt = filter_eval_boxes(Stub(), gt, cfg.class_range)
    pred = filter_eval_boxes(Stub(), pred, cfg.class_range)
    ev = DetectionEval.__new__(DetectionEval)
    ev.cfg, ev.gt_boxes, ev.pred_boxes, ev.verbose = cfg, gt, pred, False
    metrics, md_list = ev.evaluate()
    for c, ms in case.get('nan_tp', {}).items():
        for m in ms:
            metrics.add_label_tp(c, m, np.nan)
    s = metrics.serialize()
    s['md'] = {'%s|%r' % k: v.serialize() for k, v in md_list.md.items()}
    results.append(s)
    C.DETECTION_NAMES[:] = NUSC_NAMES
json.dump(results, open(sys.argv[2], 'w'))
'''


def quat(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def box(x, y, name, score=0.5, yaw=0.0, size=(2.0, 4.0, 1.5), vel=(0.0, 0.0), attr='',
        **extra):
    b = dict(translation=(float(x), float(y), 0.5), size=size, rotation=quat(yaw),
             velocity=vel, detection_name=name, detection_score=float(score),
             attribute_name=attr)
    b.update(extra)
    return b


NUSC = dict(EvalConfig().class_range)
CUSTOM = {'meteor': 50.0, 'platform': 40.0}


def _cases():
    cases = []

    def add(name, gt, pred, class_range=NUSC, **kw):
        cases.append(dict(name=name, gt=gt, pred=pred, class_range=class_range,
                          dist_ths=[0.5, 1.0, 2.0, 4.0], **kw))

    base = {'s1': [box(10, 0, 'car', attr='vehicle.moving', vel=(1.0, 0.0)),
                   box(-5, 8, 'pedestrian', size=(0.6, 0.7, 1.8), attr='pedestrian.standing'),
                   box(3, -12, 'barrier', size=(2.0, 0.5, 1.0), yaw=0.3),
                   box(6, 6, 'traffic_cone', size=(0.4, 0.4, 0.8))],
            's2': [box(20, 3, 'car', attr='vehicle.parked'),
                   box(30, -4, 'truck', size=(2.5, 8.0, 3.0), attr='vehicle.moving')]}
    perfect = {t: [dict(b, detection_score=0.9) for b in lst] for t, lst in base.items()}
    add('perfect', base, perfect)
    shifted = {t: [dict(b, translation=(b['translation'][0] + 0.7, b['translation'][1], 0.5))
                   for b in lst] for t, lst in perfect.items()}
    add('shift_0.7', base, shifted)
    shifted = {t: [dict(b, translation=(b['translation'][0] + 1.5, b['translation'][1], 0.5))
                   for b in lst] for t, lst in perfect.items()}
    add('shift_1.5', base, shifted)
    add('missing', base, {'s1': perfect['s1'][:2], 's2': []})
    fps = {'s1': perfect['s1'] + [box(40, 0, 'car', 0.95), box(0, 30, 'car', 0.1)],
           's2': perfect['s2'] + [box(21, 3, 'car', 0.99)]}
    add('false_positives', base, fps)
    yaws = {t: [dict(b, rotation=quat(2.5), attribute_name='vehicle.stopped') for b in lst]
            for t, lst in perfect.items()}
    add('wrong_yaw_attr', base, yaws)
    tie_gt = {'a': [box(0, 5, 'car')], 'b': [box(0, 5, 'car'), box(5, 5, 'car')]}
    tie_pred = {'a': [box(0, 5.2, 'car', 0.5), box(9, 9, 'car', 0.5)],
                'b': [box(0, 5.4, 'car', 0.5), box(0, 5.1, 'car', 0.5), box(5, 5.3, 'car', 0.7)]}
    add('ties', tie_gt, tie_pred)
    add('absent_classes', {'s1': [box(10, 0, 'car')]}, {'s1': [box(10.3, 0, 'car', 0.8)]})
    rng_gt = {'s1': [box(49.9, 0, 'car'), box(0, 50.0, 'car'), box(29, 0, 'barrier'),
                     box(31, 0, 'barrier'), box(5, 5, 'car', num_pts=0),
                     box(8, 8, 'car', num_pts=3, ego_translation=(60.0, 0.0, 0.0))]}
    rng_pred = {'s1': [dict(b, detection_score=0.6) for b in rng_gt['s1']]
                + [box(45, 30, 'car', 0.9)]}
    add('range_filter', rng_gt, rng_pred)
    cgt = {'s1': [box(10, 0, 'meteor', size=(1.0, 1.0, 1.0)),
                  box(-20, 5, 'platform', size=(3.0, 6.0, 0.5), yaw=0.2)],
           's2': [box(15, 15, 'meteor', size=(1.0, 1.2, 0.9), vel=(0.5, 0.5)),
                  box(35, -10, 'platform', size=(3.0, 6.0, 0.5), yaw=1.0)]}
    cpred = {'s1': [box(10.3, 0.1, 'meteor', 0.8, size=(1.1, 0.9, 1.0)),
                    box(-20.2, 5, 'platform', 0.7, yaw=0.2 + math.pi, size=(3.0, 5.0, 0.5))],
             's2': [box(15, 16.2, 'meteor', 0.6, size=(1.0, 1.2, 0.9), vel=(0.0, 0.5)),
                    box(35, -10, 'platform', 0.9, yaw=-1.0, size=(3.0, 6.0, 0.5)),
                    box(0, 0, 'meteor', 0.95)]}
    add('custom', cgt, cpred, CUSTOM)
    add('custom_pi_nan', cgt, cpred, CUSTOM, yaw_pi=['platform'],
        nan_tp={'meteor': ['attr_err'], 'platform': ['attr_err', 'vel_err']})
    add('custom_absent', {'s1': cgt['s1'][:1], 's2': cgt['s2'][:1]},
        {'s1': cpred['s1'], 's2': cpred['s2']}, CUSTOM)
    rng = np.random.default_rng(0)
    names = ['car', 'pedestrian', 'barrier', 'bicycle']
    attrs = {'car': ['vehicle.moving', 'vehicle.parked'], 'pedestrian': ['pedestrian.moving', ''],
             'barrier': [''], 'bicycle': ['cycle.with_rider', 'cycle.without_rider']}
    gt, pred = {}, {}
    for s in range(12):
        tok = f'r{s:02d}'
        gt[tok], pred[tok] = [], []
        for _ in range(rng.integers(0, 9)):
            n = names[rng.integers(len(names))]
            g = box(*rng.uniform(-45, 45, 2), n, yaw=rng.uniform(-3, 3),
                    size=tuple(rng.uniform(0.5, 4, 3)), vel=tuple(rng.normal(0, 2, 2)),
                    attr=attrs[n][rng.integers(len(attrs[n]))])
            gt[tok].append(g)
            if rng.random() < 0.8:
                t = g['translation']
                vel = (float('nan'), float('nan')) if rng.random() < 0.1 else \
                    tuple(np.add(g['velocity'], rng.normal(0, 1, 2)))
                pred[tok].append(box(t[0] + rng.normal(0, 1), t[1] + rng.normal(0, 1), n,
                                     round(rng.uniform(0.05, 1), 1),
                                     yaw=rng.uniform(-3, 3), vel=vel,
                                     size=tuple(np.abs(np.add(g['size'], rng.normal(0, .3, 3)))
                                                + 0.1),
                                     attr=attrs[n][rng.integers(len(attrs[n]))]))
        for _ in range(rng.integers(0, 4)):
            pred[tok].append(box(*rng.uniform(-45, 45, 2), names[rng.integers(4)],
                                 round(rng.uniform(0.05, 1), 1)))
    add('random', gt, pred, {n: NUSC[n] for n in names})
    return cases


def _ours(case):
    cfg = EvalConfig(class_range=case['class_range'], dist_ths=tuple(case['dist_ths']),
                     yaw_period_pi=tuple(case.get('yaw_pi', ())),
                     ignore_tp={c: tuple(m) for c, m in case.get('nan_tp', {}).items()})
    return evaluate(case['pred'], case['gt'], cfg)


def _close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    ok = ~np.isnan(a)
    assert np.allclose(a[ok], b[ok], rtol=0, atol=1e-9), f'{what}: {a} vs {b}'


def devkit_python() -> str:
    """Return the devkit env's python; skip only when that optional env or its devkit is absent.

    The comparison needs an external env (``.venv-devkit``: nuscenes-devkit and numpy<2; it
    cannot share ours). Absent env, or an env where ``import nuscenes`` itself fails: skip,
    saying so. Anything else (the devkit script crashing, a module missing from our side)
    fails the test.
    """
    if not os.path.exists(DEVKIT_PY):
        pytest.skip(f'devkit env absent ({DEVKIT_PY}): create .venv-devkit with '
                    'nuscenes-devkit and numpy<2 to run the comparison')
    probe = subprocess.run([DEVKIT_PY, '-c', 'import nuscenes.eval.detection.algo'],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0 and "No module named 'nuscenes'" in probe.stderr:
        pytest.skip(f'nuscenes-devkit is not installed in {DEVKIT_PY}')
    assert probe.returncode == 0, f'devkit env broken: {probe.stderr}'
    return DEVKIT_PY


@pytest.fixture(scope='module')
def devkit_results(tmp_path_factory):
    python = devkit_python()
    tmp = tmp_path_factory.mktemp('devkit')
    cases = _cases()
    (tmp / 'cases.json').write_text(json.dumps(cases))
    (tmp / 'run.py').write_text(DEVKIT_SCRIPT)
    proc = subprocess.run([python, str(tmp / 'run.py'), str(tmp / 'cases.json'),
                           str(tmp / 'out.json')], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, MPLBACKEND='Agg', MPLCONFIGDIR=str(tmp)))
    assert proc.returncode == 0, proc.stderr
    return cases, json.loads((tmp / 'out.json').read_text())


@pytest.mark.parametrize('index', range(len(_cases())))
def test_matches_devkit(devkit_results, index):
    cases, results = devkit_results
    case, ref = cases[index], results[index]
    ours = _ours(case)
    name = case['name']
    _close(ours.mean_ap, ref['mean_ap'], f'{name} mean_ap')
    _close(ours.nd_score, ref['nd_score'], f'{name} nd_score')
    for m in TP_METRICS:
        _close(ours.tp_errors[m], ref['tp_errors'][m], f'{name} tp_errors {m}')
    for c in case['class_range']:
        for d in case['dist_ths']:
            _close(ours.label_aps[c][d], ref['label_aps'][c][str(float(d))],
                   f'{name} AP {c}@{d}')
            md_ref = ref['md'][f'{c}|{float(d)!r}']
            for key, val in ours.md[(c, d)].serialize().items():
                _close(val, md_ref[key], f'{name} curve {key} {c}@{d}')
        for m in TP_METRICS:
            _close(ours.label_tp_errors[c][m], ref['label_tp_errors'][c][m],
                   f'{name} {m} {c}')
