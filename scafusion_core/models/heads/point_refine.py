"""Point score refinement: a second stage that rescores TransFusion's boxes from raw points.

The devkit (and the head's training targets, as in mmdetection3d) count an object only when
the key LiDAR sweep puts a point inside its box, and three quarters of the simulator's rocks
get none (``docs/log/2026-12-detection-quality-stops-13-17.md``). The head sees the LiDAR
through a 0.8 m BEV cell, so
it cannot tell a rock with three points on it from one beside a ring of ground points: that,
not localisation, is what limits meteor AP. This stage looks at the raw points around each
box, as the second stage of a two-stage detector does (PointRCNN, CenterPoint's stage two),
with fixed geometric features and a small learned point encoder. The features:

* ``logit(score)`` of the head;
* key-sweep and past-sweep point counts inside the box grown by each of ``margins``;
* the local ground (mean height of the points in a ring ``ring[0]``-``ring[1]`` m around the
  box), the box bottom and the highest point over it, the ground's roughness;
* for each of ``radii`` around the box centre (BEV): the key-sweep points standing above the
  ground by more than 4 cm and the highest elevation; then the points' mean and max intensity
  against the ring's (rock is brighter than regolith here), the points above 2 / 8 cm, the
  bright points (1.3 x the ring's mean) and the bright elevated ones, the height spread, and
  the past-sweep points above 4 cm;
* the nearest key-sweep point, the range, the bearing and the log box size.

All of them look only at the points in the box's neighbourhood (its BEV rectangle grown by
``ring[1]``), found through a BEV grid (:func:`neighbourhood_pairs`), so the cost scales
with those points, not with points x boxes.

With them goes a learned view of the raw points: the ``max_points`` points nearest the box
centre (box-frame x / y, height over the ground, intensity, sweep) through a shared point MLP
and a max-pool (PointNet's). Per class, ``ensemble`` networks (fitted with different seeds)
map features and pooled points to the refined score, the mean of their ``sigmoid``; classes not in
``classes`` keep the head's score, and boxes never change. It is fitted after the detector
(``scafusion refine``, :mod:`scafusion_core.training.refine`) on the training split's
proposals, labelled by greedy centre-distance matching to the GT that the detector's GT rule
keeps (``data.gt_filter``: ``seen`` on the lunar presets, the devkit's ``lidar`` on nuScenes),
and ships in the deploy file.

Points are the model input ``(P, 5)``: x, y, z, intensity, time lag (0 = key sweep).
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
from torch import nn

from scafusion_core.boxes import gravity_z


@dataclass(frozen=True)
class PointRefineConfig:
    """What the refinement stage measures and which classes it rescores."""

    classes: Tuple[str, ...] = ('meteor',)
    margins: Tuple[float, ...] = (0.0, 0.1, 0.2, 0.4)
    radii: Tuple[float, ...] = (0.25, 0.5, 0.8)
    ring: Tuple[float, float] = (0.2, 1.5)   # ground ring around the box (BEV margin, m)
    max_range: float = 25.6                   # bearing / range normalisation
    hidden: Tuple[int, ...] = (64, 32)        # score MLP widths
    ensemble: int = 3                         # networks per class (seeds); scores averaged
    max_points: int = 48                      # neighbourhood points per box, nearest first
    encoder_channels: Tuple[int, ...] = (32, 64)   # shared point MLP, then max-pool

    @property
    def num_features(self) -> int:
        """Length of the feature vector of one box."""
        return 1 + 2 * len(self.margins) + 6 + 2 * len(self.radii) + 1 + 8 * len(
            self.radii) + 1 + 5

    #: Channels of one neighbourhood point (:func:`box_point_inputs`), its mask excluded.
    point_channels = 7


def neighbourhood_pairs(points: torch.Tensor, boxes: torch.Tensor, reach: float,
                        cell: float = 1.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Every (point, box) pair with the point in the box's neighbourhood rectangle.

    The neighbourhood of a box is its BEV rectangle grown by ``reach`` metres per side (in the
    box frame). Points are bucketed in a ``cell``-metre BEV grid so only the cells under each
    box's window are visited: the work scales with the pairs, not points x boxes.

    Args:
        points: ``(P, >=2)``.
        boxes: ``(N, 7)`` x, y, z, l, w, h, yaw.

    Returns:
        ``(point_index (K,), box_index (K,))`` int64, grouped by box.
    """
    dev = points.device
    empty = torch.zeros(0, dtype=torch.long, device=dev)
    if len(points) == 0 or len(boxes) == 0:
        return empty, empty
    ij = torch.floor(points[:, :2] / cell).long()
    lo = ij.amin(0)
    ij = ij - lo
    ny = int(ij[:, 1].max()) + 1
    key = ij[:, 0] * ny + ij[:, 1]
    key, order = torch.sort(key)
    radius = torch.hypot(boxes[:, 3] / 2 + reach, boxes[:, 4] / 2 + reach)   # (N,)
    c0 = torch.floor((boxes[:, :2] - radius[:, None]) / cell).long() - lo     # (N, 2)
    c1 = torch.floor((boxes[:, :2] + radius[:, None]) / cell).long() - lo
    span = int((c1 - c0).max()) + 1
    off = torch.arange(span, device=dev)
    cx = c0[:, 0:1, None] + off[None, :, None]                                # (N, S, 1)
    cy = c0[:, 1:2, None] + off[None, None, :]                                # (N, 1, S)
    valid = (cx <= c1[:, 0:1, None]) & (cy <= c1[:, 1:2, None]) & (cx >= 0) & (cy >= 0) \
        & (cy < ny)
    cell_key = (cx * ny + cy).expand(-1, span, span)
    owner = torch.arange(len(boxes), device=dev)[:, None, None].expand_as(cell_key)
    cell_key, owner = cell_key[valid], owner[valid]
    start = torch.searchsorted(key, cell_key)
    count = torch.searchsorted(key, cell_key, right=True) - start
    total = int(count.sum())
    if total == 0:
        return empty, empty
    box_index = owner.repeat_interleave(count)
    first = torch.cumsum(count, 0) - count
    within = torch.arange(total, device=dev) - first.repeat_interleave(count)
    point_index = order[start.repeat_interleave(count) + within]
    # exact test in the box frame
    d = points[point_index, :2] - boxes[box_index, :2]
    cos, sin = torch.cos(boxes[box_index, 6]), torch.sin(boxes[box_index, 6])
    x = (d[:, 0] * cos + d[:, 1] * sin).abs()
    y = (-d[:, 0] * sin + d[:, 1] * cos).abs()
    inside = (x <= boxes[box_index, 3] / 2 + reach) & (y <= boxes[box_index, 4] / 2 + reach)
    return point_index[inside], box_index[inside]


def box_point_inputs(points: torch.Tensor, boxes: torch.Tensor, scores: torch.Tensor,
                     cfg: PointRefineConfig) -> Tuple[torch.Tensor, torch.Tensor]:
    """Geometric features and the nearest points of each box's neighbourhood.

    The neighbourhood is the box's BEV rectangle grown by ``cfg.ring[1]`` (every feature
    looks inside it); see the module docstring for the features, in their column order.

    Args:
        points: ``(P, 5)`` x, y, z, intensity, time lag (0 = key sweep), LiDAR frame.
        boxes: ``(N, 7)`` x, y, z (bottom centre), l, w, h, yaw.
        scores: ``(N,)`` head scores in (0, 1].

    Returns:
        ``feats (N, cfg.num_features)`` and ``neighbours (N, cfg.max_points, 8)``: per box its
        ``max_points`` points nearest the centre (BEV), each ``x, y`` in the box frame, height
        over the local ground, ``log1p(intensity)``, key-sweep flag, ``|x| / (l / 2)``,
        ``|y| / (w / 2)``, and last a validity mask (0 for padding).
    """
    n = boxes.shape[0]
    if n == 0:
        return (boxes.new_zeros((0, cfg.num_features)),
                boxes.new_zeros((0, cfg.max_points, cfg.point_channels + 1)))
    b = boxes.float()
    pts = points.to(b.device).float()
    ring_out = cfg.ring[1]
    pi, bi = neighbourhood_pairs(pts, b, ring_out)
    p = pts[pi]                                                    # (K, 5) pair points
    cz = gravity_z(b)
    dx, dy, z = p[:, 0] - b[bi, 0], p[:, 1] - b[bi, 1], p[:, 2] - cz[bi]
    cos, sin = torch.cos(b[bi, 6]), torch.sin(b[bi, 6])
    x_signed, y_signed = dx * cos + dy * sin, -dx * sin + dy * cos
    x, y = x_signed.abs(), y_signed.abs()
    hl, hw, hh = b[bi, 3] / 2, b[bi, 4] / 2, b[bi, 5] / 2
    key = p[:, 4] == 0

    dev = b.device

    def count(mask):
        return torch.zeros(n, device=dev).index_add_(
            0, bi[mask], torch.ones(int(mask.sum()), device=dev))

    def total(values, mask):
        return torch.zeros(n, device=dev).index_add_(0, bi[mask], values[mask])

    def extreme(values, mask, fill, reduce):
        out = torch.full((n,), fill, device=dev)
        return out.scatter_reduce_(0, bi[mask], values[mask], reduce, include_self=True)

    feats: List[torch.Tensor] = [torch.logit(scores.float().clamp(1e-6, 1 - 1e-6))]
    for m in cfg.margins:
        inside = (x <= hl + m) & (y <= hw + m) & (z.abs() <= hh + m)
        feats.append(torch.log1p(count(inside & key)))
        feats.append(torch.log1p(count(inside & ~key)))
    near = z.abs() <= 2.0          # x, y are inside the neighbourhood by construction
    inner = (x <= hl + cfg.ring[0]) & (y <= hw + cfg.ring[0]) & (z.abs() <= hh + 1.0)
    ring = near & ~inner
    pz = p[:, 2]
    n_ring = count(ring)
    ground = total(pz, ring) / n_ring.clamp(min=1)
    ground_min = extreme(pz, ring, 1e3, 'amin')
    top = extreme(pz, inner, -1e3, 'amax')
    has_ground, has_top = n_ring > 0, count(inner) > 0
    zero = torch.zeros_like(ground)
    feats += [has_ground.float(), has_top.float(),
              torch.where(has_ground & has_top, top - ground, zero),
              torch.where(has_ground, b[:, 2] - ground, zero),
              torch.where(has_ground, ground - ground_min, zero), torch.log1p(n_ring)]
    bev = torch.hypot(dx, dy)
    elev = pz - torch.where(has_ground, ground, b[:, 2])[bi]
    near_z = z.abs() <= hh + 1.0
    for rad in cfg.radii:
        w = (bev <= rad) & key & near_z
        feats.append(torch.log1p(count(w & (elev > 0.04))))
        feats.append(extreme(elev, w, -0.5, 'amax').clamp(-0.5, 1.5))
    inten = p[:, 3]
    ring_key = ring & key
    ring_mean = total(inten, ring_key) / count(ring_key).clamp(min=1)
    ring_i = torch.log1p(ring_mean)
    feats.append(ring_i)
    bright = inten > 1.3 * ring_mean[bi]
    for rad in cfg.radii:
        w = (bev <= rad) & key & near_z
        n_w = count(w).clamp(min=1)
        feats.append(torch.log1p(total(inten, w) / n_w) - ring_i)
        feats.append(torch.log1p(extreme(inten, w, 0.0, 'amax')) - ring_i)
        feats.append(torch.log1p(count(w & (elev > 0.02))))
        feats.append(torch.log1p(count(w & (elev > 0.08))))
        feats.append(torch.log1p(count(w & bright)))
        feats.append(torch.log1p(count(w & bright & (elev > 0.02))))
        mean_z = total(pz, w) / n_w
        feats.append(torch.sqrt(total((pz - mean_z[bi]) ** 2, w) / n_w))
        past = (bev <= rad) & ~key & near_z
        feats.append(torch.log1p(count(past & (elev > 0.04))))
    feats.append(extreme(bev, key & near, 5.0, 'amin').clamp(max=5.0))
    feats += [torch.hypot(b[:, 0], b[:, 1]) / cfg.max_range,
              torch.atan2(b[:, 1], b[:, 0]).abs() / torch.pi,
              torch.log(b[:, 3].clamp(min=1e-3)), torch.log(b[:, 4].clamp(min=1e-3)),
              torch.log(b[:, 5].clamp(min=1e-3))]
    point_rows = torch.stack([x_signed, y_signed, elev, torch.log1p(inten.clamp(min=0)),
                              key.float(), x / hl.clamp(min=1e-3), y / hw.clamp(min=1e-3)], 1)
    return torch.stack(feats, 1), nearest_points(point_rows, bi, bev, n, cfg.max_points)


def nearest_points(rows: torch.Tensor, box_index: torch.Tensor, distance: torch.Tensor,
                   n: int, k: int) -> torch.Tensor:
    """Per box the ``k`` pair rows nearest its centre, padded: ``(n, k, C + 1)`` (+ mask)."""
    out = rows.new_zeros((n, k, rows.shape[1] + 1))
    if len(rows) == 0:
        return out
    # sort by box, then by distance (distances are < 1e3 m)
    order = torch.argsort(box_index.double() * 1e4 + distance.double())
    box_sorted = box_index[order]
    first = torch.searchsorted(box_sorted, torch.arange(n, device=rows.device))
    rank = torch.arange(len(order), device=rows.device) - first[box_sorted]
    keep = rank < k
    sel_box, sel_rank = box_sorted[keep], rank[keep]
    out[sel_box, sel_rank, :-1] = rows[order][keep]
    out[sel_box, sel_rank, -1] = 1.0
    return out


class ScoreNet(nn.Module):
    """One scorer: a shared point MLP, max-pooled over the neighbourhood, then an MLP.

    ``(feats (N, F), neighbours (N, K, C + 1)) -> (N,)`` logits. The standardisation of the
    features and of the point channels are buffers (set when fitted).
    """

    def __init__(self, cfg: PointRefineConfig):
        super().__init__()
        f, c = cfg.num_features, cfg.point_channels
        self.register_buffer('feature_mean', torch.zeros(f))
        self.register_buffer('feature_std', torch.ones(f))
        self.register_buffer('point_mean', torch.zeros(c))
        self.register_buffer('point_std', torch.ones(c))
        layers: List[nn.Module] = []
        for width in cfg.encoder_channels:
            layers += [nn.Linear(c, width), nn.ReLU(inplace=True)]
            c = width
        self.point_encoder = nn.Sequential(*layers)
        layers, width_in = [], f + c
        for width in cfg.hidden:
            layers += [nn.Linear(width_in, width), nn.ReLU(inplace=True)]
            width_in = width
        self.mlp = nn.Sequential(*layers, nn.Linear(width_in, 1))

    def forward(self, feats: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        pts = (neighbours[..., :-1] - self.point_mean) / self.point_std
        enc = self.point_encoder(pts)                                 # (N, K, C')
        enc = torch.where(neighbours[..., -1:] > 0, enc, torch.zeros_like(enc)).amax(1)
        x = torch.cat([(feats - self.feature_mean) / self.feature_std, enc], 1)
        return self.mlp(x)[:, 0]


class ScoreEnsemble(nn.Module):
    """``members`` :class:`ScoreNet` s; the refined score is the mean of their sigmoids."""

    def __init__(self, cfg: PointRefineConfig):
        super().__init__()
        self.members = nn.ModuleList(ScoreNet(cfg) for _ in range(cfg.ensemble))

    def forward(self, feats: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        """Return the ``(N,)`` refined scores in (0, 1)."""
        return torch.stack([torch.sigmoid(m(feats, neighbours)) for m in self.members]).mean(0)


class PointScoreRefiner(nn.Module):
    """Rescore the decoded boxes of ``cfg.classes`` (see the module docstring).

    Args:
        cfg: the features and classes.
        class_names: the detector's classes (label index -> name).
    """

    def __init__(self, cfg: PointRefineConfig, class_names: Sequence[str]):
        super().__init__()
        unknown = [c for c in cfg.classes if c not in class_names]
        if unknown:
            raise ValueError(f'PointRefineConfig.classes {unknown} are not detector classes '
                             f'{list(class_names)}')
        self.cfg = cfg
        self.labels = [list(class_names).index(c) for c in cfg.classes]
        if cfg.ensemble < 1:
            raise ValueError(f'PointRefineConfig.ensemble must be >= 1, got {cfg.ensemble}')
        self.score_mlps = nn.ModuleList(ScoreEnsemble(cfg) for _ in cfg.classes)

    def forward(self, points: List[torch.Tensor],
                decoded: List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
        """Return ``decoded`` with refined scores.

        Args:
            points: B tensors ``(P_b, 5)``, the model's point input.
            decoded: B tuples ``(boxes (N, 7+), scores (N,), labels (N,))`` from
                :meth:`TransFusionHead.get_bboxes` (bottom-centre z).
        """
        out = []
        for pts, (boxes, scores, labels) in zip(points, decoded):
            scores = scores.clone()
            for label, mlp in zip(self.labels, self.score_mlps):
                sel = labels == label
                if bool(sel.any()):
                    feats, neighbours = box_point_inputs(pts, boxes[sel, :7], scores[sel],
                                                         self.cfg)
                    scores[sel] = mlp(feats, neighbours).to(scores.dtype)
            out.append((boxes, scores, labels))
        return out
