"""The model on the real nuScenes key frame (scene-0061): LiDAR depth image and a full forward.

The projection is checked against an independent numpy projection of the same points; the
full ``nuscenes``-preset forward (eval, batch 1, the six real cameras, 34,688 real points)
must run on CPU and fit in 12 GB.
"""
import json
from pathlib import Path
import resource
import time

import cv2
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2] / 'shared' / 'realdata' / 'nuscenes_scene0061_sample'
pytestmark = pytest.mark.skipif(not (ROOT / 'annotation' / 'sample.json').exists(),
                                reason='../shared/realdata/nuscenes_scene0061_sample absent')
CAMERAS = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK', 'CAM_BACK_LEFT',
           'CAM_BACK_RIGHT')


def _item():
    from scafusion_core.data.augment import ImageAugConfig
    from scafusion_core.data.nuscenes import NuScenesDataset
    ds = NuScenesDataset(ROOT, 'annotation', cameras=['CAM_FRONT'],
                         image_aug=ImageAugConfig(test_resize=0.48))
    return ds[0]


def test_lidar_depth_image_in_cam_front_matches_numpy_projection():
    from scafusion_core.data.collate import collate
    from scafusion_core.models.vtransform import DepthLSSConfig, DepthLSSTransform
    item = _item()
    batch = collate([item])
    vt = DepthLSSTransform(DepthLSSConfig())
    depth = vt.depth_image(batch['points'], batch['lidar2image'], batch['img_aug_matrix'],
                           batch['lidar_aug_matrix'])[0, 0, 0].numpy()
    # independent projection (float64): lidar2image, divide by clamped z, image aug
    pts = item['points'][:, :3].astype(np.float64)
    l2i, aug = item['lidar2image'][0], item['img_aug_matrix'][0]
    cam = pts @ l2i[:3, :3].T + l2i[:3, 3]
    z = np.clip(cam[:, 2], 1e-5, 1e5)
    uv = np.stack([cam[:, 0] / z, cam[:, 1] / z, z], 1) @ aug[:3, :3].T + aug[:3, 3]
    h, w = 256, 704
    on = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    idx = np.nonzero(on)[0]
    expect = np.zeros((h, w))
    for i in idx:  # ascending index: the last point on a pixel wins
        expect[int(uv[i, 1]), int(uv[i, 0])] = z[i]
    n_pix = int((expect > 0).sum())
    assert 1500 < on.sum() < 15000, on.sum()  # ~1/6 of a 34,688-point sweep in front
    # float32 (model) vs float64 (here) may put a point on the next pixel at a pixel edge
    assert abs(int((depth > 0).sum()) - n_pix) <= 3
    same = np.isclose(depth, expect, rtol=1e-5, atol=1e-4)
    assert (~same).sum() <= max(4, n_pix // 500), (~same).sum()
    assert depth[depth > 0].min() > 0.5 and depth.max() < 120.0  # metres, in front


def _quat_rot(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(row):
    m = np.eye(4)
    m[:3, :3] = _quat_rot(row['rotation'])
    m[:3, 3] = row['translation']
    return m


def six_camera_batch():
    """The real frame with all six cameras.

    The tables hold sample_data for CAM_FRONT only; the other five cameras' calibration is
    the ``calibrated_sensor`` group (12 rows, same log) that holds this frame's LIDAR_TOP and
    CAM_FRONT rows. Ego motion between the camera and LiDAR timestamps (< 45 ms) is ignored
    for those five.
    """
    from scafusion_core.data.augment import augment_image, ImageAugConfig, normalize_image
    from scafusion_core.data.collate import collate
    item = _item()
    cs = json.loads((ROOT / 'annotation' / 'calibrated_sensor.json').read_text())
    sensors = {r['token']: r['channel'] for r in json.loads(
        (ROOT / 'annotation' / 'sensor.json').read_text())}
    front = next(i for i, r in enumerate(cs) if r['token'] == '1d31c729b073425e8e0202c5c6e66ee1')
    group = cs[front - 6:front + 6]
    by_channel = {sensors[r['sensor_token']]: r for r in group}
    lidar2ego = _pose(by_channel['LIDAR_TOP'])
    aug_cfg = ImageAugConfig(test_resize=0.48)
    mats = {k: [] for k in ('camera_intrinsics', 'camera2lidar', 'lidar2camera', 'lidar2image',
                            'img_aug_matrix')}
    imgs = []
    for cam in CAMERAS:
        path = next((ROOT / 'data' / cam).glob('*.jpg'))
        img, m = augment_image(cv2.imread(str(path))[..., ::-1], aug_cfg, False, None)
        imgs.append(normalize_image(img))
        if cam == 'CAM_FRONT':  # the dataset's exact chain (ego poses included)
            vals = [item[k][0] for k in mats if k != 'img_aug_matrix']
        else:
            k4 = np.eye(4)
            k4[:3, :3] = by_channel[cam]['camera_intrinsic']
            c2l = np.linalg.inv(lidar2ego) @ _pose(by_channel[cam])
            l2c = np.linalg.inv(c2l)
            vals = [k4, c2l, l2c, k4 @ l2c]
        for k, v in zip(mats, vals + [m]):
            mats[k].append(v)
        mats.setdefault('camera2ego', []).append(
            item['camera2ego'][0] if cam == 'CAM_FRONT' else _pose(by_channel[cam]))
    item = dict(item, cameras=list(CAMERAS), images=torch.stack(imgs),
                camera_mask=np.ones(6, np.float32), **{k: np.stack(v) for k, v in mats.items()})
    return collate([item])


def _rss_kib(field):
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith(field + ':'):
                return int(line.split()[1])
    return None


@pytest.mark.slow
def test_full_nuscenes_forward_on_real_frame():
    from scafusion_core.config import nuscenes
    from scafusion_core.model import SCAFusion
    batch = six_camera_batch()
    assert batch['img'].shape == (1, 6, 3, 256, 704) and batch['points'][0].shape[0] == 34688
    torch.manual_seed(0)
    model = SCAFusion(nuscenes(), build_training_branches=False).eval()
    try:  # peak RSS of the forward alone (Linux): reset VmHWM to the current RSS
        with open('/proc/self/clear_refs', 'w') as f:
            f.write('5')
    except OSError:
        pass
    t0 = time.perf_counter()
    with torch.no_grad():
        dets = model(batch)
    seconds = time.perf_counter() - t0
    peak_kib = _rss_kib('VmHWM') or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f'nuscenes real-frame forward: {seconds:.1f} s, peak RSS {peak_kib / 2**20:.2f} GiB')
    assert len(dets) == 1 and dets[0].boxes.shape == (200, 9)
    assert np.isfinite(dets[0].boxes).all() and np.isfinite(dets[0].scores).all()
    assert not dets[0].degraded
    assert peak_kib < 12 * 2**20, peak_kib
    assert seconds < 240, seconds
