"""How high the LiDAR's returns read above the hazard map's ground model and above a local plane.

The LiDAR obstacle marks (``hazard.lidar_obstacles``, ``docs/planner_interface.md``) call a
return an obstacle when it stands ``--height`` (0.15 m) above a reference: the map's ground
model (``hazard.lidar_obstacle_reference: ground``) or a plane fitted to the returns around
it (``plane``). This replays each bag (the model's detections from the planner bench's cache,
as ``tools/detection_scatter.py`` does; the geometry needs none of them) and, at every
ground-truth keyframe, sorts the merged sweeps' returns between ``--min-range`` and
``--max-range`` of the LiDAR: a return inside a ground-truth box grown by ``GROW`` m is the
object's (a hazard rock's when the box is a meteor ``--height`` or taller), any other is
terrain. The ground model is built as the map builds it, remembered from frame to frame
(:mod:`scafusion_ros.coverage`). Prints one JSON line: per reference, the share of terrain
returns and of hazard-rock returns that read ``--height`` or more above it, the terrain's
median and 99th percentile, and the share of hazard-rock keyframes in range with at least one
such return::

    PYTHONPATH=$PWD python tools/obstacle_heights.py --cache DIR BAG [BAG ...] \
        [--checkpoint C] [-p NAME:=VALUE]

The bags must have been replayed with that cache first (a missing file is an error that names
it).
"""
import argparse
import json
from pathlib import Path
import sys
import tempfile

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hazard_map_planner import (cache_path, CachedDetections,  # noqa: E402
                                      KEYFRAME_TOL_NS)

GROW = 0.15          # m: a return this near a ground-truth box (in x, y) is the object's


def inside_boxes(xy: np.ndarray, boxes: np.ndarray, grow: float) -> np.ndarray:
    """``(N,)`` index of the first box ``(B, 7)`` (odom) whose footprint grown by ``grow``
    holds each point ``(N, 2)``, -1 for none."""
    from scafusion_core.geometry import points_in_box
    own = np.full(len(xy), -1, np.int64)
    flat = np.c_[xy[:, :2], np.zeros(len(xy))]
    for k, b in enumerate(boxes):
        hit = points_in_box(flat, (b[0], b[1], 0.0), (b[3] + 2 * grow, b[4] + 2 * grow, np.inf),
                            b[6]) & (own < 0)
        own[hit] = k
    return own


class HeightProbe:
    """A frame consumer: the map's ground model with memory, and the heights at keyframes."""

    def __init__(self, gt: dict, cfg, height: float, min_range: float, max_range: float):
        from scafusion_ros.coverage import GroundConfig
        from scafusion_ros.obstacle_layer import ObstacleConfig
        from scafusion_ros.rolling_grid import RollingWindow
        self.topics = {}
        self.keyframes = {int(k['stamp_ns']): k for k in gt.get('keyframes', [])}
        self.ground_cfg = GroundConfig()
        self.plane_cfg = ObstacleConfig(enabled=True, reference='plane', max_range=max_range)
        k = int(self.ground_cfg.cell_factor)
        self.window = RollingWindow(cfg.hazard.resolution, int(np.ceil(
            cfg.hazard.size_x / cfg.hazard.resolution / k)) * k, step=k)
        self.window.add_layer('ground', np.float32, np.nan, factor=k)
        self.height, self.min_range, self.max_range = height, min_range, max_range
        self.above = {'ground': [[], []], 'plane': [[], []]}      # (terrain, hazard rocks)
        self.rock_frames = {'ground': [0, 0], 'plane': [0, 0]}    # (with a high return, all)

    def on_frame(self, frame):
        """Update the ground model; at a keyframe, sort and measure the returns."""
        from scafusion_ros.coverage import remembered_ground, sample_ground
        from scafusion_ros.map_raster import boxes_to_frame
        from scafusion_ros.obstacle_layer import plane_heights
        from scafusion_ros.rolling_grid import transform_points
        if frame.pose is None or frame.blind:
            return []
        T = np.asarray(frame.pose) @ np.asarray(frame.T_base_lidar)
        pts = np.asarray(frame.points)[:, :3].astype(np.float64)
        pts = transform_points(pts[np.isfinite(pts).all(axis=1)], T)
        self.window.recentre(T[0, 3], T[1, 3])
        geom = self.window.geometry()
        k = int(self.ground_cfg.cell_factor)
        _, ground = remembered_ground(pts, geom, self.ground_cfg, self.window.layer('ground'))
        near = [s for s in self.keyframes if abs(s - frame.stamp_ns) <= KEYFRAME_TOL_NS]
        if not near:
            return []
        o = T[:3, 3]
        d = np.hypot(pts[:, 0] - o[0], pts[:, 1] - o[1])
        sel = (d >= self.min_range) & (d <= self.max_range)
        heights = {'ground': pts[:, 2] - sample_ground(ground, geom.coarse(k), pts[:, 0],
                                                       pts[:, 1], bilinear=True),
                   'plane': plane_heights(pts, geom, o, self.plane_cfg)}
        kf = self.keyframes[near[0]]
        boxes = np.array([list(b['center']) + list(b['size']) + [b['yaw']]
                          for b in kf['boxes']], np.float64).reshape(-1, 7)
        odom = boxes_to_frame(boxes, T)
        hazard = np.array([b['class'] == 'meteor' and b['size'][2] >= self.height
                           for b in kf['boxes']], bool)
        own = inside_boxes(pts[:, :2], odom, GROW)
        terrain = sel & (own < 0)
        on_rock = sel & (own >= 0) & hazard[np.maximum(own, 0)]
        for ref, h in heights.items():
            self.above[ref][0].append(h[terrain])
            self.above[ref][1].append(h[on_rock])
            for r in np.unique(own[on_rock]):
                mine = on_rock & (own == r)
                self.rock_frames[ref][0] += int(np.nanmax(h[mine]) >= self.height) \
                    if np.isfinite(h[mine]).any() else 0
                self.rock_frames[ref][1] += 1
        return []

    def on_timeout(self, now_ns):
        """Nothing to publish."""
        return []

    def on_reset(self, reason):
        """Forget the ground."""
        self.window.clear()


def summary(probes, height: float) -> dict:
    """Per reference: the shares and percentiles of the JSON line, over every probe."""
    out = {}
    for ref in ('ground', 'plane'):
        t, r = (np.concatenate([a for p in probes for a in p.above[ref][i]] or [np.zeros(0)])
                for i in (0, 1))
        t, r = t[np.isfinite(t)], r[np.isfinite(r)]
        out[ref] = {'terrain_returns': int(len(t)),
                    'terrain_share_high': float((t >= height).mean()) if len(t) else None,
                    'terrain_median_m': float(np.median(t)) if len(t) else None,
                    'terrain_p99_m': float(np.percentile(t, 99)) if len(t) else None,
                    'rock_returns': int(len(r)),
                    'rock_share_high': float((r >= height).mean()) if len(r) else None,
                    'rock_keyframes': sum(p.rock_frames[ref][1] for p in probes),
                    'rock_keyframes_high': sum(p.rock_frames[ref][0] for p in probes)}
    return out


def main(argv=None) -> int:
    """Replay the bags and print the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('bags', nargs='+', help='rosbag2 folders with ground_truth.json')
    ap.add_argument('--cache', required=True, help='the planner bench\'s detection cache')
    ap.add_argument('--checkpoint', default='', help='deploy checkpoint (default: shipped)')
    ap.add_argument('-p', dest='param', action='append', default=[],
                    help='node parameter NAME:=VALUE (as given to the bench)')
    ap.add_argument('--height', type=float, default=0.15, help='m above the reference')
    ap.add_argument('--min-range', type=float, default=1.0)
    ap.add_argument('--max-range', type=float, default=10.0)
    args = ap.parse_args(argv)
    from scafusion_ros.replay import replay
    from scafusion_ros.runtime import load_model
    model = load_model(args.checkpoint)
    probes = []
    for bag in args.bags:
        path = cache_path(args.cache, bag, args.checkpoint, args.param)
        if not path.exists():
            raise SystemExit(f'obstacle_heights: no cached detections {path} for {bag} '
                             '(replay it with bench/hazard_map_planner.py --cache first)')
        gt = json.loads((Path(bag) / 'ground_truth.json').read_text())

        def make(p, cfg, backend, clock, gt=gt):
            probes.append(HeightProbe(gt, cfg, args.height, args.min_range, args.max_range))
            return probes[-1:]
        with tempfile.TemporaryDirectory() as tmp:
            replay(bag, args.checkpoint, out=tmp, model=CachedDetections(model, path),
                   consumers=make, progress=False, evaluate=False, plots=False,
                   write_bag=False, verbose=False, params=args.param)
    print(json.dumps({'bags': len(args.bags), 'height_m': args.height,
                      'range_m': [args.min_range, args.max_range],
                      **summary(probes, args.height)}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
