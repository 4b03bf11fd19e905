"""tools/circle_nms_results.py: neighbours within the radius go, other classes stay."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location('circle_nms_results',
                                                  ROOT / 'tools' / 'circle_nms_results.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _box(x, score, name='meteor'):
    return {'translation': [x, 0.0, 0.0], 'detection_score': score, 'detection_name': name}


def test_suppresses_lower_scored_neighbours_only():
    tool = _tool()
    res = {'a': [_box(0.0, 0.9), _box(0.3, 0.8), _box(1.0, 0.7), _box(0.1, 0.5, 'platform')]}
    assert tool.apply(res, {'meteor': 0.5}) == 1
    assert [(b['translation'][0], b['detection_name']) for b in res['a']] == [
        (0.0, 'meteor'), (1.0, 'meteor'), (0.1, 'platform')]
