"""``tools/camera_bev_probe.py``: camera-BEV energy at rock cells against the ground at range."""
import sys
from pathlib import Path

import pytest
import torch

from scafusion_core.data.dataset import build_dataset
from scafusion_core.model import SCAFusion
from test_training_utils import make_dataroot, tiny_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))
import camera_bev_probe  # noqa: E402


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    root = make_dataroot(tmp_path_factory.mktemp('cbev'), n_scans=11)
    cfg = tiny_config()
    ds = build_dataset(cfg, root, 'v1.0-lunar', 'train')
    return SCAFusion(cfg).eval(), ds


def _with_bev(model, make):
    """Replace the view transform's output by ``make(batch_gt_boxes, shape)``."""
    pcr = model.cfg.geometry.point_cloud_range
    orig = model.forward

    def fwd(batch):
        fwd.boxes = batch['gt_boxes'][0]
        return orig(batch)

    def hook(_m, _a, out):
        return make(fwd.boxes, out.shape, pcr)
    return fwd, hook


@pytest.mark.parametrize('rock_energy', [1.0, 3.0])
def test_the_ratio_reads_the_rock_cells_against_the_ground_at_their_range(setup, monkeypatch,
                                                                          rock_energy):
    model, ds = setup
    label = model.cfg.class_names.index('meteor')

    def make(boxes, shape, pcr):
        out = torch.ones(shape)
        nx, ny = shape[-2:]
        sx, sy = (pcr[3] - pcr[0]) / nx, (pcr[4] - pcr[1]) / ny
        for box in boxes:
            ix, iy = int((box[0] - pcr[0]) / sx), int((box[1] - pcr[1]) / sy)
            if 0 <= ix < nx and 0 <= iy < ny:
                out[0, :, ix, iy] = rock_energy
        return out
    fwd, hook = _with_bev(model, make)
    monkeypatch.setattr(model, 'forward', fwd)
    h = model.vtransform.register_forward_hook(hook)
    try:
        rep = camera_bev_probe.probe(model, ds, label, every=1, near=0.5, far=40.0)
    finally:
        h.remove()
    assert rep['frames'] >= 1
    assert rep['median_rock_over_other_energy'] == pytest.approx(rock_energy, rel=1e-4)


def test_visible_cells_follow_the_camera(setup):
    from scafusion_core.data.collate import collate
    model, ds = setup
    b = collate([ds[0]])
    gx = torch.linspace(-20, 20, 41)
    seen = camera_bev_probe.visible_cells(b, gx, gx, 0.0)
    # the camera looks along +x: some cells ahead are seen and none straight behind
    assert seen[gx > 2].any() and not seen[gx < -2].any()


def test_the_image_checks_see_a_blank_image_and_the_left_half(setup):
    model, ds = setup
    rep = camera_bev_probe.probe(model, ds, model.cfg.class_names.index('meteor'), every=1,
                                 near=0.5, far=40.0)
    assert rep['camera_bev_change_blank_image'] > 0.0
    assert rep['left_half_blank_change_at_left'] > 0.5     # the fixture camera looks along +x
