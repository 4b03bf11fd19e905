"""Bag2nuS, the dataset half: sensor recordings -> a nuScenes-format dataset (ROS-free).

``scafusion bag2nus`` (:mod:`scafusion_ros.bag2nus`) reads each bag with the node's message
adapters into a :class:`BagRecording` (plain numpy: decoded points, encoded images (the
bag's JPEG bytes, or lossless PNG of raw images), odometry poses, extrinsics, intrinsics);
:func:`convert` writes the recordings, with the sidecar ``BAG/ground_truth.json``
(keyframes = LiDAR scan stamps, boxes), as a dataroot. This module imports nothing from ROS,
:mod:`msg_adapters` or :mod:`scafusion_ros`: messages are decoded
once, on the ROS side, by the code the node runs.

Output (``DATAROOT``):

- ``<version>/*.json``: the 13 nuScenes tables. One bag = one log = one scene. Every
  LiDAR scan and image becomes a ``sample_data`` (keyframes under ``samples/``, the rest under
  ``sweeps/``), each with its own ``ego_pose`` interpolated from odometry (lerp + slerp) at
  the message's header stamp. Timestamps are integer microseconds, quaternions ``[w,x,y,z]``,
  sizes ``[w, l, h]``; annotations are in the global (odometry) frame. Camera files are
  ``.jpg`` (a bag's JPEG CompressedImage bytes, as recorded) or ``.png`` (raw images, stored
  losslessly: the dataset reader decodes the pixels the node got), by :func:`image_format`.
- ``<version>/splits.json``: ``{split name: [scene names]}``. A scene goes to
  ``--split`` if given; otherwise to ``lunar_benchmark`` if its seed (``ground_truth.json``
  key ``seed`` or ``seed<N>`` in the bag name) is a benchmark seed (see ``benchmark.py``),
  else to ``<prefix>_val`` for 1 in 5 scenes (by a hash of the scene name) and
  ``<prefix>_train`` for the rest; the prefix is ``lunar`` for a ``v1.0-lunar*`` version,
  else ``--split-prefix`` (default: the version without ``v1.0-``). The lists
  ``train``/``val`` alias them. ``log.vehicle`` / ``log.location`` are ``--vehicle`` /
  ``--location`` (default ``lunar-rover`` / ``lunar-south-pole`` for a lunar version, else
  ``rover`` / ``unknown``).
- ``maps/lunar_blank.png``: the blank map mask the devkit requires.

Tokens are uuid5 hashes of the bag name and the record's key, so converting the same bags
twice gives byte-identical files. The conversion writes into a hidden temporary folder next
to ``DATAROOT`` and renames it at the end: an interrupted run leaves no dataset behind.
"""
from dataclasses import dataclass, field
import hashlib
import json
import os
from pathlib import Path
import re
import shutil
import sys
from typing import List
import uuid

import cv2
import numpy as np

from scafusion_core.data import benchmark
from scafusion_core.data import frames
from scafusion_core import geometry as geo
from scafusion_core.data.categories import MOVING_SPEED  # GT attribute threshold (m/s)

LIDAR_CHANNEL = 'LIDAR_TOP'
CAMERA_CHANNEL = 'CAM_FRONT'
_NS = uuid.UUID('6f1c3b52-5d0e-4c1e-9a57-2f7f1e0a5c11')


def token(*parts) -> str:
    """Deterministic 32-hex token of ``parts``."""
    return uuid.uuid5(_NS, '/'.join(str(p) for p in parts)).hex


def channel_of(camera_name: str) -> str:
    """Return the nuScenes channel of a camera name: ``front_left`` -> ``CAM_FRONT_LEFT``."""
    up = re.sub(r'[^A-Za-z0-9]+', '_', str(camera_name)).strip('_').upper()
    return up if up.startswith('CAM') else f'CAM_{up}'


VISIBILITY_LEVELS = ((0.4, '1'), (0.6, '2'), (0.8, '3'), (1.01, '4'))  # nuScenes v0-40 ...


def visibility_token(fraction: float) -> str:
    """Return the nuScenes ``visibility`` token of a visible fraction in [0, 1].

    Levels: '1' (0-40 %), '2' (40-60 %), '3' (60-80 %), '4' (80-100 %).
    """
    for hi, tok in VISIBILITY_LEVELS:
        if fraction < hi:
            return tok
    return VISIBILITY_LEVELS[-1][1]


def sensor_visibility(box: dict, channels: List[str]) -> dict:
    """Return the per-sensor visibility fields of one annotation, from a recording's GT box.

    The simulator's GT names its cameras by frame (``camera_visible_pixels: {frame: n}``); a
    single camera maps to the bag's single camera channel, otherwise a frame maps to
    :func:`channel_of` of it. Returns ``{}`` for boxes without the fields (older bags), so
    they convert as before. The extra keys (documented in ``docs/INTERFACES.md``) are
    ``num_lidar_pts_sweeps`` (key sweep first, then each past sweep, newest first),
    ``camera_visible_pixels`` and ``camera_visible_fraction`` (per channel); the official
    devkit ignores them and reads ``visibility_token`` (the best camera's fraction).
    """
    out = {}
    if 'num_lidar_pts_sweeps' in box:
        out['num_lidar_pts_sweeps'] = [int(n) for n in box['num_lidar_pts_sweeps']]
    px, frac = box.get('camera_visible_pixels'), box.get('camera_visible_fraction', {})
    if px is None:
        return out

    def chan(name):
        if len(px) == 1 and len(channels) == 1:
            return channels[0]
        return channel_of(name)
    out['camera_visible_pixels'] = {chan(k): int(v) for k, v in px.items()}
    out['camera_visible_fraction'] = {chan(k): float(frac.get(k, 0.0)) for k in px}
    if out['camera_visible_fraction']:
        out['visibility_token'] = visibility_token(max(out['camera_visible_fraction'].values()))
    return out


def image_format(data: bytes) -> str:
    """``'jpg'`` or ``'png'`` of encoded image bytes (by their signature); ValueError else."""
    head = bytes(data[:8])
    if head[:2] == b'\xff\xd8':
        return 'jpg'
    if head == b'\x89PNG\r\n\x1a\n':
        return 'png'
    raise ValueError(f'camera image is neither JPEG nor PNG (starts {head!r})')


@dataclass
class CameraRecording:
    """One camera of a bag: channel, pinhole ``K`` (3, 3), ``T_base_camera`` (4, 4), images.

    ``images``: ``[(stamp_ns, encoded bytes (JPEG or PNG), width, height)]`` sorted by stamp.
    """

    channel: str
    K: np.ndarray
    T_base_camera: np.ndarray
    images: List[tuple]


@dataclass
class BagRecording:
    """What a bag holds for the dataset, decoded (see :mod:`scafusion_ros.bag2nus`).

    ``odom``: ``[(stamp_ns, translation (3,), quaternion [w, x, y, z])]`` sorted (the ego
    poses ``odom <- base``; one identity sample when the bag has no odometry). ``scans``:
    ``[(stamp_ns, points (N, 5) float32 [x, y, z, intensity, ring])]`` sorted.
    ``T_base_lidar`` (4, 4). ``cameras``: the cameras with images.
    """

    odom: List[tuple]
    scans: List[tuple]
    T_base_lidar: np.ndarray
    cameras: List[CameraRecording] = field(default_factory=list)


def _scene_seed(bag_name, gt):
    if 'seed' in gt:
        return int(gt['seed'])
    m = re.search(r'seed[_-]?(\d+)', bag_name)
    return int(m.group(1)) if m else None


def default_split(scene_name, seed, prefix='lunar'):
    """Return the split a scene goes to without ``--split`` (module docstring: seed, hash)."""
    return _default_split(scene_name, seed, prefix)


def split_for(scene_name, seed, prefix='lunar', split=None, source='') -> str:
    """Return the split of a scene: ``split`` if given, else by seed (held out) or name hash.

    An explicit ``split`` may not move a held-out seed out of its held-out split
    (:class:`~scafusion_core.data.benchmark.HeldOutError`).
    """
    by_seed = _default_split(scene_name, seed, prefix)
    if split and benchmark.is_held_out_seed(seed) and split != by_seed:
        raise benchmark.HeldOutError(f'{source or scene_name}: seed {seed} is held out '
                                     f'({by_seed}); --split {split} would put it elsewhere: '
                                     'drop --split for held-out seeds')
    return split or by_seed


def _default_split(scene_name, seed, prefix='lunar'):
    if seed is not None and benchmark.is_benchmark_seed(seed):
        return benchmark.BENCHMARK_SPLIT
    if seed is not None and int(seed) in benchmark.CHECK_SEEDS:
        return benchmark.CHECK_SPLIT
    if seed is not None and int(seed) in benchmark.HAZARD_SEEDS:
        return benchmark.HAZARD_SPLIT
    if seed is not None and int(seed) in benchmark.HAZARD_CHECK_SEEDS:
        return benchmark.HAZARD_CHECK_SPLIT
    if seed is not None and int(seed) in benchmark.PLANNER_SEEDS:
        return benchmark.PLANNER_SPLIT
    h = int(hashlib.sha1(scene_name.encode()).hexdigest(), 16)
    return f'{prefix}_val' if h % 5 == 0 else f'{prefix}_train'


def naming(version, split_prefix=None, vehicle=None, location=None):
    """``(split prefix, vehicle, location)``: lunar names for a lunar version only."""
    lunar = 'lunar' in str(version).lower()
    prefix = split_prefix or ('lunar' if lunar else re.sub(
        r'[^A-Za-z0-9_]+', '_', str(version).removeprefix('v1.0-')).strip('_') or 'data')
    return (prefix, vehicle or ('lunar-rover' if lunar else 'rover'),
            location or ('lunar-south-pole' if lunar else 'unknown'))


class _Tables:
    NAMES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
             'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')

    def __init__(self):
        self.t = {n: [] for n in self.NAMES}


def _link(records):
    for i, r in enumerate(records):
        r['prev'] = records[i - 1]['token'] if i > 0 else ''
        r['next'] = records[i + 1]['token'] if i + 1 < len(records) else ''


def convert_bag(path, scene_name, tables, root, classes_acc, bag: BagRecording,
                names=None):
    """Append one recording's records to ``tables`` and write its blobs under ``root``.

    ``path``: the bag (its ``ground_truth.json`` is read); ``names``: ``(vehicle,
    location)``. Returns the seed.
    """
    path = Path(path)
    vehicle, location = names or ('lunar-rover', 'lunar-south-pole')
    gt_file = (path if path.is_dir() else path.parent) / 'ground_truth.json'
    if not gt_file.is_file():
        raise FileNotFoundError(f'{gt_file}: missing; bag2nus needs the keyframes and boxes '
                                '(schema: scafusion_core/sim/record.py; README "Your own data")')
    gt = json.loads(gt_file.read_text())
    t = tables.t
    log_tok = token(scene_name, 'log')
    track = frames.PoseTrack(max_size=max(len(bag.odom), 2), max_extrapolation_ns=2 ** 62)
    for stamp, tr, q in bag.odom:
        track.add(stamp, tr, q)

    def ego_at(ns):
        return track.pose_tq(ns)

    t_base_lidar = np.asarray(bag.T_base_lidar, np.float64)
    for cls in gt.get('classes', []):
        if cls not in classes_acc:
            classes_acc.append(cls)

    first_us = bag.scans[0][0] // 1000
    t['log'].append({'token': log_tok, 'logfile': path.name, 'vehicle': vehicle,
                     'date_captured': str(np.datetime64(first_us, 'us').astype('datetime64[D]')),
                     'location': location})
    lidar_tr, lidar_q = geo.matrix_to_tq(t_base_lidar)
    cs_lidar = {'token': token(scene_name, 'cs', LIDAR_CHANNEL),
                'sensor_token': token('sensor', LIDAR_CHANNEL),
                'translation': lidar_tr, 'rotation': lidar_q, 'camera_intrinsic': []}
    t['calibrated_sensor'].append(cs_lidar)
    cam_cs = []   # (channel, calibrated_sensor, images)
    for cam in bag.cameras:
        if not cam.images:
            continue
        k, t_base_cam, ch = cam.K, cam.T_base_camera, cam.channel
        cam_tr, cam_q = geo.matrix_to_tq(t_base_cam)
        cs_cam = {'token': token(scene_name, 'cs', ch), 'sensor_token': token('sensor', ch),
                  'translation': cam_tr, 'rotation': cam_q,
                  'camera_intrinsic': [[float(v) for v in row] for row in k]}
        t['calibrated_sensor'].append(cs_cam)
        cam_cs.append((ch, cs_cam, cam.images))

    # keyframes: each GT keyframe -> the LiDAR scan with that stamp (nearest within 50 ms)
    scan_st = np.array([s[0] for s in bag.scans], np.int64)
    key_scans = {}
    for kf in sorted(gt.get('keyframes', []), key=lambda k: k['stamp_ns']):
        i = int(np.argmin(np.abs(scan_st - int(kf['stamp_ns']))))
        if abs(int(scan_st[i]) - int(kf['stamp_ns'])) > 50_000_000 or i in key_scans:
            print(f'bag2nus: {path.name}: keyframe {kf["stamp_ns"]} has no LiDAR scan; skipped',
                  file=sys.stderr)
            continue
        key_scans[i] = kf
    if not key_scans:
        raise ValueError(f'{path}: no keyframe matches a LiDAR scan')
    key_idx = sorted(key_scans)
    samples = []
    for i in key_idx:
        us = int(scan_st[i]) // 1000
        samples.append({'token': token(scene_name, 'sample', us), 'timestamp': us,
                        'scene_token': token(scene_name, 'scene')})
    _link(samples)
    sample_us = np.array([s['timestamp'] for s in samples], np.int64)

    def owner_sample(us):
        j = int(np.searchsorted(sample_us, us, side='left'))
        return samples[min(j, len(samples) - 1)]['token']

    def add_sd(channel, cs, recs):
        """recs: list of (us, is_key, sample_token, rel filename, bytes, w, h, fmt)."""
        sds = []
        for us, is_key, s_tok, rel, blob, w, h, fmt in recs:
            tok = token(scene_name, channel, us)
            tr, q = ego_at(us * 1000)
            t['ego_pose'].append({'token': tok, 'timestamp': us,
                                  'translation': [float(v) for v in tr],
                                  'rotation': [float(v) for v in q]})
            dst = root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(blob)
            sds.append({'token': tok, 'sample_token': s_tok, 'ego_pose_token': tok,
                        'calibrated_sensor_token': cs['token'], 'timestamp': us,
                        'fileformat': fmt, 'is_key_frame': is_key, 'height': h, 'width': w,
                        'filename': rel})
        _link(sds)
        t['sample_data'].extend(sds)

    recs = []
    for i, (ns, pts) in enumerate(bag.scans):
        us = ns // 1000
        is_key = i in key_scans
        folder = 'samples' if is_key else 'sweeps'
        rel = f'{folder}/{LIDAR_CHANNEL}/{scene_name}__{LIDAR_CHANNEL}__{us}.pcd.bin'
        s_tok = samples[key_idx.index(i)]['token'] if is_key else owner_sample(us)
        recs.append((us, is_key, s_tok, rel, pts.astype('<f4').tobytes(), 0, 0, 'pcd'))
    add_sd(LIDAR_CHANNEL, cs_lidar, recs)

    for ch, cs_cam, images in cam_cs:
        img_us = np.array([im[0] // 1000 for im in images], np.int64)
        key_img = {}
        for s in samples:
            key_img[int(np.argmin(np.abs(img_us - s['timestamp'])))] = s['token']
        recs = []
        for i, (ns, data, w, h) in enumerate(images):
            us = ns // 1000
            is_key = i in key_img
            folder = 'samples' if is_key else 'sweeps'
            fmt = image_format(data)
            rel = f'{folder}/{ch}/{scene_name}__{ch}__{us}.{fmt}'
            s_tok = key_img[i] if is_key else owner_sample(us)
            recs.append((us, is_key, s_tok, rel, data, w, h, fmt))
        add_sd(ch, cs_cam, recs)

    cam_channels = [ch for ch, _, _ in cam_cs]
    # annotations: global = ego(t) * T_base_lidar * box_lidar
    by_inst = {}
    for s, i in zip(samples, key_idx):
        kf = key_scans[i]
        tr, q = ego_at(int(scan_st[i]))
        t_glob_lidar = geo.transform_matrix(tr, q) @ t_base_lidar
        pts = bag.scans[i][1]
        for b in kf.get('boxes', []):
            cls = b['class']
            if cls not in classes_acc:
                classes_acc.append(cls)
            box = geo.transform_matrix(b['center'], geo.yaw_to_quat(float(b['yaw'])))
            g_tr, g_q = geo.matrix_to_tq(t_glob_lidar @ box)
            size_l, size_w, size_h = (float(v) for v in b['size'])
            n_pts = b.get('num_lidar_pts')
            if n_pts is None:
                n_pts = int(geo.points_in_box(pts, b['center'], b['size'], b['yaw']).sum())
            vel = np.asarray(b.get('velocity', [0.0, 0.0]), float)
            state = 'moving' if np.hypot(*vel[:2]) > MOVING_SPEED else 'static'
            inst_tok = token(scene_name, 'instance', b['instance_id'])
            ann = {'token': token(scene_name, 'ann', b['instance_id'], s['timestamp']),
                   'sample_token': s['token'], 'instance_token': inst_tok,
                   'visibility_token': '', 'attribute_tokens': [token('attribute', cls, state)],
                   'translation': g_tr, 'size': [size_w, size_l, size_h], 'rotation': g_q,
                   'num_lidar_pts': int(n_pts), 'num_radar_pts': 0}
            ann.update(sensor_visibility(b, cam_channels))
            by_inst.setdefault(inst_tok, (cls, []))[1].append(ann)
    for inst_tok in sorted(by_inst, key=lambda k: by_inst[k][1][0]['token']):
        cls, anns = by_inst[inst_tok]
        _link(anns)
        t['sample_annotation'].extend(anns)
        t['instance'].append({'token': inst_tok, 'category_token': token('category', cls),
                              'nbr_annotations': len(anns),
                              'first_annotation_token': anns[0]['token'],
                              'last_annotation_token': anns[-1]['token']})
    t['sample'].extend(samples)
    seed = _scene_seed(path.name, gt)
    scene = {'token': token(scene_name, 'scene'), 'log_token': log_tok,
             'nbr_samples': len(samples), 'first_sample_token': samples[0]['token'],
             'last_sample_token': samples[-1]['token'], 'name': scene_name,
             'description': f'scene from bag {path.name}'}
    if seed is not None:
        scene['seed'] = int(seed)       # extra key (the devkit ignores it): held-out guards
    t['scene'].append(scene)
    return seed


def _write_json(path, obj):
    with open(path, 'w') as f:
        json.dump(obj, f, indent=1)
        f.write('\n')


def convert(bags, out, read, channels, version='v1.0-lunar', split=None, split_prefix=None,
            vehicle=None, location=None, progress=None) -> Path:
    """Convert ``bags`` into the nuScenes dataroot ``out`` (must not exist). Returns ``out``.

    ``read(path) -> BagRecording`` decodes one bag (:func:`scafusion_ros.bag2nus.read_bag`);
    ``channels``: every configured camera channel (the ``sensor`` table). ``progress``: a
    progress bar over the bags on stderr (``None``: when stderr is a terminal).
    """
    from scafusion_core.progress import Progress
    if progress is None:
        progress = sys.stderr.isatty()
    out = Path(out)
    prefix, vehicle, location = naming(version, split_prefix, vehicle, location)
    if out.exists():
        raise FileExistsError(f'{out} exists; remove it or pick another --out')
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f'.{out.name}.bag2nus-tmp-{os.getpid()}'
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir()
        tables = _Tables()
        classes = []
        names, splits = set(), {}
        bar = Progress(len(bags), 'bag2nus', progress, min_interval=0.0)
        for bag in bags:
            base = re.sub(r'[^A-Za-z0-9_.-]', '_', Path(bag).name.removesuffix('.mcap'))
            name, k = base, 1
            while name in names:
                k += 1
                name = f'{base}-{k}'
            names.add(name)
            rec = read(bag)
            seed = convert_bag(bag, name, tables, tmp, classes, rec, (vehicle, location))
            splits.setdefault(split_for(name, seed, prefix, split, bag), []).append(name)
            bar.update(1, f'{name}: {len(rec.scans)} scans')
        bar.close()
        t = tables.t
        t['sensor'] = [{'token': token('sensor', LIDAR_CHANNEL), 'channel': LIDAR_CHANNEL,
                        'modality': 'lidar'}]
        for ch in channels:
            t['sensor'].append({'token': token('sensor', ch), 'channel': ch,
                                'modality': 'camera'})
        for cls in classes:
            t['category'].append({'token': token('category', cls), 'name': cls,
                                  'description': cls})
            for state in ('moving', 'static'):
                t['attribute'].append({'token': token('attribute', cls, state),
                                       'name': f'{cls}.{state}',
                                       'description': f'{cls} {state} (speed threshold '
                                                      f'{MOVING_SPEED} m/s)'})
        levels = ['v0-40', 'v40-60', 'v60-80', 'v80-100']
        t['visibility'] = [{'token': str(i + 1), 'level': lv,
                            'description': f'visibility of whole object is {lv[1:]}%'}
                           for i, lv in enumerate(levels)]
        (tmp / 'maps').mkdir()
        cv2.imwrite(str(tmp / 'maps' / 'lunar_blank.png'), np.zeros((100, 100), np.uint8))
        t['map'] = [{'token': token('map', 'lunar_blank'), 'category': 'semantic_prior',
                     'filename': 'maps/lunar_blank.png',
                     'log_tokens': [lg['token'] for lg in t['log']]}]
        vdir = tmp / version
        vdir.mkdir()
        for name in _Tables.NAMES:
            _write_json(vdir / f'{name}.json', t[name])
        splits = {k: sorted(v) for k, v in sorted(splits.items())}
        for alias, src in (('train', f'{prefix}_train'), ('val', f'{prefix}_val')):
            if src in splits and alias not in splits:
                splits[alias] = splits[src]
        _write_json(vdir / 'splits.json', splits)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
