"""Shared helpers of the training tests (a tiny preset, a converted fixture dataroot).

Also tests the learning-rate schedule and the optimiser's parameter selection.
"""
import dataclasses
import math

import pytest
import torch
from torch import nn

from scafusion_core import config
from scafusion_core.model import SCAFusion
from scafusion_core.models.backbone import DropPath
from scafusion_core.training import schedule
from scafusion_core.training.train import build_optimizer

TINY = 'tiny-test'


def tiny_config(**switches):
    """Lunar-lite shrunk for tests: 32x64 image, +-12.8 m, 16 proposals (name ``tiny-test``)."""
    cfg = config.lunar_lite(**switches)
    rep = dataclasses.replace
    im, r = (32, 64), 12.8
    cfg = rep(cfg, geometry=rep(cfg.geometry, point_cloud_range=(-r, -r, -5.0, r, r, 3.0)))
    cfg.name = TINY
    cfg.data = rep(cfg.data, image_size=im, resize_lim_train=(0.9, 1.1), resize_test=1.0,
                   sweeps=1)
    cfg.vtransform = rep(cfg.vtransform, image_size=im, feature_size=(4, 8),
                         dbound=(1.0, 17.0, 4.0))
    cfg.head = rep(cfg.head, num_proposals=16,
                   post_center_range=(-r - 2, -r - 2, -10.0, r + 2, r + 2, 10.0))
    cfg.train = rep(cfg.train, warmup_iters=2, batch_size=1)
    return cfg


@pytest.fixture
def tiny_preset(monkeypatch):
    """Register ``tiny-test`` in the preset table for one test."""
    monkeypatch.setitem(config.PRESETS, TINY, tiny_config)
    return TINY


def make_dataroot(root, n_scans=11):
    """Convert one fixture bag (``n_scans // 5 + 1`` samples) into ``root/ds``, split 'train'."""
    from scafusion_ros import bag2nus
    from test_bag2nus_fixture import make_bag
    make_bag(root / 'bag', n_scans=n_scans)
    return bag2nus.convert([root / 'bag'], root / 'ds', split='train')


def deterministic_train_mode(model):
    """Train mode with BatchNorm on running statistics and no dropout / drop-path."""
    model.train()
    for m in model.modules():
        if isinstance(m, (nn.modules.batchnorm._BatchNorm, nn.Dropout, DropPath,
                          nn.MultiheadAttention)):
            m.eval()
    return model


def test_schedule_values():
    total, w, r, m = 100, 10, 1.0 / 3.0, 1e-3
    f = [schedule.lr_factor(i, total, w, r, m) for i in range(total + 1)]
    assert f[0] == pytest.approx(r * schedule.cosine_factor(0, total, m))
    assert f[0] == pytest.approx(1.0 / 3.0)
    # linear warm-up on top of the cosine curve
    for i in range(w):
        k = (1 - i / w) * (1 - r)
        assert f[i] == pytest.approx((1 - k) * (m + (1 - m) * (1 + math.cos(math.pi * i / total))
                                                / 2))
    assert all(a < b for a, b in zip(f[:w], f[1:w + 1]))
    assert f[w] == pytest.approx(schedule.cosine_factor(w, total, m))
    assert f[50] == pytest.approx(m + (1 - m) * 0.5)
    assert f[total] == pytest.approx(m)
    assert all(a >= b for a, b in zip(f[w:], f[w + 1:]))


def test_scheduler_drives_optimizer():
    p = nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=0.1)
    sch = schedule.build_scheduler(opt, 20, 5, 1.0 / 3.0, 1e-3)
    seen = []
    for _ in range(20):
        seen.append(opt.param_groups[0]['lr'])
        opt.step()
        sch.step()
    for i, lr in enumerate(seen):
        assert lr == pytest.approx(0.1 * schedule.lr_factor(i, 20, 5, 1.0 / 3.0, 1e-3))


def test_frozen_params_not_in_optimizer():
    cfg = tiny_config()            # Mona on: non-Mona Swin weights are frozen
    model = SCAFusion(cfg)
    opt = build_optimizer(model, cfg.train)
    in_opt = {id(p) for g in opt.param_groups for p in g['params']}
    names = {id(p): n for n, p in model.named_parameters()}
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert all((n.startswith('backbone.') and 'mona' not in n) or n.startswith('vtransform.')
               for n in frozen)
    assert sum(n.startswith('backbone.') for n in frozen) > 10
    assert all(p.requires_grad for p in opt.param_groups[0]['params'])
    assert {names[i] for i in in_opt} == {n for n, p in model.named_parameters()
                                          if p.requires_grad}
    assert any('mona' in names[i] for i in in_opt)
