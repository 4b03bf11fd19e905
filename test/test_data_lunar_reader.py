"""NuScenesDataset on a converted fixture bag: train-mode determinism and matrix consistency."""
import numpy as np
import pytest
import torch

from scafusion_core.data import augment
from scafusion_ros import bag2nus
from scafusion_core.data.collate import collate
from scafusion_core.data.nuscenes import NuScenesDataset
from test_bag2nus_fixture import make_bag


@pytest.fixture(scope='module')
def root(tmp_path_factory):
    d = tmp_path_factory.mktemp('lunar')
    make_bag(d / 'bag', n_scans=11)
    return bag2nus.convert([d / 'bag'], d / 'ds')


def _ds(root, **kw):
    kw.setdefault('image_aug', augment.ImageAugConfig(final_dim=(32, 48), resize_lim=(0.8, 1.0),
                                                      rot_lim=(-10, 10)))
    return NuScenesDataset(root, 'v1.0-lunar', sweeps=1, **kw)


def test_train_aug_deterministic_and_consistent(root):
    pcr = [-30, -30, -3, 30, 30, 3]
    test_item = _ds(root)[1]
    a, b = _ds(root, train=True, seed=3)[1], _ds(root, train=True, seed=3)[1]
    c = _ds(root, train=True, seed=4)[1]
    for k in ('points', 'gt_boxes', 'lidar_aug_matrix', 'img_aug_matrix'):
        np.testing.assert_array_equal(a[k], b[k])
    assert torch.equal(a['images'], b['images'])
    assert not np.array_equal(a['lidar_aug_matrix'], c['lidar_aug_matrix'])
    m = a['lidar_aug_matrix']
    ref = test_item['points'][:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    got = a['points'][:, :3].astype(np.float64)
    np.testing.assert_allclose(np.sort(got, 0), np.sort(ref, 0), atol=1e-4)
    np.testing.assert_allclose(a['gt_boxes'], augment.transform_boxes(test_item['gt_boxes'], m),
                               atol=1e-4)
    d = _ds(root, train=True, seed=3, point_cloud_range=pcr)
    d.set_epoch(1)
    e = d[1]
    assert not np.array_equal(e['lidar_aug_matrix'], a['lidar_aug_matrix'])
    assert np.all(augment.range_mask_points(e['points'], pcr))
    batch = collate([e, d[0]])
    assert batch['img'].shape == (2, 1, 3, 32, 48)
    assert batch['camera_mask'].tolist() == [[1.0], [1.0]]


def test_class_filter_and_split(root):
    ds = _ds(root, class_names=['platform'], split='train')
    assert len(ds) in (0, 3)
    ds = _ds(root, class_names=['platform'])
    item = ds[0]
    assert item['gt_names'] == ['platform'] and item['gt_labels'].tolist() == [0]
    with pytest.raises(ValueError):
        _ds(root, split='nope')


def test_yaw_period_pi_canonicalises_configured_classes(root):
    plain = _ds(root, train=True, seed=5)
    canon = _ds(root, train=True, seed=5, yaw_period_pi=('platform',))
    seen = 0
    for i in range(len(plain)):
        a, b = plain[i], canon[i]
        assert a['gt_names'] == b['gt_names']
        half = np.array([n == 'platform' for n in a['gt_names']], bool)
        np.testing.assert_array_equal(a['gt_boxes'][~half], b['gt_boxes'][~half])
        if half.any():
            y0, y1 = a['gt_boxes'][half, 6].astype(np.float64), b['gt_boxes'][half, 6]
            assert np.all((y1 >= -np.pi / 2 - 1e-6) & (y1 < np.pi / 2 + 1e-6))
            np.testing.assert_allclose(np.sin(y1 - y0), 0.0, atol=1e-5)
            seen += int(np.any(np.abs(y1 - y0) > 1.0))
    assert seen > 0, 'the fixture never needed a half turn; the test proves nothing'
