"""Small synthetic batches for model tests and benchmarks (shared by test/ and bench/)."""
import numpy as np
import torch

# optical frame (z forward, x right, y down) -> LiDAR frame (x forward, y left, z up)
R_LIDAR_FROM_OPTICAL = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)


def camera_matrices(image_size, n_cams=1, height=0.3):
    """Forward-looking pinhole cameras; returns dict of (N, 4, 4) float32 matrices."""
    h, w = image_size
    f = 0.8 * w
    K = np.eye(4)
    K[:3, :3] = [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]
    out = {k: [] for k in ('camera_intrinsics', 'camera2lidar', 'lidar2camera', 'lidar2image',
                           'img_aug_matrix')}
    for i in range(n_cams):
        yaw = 2 * np.pi * i / max(n_cams, 1)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        c2l = np.eye(4)
        c2l[:3, :3] = rz @ R_LIDAR_FROM_OPTICAL
        c2l[:3, 3] = [0.2, 0.0, height]
        l2c = np.linalg.inv(c2l)
        out['camera_intrinsics'].append(K)
        out['camera2lidar'].append(c2l)
        out['lidar2camera'].append(l2c)
        out['lidar2image'].append(K @ l2c)
        out['img_aug_matrix'].append(np.eye(4))
    return {k: torch.tensor(np.stack(v), dtype=torch.float32) for k, v in out.items()}


def synthetic_batch(cfg, batch_size=1, n_points=3000, n_boxes=3, seed=0):
    """Return a random but well-formed batch for ``cfg`` (images, points, matrices, GT)."""
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.data.image_size
    n = len(cfg.data.cameras)
    pcr = cfg.voxelize.point_cloud_range
    mats = camera_matrices((h, w), n)
    batch = {'img': torch.randn(batch_size, n, 3, h, w, generator=g), 'points': [],
             'gt_boxes': [], 'gt_labels': [], 'metas': []}
    for k, v in mats.items():
        batch[k] = v.unsqueeze(0).repeat(batch_size, 1, 1, 1)
    batch['lidar_aug_matrix'] = torch.eye(4).unsqueeze(0).repeat(batch_size, 1, 1)
    for b in range(batch_size):
        pts = torch.rand(n_points, 5, generator=g)
        lo = torch.tensor(pcr[:3])
        hi = torch.tensor(pcr[3:])
        pts[:, :3] = lo + pts[:, :3] * (hi - lo) * 0.98
        pts[:, 4] = 0.0
        batch['points'].append(pts)
        boxes = torch.zeros(n_boxes, 9)
        boxes[:, 0] = torch.rand(n_boxes, generator=g) * (hi[0] - 8) + 4
        boxes[:, 1] = torch.rand(n_boxes, generator=g) * 10 - 5
        boxes[:, 2] = -1.0
        boxes[:, 3:6] = torch.tensor([1.0, 0.8, 0.6])
        boxes[:, 6] = torch.rand(n_boxes, generator=g) * 3.0
        batch['gt_boxes'].append(boxes)
        batch['gt_labels'].append(torch.randint(0, len(cfg.class_names), (n_boxes,),
                                                generator=g))
        batch['metas'].append({'sample_token': f's{b}', 'stamp_ns': 1000 + b})
    return batch


def wait_until(pred, timeout: float = 10.0, poll: float = 0.02) -> bool:
    """Poll ``pred()`` every ``poll`` s until it holds or ``timeout`` s pass (True if it held)."""
    import time
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())
