"""``tools/detection_scatter.py``: detection-to-rock distances from the planner bench's cache."""
import json
from pathlib import Path
import sys

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

import detection_scatter  # noqa: E402

from bench.hazard_map_planner import cache_path, CachedDetections  # noqa: E402
from scafusion_core.structures import Detections  # noqa: E402


def _bag(tmp_path, objects):
    bag = tmp_path / 'bags' / 'scene_000'
    bag.mkdir(parents=True)
    boxes = [{'instance_id': f'o{i}', 'class': c, 'center': [x, y, 0.1], 'size': [0.3] * 3,
              'yaw': 0.0} for i, (c, x, y) in enumerate(objects)]
    (bag / 'ground_truth.json').write_text(json.dumps(
        {'keyframes': [{'stamp_ns': 1_000_000_000, 'boxes': boxes}]}))
    return bag


def _cache(tmp_path, bag, ck, dets):
    """Record one frame of detections ``[(label, x, y, score)]`` at the keyframe's stamp,
    through the planner bench's own cache writer."""
    path = cache_path(str(tmp_path / 'cache'), str(bag), str(ck), ['threads:=1'])
    boxes = np.zeros((len(dets), 9), np.float32)
    boxes[:, 0] = [d[1] for d in dets]
    boxes[:, 1] = [d[2] for d in dets]
    frame = Detections(boxes, np.array([d[3] for d in dets], np.float32),
                       np.array([d[0] for d in dets], np.int64), ('meteor', 'platform'),
                       'lidar', 1_000_000_000 + 10_000_000)
    recorder = CachedDetections(lambda batch: [frame], path)
    recorder({})
    recorder.save()


def test_distances_go_to_the_nearest_object_of_the_class_within_the_radius(tmp_path):
    ck = tmp_path / 'c.safetensors'
    ck.write_bytes(b'w')
    bag = _bag(tmp_path, [('meteor', 10.0, 0.0), ('meteor', 10.0, 0.9), ('platform', 3.0, 3.0)])
    _cache(tmp_path, bag, ck, [
        (0, 10.2, 0.0, 0.2),     # 0.2 m from rock 0
        (0, 10.0, 0.5, 0.4),     # nearer rock 1 (0.4) than rock 0 (0.5)
        (0, 3.1, 3.0, 0.9),      # nearest object is the platform: not a rock's
        (0, 20.0, 0.0, 0.9),     # nothing within 1 m
        (0, 10.0, 0.1, 0.01),    # below --min-score
        (1, 10.0, 0.0, 0.9)])    # another class
    rows = detection_scatter.matches(str(bag), str(tmp_path / 'cache'), str(ck),
                                     ['threads:=1'], 'meteor', 0.05, 1.0)
    assert rows.shape == (2, 4)
    np.testing.assert_allclose(rows[:, 0], [0.2, 0.4], atol=1e-6)
    np.testing.assert_allclose(rows[:, 1], [0.2, 0.4], atol=1e-6)
    np.testing.assert_allclose(rows[:, 3], [0.9, 0.9], atol=1e-6)   # rock to rock


def test_a_bag_without_cached_detections_is_named(tmp_path):
    bag = _bag(tmp_path, [('meteor', 1.0, 0.0)])
    ck = tmp_path / 'c.safetensors'
    ck.write_bytes(b'w')
    with pytest.raises(SystemExit, match='no cached detections'):
        detection_scatter.matches(str(bag), str(tmp_path / 'cache'), str(ck), ['threads:=1'],
                                  'meteor', 0.05, 1.0)
