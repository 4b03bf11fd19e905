"""Augmentation: determinism under a seed and consistency of the recorded matrices."""
import numpy as np
import pytest
import torch

from scafusion_core.data import augment
from scafusion_core.data.collate import collate


def _boxes():
    return np.array([[5.0, 2.0, 0.5, 2.0, 1.0, 1.5, 0.3, 1.0, -0.5],
                     [-8.0, 10.0, -0.2, 4.0, 3.0, 2.0, -2.0, 0.0, 0.0]])


def test_lidar_aug_matrix_matches_points_and_boxes():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 5)).astype(np.float32)
    cfg = augment.LidarAugConfig()
    for seed in range(8):
        out, boxes, m, perm = augment.augment_lidar(pts, _boxes(), cfg,
                                                    np.random.default_rng(seed))
        ref = pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        np.testing.assert_allclose(out[:, :3], ref[perm], atol=1e-4)
        np.testing.assert_array_equal(out[:, 3:], pts[perm, 3:])
        np.testing.assert_allclose(boxes[:, :3], _boxes()[:, :3] @ m[:3, :3].T + m[:3, 3],
                                   atol=1e-9)
        # box corners / heading transform like points
        for b0, b1 in zip(_boxes(), boxes):
            tip0 = b0[:3] + 0.5 * b0[3] * np.array([np.cos(b0[6]), np.sin(b0[6]), 0])
            tip1 = b1[:3] + 0.5 * b1[3] * np.array([np.cos(b1[6]), np.sin(b1[6]), 0])
            np.testing.assert_allclose(tip1, m[:3, :3] @ tip0 + m[:3, 3], atol=1e-9)
            np.testing.assert_allclose(b1[7:9], (m[:3, :3] @ [b0[7], b0[8], 0])[:2], atol=1e-9)


def test_lidar_aug_deterministic():
    pts = np.random.default_rng(1).uniform(-5, 5, (100, 5)).astype(np.float32)
    cfg = augment.LidarAugConfig()
    a = augment.augment_lidar(pts, _boxes(), cfg, np.random.default_rng(42))
    b = augment.augment_lidar(pts, _boxes(), cfg, np.random.default_rng(42))
    c = augment.augment_lidar(pts, _boxes(), cfg, np.random.default_rng(43))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[2], c[2])


@pytest.mark.parametrize('train,seed', [(False, 0), (True, 0), (True, 1), (True, 2), (True, 3)])
def test_image_aug_matrix_maps_pixels(train, seed):
    h, w = 450, 800
    cfg = augment.ImageAugConfig(final_dim=(128, 352), rot_lim=(-20, 20))
    rng = np.random.default_rng(seed)
    pts = [(400, 300), (250, 350), (600, 380)]
    img = np.zeros((h, w, 3), np.uint8)
    for u, v in pts:
        img[v - 6:v + 7, u - 6:u + 7] = 255
    out, m = augment.augment_image(img, cfg, train=train, rng=rng)
    assert out.shape == (128, 352, 3)
    for u, v in pts:
        uu, vv = m[:2, :2] @ [u, v] + m[:2, 3]
        if not (4 <= uu < 348 and 4 <= vv < 124):
            continue
        win = out[int(vv) - 4:int(vv) + 5, int(uu) - 4:int(uu) + 5, 0]
        assert win.max() > 100, (train, seed, u, v)
        ys, xs = np.nonzero(out[..., 0] > 60)
        near = (np.abs(xs - uu) < 8) & (np.abs(ys - vv) < 8)
        assert abs(xs[near].mean() - uu) < 1.5 and abs(ys[near].mean() - vv) < 1.5


def test_image_aug_deterministic_and_normalize():
    img = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    cfg = augment.ImageAugConfig(final_dim=(32, 64))
    a = augment.augment_image(img, cfg, True, np.random.default_rng(5))
    b = augment.augment_image(img, cfg, True, np.random.default_rng(5))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    x = augment.normalize_image(np.full((4, 4, 3), 255, np.uint8))
    assert x.shape == (3, 4, 4) and x.dtype == torch.float32
    np.testing.assert_allclose(x[:, 0, 0].numpy(), (1 - np.array(augment.IMAGENET_MEAN))
                               / np.array(augment.IMAGENET_STD), rtol=1e-6)


def _item(cams, n_pts=10):
    n = len(cams)
    return {'sample_token': 't', 'timestamp': 0, 'cameras': cams,
            'images': torch.ones(n, 3, 8, 16), 'camera_mask': np.ones(n, np.float32),
            **{k: np.tile(np.eye(4) * 2, (n, 1, 1)) for k in (
                'camera_intrinsics', 'camera2ego', 'camera2lidar', 'lidar2camera',
                'lidar2image', 'img_aug_matrix')},
            'lidar_aug_matrix': np.eye(4), 'lidar2ego': np.eye(4),
            'points': np.zeros((n_pts, 5), np.float32), 'gt_boxes': np.zeros((2, 9), np.float32),
            'gt_labels': np.array([0, 1]), 'gt_names': ['a', 'b']}


def test_collate_pads_missing_cameras():
    batch = collate([_item(['CAM_FRONT', 'CAM_BACK']), _item(['CAM_FRONT'], 4)])
    assert batch['img'].shape == (2, 2, 3, 8, 16) and batch['img'].dtype == torch.float32
    assert batch['camera_mask'].tolist() == [[1, 1], [1, 0]]
    assert batch['lidar2image'].shape == (2, 2, 4, 4)
    assert torch.equal(batch['lidar2image'][1, 1], torch.eye(4))
    assert batch['img'][1, 1].abs().sum() == 0
    assert batch['lidar_aug_matrix'].shape == (2, 4, 4)
    assert [p.shape[0] for p in batch['points']] == [10, 4]
    assert batch['gt_labels'][0].dtype == torch.int64
    assert batch['metas'][1]['sample_token'] == 't'


def test_canonical_yaw_wraps_half_turn_classes_only():
    yaws = np.array([-np.pi, -2.0, -np.pi / 2, 0.3, np.pi / 2, 2.9, np.pi - 1e-9])
    boxes = np.zeros((len(yaws), 9))
    boxes[:, 6] = yaws
    boxes[:, 7:] = [1.0, -0.5]
    half = np.array([True, True, True, True, True, True, False])
    out = augment.canonical_yaw(boxes, half)
    y = out[half, 6]
    assert np.all(y >= -np.pi / 2) and np.all(y < np.pi / 2)
    # same box up to a half turn: the heading line is unchanged
    d = np.abs(np.sin(y - yaws[half]))
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    np.testing.assert_allclose(out[half, 6], [0.0, np.pi - 2.0, -np.pi / 2, 0.3, -np.pi / 2,
                                              2.9 - np.pi], atol=1e-12)
    assert out[~half, 6] == yaws[~half]            # not configured: untouched
    np.testing.assert_array_equal(out[:, [0, 1, 2, 3, 4, 5, 7, 8]],
                                  boxes[:, [0, 1, 2, 3, 4, 5, 7, 8]])
    assert boxes[0, 6] == -np.pi                   # input not modified


def test_lunar_presets_canonicalise_both_classes():
    from scafusion_core.config import get_preset
    for name in ('lunar', 'lunar-lite'):
        assert set(get_preset(name).data.yaw_period_pi) == {'meteor', 'platform'}
    assert get_preset('nuscenes').data.yaw_period_pi == ()
