"""Depth supervision of the view transform (training only): targets, loss, gradients."""
import math

import numpy as np
import pytest
import torch

from scafusion_core.config import get_preset
from scafusion_core.model import SCAFusion
from scafusion_core.testing.fixtures import synthetic_batch
from scafusion_core.training_only.depth_supervision import depth_loss, depth_targets

DBOUND = (1.0, 5.0, 1.0)        # bins [1, 2), [2, 3), [3, 4), [4, 5)


def _depth_image():
    """(1, 1, 1, 4, 4): stride 2 over 2 x 2 feature cells."""
    d = torch.zeros(1, 1, 1, 4, 4)
    d[0, 0, 0, 0, 0], d[0, 0, 0, 1, 1] = 3.5, 1.2      # cell (0, 0): nearest 1.2 -> bin 0
    d[0, 0, 0, 0, 3] = 4.9                               # cell (0, 1): bin 3
    d[0, 0, 0, 3, 3] = 7.0                               # cell (1, 1): beyond the bins
    return d                                             # cell (1, 0): no point


def test_targets_take_the_nearest_point_of_each_cell_and_skip_the_rest():
    t, valid = depth_targets(_depth_image(), (2, 2), DBOUND)
    assert valid.tolist() == [[[True, True], [False, False]]]
    assert t[0, :, 0, 0].tolist() == [1, 0, 0, 0] and t[0, :, 0, 1].tolist() == [0, 0, 0, 1]
    with pytest.raises(ValueError, match='stride'):
        depth_targets(torch.zeros(1, 1, 1, 4, 5), (2, 2), DBOUND)


def test_the_loss_prefers_the_lidar_depth_and_ignores_unsupervised_cells():
    img = _depth_image()
    right = torch.full((1, 1, 4, 2, 2), 0.01)
    right[0, 0, 0, 0, 0] = right[0, 0, 3, 0, 1] = 0.97
    flat = torch.full((1, 1, 4, 2, 2), 0.25)
    # what the two unsupervised cells predict does not matter
    other = right.clone()
    other[0, 0, :, 1, :] = torch.tensor([0.97, 0.01, 0.01, 0.01]).view(4, 1)
    assert depth_loss(right, img, DBOUND) < depth_loss(flat, img, DBOUND)
    assert depth_loss(other, img, DBOUND) == pytest.approx(depth_loss(right, img, DBOUND).item())
    # the flat prediction: per cell -log(0.25) for the true bin, 3 x -log(0.75) for the others
    want = -math.log(0.25) - 3 * math.log(0.75)
    assert depth_loss(flat, img, DBOUND).item() == pytest.approx(want, rel=1e-5)
    assert depth_loss(flat, torch.zeros_like(img), DBOUND).item() == 0.0


def test_the_training_model_reports_the_loss_and_its_gradient_reaches_the_depth_net():
    cfg = get_preset('lunar-lite', use_cam=False, use_catb=False)
    assert cfg.depth_supervision.weight == 0.0                    # off in the presets
    off = SCAFusion(cfg, build_training_branches=True)
    assert off.training_branches is None
    cfg.depth_supervision.weight = 3.0
    torch.manual_seed(0)
    model = SCAFusion(cfg, build_training_branches=True).train()
    batch = synthetic_batch(cfg, batch_size=1, n_points=4000, n_boxes=2)
    out = model(batch).losses
    assert 'loss/depth/bce' in out and out['loss/depth/bce'].item() > 0
    out['loss/depth/bce'].backward()
    g = model.vtransform.depthnet[-1].weight.grad
    assert g is not None and g.abs().sum() > 0


def test_depth_input_dropout_hides_cells_from_the_depth_net_and_keeps_the_target():
    cfg = get_preset('lunar-lite', use_cam=False, use_catb=False)
    assert cfg.depth_supervision.input_dropout == 0.0             # off in the presets
    torch.manual_seed(0)
    model = SCAFusion(cfg, build_training_branches=False)
    batch = synthetic_batch(cfg, batch_size=1, n_points=4000, n_boxes=2)
    vt = model.vtransform.eval()
    with torch.no_grad():
        feat = model.extract_camera_features(batch['img'])
        args = (feat, batch['points'], batch['camera2lidar'], batch['camera_intrinsics'],
                batch['img_aug_matrix'], batch['lidar_aug_matrix'], batch['lidar2image'])
        fh, fw = feat.shape[-2:]
        whole, got = vt(*args, return_intermediates=True)
        ones = torch.ones(1, 1, 1, fh, fw)
        same = vt(*args, depth_input_keep=ones)
        hidden, got_h = vt(*args, return_intermediates=True, depth_input_keep=ones * 0)
        no_points = vt(feat, [p[:0] for p in batch['points']], *args[2:])
    assert torch.equal(same, whole)
    assert not torch.equal(hidden, whole)
    assert torch.allclose(hidden, no_points, atol=1e-6)     # every cell hidden = no LiDAR
    assert torch.equal(got_h['depth_image'], got['depth_image'])   # the target stays whole
    # the model draws the mask only in training, with the configured share
    cfg.depth_supervision.input_dropout = 0.5
    model = SCAFusion(cfg, build_training_branches=False)
    assert model.eval().depth_input_keep(feat) is None
    keep = model.train().depth_input_keep(feat)
    assert keep.shape == (1, 1, 1, fh, fw) and 0.3 < float(keep.mean()) < 0.7


def test_lidar_dropout_zeroes_the_samples_lidar_bev_and_depth_input(monkeypatch):
    import scafusion_core.model as model_mod
    cfg = get_preset('lunar-lite', use_cam=False, use_catb=False)
    assert cfg.modality_dropout.lidar == 0.0                      # off in the presets
    cfg.modality_dropout.lidar = 0.5
    torch.manual_seed(0)
    model = SCAFusion(cfg, build_training_branches=False).train()
    batch = synthetic_batch(cfg, batch_size=2, n_points=4000, n_boxes=2)
    # sample 0 loses its LiDAR, sample 1 keeps it
    monkeypatch.setattr(model_mod, 'lidar_keep', lambda b, p, device=None: torch.tensor([0., 1.]))
    seen = {}
    model.fuser.register_forward_hook(lambda _m, a, _o: seen.__setitem__('in', a[0]))
    model.vtransform.register_forward_hook(
        lambda _m, a, kw, _o: seen.__setitem__('keep', kw.get('depth_input_keep')),
        with_kwargs=True)
    model(batch)
    cam, lidar = seen['in']
    assert float(lidar[0].abs().sum()) == 0.0 and float(lidar[1].abs().sum()) > 0.0
    keep = seen['keep']
    assert float(keep[0].sum()) == 0.0 and float(keep[1].min()) == 1.0
    # eval: nothing dropped
    model.eval()
    with torch.no_grad():
        model(batch)
    assert seen['keep'] is None and float(seen['in'][1][0].abs().sum()) > 0.0


def test_camera_dropout_blanks_training_images_only():
    from scafusion_core.data.transforms import normalize_image
    from scafusion_core.training_only.modality_dropout import blank_images
    img = torch.randn(2, 3, 3, 4, 5)
    assert blank_images(img, 0.0) == (img, None)
    torch.manual_seed(0)
    out, drawn = blank_images(img, 0.5)
    black = normalize_image(np.zeros((4, 5, 3), np.uint8))
    blanked = [bool(torch.allclose(out[b, n], black, atol=1e-6))
               for b in range(2) for n in range(3)]
    kept = [bool(out[b, n].equal(img[b, n])) for b in range(2) for n in range(3)]
    assert all(x != y for x, y in zip(blanked, kept)) and any(blanked) and any(kept)
    assert drawn.flatten().tolist() == blanked
    assert not torch.allclose(img[0, 0], black)          # the input is not modified
    # in the model: every image blanked in training, none in eval
    cfg = get_preset('lunar-lite', use_cam=False, use_catb=False)
    assert cfg.modality_dropout.camera == 0.0                     # off in the presets
    cfg.modality_dropout.camera = 0.999999
    model = SCAFusion(cfg, build_training_branches=False).train()
    batch = synthetic_batch(cfg, batch_size=1, n_points=2000, n_boxes=1)
    seen = {}
    model.backbone.register_forward_hook(lambda _m, a, _o: seen.__setitem__('img', a[0]))
    model(batch)
    black_rows = black.view(1, 3, *black.shape[1:])[..., :1, :1]
    assert torch.allclose(seen['img'], black_rows.expand_as(seen['img']), atol=1e-6)
    model.eval()
    with torch.no_grad():
        model(batch)
    assert torch.allclose(seen['img'], batch['img'].flatten(0, 1))


def test_points_in_boxes_follows_yaw_and_height():
    from scafusion_core.training_only.modality_dropout import points_in_boxes
    boxes = torch.tensor([[5.0, 0.0, 0.0, 2.0, 0.4, 1.0, math.pi / 2, 0.0, 0.0],
                          [0.0, 0.0, 0.0, 0.2, 0.2, 0.2, 0.0, 0.0, 0.0]])
    along_y = torch.tensor([[5.0, 0.9, 0.0, 1.0, 0.0]])        # inside box 0 only
    along_x = torch.tensor([[5.9, 0.0, 0.0, 1.0, 0.0]])        # beyond box 0's half-width
    above = torch.tensor([[5.0, 0.0, 0.6, 1.0, 0.0]])          # over box 0's top
    assert points_in_boxes(along_y, boxes).tolist() == [True, False]
    assert points_in_boxes(torch.cat([along_x, above]), boxes).tolist() == [False, False]
    assert points_in_boxes(torch.zeros(0, 5), boxes).tolist() == [False, False]
    # more boxes than one chunk of 16: the same answers as scafusion_core.geometry's test
    from scafusion_core import geometry as geo
    gen = torch.Generator().manual_seed(0)
    pts = torch.randn(3000, 5, generator=gen) * 3
    many = torch.cat([torch.randn(40, 3, generator=gen) * 3, torch.rand(40, 3, generator=gen)
                      + 0.5, torch.rand(40, 1, generator=gen) * 6, torch.zeros(40, 2)], dim=1)
    ref = [bool(geo.points_in_box(pts.numpy(), b[:3].numpy(), b[3:6].numpy(),
                                  float(b[6])).any()) for b in many]
    assert points_in_boxes(pts, many).tolist() == ref and any(ref) and not all(ref)


def test_camera_dropout_lidar_targets_drop_camera_only_boxes_of_blanked_samples(monkeypatch):
    from scafusion_core.training_only.modality_dropout import lidar_targets_of_blanked
    hit = torch.tensor([[2.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0]])
    miss = torch.tensor([[8.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0]])
    pts = torch.tensor([[2.1, 0.1, 0.1, 1.0, 0.0]])
    boxes = [torch.cat([hit, miss]), torch.cat([hit, miss])]
    labels = [torch.tensor([0, 1]), torch.tensor([0, 1])]
    blanked = torch.tensor([[True], [False]])
    out_b, out_l = lidar_targets_of_blanked(boxes, labels, [pts, pts], blanked)
    assert out_b[0].tolist() == hit.tolist() and out_l[0].tolist() == [0]
    assert out_b[1].equal(boxes[1]) and out_l[1].tolist() == [0, 1]
    # a two-camera sample keeps its targets unless both images are blanked
    two = lidar_targets_of_blanked(boxes[:1], labels[:1], [pts], torch.tensor([[True, False]]))
    assert two[0][0].equal(boxes[0])
    # in the model: the head's loss gets the filtered targets, only with camera_targets lidar
    from scafusion_core.training_only.modality_dropout import ModalityDropoutConfig
    with pytest.raises(ValueError, match='camera_targets'):
        ModalityDropoutConfig(camera_targets='camera')
    for targets, expect in (('lidar', 1), ('all', 2)):
        cfg = get_preset('lunar-lite', use_cam=False, use_catb=False)
        cfg.modality_dropout.camera, cfg.modality_dropout.camera_targets = 0.999999, targets
        model = SCAFusion(cfg, build_training_branches=False).train()
        batch = synthetic_batch(cfg, batch_size=1, n_points=2000, n_boxes=0)
        batch['points'] = [torch.cat([batch['points'][0], pts])]
        batch['gt_boxes'], batch['gt_labels'] = [torch.cat([hit, miss])], [torch.tensor([0, 0])]
        seen = {}

        def loss(preds, gt_boxes, gt_labels, _seen=seen):
            _seen['n'] = len(gt_boxes[0])
            return {}
        monkeypatch.setattr(model.head, 'loss', loss)
        model(batch)
        assert seen['n'] == expect


def test_the_depth_probe_tool_reads_a_model_on_a_dataroot(tmp_path, monkeypatch):
    """``tools/depth_probe.py``: a flat depth net reads as flat; a depth net that copies the
    LiDAR depth reads as exact."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))
    import depth_probe
    from scafusion_core.data.dataset import build_dataset
    from test_training_utils import make_dataroot, tiny_config
    root = make_dataroot(tmp_path, n_scans=11)
    cfg = tiny_config()
    model = SCAFusion(cfg).eval()
    ds = build_dataset(cfg, root, 'v1.0-lunar', 'train')
    last = model.vtransform.depthnet[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()                   # every bin equally likely
    flat = depth_probe.probe(model, ds, every=1)
    assert flat['max_bin_probability'] == pytest.approx(flat['flat_max_bin_probability'], abs=1e-4)
    assert flat['normalised_entropy'] == pytest.approx(1.0, abs=1e-4)
    assert flat['supervised_cells'] > 0
    # a depth net that puts all mass on the nearest point's bin: the probe's error is within
    # the bin (the frustum samples each bin at its near edge)
    from scafusion_core.training_only.depth_supervision import depth_targets
    vt = model.vtransform

    def exact(_m, _a, out):
        b = exact.batch
        dimg = vt.depth_image(b['points'], b['lidar2image'], b['img_aug_matrix'],
                              b['lidar_aug_matrix'])
        t, _ = depth_targets(dimg, out.shape[-2:], vt.cfg.dbound)
        out = out.clone()
        out[:, :vt.D] = t * 50.0
        return out
    orig = model.forward

    def fwd(batch):
        exact.batch = batch
        return orig(batch)
    monkeypatch.setattr(model, 'forward', fwd)        # the hook reads the batch it runs on
    h = last.register_forward_hook(exact)
    try:
        sharp = depth_probe.probe(model, ds, every=1)
    finally:
        h.remove()
    assert sharp['normalised_entropy'] < 0.2 and sharp['max_bin_probability'] > 0.9
    assert sharp['median_abs_error_argmax_m'] <= vt.cfg.dbound[2]
