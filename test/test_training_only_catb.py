"""Tests of the Camera Auxiliary Training Branch (training only)."""
import math

import torch

from scafusion_core.training_only.catb import (CameraAuxBranch, CATBConfig, CenterHead,
                                               LUNAR_TASKS)


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _tiny_cfg(**kw):
    # non-square grid (X = 32, Y = 16) so that a transposed layout would fail the tests
    base = dict(in_channels=4, resnet_blocks=((1, 8, 2), (1, 16, 2), (1, 32, 1)),
                fpn_in_channels=(32, 8), fpn_out_channels=16, share_conv_channel=8,
                head_conv=8, tasks=LUNAR_TASKS,
                point_cloud_range=(-8.0, -4.0, -5.0, 8.0, 4.0, 3.0), voxel_size=(0.25, 0.25),
                out_size_factor=2, max_objs=10)
    base.update(kw)
    return CATBConfig(**base)


def test_catb_params_nuscenes():
    catb = CameraAuxBranch(CATBConfig())
    assert _count(catb.resnet) == 11_039_488
    assert _count(catb.fpn) == 1_345_024
    assert _count(catb.head) == 1_519_686
    assert _count(catb) == 13_904_198
    assert CATBConfig().feature_map_size == (180, 180)


def test_lunar_head_params():
    assert _count(CenterHead(256, [1, 1], 64, 64, 3)) == 604_182
    assert _count(CameraAuxBranch(CATBConfig.lunar()).head) == 604_182


def test_stage_shapes_nuscenes_widths():
    catb = CameraAuxBranch(CATBConfig())
    x = torch.randn(1, 80, 24, 16)
    with torch.no_grad():
        feats = catb.resnet(x)
        assert [tuple(f.shape) for f in feats] == [(1, 128, 12, 8), (1, 256, 6, 4),
                                                   (1, 512, 6, 4)]
        bev = catb.fpn(feats)
        assert tuple(bev.shape) == (1, 256, 24, 16)
        preds = catb.head(bev)
    assert len(preds) == 6
    want = dict(reg=2, height=1, dim=3, rot=2, vel=2)
    for task, n_cls in zip(preds, [1, 2, 2, 1, 2, 2]):
        for name, k in dict(want, heatmap=n_cls).items():
            assert tuple(task[name].shape) == (1, k, 24, 16)
    # heatmap bias prior
    assert torch.allclose(catb.head.task_heads[0].heads['heatmap'][-1].bias,
                          torch.tensor(-2.19))


def test_heatmap_peak_and_regression_targets():
    catb = CameraAuxBranch(_tiny_cfg())
    # cell size 0.5 m; x index = (x + 8) / 0.5, y index = (y + 4) / 0.5
    boxes = torch.tensor([[3.2, -1.3, 0.4, 4.0, 2.0, 1.5, 0.3, 1.0, -0.5],
                          [-6.0, 2.6, -0.2, 1.0, 1.0, 1.0, -1.0, 0.0, 0.0]])
    labels = torch.tensor([1, 1])
    hms, annos, inds, masks = catb.get_targets_single(boxes, labels)
    assert hms[0].shape == (1, 32, 16) and hms[0].max() == 0   # task 0 (meteor) is empty
    hm = hms[1][0]
    ix, iy = math.floor((3.2 + 8) / 0.5), math.floor((-1.3 + 4) / 0.5)   # 22, 5
    assert hm[ix, iy] == 1.0
    peaks = (hm == 1).nonzero().tolist()
    assert sorted(peaks) == sorted([[ix, iy], [4, 13]])
    assert masks[1][:2].tolist() == [1, 1] and masks[1][2:].sum() == 0
    assert inds[1][0].item() == ix * 16 + iy
    expect = torch.tensor([(3.2 + 8) / 0.5 - ix, (-1.3 + 4) / 0.5 - iy, 0.4, math.log(4.0),
                           math.log(2.0), math.log(1.5), math.sin(0.3), math.cos(0.3), 1.0,
                           -0.5])
    assert torch.allclose(annos[1][0], expect, atol=1e-5)


def test_out_of_range_and_class_names():
    catb = CameraAuxBranch(_tiny_cfg())
    boxes = torch.tensor([[30.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                          [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    # label order of the detector differs from the task order; 'rock' is in no task
    hms, _, _, masks = catb.get_targets_single(boxes, torch.tensor([0, 2]),
                                               class_names=('platform', 'rock', 'meteor'))
    assert masks[1].sum() == 0 and hms[1].max() == 0          # out of range: dropped
    assert masks[0].sum() == 1 and hms[0][0, 16, 8] == 1.0


def test_loss_finite_with_no_gt_and_backward():
    catb = CameraAuxBranch(_tiny_cfg())
    x = torch.randn(2, 4, 32, 16, requires_grad=True)
    preds = catb(x)
    empty = [torch.zeros(0, 9), torch.zeros(0, 9)]
    labels = [torch.zeros(0, dtype=torch.int64)] * 2
    losses = catb.loss(preds, empty, labels)
    assert sorted(losses) == ['bbox/task0', 'bbox/task1', 'heatmap/task0', 'heatmap/task1']
    assert all(torch.isfinite(v) and v.dim() == 0 for v in losses.values())
    assert all(losses[f'bbox/task{i}'].item() == 0.0 for i in range(2))
    sum(losses.values()).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_optimizer_steps_reduce_loss():
    torch.manual_seed(0)
    catb = CameraAuxBranch(_tiny_cfg())
    x = torch.randn(1, 4, 32, 16)
    boxes = [torch.tensor([[2.0, 1.0, 0.5, 3.0, 1.5, 1.2, 0.7, 0.5, 0.0],
                           [-5.0, -2.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0]])]
    labels = [torch.tensor([0, 1])]
    opt = torch.optim.Adam(catb.parameters(), lr=1e-2)
    history = []
    for _ in range(8):
        losses = catb.loss(catb(x), boxes, labels)
        total = sum(losses.values())
        history.append(total.item())
        opt.zero_grad()
        total.backward()
        opt.step()
    assert all(math.isfinite(v) for v in history)
    assert history[-1] < 0.7 * history[0]


def test_nan_velocity_is_masked():
    catb = CameraAuxBranch(_tiny_cfg())
    preds = catb(torch.randn(1, 4, 32, 16))
    boxes = [torch.tensor([[1.0, 1.0, 0.0, 2.0, 1.0, 1.0, 0.0, float('nan'), float('nan')]])]
    losses = catb.loss(preds, boxes, [torch.tensor([1])])
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses['bbox/task1'].item() > 0
