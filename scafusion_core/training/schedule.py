"""Learning-rate schedule of spec 3.11: linear warm-up, then cosine annealing to a floor.

This is mmcv's ``CosineAnnealingLrUpdaterHook`` (``min_lr_ratio``) with ``warmup='linear'``
and ``by_epoch=False``, written as a factor for :class:`torch.optim.lr_scheduler.LambdaLR`:

- cosine: ``f(i) = m + (1 - m) * (1 + cos(pi * i / T)) / 2`` with ``m = min_lr_ratio`` and
  ``T = total_iters``, so ``f(0) = 1`` and ``f(T) = m``;
- warm-up (``i < W``): ``f(i) * (1 - (1 - i / W) * (1 - r))`` with ``r = warmup_ratio``, so
  the first iteration runs at ``r * lr`` and the factor reaches the cosine curve at ``i = W``.

``LambdaLR`` calls the factor with the number of optimiser steps taken so far, so iteration
``i`` (0-based) trains at ``base_lr * factor(i)`` when ``scheduler.step()`` follows every
``optimizer.step()``.
"""
import math

import torch


def cosine_factor(it: int, total_iters: int, min_lr_ratio: float = 1e-3) -> float:
    """Cosine-annealing factor at iteration ``it`` of ``total_iters`` (1 -> ``min_lr_ratio``)."""
    t = min(max(int(it), 0), max(int(total_iters), 1))
    cos = (1.0 + math.cos(math.pi * t / max(int(total_iters), 1))) / 2.0
    return min_lr_ratio + (1.0 - min_lr_ratio) * cos


def lr_factor(it: int, total_iters: int, warmup_iters: int = 500,
              warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3) -> float:
    """Factor on the base learning rate at iteration ``it`` (module docstring)."""
    f = cosine_factor(it, total_iters, min_lr_ratio)
    if warmup_iters > 0 and it < warmup_iters:
        k = (1.0 - it / warmup_iters) * (1.0 - warmup_ratio)
        f *= 1.0 - k
    return f


def build_scheduler(optimizer: torch.optim.Optimizer, total_iters: int, warmup_iters: int,
                    warmup_ratio: float, min_lr_ratio: float
                    ) -> torch.optim.lr_scheduler.LambdaLR:
    """Return a plain ``LambdaLR`` with :func:`lr_factor` (step it once per iteration)."""
    def factor(it):
        return lr_factor(it, total_iters, warmup_iters, warmup_ratio, min_lr_ratio)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
