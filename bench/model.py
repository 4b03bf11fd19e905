"""Model benchmark: frame cost against the machine's own GEMM roof, per preset and per stage.

``python bench/model.py [--quick] [--device cpu|cuda] [--presets a,b]``; the last stdout line is
one JSON object. Every ratio comes from one run of this script (the two sides measured
interleaved in the same process), so it holds on a machine whose absolute speed drifts.

Per preset (``presets.<name>``, each in a fresh process):

- ``forward_s``: median eval forward, batch 1 (``torch.inference_mode``), over ``runs`` (>= 5).
- ``gemm_gflops``: a 2048 x 2048 fp32 GEMM timed before every forward, median; on the CPU
  the faster of MKL and oneDNN at each call (:class:`GemmProbe`), each library's median in
  ``gemm_gflops_by_library``.
- ``frame_cost_gemm_gflop = forward_s * gemm_gflops``: what one frame costs in units of this
  machine's GEMM roof (machine-independent; 50 on lunar-lite means 5 Hz at 250 GFLOP/s).
- ``useful_gflop``: dense FLOPs (``torch.utils.flop_counter``) plus sparse-conv FLOPs over the
  real (input, output) pairs only, ``2 * pairs * C_in * C_out``; ``sparse_gflop`` the latter.
- ``roof_fraction = useful_gflop / frame_cost_gemm_gflop``.
- ``stages_ms``: median per stage (forward hooks), ``other`` = post-processing and glue.
- ``peak_rss_gib``, ``points``, ``voxels``; ``page_faults_per_forward`` (minor faults, median).

``shipped`` / ``shipped_frame_cost_gemm_gflop``: the shipped deploy file itself (not a randomly
initialised preset), with every stage it runs in the node: its query count, its sweeps and its
point refiner (``refiner_ms`` inside the same forwards, ``refiner_share`` over the detector).
``--checkpoint FILE`` times another deploy file there instead (a candidate: its sweeps and
input size), under the same keys. On the CPU also its ``useful_gflop`` and ``roof_fraction``
(as for the presets), and ``sparse_layers``: each SparseEncoder convolution of one more
forward (weight shape, sites, pairs, ms, GFLOP, and ``over_gemm``, its GFLOP/s over the
run's ``gemm_gflops``): which layers run near the roof and which are bound by memory.

The presets' deploy models take the node's library for their linear layers (``linear_backend``
auto: oneDNN where it times faster than MKL on their layers at load,
``scafusion_core/models/linear_backend.py``; the key says which), as the shipped file does.

Every child process keeps freed memory for reuse as the node, replay, eval and training do
(:func:`scafusion_core.allocator.retain_freed_memory`; ``retain_freed_memory`` in each child's
JSON says whether it took effect).

lunar-lite only:

- ``onnxruntime_forward_s`` / ``onnxruntime_over_torch``: the dense parts on onnxruntime
  (``scafusion_core.onnx_deploy``) vs PyTorch, interleaved; ``onnx_export_s``.
- ``torch_table_forward_s`` / ``speedup_over_torch_table``: the same forward with the sparse
  encoder on the pure-torch neighbour-table path (the CPU path before the C kernels),
  interleaved with the default path.
- ``contended_over_quiet``: forward with one busy process pinned to CPU 0 beside it, over the
  quiet forward (alternated), with the OpenMP spin bound the node uses (``GOMP_SPINCOUNT``
  3000); ``contended_omp_default`` / ``contended_omp_passive`` / ``contended_1_thread`` the
  same with libgomp's default spinning, with passive waits, and with one torch thread.
- ``train_cost_gemm_gflop_per_sample``: one training iteration of the full SCAFusion (forward,
  backward, AdamW step, batch 2) times ``gemm_gflops``, per sample; the same on the torch-table
  path as ``train_cost_torch_table_gemm_gflop_per_sample`` and their ratio.
- ``sim_frames``: the forward on real simulator frames (``scafusion sim`` scene, 32-beam,
  640 x 400, replayed through the node's pipeline, the first ``sweeps + 1`` frames, whose past
  sweeps are not all there yet, as warm-up): median, mean and max forward and frame cost, with
  the node's camera reuse (``camera_reuse``: hits and misses) and without it
  (``no_camera_reuse``, the same frames; ``mean_no_reuse_over_reuse``). With
  ``--shipped-only`` the same runs for the shipped file (``--checkpoint``), and its
  ``shipped_sim_frame_cost_gemm_gflop`` stands beside ``shipped_frame_cost_gemm_gflop``: the
  synthetic batch's sweeps voxelise to more voxels than the simulator's (69 k against 42-51 k
  at 3 past sweeps, docs/performance.md).

``sparse_kernels`` says which sparse-conv backend ran (``c`` or ``torch (<why>)``) and
``sparse_kernels_vector_path`` which vector path the C kernels were built with (``avx512``,
``avx2``, ``neon`` or ``generic``, csrc/sparse_conv.c; null without them).

Also ``scafusion_over_baseline`` (lunar preset, SCAFusion deploy model over the BEVFusion
baseline with the same shared weights, goal <= 1.035): the baseline's median forward plus
what SCAFusion adds, both timed by hooks inside the same 15 interleaved forwards each (the
time inside the 24 Mona adapters and inside SCA, medians; ``_backbone_pairs`` takes Mona's
share as the median over adjacent pairs of backbone-with-Mona minus backbone-without
instead; see :func:`run_ratio`). A single lunar forward varies by up to 25 % on the
2-core machine, so the end-to-end ratio of those forwards (``_end_to_end``, ratio of the
medians; ``_pairwise``, the median of the adjacent pairs' ratios; ``_min``, the ratio of the
fastest forwards) is printed beside it and cannot by itself resolve 3.5 %. ``placebo`` holds
the same keys measured with the baseline against a second copy of itself (what the host's
noise alone gives; 1.0 in a quiet world). Also ``lean_pool_memory_ratio`` (goal <= 0.5).

Point clouds are synthetic 32-beam sweeps (57,600 points per sweep for the lunar presets,
34,688 for nuScenes, as in the real scene-0061 sweep) times the preset's sweep count,
restricted to the point-cloud range. Run it on a quiet machine: another busy process makes
absolute times 4-10x off (the ratios hold better).
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from scafusion_core.allocator import retain_freed_memory  # noqa: E402
from scafusion_core.testing.fixtures import synthetic_batch  # noqa: E402

POINTS_PER_SWEEP = {'lunar-lite': 57_600, 'lunar': 57_600, 'nuscenes': 34_688}
STAGES = ('backbone', 'neck', 'vtransform', 'voxelize', 'lidar_encoder', 'fuser', 'attention',
          'bev_backbone', 'bev_neck', 'head')
TARGETS = {'lunar-lite': 50.0, 'lunar': 1000.0, 'nuscenes': 2500.0}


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


def preset_batch(cfg, batch_size=1, n_boxes=1):
    """Random images and matrices, realistic point counts, ``n_boxes`` GT boxes per sample."""
    batch = synthetic_batch(cfg, batch_size=batch_size, n_points=10, n_boxes=n_boxes)
    batch['points'] = [synthetic_sweeps(POINTS_PER_SWEEP[cfg.name], cfg.data.sweeps,
                                        cfg.voxelize.point_cloud_range, seed=b)
                       for b in range(batch_size)]
    return batch


def to_device(batch, device):
    """Move every tensor of ``batch`` (lists included) to ``device``."""
    def mv(v):
        if torch.is_tensor(v):
            return v.to(device)
        if isinstance(v, list):
            return [mv(x) for x in v]
        return v
    return {k: mv(v) for k, v in batch.items()}


def _peak_gib():
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 2 ** 20
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _sync(device):
    if str(device).startswith('cuda'):
        torch.cuda.synchronize()


class GemmProbe:
    """A 2048^2 fp32 GEMM on ``device``: this machine's dense roof, measured between forwards.

    On the CPU each call times the GEMM in both libraries torch carries, MKL (``torch.mm``)
    and oneDNN (``torch.ops.mkldnn._linear_pointwise``, where this torch build has it), and
    keeps the faster: the host's best fp32 GEMM. The two differ by 2x on some hosts: MKL runs
    its generic path on AMD CPUs, so on an AVX-512 Zen 5 ``torch.mm`` reached 104 GFLOP/s
    against oneDNN's 228-279 (stop 28), and a roof taken from MKL alone let the model's own
    convolutions run "faster than the roof" (``roof_fraction`` 1.69). ``gflops_by_library()``
    gives each library's median.
    """

    def __init__(self, device='cpu', n=2048):
        g = torch.Generator().manual_seed(0)
        self.a = torch.randn(n, n, generator=g).to(device)
        self.b = torch.randn(n, n, generator=g).to(device)
        self.flop = 2.0 * n ** 3
        self.device = device
        self.samples = []
        self.by_library = {'mkl' if str(device) == 'cpu' else str(device): []}
        if str(device) == 'cpu' and _onednn_gemm_available():
            self.b_t = self.b.t().contiguous()     # oneDNN's linear takes (N, K) weights
            self.by_library['onednn'] = []
        self()

    def _time(self, fn):
        _sync(self.device)
        t0 = time.perf_counter()
        fn()
        _sync(self.device)
        return self.flop / (time.perf_counter() - t0) / 1e9

    def __call__(self):
        rates = {}
        for lib in self.by_library:
            if lib == 'onednn':
                rates[lib] = self._time(lambda: torch.ops.mkldnn._linear_pointwise(
                    self.a, self.b_t, None, 'none', [], ''))
            else:
                rates[lib] = self._time(lambda: torch.mm(self.a, self.b))
            self.by_library[lib].append(rates[lib])
        self.samples.append(max(rates.values()))
        return self.samples[-1]

    def gflops(self):
        return statistics.median(self.samples[1:] or self.samples)

    def gflops_by_library(self):
        """Median GFLOP/s of each library's GEMM (``mkl``, ``onednn``; ``cuda`` on a GPU)."""
        return {lib: round(statistics.median(v[1:] or v), 1)
                for lib, v in self.by_library.items() if v}


def _onednn_gemm_available():
    """Whether this torch build runs oneDNN's fp32 linear on the CPU."""
    try:
        a = torch.ones(4, 4)
        y = torch.ops.mkldnn._linear_pointwise(a, a, None, 'none', [], '')
        return bool(torch.allclose(y, a @ a))
    except (RuntimeError, AttributeError):
        return False


class StageTimer:
    """Wall time per top-level stage of :class:`SCAFusion`, via forward hooks."""

    def __init__(self, model, device='cpu'):
        self.device = device
        self.ms = {}
        self._t0 = {}
        for name in STAGES:
            mod = getattr(model, name, None)
            if mod is None:
                continue
            mod.register_forward_pre_hook(self._pre(name))
            mod.register_forward_hook(self._post(name))

    def _pre(self, name):
        def hook(_m, _a):
            _sync(self.device)
            self._t0[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(_m, _a, _o):
            _sync(self.device)
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - self._t0[name]) * 1e3
        return hook


class ModuleTimer:
    """Wall time (ms, summed in ``ms``) inside every submodule of type ``kind``, via hooks."""

    def __init__(self, model, kind, device='cpu'):
        self.device = device
        self.ms = 0.0
        self.count = 0
        self._t0 = {}
        for mod in model.modules():
            if isinstance(mod, kind):
                mod.register_forward_pre_hook(self._pre)
                mod.register_forward_hook(self._post)
                self.count += 1

    def _pre(self, mod, _a):
        _sync(self.device)
        self._t0[id(mod)] = time.perf_counter()

    def _post(self, mod, _a, _o):
        _sync(self.device)
        self.ms += (time.perf_counter() - self._t0[id(mod)]) * 1e3


class SparsePairCounter:
    """Records each SparseEncoder convolution: real pairs, FLOPs and wall time.

    ``layers``: per convolution, in order, ``(weight shape, input sites, output sites, pairs,
    ms)``; ``flop``: their FLOPs, ``2 * pairs * C_in * C_out`` summed.
    """

    def __init__(self):
        import scafusion_core.models.lidar_encoder as le
        self.le = le
        self.orig = le.apply_table
        self.layers = []

    @property
    def flop(self) -> int:
        """FLOPs of the recorded convolutions."""
        return sum(2 * pairs * w[0] * w[-1] for w, _, _, pairs, _ in self.layers)

    def __enter__(self):
        def recorded(feats, weight, rules, **kw):
            t0 = time.perf_counter()
            out = self.orig(feats, weight, rules, **kw)
            ms = (time.perf_counter() - t0) * 1e3
            self.layers.append((list(weight.shape), int(feats.shape[0]), int(out.shape[0]),
                                int(rules.pairs()[1].shape[0]), ms))
            return out
        self.le.apply_table = recorded
        return self

    def __exit__(self, *exc):
        self.le.apply_table = self.orig


def sparse_layers(model, batch, device, gflops: float) -> list:
    """Per sparse convolution of one forward: shape, sites, pairs, ms, GFLOP and the share
    of the GEMM rate ``gflops`` it reaches (``over_gemm``)."""
    with SparsePairCounter() as t:
        _forward_s(model, batch, device)
    rows = []
    for w, n_in, n_out, pairs, ms in t.layers:
        flop = 2.0 * pairs * w[0] * w[-1]
        rows.append({'weight': w, 'sites_in': n_in, 'sites_out': n_out, 'pairs': pairs,
                     'ms': round(ms, 2), 'gflop': round(flop / 1e9, 3),
                     'over_gemm': round(flop / (ms * 1e-3) / 1e9 / gflops, 3)})
    return rows


def _new_image(model):
    """Forget the deploy graph's camera features, so the next forward runs as on a new image.

    The timed batches repeat one frame; the node's camera reuse (``model.camera_cache``) would
    otherwise return the first forward's features and time a LiDAR-only frame. ``run_sim``
    times the real stream, hits included.
    """
    cache = getattr(model, 'camera_cache', None)
    if cache is not None:
        cache.clear()


def _forward_s(model, batch, device):
    _new_image(model)
    _sync(device)
    t0 = time.perf_counter()
    with torch.inference_mode():
        model(batch)
    _sync(device)
    return time.perf_counter() - t0


def useful_flop(model, batch):
    """(dense FLOPs counted by torch, sparse FLOPs over real pairs) of one eval forward."""
    from torch.utils.flop_counter import FlopCounterMode
    _new_image(model)
    with SparsePairCounter() as sp, FlopCounterMode(display=False) as fc, \
            torch.inference_mode():
        model(batch)
    return fc.get_total_flops(), sp.flop


def run_shipped(repeats, device, path=None):
    """Child process: the shipped deploy file itself, every stage the node runs.

    The file's own detector (query count), sweeps (the batch holds the sweeps its metadata
    names) and point refiner; ``refiner_ms`` is the refiner's time inside the same forwards
    (a hook around it, as the Mona overhead is taken), ``refiner_share`` that over the
    detector's time (the forward minus the refiner).
    """
    from scafusion_ros.runtime import default_checkpoint, load_model
    path = path or default_checkpoint()
    model = load_model(path, device, log=lambda _t: None)   # the node's loader
    cfg = model.cfg
    batch = to_device(preset_batch(cfg), device)
    refiner = getattr(model, 'point_refiner', None)
    ms = []
    if refiner is not None:
        t0 = []

        def pre(_m, _a):
            _sync(device)
            t0[:] = [time.perf_counter()]

        def post(_m, _a, _o):
            _sync(device)
            ms.append((time.perf_counter() - t0[0]) * 1e3)
        refiner.register_forward_pre_hook(pre)
        refiner.register_forward_hook(post)
    probe = GemmProbe(device)
    _forward_s(model, batch, device)
    ms.clear()
    times = []
    for _ in range(repeats):
        probe()
        times.append(_forward_s(model, batch, device))
    fwd = statistics.median(times)
    gf = probe.gflops()
    res = {'checkpoint': os.path.relpath(path), 'forward_s': round(fwd, 4),
           'gemm_gflops': round(gf, 1), 'gemm_gflops_by_library': probe.gflops_by_library(),
           'shipped_frame_cost_gemm_gflop': round(fwd * gf, 1),
           'sweeps': int(cfg.data.sweeps), 'image_size': list(cfg.data.image_size),
           'num_proposals': int(cfg.head.num_proposals),
           'points': int(batch['points'][0].shape[0]), 'runs': len(times),
           'linear_backend': getattr(model, 'linear_backend', 'torch')}
    if refiner is not None and ms:
        r = statistics.median(ms)
        res['refiner_ms'] = round(r, 2)
        res['refiner_share'] = round(r / (fwd * 1e3 - r), 4)
    if device == 'cpu':
        dense, sparse = useful_flop(model, batch)
        res['useful_gflop'] = round((dense + sparse) / 1e9, 2)
        res['roof_fraction'] = round((dense + sparse) / 1e9 / (fwd * gf), 3)
        res['sparse_layers'] = sparse_layers(model, batch, device, gf)
    return res


def run_preset(name, repeats, device):
    """Child process: one preset's forward time, frame cost, FLOPs, stages and peak RSS."""
    from scafusion_core.config import get_preset
    from scafusion_core.model import SCAFusion
    torch.manual_seed(0)
    cfg = get_preset(name)
    model = SCAFusion(cfg, build_training_branches=False).eval().to(device)
    model.prepare_for_inference()
    backend = 'torch'
    if device == 'cpu':      # the node's choice of library for the linear layers (runtime.py)
        from scafusion_core.models.linear_backend import apply_linear_backend
        backend = apply_linear_backend(model, 'auto')
    batch = to_device(preset_batch(cfg), device)
    with torch.inference_mode():
        n_vox = model.voxelize(batch['points'])[0].shape[0]
    probe = GemmProbe(device)
    _forward_s(model, batch, device)                      # warm-up (kernels, caches)
    timer = StageTimer(model, device)
    times, stage_runs, faults = [], [], []
    for _ in range(repeats):
        probe()
        timer.ms = {}
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        times.append(_forward_s(model, batch, device))
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
        # 'other' (post-processing, glue) per forward: its forward time minus its stages
        stage_runs.append(dict(timer.ms, other=times[-1] * 1e3 - sum(timer.ms.values())))
    fwd = statistics.median(times)
    gf = probe.gflops()
    stages = {k: round(statistics.median(r.get(k, 0.0) for r in stage_runs), 1)
              for k in STAGES + ('other',) if any(k in r for r in stage_runs)}
    dense, sparse = useful_flop(model, batch)
    useful = (dense + sparse) / 1e9
    cost = fwd * gf
    res = {'forward_s': round(fwd, 4), 'runs': len(times), 'gemm_gflops': round(gf, 1),
           'gemm_gflops_by_library': probe.gflops_by_library(),
           'frame_cost_gemm_gflop': round(cost, 1), 'useful_gflop': round(useful, 2),
           'sparse_gflop': round(sparse / 1e9, 2), 'roof_fraction': round(useful / cost, 3),
           'stages_ms': stages, 'peak_rss_gib': round(_peak_gib(), 3),
           'page_faults_per_forward': int(statistics.median(faults)),
           'points': int(batch['points'][0].shape[0]), 'voxels': int(n_vox),
           'linear_backend': backend, 'target_frame_cost': TARGETS.get(name)}
    if name == 'lunar-lite' and device == 'cpu':
        res.update(torch_table_comparison(model, batch, probe, repeats))
        res.update(onnxruntime_comparison(model, batch, probe, repeats))
    if str(device).startswith('cuda'):
        with torch.autocast('cuda', dtype=torch.float16):
            _forward_s(model, batch, device)
            amp = statistics.median(_forward_s(model, batch, device) for _ in range(repeats))
        res['amp_forward_s'] = round(amp, 4)
        res['amp_frame_cost_gemm_gflop'] = round(amp * gf, 1)
    return res


def torch_table_comparison(model, batch, probe, repeats):
    """Default sparse path vs the pure-torch table path, interleaved, same process."""
    new, old = [], []
    for i in range(repeats):
        for native in ((True, False) if i % 2 == 0 else (False, True)):
            model.lidar_encoder.set_cpu_backend('native' if native else 'torch')
            probe()
            (new if native else old).append(_forward_s(model, batch, 'cpu'))
    model.lidar_encoder.set_cpu_backend('native')
    mn, mo = statistics.median(new), statistics.median(old)
    return {'torch_table_forward_s': round(mo, 4),
            'torch_table_frame_cost_gemm_gflop': round(mo * probe.gflops(), 1),
            'speedup_over_torch_table': round(mo / mn, 2)}


def onnxruntime_comparison(model, batch, probe, repeats):
    """PyTorch vs onnxruntime for the dense parts (same torch-side sparse path), interleaved."""
    try:
        from scafusion_core.onnx_deploy import export_onnx, OnnxRuntimeDetector
    except ImportError as exc:
        return {'onnxruntime': f'unavailable: {exc}'}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        export_onnx(model, tmp, batch)
        export_s = time.perf_counter() - t0
        det = OnnxRuntimeDetector(model, tmp, threads=torch.get_num_threads())
        det(batch)
        pt, ox = [], []
        for i in range(repeats):
            for m in ((model, det) if i % 2 == 0 else (det, model)):
                probe()
                t0 = time.perf_counter()
                with torch.inference_mode():
                    m(batch)
                (pt if m is model else ox).append(time.perf_counter() - t0)
    mp, mo = statistics.median(pt), statistics.median(ox)
    return {'onnxruntime_forward_s': round(mo, 4), 'onnxruntime_over_torch': round(mo / mp, 3),
            'onnx_export_s': round(export_s, 1)}


_BUSY = ('import os\n'
         'os.sched_setaffinity(0, {0})\n'
         'x = 0\n'
         'while True:\n'
         '    x += 1\n')


def run_contended(repeats):
    """Child process: lite forward quiet vs beside one busy process pinned to CPU 0."""
    from scafusion_core.config import get_preset
    from scafusion_core.model import SCAFusion
    torch.manual_seed(0)
    if os.environ.get('SCAFUSION_BENCH_THREADS'):
        torch.set_num_threads(int(os.environ['SCAFUSION_BENCH_THREADS']))
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).eval()
    model.prepare_for_inference()
    batch = preset_batch(cfg)
    _forward_s(model, batch, 'cpu')
    quiet, busy = [], []
    for i in range(repeats):
        quiet.append(_forward_s(model, batch, 'cpu'))
        proc = subprocess.Popen([sys.executable, '-c', _BUSY])
        try:
            time.sleep(0.2)
            busy.append(_forward_s(model, batch, 'cpu'))
        finally:
            proc.kill()
            proc.wait()
    q, b = statistics.median(quiet), statistics.median(busy)
    return {'contended_over_quiet': round(b / q, 3), 'quiet_forward_s': round(q, 4),
            'contended_forward_s': round(b, 4), 'runs_each': repeats,
            'torch_threads': torch.get_num_threads(),
            'omp_wait_policy': os.environ.get('OMP_WAIT_POLICY', ''),
            'gomp_spincount': os.environ.get('GOMP_SPINCOUNT', '')}


def run_train(repeats):
    """Child process: lite training iteration cost per sample, C kernels vs torch table."""
    from scafusion_core.config import get_preset
    from scafusion_core.model import SCAFusion
    from scafusion_core.training.train import loss_terms
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    batch = preset_batch(cfg, batch_size=2, n_boxes=4)
    probe = GemmProbe('cpu')

    def step():
        t0 = time.perf_counter()
        total = loss_terms(model(batch))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        return time.perf_counter() - t0
    step()
    new, old = [], []
    for i in range(repeats):
        for native in ((True, False) if i % 2 == 0 else (False, True)):
            model.lidar_encoder.set_cpu_backend('native' if native else 'torch')
            probe()
            (new if native else old).append(step())
    model.lidar_encoder.set_cpu_backend('native')
    gf = probe.gflops()
    tn, to = statistics.median(new), statistics.median(old)
    return {'train_iter_s': round(tn, 3), 'train_iter_torch_table_s': round(to, 3),
            'train_cost_gemm_gflop_per_sample': round(tn * gf / 2, 1),
            'train_cost_torch_table_gemm_gflop_per_sample': round(to * gf / 2, 1),
            'train_cost_ratio': round(tn / to, 3), 'gemm_gflops': round(gf, 1),
            'gemm_gflops_by_library': probe.gflops_by_library(),
            'runs_each': repeats, 'batch_size': 2}


def run_sim(frames, path=None):
    """Child process: the shipped lite model (or ``path``) on real simulator frames.

    One recorded scene replayed four times through the node's pipeline, in this process
    (A B B A, so a drift of the host's speed moves both arms alike): with the
    deploy graph's camera reuse (``model.camera_cache``, what the node runs; the camera runs at
    2 Hz against the LiDAR's 10 Hz, so most frames repeat an image or have none near enough)
    and with it off (every frame runs the camera stream). ``forward_s`` / ``forward_mean_s`` /
    ``forward_max_s`` are the first over its two replays; ``no_camera_reuse`` holds the
    second's. Per replay, ``camera_reuse_hits`` / ``camera_misses`` / ``camera_skipped``
    (every camera masked) count the frames, warm-up included.
    """
    from scafusion_core.sim.record import record
    from scafusion_ros.runtime import load_model
    from scafusion_ros.replay import replay
    model = load_model(path or '', log=lambda _t: None)
    cache = model.camera_cache
    warm = int(model.cfg.data.sweeps) + 1       # until every past sweep is there
    probe = GemmProbe('cpu')
    times = []
    t0 = {}

    def pre(_m, _a):
        probe()
        t0['t'] = time.perf_counter()

    def post(_m, _a, _o):
        times.append(time.perf_counter() - t0['t'])
    model.register_forward_pre_hook(pre)
    model.register_forward_hook(post)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        bag = os.path.join(tmp, 'scene')
        record(bag, 9005, 3.0, 640, 400, 'mcap', False, 2.0, progress=False)
        per_arm = {'reuse': [], 'no_reuse': []}
        for arm in ('reuse', 'no_reuse', 'no_reuse', 'reuse'):   # ABBA: drift cancels
            times.clear()
            model.camera_cache = cache if arm == 'reuse' else None
            if cache is not None:
                cache.clear()
            h0, m0 = cache.counts() if cache is not None else (0, 0)
            replay(bag, out=os.path.join(tmp, 'out_' + arm), model=model,
                   max_frames=frames + warm, progress=False, evaluate=False, plots=False,
                   write_bag=False, verbose=False)
            per_arm[arm] += times[warm:]
            n_timed = len(times) - warm
            if arm == 'reuse' and cache is not None:
                h, m = cache.counts()
                hits, misses = h - h0, m - m0             # warm-up frames included
    for arm, t in per_arm.items():
        runs[arm] = {'median_s': round(statistics.median(t), 4),
                     'mean_s': round(statistics.fmean(t), 4), 'max_s': round(max(t), 4)}
    if cache is not None:
        runs['reuse'].update(camera_reuse_hits=hits, camera_misses=misses,
                             camera_skipped=n_timed + warm - hits - misses)
    model.camera_cache = cache
    fwd = runs['reuse']['median_s']
    gf = probe.gflops()
    return {'forward_s': fwd, 'forward_mean_s': runs['reuse']['mean_s'],
            'forward_max_s': runs['reuse']['max_s'], 'frames': n_timed,
            'camera_reuse': runs['reuse'], 'no_camera_reuse': runs['no_reuse'],
            'mean_no_reuse_over_reuse': round(runs['no_reuse']['mean_s']
                                              / runs['reuse']['mean_s'], 3),
            'gemm_gflops': round(gf, 1),
            'gemm_gflops_by_library': probe.gflops_by_library(),
            'linear_backend': getattr(model, 'linear_backend', 'torch'),
            'frame_cost_gemm_gflop': round(fwd * gf, 1),
            'mean_frame_cost_gemm_gflop': round(runs['reuse']['mean_s'] * gf, 1),
            'seed': 9005, 'image': [640, 400], 'camera_hz': 2.0,
            'lidar_beams': 32, 'sweeps': int(model.cfg.data.sweeps), 'warm_up_frames': warm}


def run_ratio(repeats, placebo=False):
    """Child process: lunar SCAFusion (deploy) vs BEVFusion baseline, interleaved.

    ``placebo``: the same measurement with a second copy of the baseline in SCAFusion's place
    (the same weights, the same work): its ratios show this host's noise floor.

    The baseline carries the SCAFusion model's weights for every part they share, so the two
    forwards differ only in what SCAFusion adds: Mona inside the backbone and SCA after the
    fuser. Each forward's stages, and each of the 24 Mona adapters, are timed by forward
    hooks. ``scafusion_over_baseline`` is ``(T_b + T_mona + T_sca) / T_b``: ``T_b`` the
    baseline's median forward, ``T_mona`` the median over SCAFusion's forwards of the time
    spent inside its adapters and ``T_sca`` SCA's median, all inside the same end-to-end
    forwards (a module timed alone in a loop runs with warm caches and hides a third of
    Mona's cost; inside the forward it pays for the real cache state).

    Beside it: ``_backbone_pairs``, the same with Mona's share taken as the median over the
    adjacent pairs of (SCAFusion backbone - baseline backbone), which also holds any indirect
    cost Mona puts on the Swin layers around it (``scafusion_extra_ms.mona_indirect`` is the
    difference); it subtracts two 250-450 ms timings, so its spread between runs is a few per
    cent of the frame. The end-to-end ratio of the forward medians (``_end_to_end``): on this
    2-core host one lunar forward varies by up to 25 % between runs, more than the 3.5 % it is
    asked to resolve, and the stages SCAFusion shares with the baseline (the same weights, the
    same work) carry that noise without carrying any of the difference.
    """
    from scafusion_core.config import baseline, get_preset
    from scafusion_core.model import SCAFusion
    from scafusion_core.models.mona import Mona
    torch.manual_seed(0)
    full = SCAFusion(baseline('lunar') if placebo else get_preset('lunar'),
                     build_training_branches=False).eval()
    base = SCAFusion(baseline('lunar'), build_training_branches=False).eval()
    shared = {k: v for k, v in full.state_dict().items() if k in base.state_dict()}
    bad = base.load_state_dict(shared, strict=False)
    if bad.missing_keys:
        raise RuntimeError(f'baseline keys not in SCAFusion: {bad.missing_keys[:5]}')
    for m in (full, base):
        m.prepare_for_inference()
    batch = preset_batch(full.cfg)
    timers = {id(full): StageTimer(full), id(base): StageTimer(base)}
    mona = ModuleTimer(full, Mona)
    _forward_s(full, batch, 'cpu')  # warm-up both
    _forward_s(base, batch, 'cpu')
    tf, tb, bf, bb, sca, in_mona = [], [], [], [], [], []
    stages = {id(full): [], id(base): []}
    faults = {id(full): [], id(base): []}
    for i in range(repeats):
        order = (full, base) if i % 2 == 0 else (base, full)
        for m in order:
            timers[id(m)].ms.clear()
            mona.ms = 0.0
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t = _forward_s(m, batch, 'cpu')
            faults[id(m)].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
            (tf if m is full else tb).append(t)
            (bf if m is full else bb).append(timers[id(m)].ms['backbone'] / 1e3)
            if m is full:
                sca.append(timers[id(m)].ms.get('attention', 0.0) / 1e3)
                in_mona.append(mona.ms / 1e3)
            stages[id(m)].append(dict(timers[id(m)].ms, other=t * 1e3 - sum(
                timers[id(m)].ms.values())))
    mf, mb = statistics.median(tf), statistics.median(tb)
    d_mona = statistics.median(f - b for f, b in zip(bf, bb))
    t_mona = statistics.median(in_mona)
    t_sca = statistics.median(sca)
    pairwise = statistics.median(f / b for f, b in zip(tf, tb))
    return {'scafusion_over_baseline': round((mb + t_mona + t_sca) / mb, 4),
            'scafusion_over_baseline_backbone_pairs': round((mb + d_mona + t_sca) / mb, 4),
            'scafusion_extra_ms': {'mona': round(t_mona * 1e3, 1),
                                   'mona_backbone_pairs': round(d_mona * 1e3, 1),
                                   'mona_indirect': round((d_mona - t_mona) * 1e3, 1),
                                   'sca': round(t_sca * 1e3, 1), 'adapters': mona.count},
            'backbone_ms': {'scafusion': round(statistics.median(bf) * 1e3, 1),
                            'baseline': round(statistics.median(bb) * 1e3, 1),
                            'pairs': len(bf)},
            'scafusion_forward_s': round(mf, 3), 'baseline_forward_s': round(mb, 3),
            'runs_each': repeats,
            # median per stage of the end-to-end forwards, to see where they differ
            'stages_ms': {tag: {k: round(statistics.median(r[k] for r in stages[id(m)]), 1)
                                for k in stages[id(m)][0]}
                          for tag, m in (('scafusion', full), ('baseline', base))},
            'page_faults_per_forward': {'scafusion': int(statistics.median(faults[id(full)])),
                                        'baseline': int(statistics.median(faults[id(base)]))},
            'scafusion_over_baseline_end_to_end': round(mf / mb, 4),
            'scafusion_over_baseline_pairwise': round(pairwise, 4),
            'scafusion_over_baseline_min': round(min(tf) / min(tb), 4)}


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


def _child(args, env=None):
    proc = subprocess.run([sys.executable, os.path.abspath(__file__)] + args,
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f'bench child {args} failed:\n{proc.stderr[-4000:]}')
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
    """Run every measurement (each in its own process) and print the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='fewer repeats (smoke run)')
    ap.add_argument('--device', default='cpu', help='cpu or cuda')
    ap.add_argument('--presets', default='lunar-lite,lunar,nuscenes')
    ap.add_argument('--checkpoint', default='', help='deploy file of the shipped entry '
                    '(default: the shipped one)')
    ap.add_argument('--shipped-only', action='store_true', help='time only the shipped entry '
                    '(of --checkpoint) and print its JSON')
    ap.add_argument('--child', nargs=2, metavar=('KIND', 'ARG'), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        kind, arg = args.child
        # as the node, replay, eval and training run (scafusion_core/allocator.py)
        retained = retain_freed_memory()
        if kind == 'preset':
            name, reps = arg.split(':')
            res = run_preset(name, int(reps), args.device)
        elif kind == 'shipped':
            res = run_shipped(int(arg), args.device, args.checkpoint or None)
        elif kind == 'contended':
            res = run_contended(int(arg))
        elif kind == 'train':
            res = run_train(int(arg))
        elif kind == 'sim':
            res = run_sim(int(arg), args.checkpoint or None)
        elif kind == 'placebo':
            res = run_ratio(int(arg), placebo=True)
        else:
            res = run_ratio(int(arg))
        res['retain_freed_memory'] = retained
        print(json.dumps(res))
        return 0
    t0 = time.perf_counter()
    quick = args.quick
    reps = 2 if quick else 5
    dev = args.device
    result = {'device': dev, 'torch_threads': torch.get_num_threads(),
              'cpu_count': os.cpu_count(), 'presets': {}}
    from scafusion_core.models import sparse_native
    result['sparse_kernels'] = 'c' if sparse_native.available() else \
        f'torch ({sparse_native.load_error()})'
    result['sparse_kernels_vector_path'] = sparse_native.vector_path()
    dev_arg = ['--device', dev]
    for name in [p for p in args.presets.split(',') if p and not args.shipped_only]:
        result['presets'][name] = _child(['--child', 'preset', f'{name}:{reps}'] + dev_arg)
    ck_arg = ['--checkpoint', os.path.abspath(args.checkpoint)] if args.checkpoint else []
    result['shipped'] = _child(['--child', 'shipped', str(reps)] + dev_arg + ck_arg)
    if args.shipped_only:
        if dev == 'cpu':
            sim = _child(['--child', 'sim', str(10 if quick else 20)] + ck_arg)
            result['shipped']['shipped_sim_frame_cost_gemm_gflop'] = \
                sim['frame_cost_gemm_gflop']
            result['shipped']['sim_frames'] = sim
        for key in ('sparse_kernels', 'sparse_kernels_vector_path'):
            result['shipped'][key] = result[key]
        print(json.dumps(result['shipped']))
        return 0
    result['shipped_frame_cost_gemm_gflop'] = result['shipped']['shipped_frame_cost_gemm_gflop']
    if dev == 'cpu':
        n = str(3 if quick else 5)
        # as the node runs (libgomp spins 3000 iterations, see scafusion_ros/__init__.py),
        # with libgomp's default spinning, passive waits, and one torch thread
        env = {k: v for k, v in os.environ.items()
               if k not in ('OMP_WAIT_POLICY', 'GOMP_SPINCOUNT')}
        result['contended'] = _child(['--child', 'contended', n],
                                     env={**env, 'GOMP_SPINCOUNT': '3000'})
        result['contended_over_quiet'] = result['contended']['contended_over_quiet']
        result['contended_omp_default'] = _child(['--child', 'contended', n], env=env)
        result['contended_omp_passive'] = _child(['--child', 'contended', n],
                                                 env={**env, 'OMP_WAIT_POLICY': 'PASSIVE'})
        result['contended_1_thread'] = _child(['--child', 'contended', n],
                                              env={**env, 'GOMP_SPINCOUNT': '3000',
                                                   'SCAFUSION_BENCH_THREADS': '1'})
        result['train'] = _child(['--child', 'train', str(2 if quick else 3)])
        result['train_cost_gemm_gflop_per_sample'] = \
            result['train']['train_cost_gemm_gflop_per_sample']
        result['sim_frames'] = _child(['--child', 'sim', str(10 if quick else 20)])
        result.update(_child(['--child', 'ratio', str(2 if quick else 15)]))
        # the same with the baseline against itself: the noise floor of those ratios
        placebo = _child(['--child', 'placebo', str(2 if quick else 15)])
        result['placebo'] = {k: placebo[k] for k in (
            'scafusion_over_baseline', 'scafusion_over_baseline_backbone_pairs',
            'scafusion_over_baseline_end_to_end',
            'scafusion_over_baseline_pairwise', 'scafusion_over_baseline_min',
            'scafusion_extra_ms', 'scafusion_forward_s', 'baseline_forward_s')}
        from scafusion_core.testing.pool_memory import pool_memory_benchmark
        mem = pool_memory_benchmark()
        t = pool_timing(2 if quick else 3)
        result['lean_pool_memory_ratio'] = round(mem['ratio'], 4)
        result['pool'] = {'lean_peak_mib': round(mem['lean'] / 2 ** 20, 1),
                          'reference_peak_mib': round(mem['reference'] / 2 ** 20, 1),
                          'lean_s': t['lean'], 'reference_s': t['reference']}
    goals = {}
    for name, r in result['presets'].items():
        if name in TARGETS:
            goals[f'{name}_frame_cost<={TARGETS[name]:g}'] = r['frame_cost_gemm_gflop'] \
                <= TARGETS[name]
    lite = result['presets'].get('lunar-lite')
    if lite:
        goals['lunar-lite_roof_fraction>=0.3'] = lite['roof_fraction'] >= 0.3
    if 'contended_over_quiet' in result:
        goals['contended_over_quiet<=2.5'] = result['contended_over_quiet'] <= 2.5
        goals['train_cost_ratio<=0.333'] = result['train']['train_cost_ratio'] <= 1 / 3
        goals['scafusion_over_baseline<=1.035'] = result['scafusion_over_baseline'] <= 1.035
        goals['lean_pool_memory_ratio<=0.5'] = result['lean_pool_memory_ratio'] <= 0.5
    result['goals'] = goals
    result['bench_s'] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
