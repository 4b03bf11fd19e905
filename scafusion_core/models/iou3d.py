"""Rotated BEV and 3-D IoU in pure PyTorch (replaces mmdet3d's ``iou3d_cuda``).

Boxes are head-internal, bottom-centre: ``[x, y, z_bottom, l, w, h, yaw, ...]`` (extra columns
such as velocities are ignored); ``l`` lies along the heading, yaw counter-clockwise from +x.

The BEV intersection of two rotated rectangles is the convex polygon whose vertices are the
corners of each box inside the other plus the edge-edge crossings. All candidates (4 + 4 + 16)
are computed at once for every pair, invalid ones masked, the valid ones sorted by angle about
their mean and the area taken with the shoelace formula. Everything is batched over the
``(N, M)`` pairs, so it runs unchanged on CPU and CUDA.
"""
import torch


def _tol(dtype: torch.dtype) -> float:
    """Absolute point-in-box tolerance (metres) for ``dtype``."""
    return 1e-9 if dtype == torch.float64 else 1e-5


def box_bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Return the BEV corners of ``boxes`` ``(N, >=7)`` as ``(N, 4, 2)``, counter-clockwise."""
    x, y, l, w, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    sx = torch.tensor([0.5, -0.5, -0.5, 0.5], dtype=boxes.dtype, device=boxes.device)
    sy = torch.tensor([0.5, 0.5, -0.5, -0.5], dtype=boxes.dtype, device=boxes.device)
    lx = l[:, None] * sx  # (N, 4) local x
    ly = w[:, None] * sy
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    gx = x[:, None] + lx * c - ly * s
    gy = y[:, None] + lx * s + ly * c
    return torch.stack([gx, gy], dim=-1)


def _inside(px: torch.Tensor, py: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor,
            cos: torch.Tensor, sin: torch.Tensor, hl: torch.Tensor,
            hw: torch.Tensor, tol: float) -> torch.Tensor:
    """Return whether points ``(px, py)`` lie in the rectangles (all args broadcast)."""
    dx, dy = px - cx, py - cy
    u = dx * cos + dy * sin
    v = -dx * sin + dy * cos
    return (u.abs() <= hl + tol) & (v.abs() <= hw + tol)


def bev_overlap_area(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Pairwise BEV intersection area of rotated boxes.

    Args:
        boxes_a: ``(N, >=7)`` boxes.
        boxes_b: ``(M, >=7)`` boxes.

    Returns:
        ``(N, M)`` intersection areas (same dtype as the inputs).
    """
    n, m = boxes_a.shape[0], boxes_b.shape[0]
    if n == 0 or m == 0:
        return boxes_a.new_zeros((n, m))
    ca = box_bev_corners(boxes_a)  # (N, 4, 2)
    cb = box_bev_corners(boxes_b)  # (M, 4, 2)

    def params(boxes):
        return (boxes[:, 0], boxes[:, 1], torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6]),
                boxes[:, 3] * 0.5, boxes[:, 4] * 0.5)

    pa, pb = params(boxes_a), params(boxes_b)
    # corners of A inside B: (N, M, 4)
    in_b = _inside(ca[:, None, :, 0], ca[:, None, :, 1],
                   *[p[None, :, None] for p in pb], _tol(boxes_a.dtype))
    # corners of B inside A: (N, M, 4)
    in_a = _inside(cb[None, :, :, 0], cb[None, :, :, 1],
                   *[p[:, None, None] for p in pa], _tol(boxes_a.dtype))

    # edge-edge crossings: edge i of A (p + t r) with edge j of B (q + u s)
    pa0 = ca[:, None, :, None, :]  # (N, 1, 4, 1, 2)
    ra = (torch.roll(ca, -1, dims=1) - ca)[:, None, :, None, :]
    qb0 = cb[None, :, None, :, :]  # (1, M, 1, 4, 2)
    sb = (torch.roll(cb, -1, dims=1) - cb)[None, :, None, :, :]

    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    denom = cross(ra, sb)  # (N, M, 4, 4)
    qp = qb0 - pa0
    parallel = denom.abs() < 1e-12
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = cross(qp, sb) / safe
    u = cross(qp, ra) / safe
    tol = 1e-7
    hit = (~parallel) & (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    inter = pa0 + t[..., None] * ra  # (N, M, 4, 4, 2)

    pts = torch.cat([ca[:, None].expand(n, m, 4, 2), cb[None].expand(n, m, 4, 2),
                     inter.reshape(n, m, 16, 2)], dim=2)  # (N, M, 24, 2)
    valid = torch.cat([in_b, in_a, hit.reshape(n, m, 16)], dim=2)  # (N, M, 24)

    vf = valid.to(pts.dtype)
    count = vf.sum(-1)  # (N, M)
    centre = (pts * vf[..., None]).sum(2) / count.clamp(min=1)[..., None]
    rel = pts - centre[:, :, None, :]
    ang = torch.atan2(rel[..., 1], rel[..., 0])
    ang = torch.where(valid, ang, torch.full_like(ang, 1e9))
    order = ang.argsort(dim=-1)
    rel = rel.gather(2, order[..., None].expand(-1, -1, -1, 2))
    valid_s = valid.gather(2, order)
    # invalid slots (sorted last) repeat the first vertex: zero-length edges
    rel = torch.where(valid_s[..., None], rel, rel[:, :, :1, :].expand_as(rel))
    nxt = torch.roll(rel, -1, dims=2)
    area = 0.5 * cross(rel, nxt).sum(-1).abs()
    return torch.where(count >= 3, area, torch.zeros_like(area))


def bev_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Pairwise rotated BEV IoU ``(N, M)`` of ``boxes_a`` ``(N, >=7)`` and ``boxes_b``."""
    inter = bev_overlap_area(boxes_a, boxes_b)
    area_a = (boxes_a[:, 3] * boxes_a[:, 4])[:, None]
    area_b = (boxes_b[:, 3] * boxes_b[:, 4])[None, :]
    return inter / torch.clamp(area_a + area_b - inter, min=1e-8)


def height_overlap(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Pairwise overlap ``(N, M)`` of the ``[z_bottom, z_bottom + h]`` intervals."""
    top = torch.minimum((boxes_a[:, 2] + boxes_a[:, 5])[:, None],
                        (boxes_b[:, 2] + boxes_b[:, 5])[None, :])
    bottom = torch.maximum(boxes_a[:, 2][:, None], boxes_b[:, 2][None, :])
    return torch.clamp(top - bottom, min=0)


def iou3d(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Pairwise 3-D IoU ``(N, M)`` of bottom-centre boxes (mmdet3d ``bbox_overlaps_3d``)."""
    inter = bev_overlap_area(boxes_a, boxes_b) * height_overlap(boxes_a, boxes_b)
    vol_a = (boxes_a[:, 3] * boxes_a[:, 4] * boxes_a[:, 5])[:, None]
    vol_b = (boxes_b[:, 3] * boxes_b[:, 4] * boxes_b[:, 5])[None, :]
    return inter / torch.clamp(vol_a + vol_b - inter, min=1e-8)
