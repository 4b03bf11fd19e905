#!/usr/bin/env python3
"""Average the weights of training checkpoints of one model (a "model soup").

Usage::

    python tools/average_checkpoints.py A/latest.pt B/latest.pt --out soup.pt [--weights 0.5,0.5]
    scafusion export soup.pt --out soup_h.safetensors --half

Every input must be a ``scafusion train`` checkpoint of the same preset, parts and classes
(``meta``), with the same state-dict keys and shapes; otherwise the tool names what differs
and writes nothing. Floating tensors (weights and BatchNorm running statistics) are averaged
with ``--weights`` (default: equal); integer tensors (BatchNorm's ``num_batches_tracked``)
are taken from the first input. The output holds the first input's ``meta``, ``train_cfg``
and ``yaw_period_pi`` and no optimizer state, so ``scafusion export`` reads it and a
``scafusion train --load-from`` starts from its weights. Averaging fine-tunes of one start
(two seeds, or consecutive cycles) is the use it is meant for: weights of unrelated trainings
do not average into a working model.
"""
import argparse
from typing import List, Sequence

import torch

from scafusion_core.checkpoint import read_torch


def load(path: str) -> dict:
    """Read one training checkpoint (``weights_only``); SystemExit naming a bad file."""
    try:
        ckpt = read_torch(path)
    except Exception as exc:  # noqa: BLE001 - the message names the file
        raise SystemExit(f'average_checkpoints: cannot read {path}: {exc}') from exc
    if not isinstance(ckpt, dict) or 'model' not in ckpt or 'meta' not in ckpt:
        raise SystemExit(f'average_checkpoints: {path} is not a scafusion train checkpoint '
                         "(no 'model' / 'meta')")
    return ckpt


def average(ckpts: Sequence[dict], weights: Sequence[float], names: Sequence[str]) -> dict:
    """Return the weighted average of the ``model`` state dicts of ``ckpts``.

    Raises SystemExit when metadata, keys or shapes differ (naming the input and the keys).
    """
    first = ckpts[0]
    for c, n in zip(ckpts[1:], names[1:]):
        for k in ('preset', 'switches', 'class_names', 'data', 'head'):
            if c['meta'].get(k) != first['meta'].get(k):
                raise SystemExit(f"average_checkpoints: {n}: meta '{k}' differs from "
                                 f'{names[0]}: {c["meta"].get(k)!r} vs {first["meta"].get(k)!r}')
        missing = sorted(set(first['model']) - set(c['model']))
        unexpected = sorted(set(c['model']) - set(first['model']))
        if missing or unexpected:
            raise SystemExit(f'average_checkpoints: {n}: missing keys {missing[:8]}, '
                             f'unexpected keys {unexpected[:8]} against {names[0]}')
        bad = [k for k, v in first['model'].items() if c['model'][k].shape != v.shape]
        if bad:
            raise SystemExit(f'average_checkpoints: {n}: shapes differ for {bad[:8]}')
    out = {}
    for k, v in first['model'].items():
        if v.is_floating_point():
            acc = torch.zeros_like(v, dtype=torch.float64)
            for c, w in zip(ckpts, weights):
                acc += float(w) * c['model'][k].to(torch.float64)
            out[k] = acc.to(v.dtype)
        else:
            out[k] = v.clone()
    return out


def parse_weights(text: str, n: int) -> List[float]:
    """``'0.5,0.5'`` -> weights summing to 1 (SystemExit on a wrong count or sum)."""
    if not text:
        return [1.0 / n] * n
    w = [float(x) for x in text.split(',')]
    if len(w) != n or any(x < 0 for x in w) or abs(sum(w) - 1.0) > 1e-6:
        raise SystemExit(f'average_checkpoints: --weights needs {n} non-negative values '
                         f'summing to 1, got {text!r}')
    return w


def main(argv=None) -> int:
    """Run the tool."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('checkpoints', nargs='+')
    p.add_argument('--out', required=True)
    p.add_argument('--weights', default='', help='comma-separated, summing to 1')
    args = p.parse_args(argv)
    if len(args.checkpoints) < 2:
        raise SystemExit('average_checkpoints: give at least two checkpoints')
    weights = parse_weights(args.weights, len(args.checkpoints))
    ckpts = [load(c) for c in args.checkpoints]
    model = average(ckpts, weights, args.checkpoints)
    first = ckpts[0]
    out = {'model': model, 'meta': first['meta'], 'epoch': first.get('epoch', 0),
           'iter': first.get('iter', 0), 'train_cfg': first.get('train_cfg', {}),
           'yaw_period_pi': first.get('yaw_period_pi', []),
           'averaged_from': {'checkpoints': list(args.checkpoints), 'weights': weights}}
    torch.save(out, args.out)
    print(f'averaged {len(ckpts)} checkpoints ({", ".join(f"{w:g}" for w in weights)}) '
          f'-> {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
