"""Reader for nuScenes-format dataroots (real nuScenes and ``scafusion bag2nus`` output).

Reads ``<dataroot>/<version>/*.json`` directly (no devkit) and yields one dict per key frame
with what BEVFusion's ``NuScenesDataset.get_data_info`` + pipeline provide:

- ``points`` ``(P, 5)`` float32 ``[x, y, z, intensity, time_lag]`` in the key LiDAR frame:
  the key sweep (time lag 0) plus up to ``sweeps`` previous LiDAR sweeps (walking
  ``sample_data.prev``, none older than ``max_sweep_age``: the node's rule,
  :func:`~scafusion_core.data.frames.sweep_admitted`), each moved by ego motion (sweep lidar
  -> ego -> global -> key ego -> key lidar), points within ``remove_close`` of the sensor
  dropped (``LoadPointsFromMultiSweeps``). :func:`scafusion_core.data.dataset.build_dataset`
  takes the three from the model's input spec.
- ``images`` ``(N, 3, H, W)`` float32 (image aug + ImageNet normalisation), ``cameras`` (names
  in order; a configured camera missing from a sample is skipped with a warning),
  ``camera_mask`` ``(N,)``.
- Per camera ``(N, 4, 4)``: ``camera_intrinsics``, ``camera2ego``, ``camera2lidar`` (includes
  the ego motion between the camera and LiDAR stamps, as BEVFusion's ``sensor2lidar``),
  ``lidar2camera``, ``lidar2image`` (= K @ lidar2camera), ``img_aug_matrix``. Per sample
  ``(4, 4)``: ``lidar2ego``, ``ego2global``, ``lidar_aug_matrix``.
- ``gt_boxes`` ``(M, 9)`` ``[x, y, z, l, w, h, yaw, vx, vy]`` in the LiDAR frame (gravity
  centre, REP-103 yaw, velocity from the annotation prev/next chain as the devkit's
  ``box_velocity``, NaN -> 0), ``gt_names``, ``gt_labels`` (index into ``class_names``; other
  classes dropped). nuScenes category names map to the 10 detection classes.
"""
import json
import os
from pathlib import Path
import warnings

import cv2
import numpy as np
import torch

from scafusion_core.data import augment
from scafusion_core.data.gt_filter import GTFilter
from scafusion_core.data import frames
from scafusion_core import geometry as geo
from scafusion_core.data.categories import (CATEGORY_TO_DETECTION, NUSCENES_CAMERAS,
                                            NUSCENES_CLASSES)


def detection_name(category):
    """Return the detection class of a nuScenes category (other names map to themselves)."""
    return CATEGORY_TO_DETECTION.get(category, category)


def _load_table(vdir, name, required=True):
    p = vdir / f'{name}.json'
    if not p.exists():
        if required:
            raise FileNotFoundError(p)
        return []
    return json.loads(p.read_text())


class NuScenesDataset(torch.utils.data.Dataset):
    """Key frames of a nuScenes-format dataroot as BEVFusion-style dicts (module docstring).

    ``split``: None / ``'all'`` = every sample; otherwise a key of ``<version>/splits.json``
    (``{split: [scene names]}``). ``cameras``: channel names in order (None = every camera
    channel of the dataset, nuScenes order first). ``sweeps``: previous LiDAR sweeps merged
    into each key frame. ``train``: random image / LiDAR augmentation, point shuffle,
    deterministic for a given ``seed``, ``set_epoch`` and index. ``class_names``: None = the
    10 nuScenes classes if the categories are nuScenes ones, else the category table's names.
    ``point_cloud_range``: ``[x0, y0, z0, x1, y1, z1]`` filter for points and boxes (BEV
    centre). ``image_aug`` / ``lidar_aug``: :class:`augment.ImageAugConfig` /
    :class:`augment.LidarAugConfig`. ``load_images=False`` skips decoding images.
    ``remove_close`` (m) and ``max_sweep_age`` (s, None = no limit): the past-sweep rules.
    ``object_point_dropout``: training only, the probability that a camera-seen GT box loses
    its LiDAR points (:func:`~scafusion_core.data.augment.drop_object_points`).
    """

    def __init__(self, dataroot, version, split=None, cameras=None, sweeps=0, train=False,
                 class_names=None, image_aug=None, lidar_aug=None, point_cloud_range=None,
                 load_images=True, seed=0, filter_empty_gt=True, remove_close=1.0,
                 yaw_period_pi=(), gt_filter=None, max_sweep_age=None,
                 object_point_dropout=0.0):
        self.root = Path(dataroot)
        vdir = self.root / version
        self.version = version
        self.sweeps = int(sweeps)
        self.train = bool(train)
        self.image_aug = image_aug or augment.ImageAugConfig()
        self.lidar_aug = lidar_aug or augment.LidarAugConfig()
        self.pcr = None if point_cloud_range is None else np.asarray(point_cloud_range, float)
        self.load_images = load_images
        self.seed = int(seed)
        self.epoch = 0
        # which GT boxes are targets (data/gt_filter.py); filter_empty_gt=False keeps all
        if gt_filter is None:
            gt_filter = GTFilter('lidar' if filter_empty_gt else 'all')
        self.gt_filter = gt_filter if filter_empty_gt else GTFilter('all')
        self.remove_close = remove_close
        self.max_sweep_age = None if max_sweep_age is None else float(max_sweep_age)
        self.yaw_period_pi = tuple(yaw_period_pi)
        if not 0.0 <= float(object_point_dropout) <= 1.0:
            raise ValueError(f'object_point_dropout must be in [0, 1], got {object_point_dropout}')
        self.object_point_dropout = float(object_point_dropout)
        tab = {n: _load_table(vdir, n) for n in (
            'sample', 'sample_data', 'ego_pose', 'calibrated_sensor', 'sensor', 'scene',
            'sample_annotation', 'instance', 'category')}
        self.sample = {r['token']: r for r in tab['sample']}
        self.sample_data = {r['token']: r for r in tab['sample_data']}
        self.ego_pose = {r['token']: r for r in tab['ego_pose']}
        self.calib = {r['token']: r for r in tab['calibrated_sensor']}
        self.sensor = {r['token']: r for r in tab['sensor']}
        self.scene = {r['token']: r for r in tab['scene']}
        self.ann = {r['token']: r for r in tab['sample_annotation']}
        self.instance = {r['token']: r for r in tab['instance']}
        self.category = {r['token']: r for r in tab['category']}
        self.key_sd = {}
        for sd in tab['sample_data']:
            if sd['is_key_frame']:
                self.key_sd.setdefault(sd['sample_token'], {})[self._channel(sd)] = sd
        self.sample_anns = {}
        for a in tab['sample_annotation']:
            self.sample_anns.setdefault(a['sample_token'], []).append(a)
        if class_names is None:
            cats = [c['name'] for c in tab['category']]
            if any(c in CATEGORY_TO_DETECTION for c in cats):
                class_names = NUSCENES_CLASSES
            else:
                class_names = tuple(dict.fromkeys(cats))
        self.class_names = tuple(class_names)
        if cameras is None:
            chans = {self._channel(sd) for sd in tab['sample_data']
                     if self._modality(sd) == 'camera'}
            cameras = [c for c in NUSCENES_CAMERAS if c in chans] + \
                sorted(chans - set(NUSCENES_CAMERAS))
        self.cameras = list(cameras)
        scenes = None
        if split not in (None, 'all'):
            splits_path = vdir / 'splits.json'
            if not splits_path.exists():
                raise ValueError(f'split {split!r} asked for but {splits_path} does not exist')
            splits = json.loads(splits_path.read_text())
            if split not in splits:
                raise ValueError(f'unknown split {split!r}; splits.json has {sorted(splits)}')
            scenes = set(splits[split])
        order = {s['token']: i for i, s in enumerate(tab['scene'])}
        keep = [s for s in tab['sample'] if scenes is None or (
            s['scene_token'] in self.scene and self.scene[s['scene_token']]['name'] in scenes)]
        keep.sort(key=lambda s: (order.get(s['scene_token'], -1), s['timestamp']))
        self.tokens = [s['token'] for s in keep]
        splits_path = vdir / 'splits.json'
        self.splits = json.loads(splits_path.read_text()) if splits_path.exists() else {}

    def scenes_read(self):
        """Return the scene records (``scene.json`` rows) of the samples this reader yields."""
        used = {self.sample[t]['scene_token'] for t in self.tokens}
        return [self.scene[k] for k in sorted(used) if k in self.scene]

    # ----------------------------------------------------------------- table helpers
    def _channel(self, sd):
        if 'channel' in sd:
            return sd['channel']
        return self.sensor[self.calib[sd['calibrated_sensor_token']]['sensor_token']]['channel']

    def _modality(self, sd):
        if 'sensor_modality' in sd:
            return sd['sensor_modality']
        return self.sensor[self.calib[sd['calibrated_sensor_token']]['sensor_token']]['modality']

    def _sensor2ego(self, sd):
        cs = self.calib[sd['calibrated_sensor_token']]
        return geo.transform_matrix(cs['translation'], cs['rotation'])

    def _ego2global(self, sd):
        ep = self.ego_pose[sd['ego_pose_token']]
        return geo.transform_matrix(ep['translation'], ep['rotation'])

    def _sensor2global(self, sd):
        return self._ego2global(sd) @ self._sensor2ego(sd)

    def __len__(self):
        return len(self.tokens)

    def set_epoch(self, epoch):
        """Change the augmentation stream (train) for a new epoch."""
        self.epoch = int(epoch)

    # ----------------------------------------------------------------- points
    def _load_points(self, sd):
        pts = np.fromfile(self.root / sd['filename'], dtype=np.float32).reshape(-1, 5)
        return pts

    def load_points(self, lidar_sd):
        """Key sweep + ``self.sweeps`` previous sweeps in the key LiDAR frame ``(P, 5)``.

        Merged by :func:`~scafusion_core.data.frames.merge_sweeps` (the node's code).
        """
        key = self._load_points(lidar_sd)
        ego_key, t_key = self._ego2global(lidar_sd), self._sensor2ego(lidar_sd)
        past = []
        sd = lidar_sd
        for _ in range(self.sweeps):
            prev = sd.get('prev', '')
            if not prev or prev not in self.sample_data:
                break
            sd = self.sample_data[prev]
            if not (self.root / sd['filename']).exists() or not frames.sweep_admitted(
                    lidar_sd['timestamp'] * 1000, sd['timestamp'] * 1000, self.max_sweep_age):
                break
            t = frames.sensor_to_sensor(ego_key, t_key, self._ego2global(sd),
                                        self._sensor2ego(sd))
            past.append((frames.lag_seconds(lidar_sd['timestamp'] * 1000, sd['timestamp'] * 1000),
                         self._load_points(sd), t))
        return frames.merge_sweeps(key, past, self.remove_close)

    # ----------------------------------------------------------------- annotations
    def _category_name(self, ann):
        inst = self.instance.get(ann['instance_token'])
        if inst is not None and inst['category_token'] in self.category:
            return self.category[inst['category_token']]['name']
        return ann.get('category_name', '')

    def box_velocity(self, ann, max_time_diff=1.5):
        """Global-frame velocity (3,) from the prev/next chain, as the devkit (NaN if none)."""
        prev = self.ann.get(ann['prev']) if ann.get('prev') else None
        nxt = self.ann.get(ann['next']) if ann.get('next') else None
        if prev is None and nxt is None:
            return np.full(3, np.nan)
        first = prev if prev is not None else ann
        last = nxt if nxt is not None else ann
        dt = 1e-6 * (self.sample[last['sample_token']]['timestamp']
                     - self.sample[first['sample_token']]['timestamp'])
        if prev is not None and nxt is not None:
            max_time_diff *= 2
        if dt > max_time_diff or dt <= 0:
            return np.full(3, np.nan)
        return (np.asarray(last['translation']) - np.asarray(first['translation'])) / dt

    def load_boxes(self, sample_token, lidar_sd):
        """GT ``(M, 9)`` in the LiDAR frame, names, labels, camera flags ``(M,)`` ``(M,)``.

        ``camera_seen`` (:meth:`GTFilter.camera_seen`) says which boxes some camera shows;
        the training reader's object point dropout reads it. ``camera_visible`` is the same
        where the annotation records visible pixels and True where it does not (nothing is
        known then); the image-plane targets of ``--stage image`` read it.
        """
        glob2lidar = geo.inv_transform(self._sensor2global(lidar_sd))
        boxes, names, camera_seen, camera_visible = [], [], [], []
        for a in self.sample_anns.get(sample_token, []):
            name = detection_name(self._category_name(a))
            if name not in self.class_names:
                continue
            if not self.gt_filter.keep(a):
                continue
            camera_seen.append(self.gt_filter.camera_seen(a))
            camera_visible.append(camera_seen[-1] or 'camera_visible_pixels' not in a)
            c = glob2lidar[:3, :3] @ np.asarray(a['translation']) + glob2lidar[:3, 3]
            r = glob2lidar[:3, :3] @ geo.quat_to_rot(a['rotation'])
            v = glob2lidar[:3, :3] @ np.nan_to_num(self.box_velocity(a), nan=0.0)
            w, length, h = a['size']
            boxes.append([*c, length, w, h, geo.rot_to_yaw(r), v[0], v[1]])
            names.append(name)
        boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 9)
        labels = np.array([self.class_names.index(n) for n in names], dtype=np.int64)
        return (boxes, names, labels, np.asarray(camera_seen, bool),
                np.asarray(camera_visible, bool))

    # ----------------------------------------------------------------- item
    def _rng(self, index):
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def get_raw(self, index):
        """Item before any augmentation (test-time geometry, no image decoding)."""
        tok = self.tokens[index]
        sample = self.sample[tok]
        sds = self.key_sd.get(tok, {})
        lidar_sd = sds.get('LIDAR_TOP') or next(
            (sd for sd in sds.values() if self._modality(sd) == 'lidar'), None)
        if lidar_sd is None:
            raise KeyError(f'sample {tok} has no LiDAR key frame')
        lidar2ego = self._sensor2ego(lidar_sd)
        ego2global = self._ego2global(lidar_sd)
        cams, mats = [], {k: [] for k in ('camera_intrinsics', 'camera2ego', 'camera2lidar',
                                          'lidar2camera', 'lidar2image')}
        cam_sds = []
        for cam in self.cameras:
            sd = sds.get(cam)
            if sd is None or not (self.root / sd['filename']).exists():
                warnings.warn(f'sample {tok}: camera {cam} missing; skipped', stacklevel=2)
                continue
            c2l = frames.sensor_to_sensor(ego2global, lidar2ego, self._ego2global(sd),
                                          self._sensor2ego(sd))
            m = frames.camera_matrices(
                self.calib[sd['calibrated_sensor_token']]['camera_intrinsic'], c2l)
            cams.append(cam)
            cam_sds.append(sd)
            mats['camera2ego'].append(self._sensor2ego(sd))
            for k in frames.CAMERA_MATRIX_KEYS:
                mats[k].append(m[k])
        boxes, names, labels, camera_seen, camera_visible = self.load_boxes(tok, lidar_sd)
        scene = self.scene.get(sample['scene_token'], {})
        item = {'sample_token': tok, 'timestamp': sample['timestamp'],
                'scene_name': scene.get('name', ''), 'lidar_path': str(
                    self.root / lidar_sd['filename']),
                'image_paths': [str(self.root / sd['filename']) for sd in cam_sds],
                'cameras': cams, 'lidar2ego': lidar2ego, 'ego2global': ego2global,
                'gt_boxes': boxes, 'gt_names': names, 'gt_labels': labels,
                'gt_camera_seen': camera_seen, 'gt_camera_visible': camera_visible,
                '_lidar_sd': lidar_sd}
        for k, v in mats.items():
            item[k] = np.asarray(v, dtype=np.float64).reshape(-1, 4, 4)
        return item

    def __getitem__(self, index):
        item = self.get_raw(index)
        rng = self._rng(index) if self.train else None
        points = self.load_points(item.pop('_lidar_sd'))
        camera_seen = item.pop('gt_camera_seen')
        aug_m = []
        imgs = []
        for path in item['image_paths']:
            bgr = cv2.imread(path, cv2.IMREAD_COLOR)
            if bgr is None:
                raise OSError(f'cannot read {path}')
            if self.load_images:
                img, m = frames.camera_image(np.ascontiguousarray(bgr[..., ::-1]),
                                             self.image_aug, self.train, rng)
                imgs.append(img)
            else:
                h, w = bgr.shape[:2]
                m = frames.image_aug_matrix_only(w, h, self.image_aug, self.train, rng)
            aug_m.append(m)
        item['img_aug_matrix'] = np.asarray(aug_m, dtype=np.float64).reshape(-1, 4, 4)
        fh, fw = self.image_aug.final_dim
        item['images'] = torch.stack(imgs) if imgs else torch.zeros(0, 3, fh, fw)
        boxes = item['gt_boxes']
        lidar_m = np.eye(4)
        if self.train and self.object_point_dropout > 0:
            points = augment.drop_object_points(points, boxes, camera_seen,
                                                self.object_point_dropout, rng)
        if self.train:
            points, boxes, lidar_m, _ = augment.augment_lidar(points, boxes, self.lidar_aug, rng)
        keep = np.ones(len(boxes), bool)
        if self.pcr is not None:
            points = points[augment.range_mask_points(points, self.pcr)]
            keep = augment.range_mask_boxes(boxes, self.pcr)
        item['points'] = np.ascontiguousarray(points, dtype=np.float32)
        item['gt_names'] = [n for n, k in zip(item['gt_names'], keep) if k]
        boxes = np.asarray(boxes, dtype=np.float64)[keep].reshape(-1, 9)
        if self.yaw_period_pi:
            half_turn = np.array([n in self.yaw_period_pi for n in item['gt_names']], bool)
            boxes = augment.canonical_yaw(boxes, half_turn)
        item['gt_boxes'] = boxes.astype(np.float32)
        item['gt_labels'] = item['gt_labels'][keep]
        item['gt_camera_visible'] = item['gt_camera_visible'][keep]
        item['lidar_aug_matrix'] = lidar_m
        item['camera_mask'] = np.ones(len(item['cameras']), dtype=np.float32)
        return item


def find_version(dataroot):
    """Name of the table folder under ``dataroot`` (the one holding ``sample.json``)."""
    for name in sorted(os.listdir(dataroot)):
        if (Path(dataroot) / name / 'sample.json').exists():
            return name
    raise FileNotFoundError(f'no <version>/sample.json under {dataroot}')
