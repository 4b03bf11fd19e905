"""Deploy files A, B, ... on the same simulator frames, their forwards interleaved in one process.

``python bench/checkpoint_ab.py A.safetensors B.safetensors [...] [--frames N] [--repeats R]``;
the last stdout line is one JSON object. Each file's frames come from the node's pipeline
(:func:`scafusion_ros.replay.replay` of one ``scafusion sim`` scene: 640 x 400, 32 beams,
seed 9005, as ``bench/model.py``'s ``sim_frames``), so each reads the sensors as the node
would feed it: its own camera input (``input_spec``) and its own sweep count. The first
``sweeps + 1`` frames, whose past sweeps are not all there yet, are left out. The model inputs
of the kept frames are captured, then timed in rounds: in every round each file runs every
frame once, the files in turn, with a 2048^2 GEMM before each forward. So a host whose speed
drifts moves every file alike, and the ratios hold where the absolute figures do not.

Per file (``files.<name>``):

- ``forward_s``: median eval forward over the rounds and frames; ``frame_cost_gemm_gflop`` that
  times the median GEMM rate of the run (``docs/performance.md``);
- ``over_first``: the median over rounds of (this file's forward / the first file's forward),
  frame by frame; ``over_first_of_medians`` the ratio of the medians;
- ``stages_ms``: median per top-level stage (forward hooks; ``camera`` = backbone + neck +
  view transform); ``image_size``, ``sweeps``, ``voxels`` (median).

Every timed forward runs the camera stream on its frame's image (the node's reuse of the last
image's features, ``model.camera_cache``, is off here: the rounds repeat each frame); a frame
that the node pairs with no image (the camera at 2 Hz, ``max_camera_lidar_delay``) skips it, as
in the node.

Run it on a quiet machine; say what else was running.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.model import GemmProbe, StageTimer  # noqa: E402

CAMERA_STAGES = ('backbone', 'neck', 'vtransform')


def capture_inputs(path, bag, frames):
    """Return ``(model, [batch, ...])``: the inputs of ``path``'s model on ``frames`` frames."""
    from scafusion_ros.replay import replay
    from scafusion_ros.runtime import load_model
    model = load_model(path)
    warm = int(model.cfg.data.sweeps) + 1
    batches = []

    def grab(_m, args, kwargs):
        batches.append(_clone((args, kwargs)))     # the pipeline may reuse its buffers
    handle = model.register_forward_pre_hook(grab, with_kwargs=True)
    with tempfile.TemporaryDirectory() as tmp:
        replay(bag, out=os.path.join(tmp, 'out'), model=model, max_frames=frames + warm,
               progress=False, evaluate=False, plots=False, write_bag=False, verbose=False)
    handle.remove()
    # the rounds run each frame again: with the node's camera reuse the repeats would time a
    # LiDAR-only frame, so every timed forward runs the camera stream on its image (a frame
    # with no image near enough still skips it, as in the node)
    model.camera_cache = None
    return model, batches[warm:]


def _clone(x):
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_clone(v) for v in x)
    return x


def _voxels(model, args, kwargs):
    seen = {}

    def hook(_m, _a, out):
        feats = out[0] if isinstance(out, (tuple, list)) else out
        seen['n'] = int(feats.shape[0])
    mod = getattr(model, 'voxelize', None)
    if mod is None:
        return None
    h = mod.register_forward_hook(hook)
    with torch.inference_mode():
        model(*args, **kwargs)
    h.remove()
    return seen.get('n')


def main(argv=None):
    """Time every deploy file on the same scene, interleaved, and print the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('files', nargs='+', help='deploy files (.safetensors); the first is the '
                    'reference of over_first')
    ap.add_argument('--frames', type=int, default=4, help='kept frames per file (default 4)')
    ap.add_argument('--repeats', type=int, default=5, help='rounds (default 5)')
    ap.add_argument('--threads', type=int, default=None, help='torch threads (default: torch)')
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        ap.error('--frames and --repeats must be >= 1')
    for f in args.files:
        if not os.path.isfile(f):
            ap.error(f'not a file: {f}')
    if args.threads:
        torch.set_num_threads(args.threads)
    from scafusion_core.allocator import retain_freed_memory
    from scafusion_core.sim.record import record
    retained = retain_freed_memory()
    names = [os.path.basename(f) for f in args.files]
    if len(set(names)) != len(names):
        names = list(args.files)
    with tempfile.TemporaryDirectory() as tmp:
        bag = os.path.join(tmp, 'scene')
        record(bag, 9005, 3.0, 640, 400, 'mcap', False, 2.0, progress=False)
        runs = [capture_inputs(f, bag, args.frames) for f in args.files]
    n = min(len(b) for _, b in runs)
    if n == 0:
        ap.error('the scene gave no frame past the warm-up')
    probe = GemmProbe('cpu')
    timers = [StageTimer(m) for m, _ in runs]
    times = [[[] for _ in range(n)] for _ in runs]
    stages = [{} for _ in runs]
    for m, batches in runs:                       # one untimed pass each: caches, allocator
        with torch.inference_mode():
            m(*batches[0][0], **batches[0][1])
    for _ in range(args.repeats):
        for j in range(n):
            for i, (m, batches) in enumerate(runs):
                a, kw = batches[j]
                probe()
                timers[i].ms.clear()
                t0 = time.perf_counter()
                with torch.inference_mode():
                    m(*a, **kw)
                times[i][j].append(time.perf_counter() - t0)
                for k, v in timers[i].ms.items():
                    stages[i].setdefault(k, []).append(v)
    gf = probe.gflops()
    ref = times[0]
    out = {'files': {}, 'frames': n, 'repeats': args.repeats, 'gemm_gflops': round(gf, 1),
           'torch_threads': torch.get_num_threads(), 'seed': 9005, 'image': [640, 400],
           'lidar_beams': 32, 'retain_freed_memory': retained}
    for i, (name, (m, batches)) in enumerate(zip(names, runs)):
        flat = [t for fr in times[i] for t in fr]
        fwd = statistics.median(flat)
        pair = [times[i][j][r] / ref[j][r] for j in range(n) for r in range(args.repeats)]
        st = {k: round(statistics.median(v), 1) for k, v in stages[i].items()}
        st['camera'] = round(sum(st.get(k, 0.0) for k in CAMERA_STAGES), 1)
        vox = [_voxels(m, *batches[j]) for j in range(n)]
        out['files'][name] = {
            'forward_s': round(fwd, 4), 'frame_cost_gemm_gflop': round(fwd * gf, 1),
            'over_first': round(statistics.median(pair), 3),
            'over_first_of_medians': round(fwd / statistics.median(
                [t for fr in ref for t in fr]), 3),
            'stages_ms': st, 'image_size': list(m.cfg.data.image_size),
            'sweeps': int(m.cfg.data.sweeps),
            'voxels': statistics.median(v for v in vox if v is not None) if any(
                v is not None for v in vox) else None}
    print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
