"""Cost of the point score refiner in the deployed model; prints a JSON line.

Usage: python bench/point_refine.py [--checkpoint CKPT] [--against OTHER] [--frames N]
                                    [--threads T]

A simulated lunar scan (key + one past sweep, the lunar-lite input) goes through the frozen
model with and without its refiner, interleaved, on the same batch; the ratio
``refined_over_detector`` is the whole model's time with the refiner over without it, and
``refiner_ms`` the refiner's own median time (features + MLPs) on the model's proposals.
``--against OTHER`` times a second deploy file (e.g. the previously shipped one, with its own
query count) in the same interleaved loop: ``refined_over_against``.
"""
import argparse
import json
import statistics
import time

import numpy as np
import torch


def lunar_points(seed: int = 0) -> torch.Tensor:
    """Key scan + the previous one of a simulated scene, as the model input ``(P, 5)``."""
    from scafusion_core.sim.lidar import Lidar
    from scafusion_core.sim.scene import Scene
    scene, lidar = Scene(seed, 2.0), Lidar()
    key, past = lidar.scan(scene, 0.1, 1), lidar.scan(scene, 0.0, 0)
    rows = []
    for scan, lag in ((key, 0.0), (past, 0.1)):
        xyz = scan['xyz']
        rows.append(np.c_[xyz, scan['intensity'], np.full(len(xyz), lag)])
    pts = np.concatenate(rows).astype(np.float32)
    keep = (np.abs(pts[:, 0]) < 25.6) & (np.abs(pts[:, 1]) < 25.6) & (np.hypot(
        pts[:, 0], pts[:, 1]) > 1.0)
    return torch.from_numpy(pts[keep])


def main(argv=None):
    """Run the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--checkpoint', default='', help='deploy file with a refiner (default: '
                    'the shipped one)')
    ap.add_argument('--against', default='', help='a second deploy file timed in the same loop')
    ap.add_argument('--frames', type=int, default=10)
    ap.add_argument('--threads', type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from scafusion_core.deploy import load_deploy
    from scafusion_core.testing.fixtures import synthetic_batch
    from scafusion_ros.runtime import default_checkpoint
    path = args.checkpoint or default_checkpoint()
    model = load_deploy(path)
    model.camera_cache = None     # one repeated batch: time every forward as a new image
    refiner = model.point_refiner
    if refiner is None:
        raise SystemExit(f'{path} has no point refiner')
    batch = synthetic_batch(model.cfg, seed=0)
    batch['points'] = [lunar_points()]
    timed = Timed(refiner)
    other = load_deploy(args.against) if args.against else None
    if other is not None:
        other.camera_cache = None
    with torch.inference_mode():
        for _ in range(2):
            model(batch)
            if other is not None:
                other(batch)
        full, bare, against = [], [], []
        for _ in range(args.frames):
            if other is not None:
                t0 = time.perf_counter()
                other(batch)
                against.append(time.perf_counter() - t0)
            model.point_refiner = timed
            t0 = time.perf_counter()
            model(batch)
            full.append(time.perf_counter() - t0)
            model.point_refiner = None
            t0 = time.perf_counter()
            model(batch)
            bare.append(time.perf_counter() - t0)
    own = timed.times
    model.point_refiner = refiner
    med = statistics.median
    out = {'checkpoint': path, 'points': int(len(batch['points'][0])),
           'num_proposals': int(model.head.num_proposals),
           'threads': args.threads, 'frames': args.frames,
           'detector_ms': round(1e3 * med(bare), 1),
           'refined_ms': round(1e3 * med(full), 1),
           'refiner_ms': round(1e3 * med(own), 2),
           'refined_over_detector': round(med(full) / med(bare), 3)}
    if other is not None:
        out.update({'against': args.against,
                    'against_num_proposals': int(other.head.num_proposals),
                    'against_ms': round(1e3 * med(against), 1),
                    'refined_over_against': round(med(full) / med(against), 3)})
    print(json.dumps(out))


class Timed(torch.nn.Module):
    """Wrap the refiner and record the wall time of each call."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.times = []

    def forward(self, points, decoded):
        t0 = time.perf_counter()
        out = self.inner(points, decoded)
        self.times.append(time.perf_counter() - t0)
        return out


if __name__ == '__main__':
    main()
