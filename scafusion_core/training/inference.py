"""Run a SCAFusion model over a dataset split and write nuScenes results (global frame).

The results dict is the nuScenes detection-results format read by
:mod:`scafusion_core.eval.loaders`::

    {'meta': {...}, 'results': {sample_token: [box, ...]}}

with each box in the GLOBAL frame, like the GT that ``loaders.NuScenesGT`` reads from the
``sample_annotation`` table: ``translation`` (3,) gravity centre, ``size`` ``[w, l, h]``,
``rotation`` quaternion ``[w, x, y, z]``, ``velocity`` ``[vx, vy]`` (global), ``detection_name``,
``detection_score``, ``attribute_name`` (from
:func:`~scafusion_core.data.categories.default_attribute`) and ``ego_translation`` (box
centre minus the ego position of the sample's LiDAR key frame).

The model returns LiDAR-frame boxes ``[x, y, z, l, w, h, yaw, vx, vy]``; they go to the global
frame with ``lidar2global = ego2global @ lidar2ego`` of the LiDAR key frame, in float64 from the
dataset tables (:meth:`NuScenesDataset.get_raw`), the inverse of the path
``NuScenesDataset.load_boxes`` takes for GT.
"""
import contextlib
import sys
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from scafusion_core.data import augment
from scafusion_core.data import geometry as geo
from scafusion_core.data.categories import default_attribute
from scafusion_core.data.collate import collate
from scafusion_core.data.nuscenes import NuScenesDataset

# Image augmentation rotation range (degrees) of BEVFusion's ImageAug3D (train).
IMAGE_ROT_LIM = (-5.4, 5.4)


def build_dataset(cfg, dataroot: str, version: str, split: Optional[str] = None,
                  train: bool = False, seed: int = 0) -> NuScenesDataset:
    """Return the dataset reader configured by ``cfg.data`` (cameras, image size, sweeps)."""
    d = cfg.data
    image_aug = augment.ImageAugConfig(final_dim=tuple(d.image_size),
                                       resize_lim=tuple(d.resize_lim_train),
                                       rot_lim=IMAGE_ROT_LIM, rand_flip=True,
                                       test_resize=d.resize_test)
    lidar_aug = augment.LidarAugConfig(rot_lim=tuple(d.rot_lim), scale_lim=tuple(d.scale_lim),
                                       trans_std=d.trans_std)
    return NuScenesDataset(dataroot, version, split=split, cameras=list(d.cameras),
                           sweeps=d.sweeps, train=train, class_names=cfg.class_names,
                           image_aug=image_aug, lidar_aug=lidar_aug,
                           point_cloud_range=d.point_cloud_range, seed=seed,
                           yaw_period_pi=tuple(d.yaw_period_pi))


def to_device(batch, device):
    """Move every tensor of a (nested) batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def lidar_boxes_to_global(boxes: np.ndarray, lidar2global: np.ndarray) -> Dict[str, np.ndarray]:
    """Move LiDAR-frame boxes ``(K, 9)`` to the global frame.

    Returns ``translation (K, 3)``, ``size (K, 3)`` ``[w, l, h]``, ``rotation (K, 4)``
    ``[w, x, y, z]`` and ``velocity (K, 2)``.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    t = np.asarray(lidar2global, dtype=np.float64)
    rot = t[:3, :3]
    centre = boxes[:, :3] @ rot.T + t[:3, 3]
    vel = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], 1) @ rot.T
    quats = np.zeros((len(boxes), 4))
    for i, yaw in enumerate(boxes[:, 6]):
        c, s = np.cos(yaw), np.sin(yaw)
        quats[i] = geo.rot_to_quat(rot @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    size = boxes[:, [4, 3, 5]]
    return {'translation': centre, 'size': size, 'rotation': quats, 'velocity': vel[:, :2]}


def detections_to_results(det, lidar2global: np.ndarray, ego_xyz, score_threshold: float = 0.0
                          ) -> List[dict]:
    """One :class:`Detections` (LiDAR frame) -> list of results-format boxes (global frame)."""
    g = lidar_boxes_to_global(det.boxes, lidar2global)
    ego = np.asarray(ego_xyz, dtype=np.float64)
    out = []
    for i in range(len(det.boxes)):
        score = float(det.scores[i])
        if score < score_threshold:
            continue
        tr = g['translation'][i]
        out.append({
            'translation': [float(v) for v in tr],
            'size': [float(v) for v in g['size'][i]],
            'rotation': [float(v) for v in g['rotation'][i]],
            'velocity': [float(v) for v in g['velocity'][i]],
            'detection_name': det.class_names[int(det.labels[i])],
            'detection_score': score,
            'attribute_name': default_attribute(
                det.class_names[int(det.labels[i])],
                float(np.hypot(*g['velocity'][i][:2]))),
            'ego_translation': [float(tr[k] - ego[k]) for k in range(3)],
        })
    return out


def sample_poses(dataset: NuScenesDataset, index: int):
    """``(lidar2global (4, 4), ego_xyz (3,))`` of sample ``index`` in float64."""
    raw = dataset.get_raw(index)
    ego2global = np.asarray(raw['ego2global'], dtype=np.float64)
    return ego2global @ np.asarray(raw['lidar2ego'], dtype=np.float64), ego2global[:3, 3]


def run_inference(model, dataset: NuScenesDataset, batch_size: int = 1, device: str = 'cpu',
                  num_workers: int = 0, progress: bool = True, score_threshold: float = 0.0,
                  meta: Optional[dict] = None, amp: bool = False) -> dict:
    """Detect every sample of ``dataset`` (test-time pipeline); return the results dict.

    ``amp``: run the forward under ``torch.autocast`` float16 (CUDA only).
    """
    if amp and not str(device).startswith('cuda'):
        raise ValueError('amp (mixed precision) needs a CUDA device')
    was_training = model.training
    model.eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False,
                                         num_workers=num_workers, collate_fn=collate)
    index = {tok: i for i, tok in enumerate(dataset.tokens)}
    results: Dict[str, List[dict]] = {}
    t0 = time.time()
    done = 0
    autocast = torch.autocast('cuda', dtype=torch.float16, enabled=amp) if amp else \
        contextlib.nullcontext()
    with torch.inference_mode(), autocast:
        for batch in loader:
            dets = model(to_device(batch, device))
            for det, m in zip(dets, batch['metas']):
                tok = m['sample_token']
                l2g, ego = sample_poses(dataset, index[tok])
                results[tok] = detections_to_results(det, l2g, ego, score_threshold)
            done += len(dets)
            if progress:
                rate = done / max(time.time() - t0, 1e-9)
                print(f'\rinference {done}/{len(dataset)} ({rate:.2f} samples/s)', end='',
                      file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    model.train(was_training)
    info = {'use_camera': True, 'use_lidar': True, 'use_radar': False, 'use_map': False,
            'use_external': False}
    info.update(meta or {})
    return {'meta': info, 'results': results}
