"""Same-process A/B of the shipped lite forward: float32 against lower-precision linear layers.

``python bench/precision_ab.py [--runs 15] [--threads 1] [--variants fp32,int8,...] [--layers]``;
the last stdout line is one JSON object.

Variants (each a copy of the shipped deploy model, :func:`quantize_linear` applied to the same
53 layers, :func:`quantizable_linears`: Swin's and Mona's linears but Mona's ``project2``, the
TransFusion decoder's ``linear1`` / ``linear2``):

- ``fp32``: the shipped model;
- ``int8`` / ``int8_x86`` / ``int8_onednn``: dynamic int8 (per-channel int8 weights, inputs
  quantized per call) packed by the ``fbgemm`` / ``x86`` / ``onednn`` engine;
- ``fp16w``: float16-stored weights on fbgemm's fp16 GEMM (float32 arithmetic);
- ``fp32_onednn``: float32, every plain linear on oneDNN instead of MKL (the node's
  ``linear_backend``, :mod:`scafusion_core.models.linear_backend`); ``fp32`` is MKL;
- ``channels_last``: float32 on MKL, the dense BEV stages (fuser, SCA, SECOND, SECONDFPN) in
  channels-last memory layout (:func:`to_channels_last`), back to NCHW before the head.

All sides run the same synthetic batch (``bench/model.py``'s), alternating in a rotating
order, in one process; per stage (forward hooks) and ``total`` the median milliseconds, and
``linears``: the time inside the swapped layers (hooks on each). ``change`` is relative to
``fp32``. ``max_score_diff``: the largest score difference to ``fp32`` on that batch.

``--layers`` adds ``layers_ms``: every swapped layer called alone on the input it got in the
forward, summed medians, for the variants above plus ``bf16`` / ``fp16`` (weights and input
cast, ``F.linear`` in that dtype: no native bf16 / fp16 arithmetic on an AVX2 CPU).

``--clock cpu`` (the default with one thread) times the main thread's CPU time, which a busy
neighbour inflates far less than the wall clock.

Result (AMD EPYC Zen 3, 2 cores, AVX2 + FMA + F16C, no AVX-512 / VNNI / BF16; torch 2.13 CPU;
host loaded, load 6.1-6.6; two runs of ``--runs 21 --layers``): the swapped layers 25-27 ms
-> 19.5-21 ms with int8 (-21 to -25 %), the backbone -5 to -10 %, the whole frame (307-317 ms)
-0.5 to -3.3 %: below the 5 % that would make int8 a deploy option. Even free linears would
save under 9 % of the frame (the sparse encoder is about half of it). ``fp16w`` +14-18 % on
the layers; ``bf16`` / ``fp16`` arithmetic 7x slower (layers alone). int8 on the validation
set (``scafusion eval ... lunar18_val_b --hazards``, the bench's int8 applied after
``load_deploy``): every hazard figure equal to float32 (recall 80.2 %, precision 95.6 %,
camera-only 28.0 %, rocks caught 95.6 %), mAP 72.5 -> 72.4, NDS 70.5; scores within 0.016.
"""
import argparse
import contextlib
import copy
import json
import os
import statistics
import sys
import time
import warnings
from typing import Dict, List

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from scafusion_core.allocator import retain_freed_memory  # noqa: E402


def quantizable_linears(model: nn.Module) -> List[str]:
    """Names (in ``model``) of the linear layers :func:`quantize_linear` swaps.

    Every exact ``nn.Linear`` of the camera backbone (Swin's ``qkv`` / ``proj`` / MLPs / patch
    merges, Mona's ``project1``) and of the head (the decoder's ``linear1`` / ``linear2``), but
    Mona's ``project2``: its inference path reads ``project2.weight`` for a fused residual GEMM
    (``mona.py``), which a packed layer lacks. ``nn.MultiheadAttention``'s projections are not
    ``nn.Linear`` (PyTorch does not quantize them dynamically); convolutions stay float32.
    """
    names = []
    for prefix in ('backbone', 'head'):
        root = getattr(model, prefix, None)
        if root is None:
            continue
        for name, mod in root.named_modules():
            if type(mod) is not nn.Linear:      # exact: MultiheadAttention's out_proj is not
                continue
            if name.rsplit('.', 1)[-1] == 'project2' and '.mona' in f'.{name}':
                continue                        # Mona reads project2.weight (fused residual)
            names.append(f'{prefix}.{name}')
    return names


def check_engine(engine: str) -> str:
    """``engine`` if this torch build supports it (``torch.backends.quantized``), else error."""
    supported = torch.backends.quantized.supported_engines
    if engine not in supported:
        raise ValueError(f'quantized engine {engine!r} is not supported by this torch build '
                         f'(supported: {supported})')
    return engine


@contextlib.contextmanager
def _packing_engine(engine: str):
    old = torch.backends.quantized.engine
    torch.backends.quantized.engine = engine
    try:
        yield
    finally:
        torch.backends.quantized.engine = old


def quantize_linear(model: nn.Module, engine: str = 'fbgemm',
                    dtype: torch.dtype = torch.qint8) -> Dict[str, object]:
    """Turn :func:`quantizable_linears` of ``model`` (an eval CPU model) into int8, in place.

    PyTorch's dynamic quantization (``torch.ao.quantization.quantize_dynamic``): per-channel
    int8 weights packed once by ``engine`` (the process-wide engine is set for the packing
    only; a packed layer runs on the engine that packed it), each call quantizes its input
    from the input's own range, multiplies in integers, returns float32. Returns a summary:
    ``engine``, ``dtype``, ``layers`` (how many were swapped). ``dtype=torch.float16`` packs
    float16 weights instead (fbgemm's fp16 GEMM: float32 arithmetic on float16-stored
    weights).
    """
    from torch.ao.quantization import (float16_dynamic_qconfig, per_channel_dynamic_qconfig,
                                       quantize_dynamic)
    if dtype not in (torch.qint8, torch.float16):
        raise ValueError(f'dtype must be torch.qint8 or torch.float16, got {dtype}')
    qconfig = per_channel_dynamic_qconfig if dtype == torch.qint8 else float16_dynamic_qconfig
    if model.training:
        raise RuntimeError('quantize_linear is for inference: call model.eval() first')
    engine = check_engine(engine)
    names = quantizable_linears(model)
    with _packing_engine(engine), warnings.catch_warnings():
        warnings.simplefilter('ignore')         # torch.ao.quantization's deprecation notice
        for prefix in ('backbone', 'head'):
            root = getattr(model, prefix, None)
            spec = {n[len(prefix) + 1:]: qconfig for n in names
                    if n.startswith(prefix + '.')}
            if root is not None and spec:
                quantize_dynamic(root, qconfig_spec=spec, dtype=dtype, inplace=True)
    return {'engine': engine, 'dtype': str(dtype).replace('torch.', ''), 'layers': len(names)}


VARIANTS = {'fp32': None, 'int8': ('fbgemm', torch.qint8), 'int8_x86': ('x86', torch.qint8),
            'int8_onednn': ('onednn', torch.qint8), 'fp16w': ('fbgemm', torch.float16),
            'fp32_onednn': 'onednn', 'channels_last': 'channels_last'}

# the dense BEV stages between the two BEVs and the head (``fp32`` runs them NCHW)
DENSE_BEV_STAGES = ('fuser', 'attention', 'bev_backbone', 'bev_neck')


def to_channels_last(model: nn.Module) -> nn.Module:
    """Run ``model``'s dense BEV stages in channels-last (NHWC) memory layout, in place.

    Their weights are converted, the fused BEV enters them channels-last (a pre-hook on the
    fuser) and leaves them contiguous NCHW again before the head (whose decoder flattens the
    map with ``view``). The values are the same; the convolutions choose other kernels.
    """
    for name in DENSE_BEV_STAGES:
        mod = getattr(model, name, None)
        if mod is not None:
            mod.to(memory_format=torch.channels_last)

    def nhwc(_m, args):
        (feats,) = args
        return ([f.contiguous(memory_format=torch.channels_last) for f in feats],)

    def nchw(_m, args):
        return tuple(a.contiguous() if torch.is_tensor(a) else a for a in args)
    model.fuser.register_forward_pre_hook(nhwc)
    model.head.register_forward_pre_hook(nchw)
    return model


class _CastLinear(nn.Module):
    """``F.linear`` with weights and input in ``dtype`` (float32 out), for ``--layers``."""

    def __init__(self, lin, dtype):
        super().__init__()
        self.w = lin.weight.to(dtype)
        self.b = None if lin.bias is None else lin.bias.to(dtype)
        self.dtype = dtype

    def forward(self, x):
        return F.linear(x.to(self.dtype), self.w, self.b).float()


def _get(model, name):
    for part in name.split('.'):
        model = model[int(part)] if part.isdigit() else getattr(model, part)
    return model


def layer_times(models, names, batch, clock, runs):
    """Sum over ``names`` of each layer's median time alone, per variant (ms)."""
    inputs = {}
    hooks = [_get(models['fp32'], n).register_forward_hook(
        lambda m, a, o, n=n: inputs.__setitem__(n, a[0].clone())) for n in names]
    models['fp32'](batch)
    for h in hooks:
        h.remove()
    total = {}
    for n in names:
        lin = _get(models['fp32'], n)
        sides = {k: _get(m, n) for k, m in models.items()}
        sides.update(bf16=_CastLinear(lin, torch.bfloat16), fp16=_CastLinear(lin, torch.float16))
        t = {k: [] for k in sides}
        for rep in range(runs):
            for k, mod in sides.items():
                t0 = clock()
                mod(inputs[n])
                t[k].append(clock() - t0)
        for k, v in t.items():
            total[k] = total.get(k, 0.0) + statistics.median(v) * 1e3
    return {k: round(v, 2) for k, v in total.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--runs', type=int, default=15)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--clock', choices=('cpu', 'wall'), default=None)
    ap.add_argument('--variants', default='fp32,int8,int8_x86,fp16w')
    ap.add_argument('--layers', action='store_true')
    args = ap.parse_args(argv)
    retain_freed_memory()
    torch.set_num_threads(args.threads)
    clock_name = args.clock or ('cpu' if args.threads == 1 else 'wall')
    clock = time.thread_time if clock_name == 'cpu' else time.perf_counter
    from bench.model import preset_batch, STAGES
    from scafusion_core.deploy import load_deploy
    from scafusion_core.models.linear_backend import apply_linear_backend
    from scafusion_ros.runtime import default_checkpoint
    base = load_deploy(default_checkpoint(), device='cpu')
    base.camera_cache = None   # one repeated batch: every forward runs the camera stream
    names = quantizable_linears(base)
    batch = preset_batch(base.cfg)
    variants = ['fp32'] + [v for v in args.variants.split(',') if v != 'fp32']
    models = {}
    for v in variants:
        m = copy.deepcopy(base)
        if VARIANTS[v] == 'onednn':
            apply_linear_backend(m, 'onednn')
        elif VARIANTS[v] == 'channels_last':
            to_channels_last(m)
        elif VARIANTS[v] is not None:
            quantize_linear(m, engine=VARIANTS[v][0], dtype=VARIANTS[v][1])
        models[v] = m
    ms, t0 = {}, {}

    def timed(mod, key):
        mod.register_forward_pre_hook(lambda m, a: t0.__setitem__(id(m), clock()))
        mod.register_forward_hook(lambda m, a, o: ms.__setitem__(
            key, ms.get(key, 0.0) + (clock() - t0[id(m)]) * 1e3))

    for m in models.values():
        for name in STAGES:
            if getattr(m, name, None) is not None:
                timed(getattr(m, name), name)
        for n in names:
            timed(_get(m, n), 'linears')

    def forward(v):
        ms.clear()
        t = clock()
        out = models[v](batch)
        return out, dict(ms, total=(clock() - t) * 1e3)

    runs = {v: [] for v in variants}
    res = {'threads': args.threads, 'clock': clock_name, 'runs': args.runs,
           'swapped_layers': len(names), 'max_score_diff': {}, 'stages_ms': {}}
    with torch.inference_mode():
        ref = forward('fp32')[0]
        for v in variants[1:]:
            out = forward(v)[0]
            res['max_score_diff'][v] = round(max(
                float(np.abs(np.asarray(a.scores) - np.asarray(b.scores)).max())
                for a, b in zip(ref, out)), 5)
        for rep in range(args.runs):
            k = rep % len(variants)
            for v in variants[k:] + variants[:k]:
                runs[v].append(forward(v)[1])
        if args.layers:
            res['layers_ms'] = layer_times(models, names, batch, clock, args.runs)
    for key in runs['fp32'][0]:
        row = {v: round(statistics.median(r[key] for r in runs[v]), 1) for v in variants}
        for v in variants[1:]:
            row[f'{v}_change'] = round((row[v] - row['fp32']) / row['fp32'], 3)
        res['stages_ms'][key] = row
    res['loadavg'] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(res))


if __name__ == '__main__':
    main()
