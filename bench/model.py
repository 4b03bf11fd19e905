"""Model benchmark on CPU: eval forward time and peak memory per preset, SCAFusion / BEVFusion
forward-time ratio, lean vs straightforward BEV pooling.

``python bench/model.py [--quick]``; the last stdout line is one JSON object:

- ``presets.<name>``: ``forward_s`` (median, batch 1, eval, no_grad), ``peak_rss_gib`` (peak
  resident memory of a fresh process running that preset), ``points`` / ``voxels``.
- ``scafusion_over_baseline``: lunar preset, SCAFusion deploy model (Mona + SCA) over the
  BEVFusion baseline (all four parts off), interleaved runs, ratio of medians (goal <= 1.035).
- ``lean_pool_memory_ratio``: peak extra memory of the lean BEV pool over the
  straightforward (outer product) pool at nuScenes sizes (goal <= 0.5), with both times.

Point clouds are synthetic 32-beam sweeps (57,600 points per sweep for the lunar presets,
34,688 for nuScenes, as in the real scene-0061 sweep) times the preset's sweep count,
restricted to the point-cloud range.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, 'test'))

POINTS_PER_SWEEP = {'lunar-lite': 57_600, 'lunar': 57_600, 'nuscenes': 34_688}


def synthetic_sweeps(n_per_sweep, sweeps, pcr, seed=0, height=1.8):
    """32-beam LiDAR-like points ``(P, 5)``: ground rings from the down beams, walls beyond."""
    rng = np.random.default_rng(seed)
    out = []
    for s in range(sweeps):
        elev = np.deg2rad(rng.choice(np.linspace(-30.0, 10.0, 32), n_per_sweep))
        az = rng.uniform(-np.pi, np.pi, n_per_sweep)
        down = elev < -0.02
        far = rng.uniform(3, 80, n_per_sweep)
        r = np.where(down, height / np.tan(np.abs(elev).clip(0.02)), far)
        r = r * rng.uniform(0.97, 1.03, n_per_sweep)
        z = np.where(down, -height + rng.normal(0, 0.05, n_per_sweep), r * np.tan(elev))
        p = np.stack([r * np.cos(az), r * np.sin(az), z, rng.uniform(0, 255, n_per_sweep),
                      np.full(n_per_sweep, 0.05 * s)], 1)
        out.append(p)
    p = np.concatenate(out).astype(np.float32)
    lo, hi = np.asarray(pcr[:3]), np.asarray(pcr[3:])
    keep = np.all((p[:, :3] >= lo) & (p[:, :3] < hi), 1)
    return torch.from_numpy(p[keep])


def preset_batch(cfg):
    """Batch 1 for ``cfg``: random images and matrices, realistic point counts."""
    from model_fixtures import synthetic_batch
    batch = synthetic_batch(cfg, batch_size=1, n_points=10, n_boxes=1)
    batch['points'] = [synthetic_sweeps(POINTS_PER_SWEEP[cfg.name], cfg.data.sweeps,
                                        cfg.voxelize.point_cloud_range)]
    return batch


def _peak_gib():
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 2 ** 20
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _forward_s(model, batch):
    t0 = time.perf_counter()
    with torch.no_grad():
        model(batch)
    return time.perf_counter() - t0


def run_preset(name, repeats):
    """Child process: one preset's forward time and peak RSS."""
    from scafusion_core.config import get_preset
    from scafusion_core.model import SCAFusion
    torch.manual_seed(0)
    cfg = get_preset(name)
    model = SCAFusion(cfg, build_training_branches=False).eval()
    batch = preset_batch(cfg)
    with torch.no_grad():
        n_vox = model.voxelize(batch['points'])[0].shape[0]
    times = [_forward_s(model, batch) for _ in range(repeats)]
    return {'forward_s': round(statistics.median(times), 3), 'runs': len(times),
            'peak_rss_gib': round(_peak_gib(), 3), 'points': int(batch['points'][0].shape[0]),
            'voxels': int(n_vox)}


def run_ratio(repeats):
    """Child process: lunar SCAFusion (deploy) vs BEVFusion baseline, interleaved."""
    from scafusion_core.config import baseline, get_preset
    from scafusion_core.model import SCAFusion
    torch.manual_seed(0)
    full = SCAFusion(get_preset('lunar'), build_training_branches=False).eval()
    base = SCAFusion(baseline('lunar'), build_training_branches=False).eval()
    batch = preset_batch(full.cfg)
    _forward_s(full, batch)  # warm-up both
    _forward_s(base, batch)
    tf, tb = [], []
    for i in range(repeats):
        order = (full, base) if i % 2 == 0 else (base, full)
        for m in order:
            (tf if m is full else tb).append(_forward_s(m, batch))
    mf, mb = statistics.median(tf), statistics.median(tb)
    return {'scafusion_over_baseline': round(mf / mb, 4), 'scafusion_forward_s': round(mf, 3),
            'baseline_forward_s': round(mb, 3), 'runs_each': repeats}


def pool_timing(repeats=3):
    """Lean vs straightforward pooling time at nuScenes sizes (forward only)."""
    from scafusion_core.models import bev_pool as bp
    torch.manual_seed(0)
    b, n, d, h, w, c, nxy = 1, 6, 118, 32, 88, 80, 360
    geom = (torch.rand(b, n, d, h, w, 3) * 2.4 - 1.2) * nxy * 0.5
    geom[..., 2] = torch.rand(b, n, d, h, w) * 2 - 1
    depth = torch.rand(b, n, d, h, w).softmax(2)
    feat = torch.randn(b, n, h, w, c)
    dx = torch.tensor([1.0, 1.0, 2.0])
    bx = torch.tensor([-nxy / 2 + 0.5, -nxy / 2 + 0.5, 0.0])
    nx = (nxy, nxy, 1)

    def lean():
        return bp.bev_pool_lean(depth, feat, bp.compute_ranks(geom, bx, dx, nx))

    def ref():
        return bp.bev_pool_reference(geom, depth.unsqueeze(-1) * feat.unsqueeze(2), bx, dx, nx)
    out = {}
    for name, fn in (('lean', lean), ('reference', ref)):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        out[name] = round(statistics.median(ts), 3)
    return out


def _child(args):
    proc = subprocess.run([sys.executable, os.path.abspath(__file__)] + args,
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
    """Run every measurement (each preset in its own process) and print the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--quick', action='store_true', help='fewer repeats')
    ap.add_argument('--child', nargs=2, metavar=('KIND', 'ARG'), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        kind, arg = args.child
        if kind == 'preset':
            name, reps = arg.split(':')
            res = run_preset(name, int(reps))
        else:
            res = run_ratio(int(arg))
        print(json.dumps(res))
        return 0
    t0 = time.perf_counter()
    quick = args.quick
    reps = {'lunar-lite': 2 if quick else 3, 'lunar': 1 if quick else 2, 'nuscenes': 1}
    result = {'device': 'cpu', 'torch_threads': torch.get_num_threads(), 'presets': {}}
    for name, r in reps.items():
        result['presets'][name] = _child(['--child', 'preset', f'{name}:{r}'])
    result.update(_child(['--child', 'ratio', str(2 if quick else 5)]))
    from scafusion_core.models.bev_pool import pool_memory_benchmark
    mem = pool_memory_benchmark()
    t = pool_timing(2 if quick else 3)
    result['lean_pool_memory_ratio'] = round(mem['ratio'], 4)
    result['pool'] = {'lean_peak_mib': round(mem['lean'] / 2 ** 20, 1),
                      'reference_peak_mib': round(mem['reference'] / 2 ** 20, 1),
                      'lean_s': t['lean'], 'reference_s': t['reference']}
    result['goals'] = {'scafusion_over_baseline<=1.035': result['scafusion_over_baseline']
                       <= 1.035, 'lean_pool_memory_ratio<=0.5':
                       result['lean_pool_memory_ratio'] <= 0.5}
    result['bench_s'] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
