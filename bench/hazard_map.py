"""Cost of the hazard map + tracking per frame on synthetic data; prints one JSON line.

The scene: flat ground with 20 box rocks (0.3-0.6 m) around a rover driving at 1 m/s, LiDAR
frames at 10 Hz of 3 merged sweeps (about 30k returns each, a 32-beam scan from
``scafusion_core.testing.lunar_scan``), 20 detections a frame (the rocks, jittered; with
``--detections N``, N a frame: the rocks plus weak boxes at new places on bare ground), one
front camera. It times :meth:`scafusion_ros.hazard_map.HazardMap.on_frame` only (the scans
are made beforehand), for ``coverage`` ``sensors`` and ``range``, after warm-up frames; medians
and 90th percentiles in ms. On a shared machine, compare numbers only within one run.

``--forward`` (default) also times the shipped lite model's forward (``bench/model.py``'s
``preset_batch``: random images, realistic point counts) interleaved with the map frames, one
forward then one ``sensors`` frame, and prints ``map_over_forward``: median map + tracking
time over median forward time in the same run (target <= 0.10, issue 26).

Usage: ``PYTHONPATH=$PWD python bench/hazard_map.py [--frames 25] [--threads 2]``.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

from scafusion_core.structures import Detections
from scafusion_core.testing.lunar_scan import front_camera, pose, scan
from scafusion_ros.coverage import CoverageConfig
from scafusion_ros.hazard_map import CameraView, HazardMap, HazardMapConfig
from scafusion_ros.obstacle_layer import ObstacleConfig


def make_frames(n_frames: int, n_azimuth: int = 1900, n_rocks: int = 20, seed: int = 0,
                n_detections: int = 0):
    """``[(stamp_ns, T_odom_lidar (4, 4), points (N, 3), Detections)]`` of the scene."""
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng(seed + 1)
    rocks = [(rng.uniform(-5, 25), rng.uniform(-15, 15), s, s, 0.6 * s)
             for s in rng.uniform(0.3, 0.6, n_rocks)]
    frames = []
    sweeps = []
    for k in range(n_frames + 2):
        T = pose(0.1 * k, 0.0, yaw=0.005 * k)
        sweeps.append((T, scan(T, rocks, n_azimuth=n_azimuth, noise=0.01, rng=rng)))
        if k < 2:
            continue
        inv = np.linalg.inv(T)
        # past sweeps moved into the current LiDAR frame (as the node merges them)
        pts = np.concatenate([(inv @ Tp)[:3, :3] @ p.T + (inv @ Tp)[:3, 3:4]
                              for Tp, p in sweeps[-3:]], axis=1).T
        boxes = []
        for x, y, sx, sy, h in rocks:
            c = inv @ np.array([x + rng.normal(0, 0.1), y + rng.normal(0, 0.1), h / 2, 1.0])
            boxes.append([c[0], c[1], c[2], sx, sy, h, 0.0, 0.0, 0.0])
        scores = list(rng.uniform(0.3, 0.9, n_rocks))
        for _ in range(max(n_detections - n_rocks, 0)):
            # weak boxes on bare ground, new places every frame (the shipped model's load)
            c = inv @ np.array([extra.uniform(-5, 25), extra.uniform(-15, 15), 0.15, 1.0])
            boxes.append([c[0], c[1], c[2], 0.4, 0.4, 0.3, 0.0, 0.0, 0.0])
            scores.append(extra.uniform(0.15, 0.3))
        dets = Detections(np.array(boxes), np.array(scores), np.zeros(len(boxes), np.int64),
                          ('meteor', 'platform'))
        frames.append((k * 100_000_000, T, pts, dets))
    return frames


def _obstacles(obstacles) -> ObstacleConfig:
    """``obstacles``: an :class:`ObstacleConfig`, or a bool (the default rule, on or off)."""
    return obstacles if isinstance(obstacles, ObstacleConfig) else \
        ObstacleConfig(enabled=bool(obstacles))


def time_map(frames, mode: str, warmup: int, obstacles=False):
    """Milliseconds per ``on_frame`` call after ``warmup`` frames: ``(median, p90)``."""
    hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(mode=mode),
                                   obstacles=_obstacles(obstacles)))
    cam = CameraView(*front_camera())
    ts = []
    for i, (stamp, T, pts, dets) in enumerate(frames):
        t0 = time.perf_counter()
        hm.on_frame(stamp, T, pts, dets, [cam])
        if i >= warmup:
            ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def time_against_forward(frames, warmup: int, threads: int, obstacles=False):
    """``(map ms median, forward ms median)``, interleaved: one forward, one map frame."""
    import torch

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))    # bench/ as run
    from model import preset_batch
    from scafusion_core.deploy import load_deploy
    from scafusion_ros.runtime import default_checkpoint
    if threads:
        torch.set_num_threads(threads)
    model = load_deploy(default_checkpoint(), device='cpu')
    model.camera_cache = None     # one repeated batch: time every forward as a new image
    batch = preset_batch(model.cfg)
    hm = HazardMap(HazardMapConfig(obstacles=_obstacles(obstacles)))
    cam = CameraView(*front_camera())
    fwd, ms = [], []
    for i, (stamp, T, pts, dets) in enumerate(frames):
        t0 = time.perf_counter()
        with torch.inference_mode():
            model(batch)
        t1 = time.perf_counter()
        hm.on_frame(stamp, T, pts, dets, [cam])
        t2 = time.perf_counter()
        if i >= warmup:
            fwd.append((t1 - t0) * 1e3)
            ms.append((t2 - t1) * 1e3)
    return float(np.median(ms)), float(np.median(fwd))


def main(argv=None) -> int:
    """Run the benchmark and print its JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--frames', type=int, default=25)
    ap.add_argument('--warmup', type=int, default=5)
    ap.add_argument('--no-forward', action='store_true', help='do not time the model forward')
    ap.add_argument('--threads', type=int, default=2, help='torch threads of the forward')
    ap.add_argument('--detections', type=int, default=20, help='boxes a frame: the 20 rocks, '
                    'then weak boxes (0.15-0.3) at new places on bare ground each frame (the '
                    'shipped model publishes 160-256 a frame at the node\'s thresholds)')
    ap.add_argument('--lidar-obstacles', action='store_true',
                    help='with the LiDAR obstacle marks (hazard.lidar_obstacles, off in the node)')
    ap.add_argument('--obstacle-reference', default='ground', choices=('ground', 'plane'),
                    help='what the marks measure a return\'s height above '
                         '(hazard.lidar_obstacle_reference)')
    args = ap.parse_args(argv)
    obstacles = ObstacleConfig(enabled=args.lidar_obstacles, reference=args.obstacle_reference)
    frames = make_frames(args.frames + args.warmup, n_detections=args.detections)
    out = {'points_per_frame': int(np.mean([len(f[2]) for f in frames])),
           'detections_per_frame': len(frames[0][3]), 'frames_timed': args.frames}
    for mode in ('sensors', 'range'):
        med, p90 = time_map(frames, mode, args.warmup, obstacles)
        out[f'hazard_map_{mode}_ms_median'] = round(med, 2)
        out[f'hazard_map_{mode}_ms_p90'] = round(p90, 2)
    if not args.no_forward:
        med, fwd = time_against_forward(frames, args.warmup, args.threads, obstacles)
        out.update(interleaved_map_ms_median=round(med, 2), forward_ms_median=round(fwd, 2),
                   map_over_forward=round(med / fwd, 3), torch_threads=args.threads)
    out.update(lidar_obstacles=args.lidar_obstacles,
               lidar_obstacle_reference=args.obstacle_reference)
    print(json.dumps(out))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
