"""``--stage image``: projected GT centres, perspective targets and losses, the CLI stage."""
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from scafusion_core import cli
from scafusion_core.checkpoint import read_torch
from scafusion_core.models.vtransform import DepthLSSConfig, DepthLSSTransform
from scafusion_core.training_only.image_pretrain import (PerspectiveConfig, PerspectiveHead,
                                                         perspective_targets, project_boxes)
from test_training_utils import make_dataroot, tiny_preset  # noqa: F401  (fixture)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))
import perspective_probe  # noqa: E402

H, W = 64, 176


def _rt(yaw=0.0, t=(0.0, 0.0, 0.0)):
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def _camera():
    """One pinhole camera at (0.5, 0, 1) looking along LiDAR +x: ``lidar2image (1, 4, 4)``."""
    k = torch.eye(4, dtype=torch.float64)
    k[:3, :3] = torch.tensor([[100.0, 0, 88.0], [0, 100.0, 32.0], [0, 0, 1]])
    axes = torch.eye(4, dtype=torch.float64)
    axes[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    c2l = _rt(0.0, (0.5, 0.0, 1.0)) @ axes
    return (k @ torch.inverse(c2l))[None]


def test_the_centre_projects_where_the_view_transform_puts_a_point_there():
    l2i = _camera()
    ia = torch.eye(4, dtype=torch.float64)[None].clone()
    ia[0, 0, 0] = ia[0, 1, 1] = 0.8
    ia[0, :2, 3] = torch.tensor([-5.0, -3.0])
    la = _rt(0.3, (0.4, -0.2, 0.1))
    centre = torch.tensor([[6.0, 1.5, 0.2]], dtype=torch.float64)
    boxes = torch.cat([(centre @ la[:3, :3].T + la[:3, 3]),          # augmented frame
                       torch.tensor([[0.4, 0.3, 0.2, 0.7, 0.0, 0.0]], dtype=torch.float64)], 1)
    uvz = project_boxes(boxes, l2i, ia, la)
    assert uvz.shape == (1, 1, 9, 3)
    # by hand: camera frame x = -y_l, y = -(z_l - 1), z = x_l - 0.5
    x, y, z = -1.5, 0.8, 5.5
    u, v = 0.8 * (100 * x / z + 88) - 5, 0.8 * (100 * y / z + 32) - 3
    assert uvz[0, 0, 0].tolist() == pytest.approx([u, v, z])
    # the view transform's depth image puts the same point on the same pixel
    vt = DepthLSSTransform(DepthLSSConfig(in_channels=8, out_channels=8, image_size=(H, W),
                                          feature_size=(8, 22), dbound=(1.0, 20.0, 1.0),
                                          xbound=(-16.0, 16.0, 1.0), ybound=(-16.0, 16.0, 1.0),
                                          zbound=(-10.0, 10.0, 20.0)))
    dimg = vt.depth_image([boxes[:, :3].float()], l2i[None].float(), ia[None].float(),
                          la[None].float())
    hit = dimg[0, 0, 0].nonzero()
    assert hit.tolist() == [[int(v), int(u)]]
    assert float(dimg[0, 0, 0, int(v), int(u)]) == pytest.approx(z, rel=1e-5)
    # corners surround the centre, within the box's extent
    corners = uvz[0, 0, 1:]
    assert corners[:, 0].min() < u < corners[:, 0].max()
    assert corners[:, 1].min() < v < corners[:, 1].max()
    # nearest corner: yaw 0.7 in the augmented frame is 0.7 - 0.3 in the camera's
    assert float(corners[:, 2].min()) == pytest.approx(z - 0.2 * math.cos(0.4)
                                                       - 0.15 * math.sin(0.4), abs=1e-6)


def _batch(boxes, labels, visible=None):
    eye = torch.eye(4, dtype=torch.float64)
    b = {'gt_boxes': [torch.tensor(boxes, dtype=torch.float32).reshape(-1, 9)],
         'gt_labels': [torch.tensor(labels, dtype=torch.int64)],
         'lidar2image': _camera()[None].float(), 'img_aug_matrix': eye[None, None].float(),
         'lidar_aug_matrix': eye[None].float(), 'camera_mask': torch.ones(1, 1)}
    if visible is not None:
        b['gt_camera_visible'] = [torch.tensor(visible)]
    return b


def _box(x, y, z=0.2, size=0.4):
    return [x, y, z, size, size, size, 0.0, 0.0, 0.0]


def test_targets_peak_at_the_centre_cell_and_skip_what_the_camera_cannot_see():
    cfg = PerspectiveConfig(in_channels=8, num_classes=2, stride=8)
    near, far = _box(4.5, 0.0), _box(12.5, 0.0)
    behind, outside = _box(-5.0, 0.0), _box(3.0, 9.0)
    hidden = _box(8.0, -1.0)
    batch = _batch([near, far, behind, outside, hidden], [0, 1, 0, 0, 0],
                   visible=[True, True, True, True, False])
    heat, depth, peak = perspective_targets(batch, (8, 22), cfg)
    assert heat.shape == (1, 2, 8, 22) and depth.shape == (1, 1, 8, 22)
    # near: z = 4.0, u = 88, v = 100 * 0.8 / 4 + 32 = 52 -> cell (6, 11); far: z = 12
    assert peak[0, 0].nonzero().tolist() == [[4, 11], [6, 11]]
    assert float(heat[0, 0, 6, 11]) == 1.0 and float(heat[0, 1, 4, 11]) == 1.0
    assert float(heat[0, 0, 4, 11]) < 1.0 and float(heat[0, 1, 6, 11]) < 1.0
    assert float(depth[0, 0, 6, 11]) == pytest.approx(math.log(4.0))
    assert float(depth[0, 0, 4, 11]) == pytest.approx(math.log(12.0))
    # the hidden box (camera_visible False) drew nothing: its cell is not a peak
    assert int(peak.sum()) == 2
    # without the flags every box in view counts
    _, _, peak_all = perspective_targets(_batch([near, far, hidden], [0, 1, 0]), (8, 22), cfg)
    assert int(peak_all.sum()) == 3
    # two boxes on one cell: the nearer one's depth
    _, d2, p2 = perspective_targets(_batch([_box(12.5, 0.0), _box(12.6, 0.0)], [0, 0]),
                                    (8, 22), cfg)
    assert int(p2.sum()) == 1 and float(d2[p2]) == pytest.approx(math.log(12.0))
    # a masked camera gets no target
    masked = _batch([near], [0])
    masked['camera_mask'] = torch.zeros(1, 1)
    assert int(perspective_targets(masked, (8, 22), cfg)[2].sum()) == 0


def test_head_loss_falls_when_fitted_to_the_targets():
    torch.manual_seed(0)
    cfg = PerspectiveConfig(in_channels=8, num_classes=2, stride=8)
    head = PerspectiveHead(cfg)
    batch = _batch([_box(4.5, 0.0), _box(12.5, 0.0)], [0, 1])
    feat = torch.randn(1, 8, 8, 22)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        out = head.loss(head(feat), batch)
        total = out.total()
        first = float(total) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert set(out.losses) == {'loss/perspective/heatmap', 'loss/perspective/depth'}
    assert float(out.stats['perspective/peaks']) == 2.0
    assert float(total) < 0.3 * first
    # no box: finite zero-peak losses with a gradient path
    empty = head.loss(head(feat), _batch(torch.zeros(0, 9).tolist(), []))
    assert torch.isfinite(empty.total()) and float(empty.stats['perspective/peaks']) == 0.0


@pytest.fixture(scope='module')
def root(tmp_path_factory):
    return make_dataroot(tmp_path_factory.mktemp('img'), n_scans=11)


def _argv(root, work, *extra):
    return ['train', '--preset', 'tiny-test', '--dataroot', str(root), '--version',
            'v1.0-lunar', '--split', 'train', '--work-dir', str(work), '--threads', '1',
            '--no-progress', '--max-iters', '2', '--batch-size', '1', *extra]


def test_stage_image_trains_the_camera_stream_and_seeds_a_detector(root, tmp_path, capsys,
                                                                   tiny_preset):  # noqa: F811
    img = tmp_path / 'img'
    assert cli.main(_argv(root, img, '--stage', 'image', '--stop-after', '1')) == 0
    ck = read_torch(str(img / 'latest.pt'))
    keys = set(ck['model'])
    assert {k.split('.')[0] for k in keys} == {'backbone', 'neck', 'perspective_head'}
    assert not any('mona' in k for k in keys)
    assert ck['train_cfg']['stage'] == 'image'
    lines = [ln for ln in (img / 'log.jsonl').read_text().splitlines() if ln]
    assert 'loss/perspective/heatmap' in lines[-1]
    # --freeze-backbone: a probe of the Swin's features, only the neck and head train
    probe_dir = tmp_path / 'probe'
    assert cli.main(_argv(root, probe_dir, '--stage', 'image', '--stop-after', '1',
                          '--freeze-backbone', '--load-from', str(img / 'latest.pt'))) == 0
    pk = read_torch(str(probe_dir / 'latest.pt'))['model']
    floats = [k for k in pk if pk[k].is_floating_point() and k.endswith('weight')]
    assert all(pk[k].equal(ck['model'][k]) for k in floats if k.startswith('backbone.'))
    assert any(not pk[k].equal(ck['model'][k]) for k in floats if k.startswith('neck.'))
    # a detector from a detector file, then the image-stage file: later wins on shared keys
    det = tmp_path / 'det'
    assert cli.main(_argv(root, det, '--stage', 'camera', '--stop-after', '1',
                          '--no-catb', '--no-cam')) == 0
    capsys.readouterr()
    both = tmp_path / 'both'
    assert cli.main(_argv(root, both, '--stage', 'camera', '--stop-after', '1', '--lr', '0',
                          '--no-catb', '--no-cam', '--load-from', str(det / 'latest.pt'),
                          str(img / 'latest.pt'))) == 0
    err = capsys.readouterr().err
    assert err.count('--load-from') == 2
    got = read_torch(str(both / 'latest.pt'))['model']
    start_det = read_torch(str(det / 'latest.pt'))['model']
    conv = next(k for k in got if k.startswith('neck.') and k.endswith('weight')
                and got[k].dim() == 4)
    assert got[conv].equal(ck['model'][conv])       # from the image stage (lr 0)
    head_w = next(k for k in got if k.startswith('head.') and k.endswith('weight'))
    assert got[head_w].equal(start_det[head_w])     # from the detector file
    # the probe scores an image-stage file and refuses a detector's
    assert perspective_probe.main([str(img / 'latest.pt'), '--dataroot', str(root),
                                   '--version', 'v1.0-lunar', '--every', '1']) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep['frames'] == 3 and set(rep['classes']) == {'meteor', 'platform'}
    assert all(0.0 <= (c['recall'] or 0.0) <= 1.0 for c in rep['classes'].values())
    assert perspective_probe.main([str(det / 'latest.pt'), '--dataroot', str(root),
                                   '--version', 'v1.0-lunar']) == 1
    assert 'not a --stage image checkpoint' in capsys.readouterr().out
    # a resume keeps the stage
    assert cli.main(_argv(root, img, '--stage', 'camera', '--resume',
                          str(img / 'latest.pt'))) != 0
    assert '--stage image run' in capsys.readouterr().err
    assert cli.main(_argv(root, img, '--resume', str(img / 'latest.pt'))) == 0
    assert read_torch(str(img / 'latest.pt'))['iter'] == 2
