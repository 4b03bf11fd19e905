"""Rotated BEV / 3-D IoU against shapely."""
import math

import numpy as np
import pytest
import torch

from scafusion_core.models.iou3d import bev_iou, bev_overlap_area, box_bev_corners, iou3d

shapely_geometry = pytest.importorskip('shapely.geometry')


def _random_boxes(n, gen, dtype=torch.float64):
    b = torch.zeros(n, 7, dtype=dtype)
    b[:, :2] = torch.rand(n, 2, generator=gen, dtype=dtype) * 6 - 3
    b[:, 2] = torch.rand(n, generator=gen, dtype=dtype) * 2 - 1
    b[:, 3:6] = torch.rand(n, 3, generator=gen, dtype=dtype) * 4 + 0.2
    b[:, 6] = torch.rand(n, generator=gen, dtype=dtype) * 2 * math.pi - math.pi
    return b


def _shapely_reference(a, b):
    poly = shapely_geometry.Polygon
    ca = box_bev_corners(a).double().numpy()
    cb = box_bev_corners(b).double().numpy()
    inter = np.array([[poly(ca[i]).intersection(poly(cb[j])).area for j in range(len(b))]
                      for i in range(len(a))])
    a64, b64 = a.double().numpy(), b.double().numpy()
    area_a, area_b = a64[:, 3] * a64[:, 4], b64[:, 3] * b64[:, 4]
    bev = inter / (area_a[:, None] + area_b[None] - inter)
    top = np.minimum((a64[:, 2] + a64[:, 5])[:, None], (b64[:, 2] + b64[:, 5])[None])
    bottom = np.maximum(a64[:, 2][:, None], b64[:, 2][None])
    vol_inter = inter * np.clip(top - bottom, 0, None)
    vol_a, vol_b = area_a * a64[:, 5], area_b * b64[:, 5]
    iou = vol_inter / (vol_a[:, None] + vol_b[None] - vol_inter)
    return inter, bev, iou


def test_corners_ccw_and_heading():
    box = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]])
    c = box_bev_corners(box)[0]
    # length along the heading (+y here): front corners at y = 2 + 2
    assert torch.allclose(c[0], torch.tensor([0.0, 4.0]), atol=1e-6)
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * float((x * torch.roll(y, -1) - torch.roll(x, -1) * y).sum())
    assert math.isclose(area, 8.0, rel_tol=1e-6)


@pytest.mark.parametrize('dtype,tol', [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_random_boxes_vs_shapely(dtype, tol):
    gen = torch.Generator().manual_seed(0)
    a, b = _random_boxes(30, gen, dtype), _random_boxes(40, gen, dtype)
    inter, bev, iou = _shapely_reference(a, b)
    assert (inter > 0).mean() > 0.2  # the test set has many overlaps
    assert np.abs(bev_overlap_area(a, b).double().numpy() - inter).max() < tol * 10
    assert np.abs(bev_iou(a, b).double().numpy() - bev).max() < tol
    assert np.abs(iou3d(a, b).double().numpy() - iou).max() < tol


def test_special_cases():
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3],
                        [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3],
                        [0.0, 0.0, 5.0, 4.0, 2.0, 1.5, 0.3]])
    iou = iou3d(box, box)
    assert torch.allclose(iou.diag(), torch.ones(3), atol=1e-5)
    assert iou[0, 1] == 0 and iou[1, 0] == 0
    assert iou[0, 2] == 0  # same footprint, disjoint heights
    assert math.isclose(float(bev_iou(box, box)[0, 2]), 1.0, rel_tol=1e-5)
    # axis-aligned, half shifted: inter 2 x 2 = 4, union 12
    a = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    b = torch.tensor([[2.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    assert math.isclose(float(bev_iou(a, b)), 4 / 12, rel_tol=1e-5)
    # contained box; yaw by pi gives the same box
    small = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.7]])
    assert math.isclose(float(bev_overlap_area(a, small)), 1.0, rel_tol=1e-5)
    flipped = a.clone()
    flipped[0, 6] = math.pi
    assert math.isclose(float(iou3d(a, flipped)), 1.0, rel_tol=1e-5)
    # float32 far from the origin: identical boxes still give 1
    far = torch.tensor([[50.0, -48.0, -1.0, 4.5, 1.9, 1.6, 2.1]])
    assert math.isclose(float(iou3d(far, far)), 1.0, rel_tol=1e-4)
    # empty inputs
    assert iou3d(a[:0], b).shape == (0, 1) and iou3d(a, b[:0]).shape == (1, 0)
