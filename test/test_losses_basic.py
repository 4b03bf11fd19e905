"""Losses and heatmap-target helpers against hand-computed values."""
import math

import torch

from scafusion_core.models.losses import gaussian_focal_loss, l1_loss, sigmoid_focal_loss
from scafusion_core.models.target_utils import (clip_sigmoid, draw_heatmap_gaussian,
                                                gaussian_radius)


def test_gaussian_focal_hand_values():
    pred = torch.tensor([0.8, 0.3, 0.1])
    target = torch.tensor([1.0, 0.5, 0.0])
    pos = -math.log(0.8) * 0.2 ** 2
    neg1 = -math.log(0.7) * 0.3 ** 2 * 0.5 ** 4
    neg2 = -math.log(0.9) * 0.1 ** 2
    total = pos + neg1 + neg2
    out = gaussian_focal_loss(pred, target, reduction='none')
    assert torch.allclose(out, torch.tensor([pos, neg1, neg2]), atol=1e-6)
    assert math.isclose(float(gaussian_focal_loss(pred, target)), total / 3, rel_tol=1e-5)
    assert math.isclose(float(gaussian_focal_loss(pred, target, avg_factor=1)), total,
                        rel_tol=1e-5)
    assert math.isclose(float(gaussian_focal_loss(pred, target, avg_factor=torch.tensor(2.0))),
                        total / 2, rel_tol=1e-5)


def test_sigmoid_focal_hand_values():
    logits = torch.zeros(2, 2)
    onehot = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    pos = math.log(2) * 0.25 * 0.5 ** 2
    neg = math.log(2) * 0.75 * 0.5 ** 2
    out = sigmoid_focal_loss(logits, onehot, reduction='none')
    assert torch.allclose(out, torch.tensor([[pos, neg], [neg, neg]]), atol=1e-6)
    total = pos + 3 * neg
    assert math.isclose(float(sigmoid_focal_loss(logits, onehot, avg_factor=1)), total,
                        rel_tol=1e-5)
    # integer labels, label == C is background; per-sample weights
    labels = torch.tensor([0, 2])
    assert math.isclose(float(sigmoid_focal_loss(logits, labels, avg_factor=1)), total,
                        rel_tol=1e-5)
    w = torch.tensor([1.0, 0.0])
    assert math.isclose(float(sigmoid_focal_loss(logits, labels, weight=w, avg_factor=1)),
                        pos + neg, rel_tol=1e-5)
    # a confident correct logit costs much less than an unsure one
    sure = sigmoid_focal_loss(torch.tensor([[4.0]]), torch.tensor([[1.0]]))
    assert float(sure) < 1e-3


def test_l1_loss():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([[0.0, 0.0], [3.0, 5.0]])
    w = torch.tensor([[1.0, 0.5], [1.0, 0.2]])
    assert math.isclose(float(l1_loss(pred, target)), 4.0 / 4, rel_tol=1e-6)
    assert math.isclose(float(l1_loss(pred, target, w, avg_factor=2)), (1 + 1 + 0.2) / 2,
                        rel_tol=1e-5)
    empty = l1_loss(torch.zeros(0, 10, requires_grad=True), torch.zeros(0, 10))
    assert float(empty.detach()) == 0.0


def test_clip_sigmoid():
    x = torch.tensor([-100.0, 0.0, 100.0])
    out = clip_sigmoid(x)
    assert torch.allclose(out, torch.tensor([1e-4, 0.5, 1 - 1e-4]))


def test_gaussian_radius_formula():
    h, w, o = 3.0, 4.0, 0.1
    b1 = h + w
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
    b2 = 2 * (h + w)
    r2 = (b2 + math.sqrt(b2 ** 2 - 16 * (1 - o) * w * h)) / 2
    b3 = -2 * o * (h + w)
    r3 = (b3 + math.sqrt(b3 ** 2 - 16 * o * (o - 1) * w * h)) / 2
    assert math.isclose(gaussian_radius((h, w), o), min(r1, r2, r3), rel_tol=1e-9)
    assert math.isclose(gaussian_radius((h, w), o), gaussian_radius((w, h), o))


def test_draw_heatmap_gaussian():
    hm = torch.zeros(10, 12)
    draw_heatmap_gaussian(hm, (3, 5), 2)  # center[0] -> dim 1, center[1] -> dim 0
    assert hm[5, 3] == 1.0 and hm.argmax() == 5 * 12 + 3
    assert (hm > 0).sum() == 25
    sigma = 5 / 6
    assert math.isclose(float(hm[5, 4]), math.exp(-1 / (2 * sigma ** 2)), rel_tol=1e-5)
    assert math.isclose(float(hm[6, 4]), math.exp(-2 / (2 * sigma ** 2)), rel_tol=1e-5)
    # max-in-place: a second, weaker overlapping peak keeps the larger values
    before = hm.clone()
    draw_heatmap_gaussian(hm, (4, 5), 2, k=0.5)
    second = draw_heatmap_gaussian(torch.zeros(10, 12), (4, 5), 2, k=0.5)
    assert torch.equal(hm, torch.maximum(before, second)) and hm[5, 3] == 1.0
    # clipped at the border, and a centre off the map draws nothing
    edge = torch.zeros(6, 6)
    draw_heatmap_gaussian(edge, (0, 0), 2)
    assert edge[0, 0] == 1.0 and (edge > 0).sum() == 9
    off = torch.zeros(6, 6)
    draw_heatmap_gaussian(off, (8, 2), 2)
    draw_heatmap_gaussian(off, (-1, 2), 2)
    assert off.sum() == 0
