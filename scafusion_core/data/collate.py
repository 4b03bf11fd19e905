"""The one batch assembler: ``collate(items) -> batch`` in the format of docs/INTERFACES.md.

Items are per-sample dicts of numpy arrays / tensors: from
:class:`scafusion_core.data.nuscenes.NuScenesDataset` (training, eval) and from the node's
:class:`scafusion_ros.batch.BatchBuilder` (node, replay, benchmark), which builds the same
item from live sensor data (:mod:`scafusion_core.data.frames`) and assembles it here. An item
holds ``cameras`` (names), ``images`` ``(N, 3, H, W)`` (optional), the per-camera matrices
``(N, 4, 4)`` of :data:`CAMERA_MATRICES` (absent ones: identity), ``camera_mask`` ``(N,)``,
``points`` ``(P, 5)``, optional ``lidar_aug_matrix`` / ``lidar2ego`` / ``ego2global`` (4, 4)
(default identity), ``gt_boxes`` ``(M, 9)`` / ``gt_labels`` / ``gt_camera_visible`` (default
none; the last defaults to all True) and the meta keys
of :data:`META_KEYS`. When items carry different camera sets (a camera skipped in one
sample), the batch uses the union of camera names in first-seen order; a missing camera gets
a zero image, identity matrices and ``camera_mask = 0``.
"""
import numpy as np
import torch

CAMERA_MATRICES = ('camera_intrinsics', 'camera2ego', 'camera2lidar', 'lidar2camera',
                   'lidar2image', 'img_aug_matrix')
META_KEYS = ('sample_token', 'timestamp', 'scene_name', 'cameras', 'gt_names', 'lidar_path',
             'image_paths', 'frame_id', 'stamp_ns')


def _t(x, dtype=torch.float32):
    if isinstance(x, torch.Tensor):
        return x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def collate(items):
    """Stack a list of items into one batch dict (see module docstring)."""
    names = []
    for it in items:
        for c in it['cameras']:
            if c not in names:
                names.append(c)
    b, n = len(items), len(names)
    batch = {}
    imgs = [it.get('images') for it in items]
    have_img = all(im is not None for im in imgs)
    if have_img:
        hw = next((im.shape[-2:] for im in imgs if im.shape[0] > 0), (0, 0))
        img = torch.zeros(b, n, 3, *hw)
    mats = {k: torch.eye(4).repeat(b, n, 1, 1) for k in CAMERA_MATRICES}
    mask = torch.zeros(b, n)
    for i, it in enumerate(items):
        for j, cam in enumerate(it['cameras']):
            k = names.index(cam)
            mask[i, k] = float(np.asarray(it.get('camera_mask', np.ones(len(it['cameras']))))[j])
            if have_img:
                img[i, k] = _t(imgs[i][j])
            for key in CAMERA_MATRICES:
                if key in it:
                    mats[key][i, k] = _t(it[key][j])
    if have_img:
        batch['img'] = img
    batch.update(mats)
    batch['camera_mask'] = mask
    batch['points'] = [_t(it['points']) for it in items]
    for key in ('lidar_aug_matrix', 'lidar2ego', 'ego2global'):
        batch[key] = torch.stack([_t(it.get(key, np.eye(4))) for it in items])
    batch['gt_boxes'] = [_t(it.get('gt_boxes', np.zeros((0, 9)))).reshape(-1, 9)
                         for it in items]
    batch['gt_labels'] = [_t(it.get('gt_labels', np.zeros(0)), torch.int64).reshape(-1)
                          for it in items]
    batch['gt_camera_visible'] = [
        _t(it['gt_camera_visible'], torch.bool).reshape(-1) if 'gt_camera_visible' in it
        else torch.ones(len(gb), dtype=torch.bool) for it, gb in zip(items, batch['gt_boxes'])]
    batch['metas'] = [dict({k: it[k] for k in META_KEYS if k in it}, batch_cameras=list(names))
                      for it in items]
    return batch


def to_device(batch, device):
    """Move every tensor of a (nested) batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch
