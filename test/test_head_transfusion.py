"""TransFusion head: parameter counts, coder, assignment, proposals, losses, overfitting."""
import math

import torch

from scafusion_core.models.assigner import HungarianAssigner3D, HungarianAssignerConfig
from scafusion_core.models.heads import (TransFusionBBoxCoder, TransFusionHead,
                                         TransFusionHeadConfig)


def _tiny_cfg(**kw):
    base = dict(in_channels=16, hidden_channel=32, num_heads=4, ffn_channel=64, head_conv=16,
                num_proposals=20, point_cloud_range=(-16.0, -16.0, -5.0, 16.0, 16.0, 3.0),
                voxel_size=(0.5, 0.5), out_size_factor=2, dropout=0.0,
                post_center_range=(-20.0, -20.0, -10.0, 20.0, 20.0, 10.0))
    base.update(kw)
    return TransFusionHeadConfig.lunar(**base)


def _gt():
    boxes = torch.tensor([[3.0, -5.0, 0.5, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0],
                          [-8.0, 6.0, 0.0, 2.0, 2.0, 1.0, -1.0, 0.0, 0.5]])
    return [boxes], [torch.tensor([0, 1])]


def _nparams(m):
    return sum(p.numel() for p in m.parameters())


def test_param_counts_and_grid():
    cfg = TransFusionHeadConfig()
    assert cfg.feature_map_size == (180, 180) and cfg.code_size == 10
    assert _nparams(TransFusionHead(cfg)) == 1_034_910
    assert _nparams(TransFusionHead(TransFusionHeadConfig.lunar())) == 1_024_142
    keys = TransFusionHead(_tiny_cfg()).state_dict().keys()
    for k in ('shared_conv.weight', 'heatmap_head.0.conv.weight', 'heatmap_head.0.bn.weight',
              'heatmap_head.1.bias', 'class_encoding.weight', 'decoder.0.self_attn.in_proj_weight',
              'decoder.0.multihead_attn.out_proj.weight', 'decoder.0.norm3.weight',
              'decoder.0.self_posembed.position_embedding_head.3.weight',
              'prediction_heads.0.center.0.conv.weight', 'prediction_heads.0.heatmap.1.bias'):
        assert k in keys, k


def test_bev_pos_is_x_major():
    head = TransFusionHead(_tiny_cfg())
    pos = head.bev_pos[0]
    fy = head.cfg.feature_map_size[1]
    assert torch.equal(pos[3 * fy + 7], torch.tensor([3.5, 7.5]))


def test_coder_round_trip():
    coder = TransFusionBBoxCoder([-54, -54, -5, 54, 54, 3], 8, [0.075, 0.075],
                                 [-61.2, -61.2, -10, 61.2, 61.2, 10], None, 10)
    gen = torch.Generator().manual_seed(1)
    n = 50
    boxes = torch.cat([torch.rand(n, 2, generator=gen) * 100 - 50,
                       torch.rand(n, 1, generator=gen) * 4 - 3,
                       torch.rand(n, 3, generator=gen) * 5 + 0.3,
                       torch.rand(n, 1, generator=gen) * 6.2 - 3.1,
                       torch.randn(n, 2, generator=gen)], dim=1)
    t = coder.encode(boxes)
    assert torch.allclose(t[:, 2], boxes[:, 2] + boxes[:, 5] / 2)
    assert torch.allclose(t[:, 0], (boxes[:, 0] + 54) / 0.6)
    maps = t.t()[None]  # (1, 10, n)
    dec = coder.decode(torch.rand(1, 3, n, generator=gen), maps[:, 6:8], maps[:, 3:6],
                       maps[:, 0:2], maps[:, 2:3], maps[:, 8:10])[0]
    assert torch.allclose(dec['bboxes'], boxes, atol=1e-4)


def test_hungarian_obvious_match():
    assigner = HungarianAssigner3D(HungarianAssignerConfig())
    gt = torch.tensor([[10.0, 10.0, -1.0, 4.0, 2.0, 1.5, 0.0],
                       [-20.0, 5.0, -1.0, 1.0, 1.0, 1.8, 1.0]])
    preds = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0],
                          [-20.2, 5.1, -1.0, 1.0, 1.0, 1.8, 1.0],
                          [30.0, 30.0, 0.0, 1.0, 1.0, 1.0, 0.0],
                          [10.1, 9.9, -1.0, 4.0, 2.0, 1.5, 0.05]])
    logits = torch.full((4, 3), -3.0)
    logits[1, 2] = 3.0
    logits[3, 0] = 3.0
    res = assigner.assign(preds, gt, torch.tensor([0, 2]), logits)
    assert res.assigned_gt_inds.tolist() == [0, 2, 0, 1]
    assert res.labels.tolist() == [-1, 2, -1, 0]
    assert res.max_overlaps[3] > 0.8 and res.max_overlaps[0] == 0
    empty = assigner.assign(preds, gt[:0], torch.zeros(0, dtype=torch.long), logits)
    assert empty.assigned_gt_inds.sum() == 0 and empty.pos_inds.numel() == 0


def test_proposals_local_max_and_border():
    head = TransFusionHead(_tiny_cfg(num_proposals=5))
    hm = torch.zeros(1, 2, 32, 32)
    hm[0, 0, 0, 5] = 0.99   # border cell: suppressed
    hm[0, 0, 10, 10] = 0.9  # peak
    hm[0, 0, 10, 11] = 0.8  # neighbour of the peak: suppressed
    hm[0, 1, 20, 20] = 0.7
    hm[0, 1, 20, 22] = 0.6  # two cells away: a separate local max
    hm[0, 1, 31, 31] = 0.95  # corner: suppressed
    idx, cls, flat = head.select_proposals(hm)
    got = list(zip(cls[0].tolist(), idx[0].tolist()))
    assert got[:3] == [(0, 10 * 32 + 10), (1, 20 * 32 + 20), (1, 20 * 32 + 22)]
    assert flat[0, 0, 5] == 0 and flat[0, 0, 10 * 32 + 11] == 0
    # kernel 1 for class 1: no suppression, borders kept
    head1 = TransFusionHead(_tiny_cfg(num_proposals=3, small_kernel_classes=(1,)))
    idx, cls, _ = head1.select_proposals(hm)
    assert (cls[0, 0].item(), idx[0, 0].item()) == (1, 31 * 32 + 31)


def test_heatmap_target_indexing():
    head = TransFusionHead(_tiny_cfg())
    boxes, labels = _gt()
    hm = head._heatmap_target(boxes[0], labels[0])
    # x = 3 -> cell (3 + 16) / 1 = 19, y = -5 -> 11; indexed [cls, x, y]
    assert hm[0, 19, 11] == 1.0 and hm[1, 8, 22] == 1.0
    assert int(hm.eq(1).sum()) == 2


def test_loss_zero_gt_and_overfit():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: threading only adds contention
    try:
        _overfit()
    finally:
        torch.set_num_threads(threads)


def _overfit():
    torch.manual_seed(0)
    head = TransFusionHead(_tiny_cfg())
    x = torch.randn(1, 16, 32, 32)
    out = head(x)
    assert out['center'].shape == (1, 2, 20) and out['heatmap'].shape == (1, 2, 20)
    assert out['dense_heatmap'].shape == (1, 2, 32, 32)
    zero = head.loss(out, [torch.zeros(0, 9)], [torch.zeros(0, dtype=torch.long)])
    assert set(zero.losses) == {'loss/object/heatmap', 'loss/object/cls', 'loss/object/bbox'}
    assert set(zero.stats) == {'object/matched_ious'}
    assert all(torch.isfinite(v) for v in list(zero.losses.values()) + list(zero.stats.values()))
    assert float(zero.losses['loss/object/bbox'].detach()) == 0.0
    zero.total().backward()

    boxes, labels = _gt()
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    history = []
    for _ in range(80):
        losses = head.loss(head(x), boxes, labels)
        total = losses.total()
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(float(total.detach()))
    assert history[-1] < 0.2 * history[0]
    assert float(losses.stats['object/matched_ious']) > 0.5

    head.eval()
    b, s, lab = head.get_bboxes(head(x))[0]
    assert b.shape[1] == 9 and s.shape == lab.shape == b.shape[:1]
    top = s.argsort(descending=True)[:2]
    gt_bottom = boxes[0].clone()
    gt_bottom[:, 2] -= gt_bottom[:, 5] / 2
    for j in range(2):
        d = (b[top, :2] - gt_bottom[j, :2]).norm(dim=1)
        k = int(d.argmin())
        assert d[k] < 0.5 and int(lab[top[k]]) == int(labels[0][j])
        assert torch.allclose(b[top[k], 2:6], gt_bottom[j, 2:6], atol=0.3)
        assert abs(math.remainder(float(b[top[k], 6] - gt_bottom[j, 6]), 2 * math.pi)) < 0.2
