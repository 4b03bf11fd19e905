"""Peak-memory harness of the two camera BEV pooling routes (test and benchmark support).

:func:`pool_memory_benchmark` runs :func:`~scafusion_core.models.bev_pool.bev_pool_reference`
and :func:`~scafusion_core.models.bev_pool.bev_pool_lean` on random geometry, each in a fresh
interpreter, and reports their peak extra memory. Used by ``test/test_camera_pool.py`` and
``bench/model.py``; the model never imports it.
"""
import os
import subprocess
import sys
from typing import Optional

_BENCH_CODE = r'''
import resource, sys, torch
from scafusion_core.models import bev_pool as bp


def rss_kib(field):
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith(field + ':'):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak():
    # Linux: make VmHWM equal the current RSS (ru_maxrss survives exec, so avoid it).
    try:
        with open('/proc/self/clear_refs', 'w') as f:
            f.write('5')
        return rss_kib('VmRSS') * 1024
    except (OSError, TypeError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def peak_bytes():
    hwm = rss_kib('VmHWM')
    if hwm is not None:
        return hwm * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


mode, b, n, d, h, w, c, nxy, dev, back = sys.argv[1:]
b, n, d, h, w, c, nxy, back = map(int, (b, n, d, h, w, c, nxy, back))
torch.manual_seed(0)
dev = torch.device(dev)
geom = (torch.rand(b, n, d, h, w, 3, device=dev) * 2.4 - 1.2) * nxy * 0.5
geom[..., 2] = torch.rand(b, n, d, h, w, device=dev) * 2 - 1
depth = torch.rand(b, n, d, h, w, device=dev).softmax(2).requires_grad_(bool(back))
feat = torch.randn(b, n, h, w, c, device=dev).requires_grad_(bool(back))
dx = torch.tensor([1.0, 1.0, 2.0], device=dev)
bx = torch.tensor([-nxy / 2 + 0.5, -nxy / 2 + 0.5, 0.0], device=dev)
nx = (nxy, nxy, 1)
if dev.type == 'cuda':
    torch.cuda.synchronize(); torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
else:
    base = reset_peak()
if mode == 'lean':
    out = bp.bev_pool_lean(depth, feat, bp.compute_ranks(geom, bx, dx, nx))
else:
    x = depth.unsqueeze(-1) * feat.unsqueeze(2)
    out = bp.bev_pool_reference(geom, x, bx, dx, nx)
    del x
if back:
    out.sum().backward()
if dev.type == 'cuda':
    torch.cuda.synchronize(); peak = torch.cuda.max_memory_allocated() - base
else:
    peak = peak_bytes() - base
print(peak)
'''


def pool_memory_benchmark(batch: int = 1, cams: int = 6, depth_bins: int = 118,
                          fh: int = 32, fw: int = 88, channels: int = 80, grid: int = 360,
                          device: str = 'cpu', backward: bool = False,
                          python: Optional[str] = None) -> dict:
    """Measure peak extra memory (bytes) of reference vs lean pooling on random geometry.

    Each variant runs in a fresh interpreter (CPU: growth of the peak RSS ``VmHWM``, reset
    through ``/proc/self/clear_refs`` once the inputs exist, ``ru_maxrss`` elsewhere; CUDA:
    ``torch.cuda.max_memory_allocated``) after its inputs exist, so the numbers cover the
    pooling (and, with ``backward``, its gradient) only.  Returns ``{'reference', 'lean',
    'ratio'}``.  Defaults are the nuScenes sizes (about 0.6 GB outer product per sample).
    """
    python = python or sys.executable
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
    res = {}
    for mode in ('reference', 'lean'):
        args = [python, '-c', _BENCH_CODE, mode] + [str(v) for v in (
            batch, cams, depth_bins, fh, fw, channels, grid, device, int(backward))]
        proc = subprocess.run(args, capture_output=True, text=True, env=env, check=True)
        res[mode] = int(proc.stdout.strip().splitlines()[-1])
    res['ratio'] = res['lean'] / max(1, res['reference'])
    return res


__all__ = ['pool_memory_benchmark']
