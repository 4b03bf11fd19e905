"""Same-process A/B of the shipped lite forward: an earlier commit's sparse-conv C kernels and
per-frame camera geometry against this tree's, interleaved.

``python bench/forward_ab.py [--old-ref main] [--old-march TARGET] [--runs 20] [--threads 1]
[--clock cpu|wall]``;
the last stdout line is one JSON object: per stage (forward hooks) and ``total``, the median
milliseconds of the ``old`` and ``new`` forwards and their relative change.

``old``: ``csrc/sparse_conv.c`` as of ``--old-ref`` (built here with the production flags and
loaded beside this tree's library) and the view transform's pool geometry recomputed every
frame (its cache cleared before each ``old`` forward); ``new``: this tree. Both run the same
shipped deploy file on the same synthetic batch (``bench/model.py``'s), alternating, in one
process; the two sides' detections must be equal bit for bit. Only the C kernels and the
geometry cache switch: a change elsewhere in Python is in both sides. ``--old-march x86-64-v3``
builds the old side's kernels for that target instead of ``native`` (AVX2 + FMA: the AVX2 path on
an AVX-512 host; ``old_vector_path`` / ``new_vector_path`` say which ran), with the geometry
cache on in both sides, so only the vector path differs; the two paths' detections may differ
in the last bits (``detections_differ`` says by how much; without ``--old-march`` any
difference stops the bench).

``--clock cpu`` (the default with one thread) times the main thread's CPU time, which a busy
neighbour process inflates far less than the wall clock; with two threads use ``wall`` on a
quiet machine (libgomp's spinning workers make the main thread's CPU time meaningless there).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from scafusion_core.allocator import retain_freed_memory  # noqa: E402


def _old_library(ref, march=None):
    from scafusion_core.models import sparse_native as sn
    rel = os.path.relpath(sn.SOURCES[0], ROOT)
    src = subprocess.run(['git', '-C', ROOT, 'show', f'{ref}:{rel}'], check=True,
                         capture_output=True, text=True).stdout
    tmp = tempfile.mkdtemp(prefix='scaf_ab_')
    c_path, so_path = os.path.join(tmp, 'sparse_conv.c'), os.path.join(tmp, 'old.so')
    with open(c_path, 'w') as f:
        f.write(src)
    flags = sn.library_flags()
    if march:                       # the same kernels built for another target
        flags = tuple(f'-march={march}' if f.startswith('-march=') else f for f in flags)
    subprocess.run([os.environ.get('CC', 'cc'), *flags, c_path, *sn.SOURCES[1:], '-o',
                    so_path], check=True)
    return sn.open_library(so_path)


def _differences(a, b):
    """``{}`` when the two sides' detections are equal bit for bit, else how far apart."""
    out = {}
    for x, y in zip(a, b):
        if len(x.boxes) != len(y.boxes) or not torch.equal(torch.as_tensor(x.labels),
                                                           torch.as_tensor(y.labels)):
            out['same_boxes_and_labels'] = False
            continue
        for f in ('boxes', 'scores'):
            d = (torch.as_tensor(getattr(x, f)) - torch.as_tensor(getattr(y, f))).abs()
            if len(d) and float(d.max()) > 0:
                out[f'max_{f}_diff'] = max(out.get(f'max_{f}_diff', 0.0), float(d.max()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--old-ref', default='main')
    ap.add_argument('--old-march', default=None,
                    help="build the old side's kernels for this -march target (e.g. "
                    'x86-64-v3: the AVX2 path, timed on an AVX-512 host); the geometry cache '
                    'then stays on in both sides')
    ap.add_argument('--runs', type=int, default=20)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--clock', choices=('cpu', 'wall'), default=None)
    args = ap.parse_args(argv)
    retain_freed_memory()
    torch.set_num_threads(args.threads)
    clock_name = args.clock or ('cpu' if args.threads == 1 else 'wall')
    clock = time.thread_time if clock_name == 'cpu' else time.perf_counter
    from bench.model import preset_batch, STAGES
    from scafusion_core.deploy import load_deploy
    from scafusion_core.models import sparse_native as sn
    from scafusion_ros.runtime import default_checkpoint
    new_lib = sn.load()
    if new_lib is None:
        raise SystemExit(f'the C kernels are not built here: {sn.load_error()}')
    old_lib = _old_library(args.old_ref, args.old_march)
    model = load_deploy(default_checkpoint(), device='cpu')
    model.camera_cache = None   # one repeated batch: every forward runs the camera stream
    batch = preset_batch(model.cfg)
    ms, t0 = {}, {}
    for name in STAGES:
        mod = getattr(model, name, None)
        if mod is not None:
            mod.register_forward_pre_hook(lambda m, a, n=name: t0.__setitem__(n, clock()))
            mod.register_forward_hook(lambda m, a, o, n=name: ms.__setitem__(
                n, ms.get(n, 0.0) + (clock() - t0[n]) * 1e3))
    load = sn.load

    def forward(side):
        lib = old_lib if side == 'old' else new_lib
        sn.load = lambda: lib
        if side == 'old' and not args.old_march:
            model.vtransform.clear_geometry_cache()
        ms.clear()
        t = clock()
        out = model(batch)
        return out, dict(ms, total=(clock() - t) * 1e3)

    runs = {'old': [], 'new': []}
    try:
        with torch.inference_mode():
            a, _ = forward('old')
            b, _ = forward('new')
            diff = _differences(a, b)
            if diff and not args.old_march:
                raise SystemExit(f'old and new detections differ ({diff})')
            for rep in range(args.runs):
                for side in (('old', 'new') if rep % 2 == 0 else ('new', 'old')):
                    runs[side].append(forward(side)[1])
    finally:
        sn.load = load
    res = {'old_ref': args.old_ref, 'old_march': args.old_march, 'detections_differ': diff,
           'old_vector_path': old_lib.scaf_vector_path().decode(),
           'new_vector_path': new_lib.scaf_vector_path().decode(),
           'threads': args.threads, 'clock': clock_name,
           'runs': args.runs, 'loadavg': [round(v, 2) for v in os.getloadavg()], 'stages_ms': {}}
    for key in runs['old'][0]:
        o = statistics.median(r[key] for r in runs['old'])
        n = statistics.median(r[key] for r in runs['new'])
        res['stages_ms'][key] = {'old': round(o, 1), 'new': round(n, 1),
                                 'change': round((n - o) / o, 3) if o else None}
    print(json.dumps(res))


if __name__ == '__main__':
    main()
