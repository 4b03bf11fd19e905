"""Per-object modality dropout: camera-seen boxes lose their LiDAR points, nothing else does."""
import numpy as np
import pytest

from scafusion_core.data.augment import drop_object_points


def _scene():
    rng = np.random.default_rng(0)
    bg = np.c_[rng.uniform(-20, 20, (500, 3)), np.zeros((500, 2))]
    boxes = np.array([[5.0, 0, 0, 1, 1, 1, 0.3, 0, 0],
                      [-5.0, 3, 0, 1, 1, 1, 0.0, 0, 0]])
    rocks = [np.c_[b[:3] + rng.uniform(-0.4, 0.4, (40, 3)), np.ones((40, 2))] for b in boxes]
    return np.concatenate([bg] + rocks).astype(np.float32), boxes


def test_only_camera_seen_boxes_lose_points():
    pts, boxes = _scene()
    out = drop_object_points(pts, boxes, np.array([True, False]), 1.0, np.random.default_rng(1))
    from scafusion_core.geometry import points_in_box
    assert points_in_box(out, boxes[0, :3], boxes[0, 3:6], boxes[0, 6]).sum() == 0
    assert points_in_box(out, boxes[1, :3], boxes[1, 3:6], boxes[1, 6]).sum() == 40
    assert 40 <= len(pts) - len(out) <= 50          # the rock's points, plus the margin's
    assert out.dtype == pts.dtype and out.shape[1] == 5


def test_probability_zero_or_no_box_keeps_everything():
    pts, boxes = _scene()
    rng = np.random.default_rng(2)
    assert drop_object_points(pts, boxes, np.array([True, True]), 0.0, rng) is pts
    assert drop_object_points(pts, np.zeros((0, 9)), np.zeros(0, bool), 1.0, rng) is pts


def test_rate_follows_probability():
    pts, boxes = _scene()
    rng = np.random.default_rng(3)
    dropped = [len(drop_object_points(pts, boxes[:1], np.array([True]), 0.3, rng)) < len(pts)
               for _ in range(400)]
    assert np.mean(dropped) == pytest.approx(0.3, abs=0.07)


def test_dataset_rejects_bad_probability(tmp_path):
    from scafusion_core.data.nuscenes import NuScenesDataset
    with pytest.raises(ValueError, match='object_point_dropout'):
        NuScenesDataset(tmp_path, 'v1.0-x', object_point_dropout=1.5)
