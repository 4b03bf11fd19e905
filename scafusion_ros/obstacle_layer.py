"""LiDAR obstacle marks: hazards from geometry alone, beside the detector's tracks.

Nav2's obstacle layer marks the cells where a return stands above the ground; this is that
rule on the hazard map's ground model (:mod:`scafusion_ros.coverage`), for the rocks that the
LiDAR hits and the detector misses or mislocates (a boulder-field rock whose detections join a
neighbour's track). Numpy only, no ROS; :class:`~scafusion_ros.hazard_map.HazardMap` keeps
the marks in its rolling odom-frame window (a ``uint8`` layer of frame counts) and calls the
functions below once per frame:

- :func:`obstacle_cells`: the map cells holding a return at least ``min_height`` above the
  local ground, between ``min_range`` and ``max_range`` of the LiDAR (this frame), with at
  least ``min_returns`` such returns in the cell and its 8 neighbours. The local
  ground is the map's ground model (``reference: ground``) or, for each return, a plane fitted
  to the returns around it (``reference: plane``, :func:`plane_heights`): the ground model
  (each cell's lowest return, carried to its neighbours with a slope limit) lies at or below
  the true ground, the safe side for free space and the unsafe one for marks, since on a slope
  every return above a cell's lowest reads as raised;
- :func:`update_marks`: a marked cell counts one more frame, up to twice ``min_frames``
  (so that a long-marked cell still clears in a few frames); each low ray to a ground return
  beyond that crosses a cell with no obstacle return in it this frame takes one frame off its
  count (the ray would have hit a ``hazard.height`` rock there);
- :func:`mark_cells` / :func:`draw_marks`: the cells seen in at least ``min_frames`` frames
  are lethal, grown by the map's inflation radius.

The marks persist, like tracks, out of every sensor's view (the blind zone included) until
rays contradict them or they leave the window.
"""
from dataclasses import dataclass
from typing import Tuple

import numpy as np
from scipy.ndimage import convolve, uniform_filter

from msg_adapters.hazards import LETHAL
from scafusion_ros.coverage import GroundEstimate, sample_ground
from scafusion_ros.rolling_grid import GridGeometry, transform_points

MAX_COUNT = 127      # the largest min_frames: a count (up to 2 * min_frames) fits in uint8
REFERENCES = ('ground', 'plane')
# below this many returns in its window a cell gets no plane (its returns mark nothing)
PLANE_MIN_RETURNS = 6
# m2; added to the window's horizontal covariance: a window of one ring's arc fixes no slope
# across the arc, and this keeps that slope bounded (it biases a fitted slope by about this over
# the window's variance, 0.1 % in a 1.2 m window)
PLANE_RIDGE = 1e-4


@dataclass
class ObstacleConfig:
    """The LiDAR obstacle rule (``hazard.lidar_obstacles*`` parameters).

    ``enabled``: mark at all. ``min_height`` (m): a return this far above the local ground
    marks its cell. ``min_range`` / ``max_range`` (m, horizontal from the LiDAR): returns
    nearer (the rover's own body) or farther (sparse rings over an uncertain ground) mark
    nothing. ``min_frames``: frames a cell must be marked in before it is lethal (one frame's
    mark may be terrain read against a poor ground estimate). ``reference``: what a return's
    height is taken above, ``ground`` (the map's ground model) or ``plane`` (a local plane,
    :func:`plane_heights`, over the map cells within ``plane_radius`` m of the return's cell,
    refitted ``plane_iterations`` times to the returns at most ``plane_inlier`` m above the
    previous fit, no steeper than ``plane_max_slope_deg``), from this frame's returns.
    ``min_returns``: marking returns a cell and its 8 neighbours must hold together in one
    frame (a rock face the LiDAR hits gives many; a return of rough terrain read high
    against its reference is mostly alone).
    """

    enabled: bool = False
    min_height: float = 0.15
    min_range: float = 1.0
    max_range: float = 10.0
    min_frames: int = 2
    reference: str = 'ground'
    plane_radius: float = 0.6
    plane_iterations: int = 3
    plane_inlier: float = 0.05
    plane_max_slope_deg: float = 30.0
    min_returns: int = 1

    def __post_init__(self):
        if not (self.min_height > 0 and 0 <= self.min_range < self.max_range):
            raise ValueError('ObstacleConfig: min_height must be > 0 and '
                             '0 <= min_range < max_range')
        if self.reference not in REFERENCES:
            raise ValueError(f'ObstacleConfig: reference must be one of {REFERENCES}, got '
                             f'{self.reference!r}')
        if not (self.plane_radius > 0 and int(self.plane_iterations) >= 1 and
                self.plane_inlier > 0):
            raise ValueError('ObstacleConfig: plane_radius > 0, plane_iterations >= 1 and '
                             'plane_inlier > 0')
        if not 1 <= int(self.min_frames) <= MAX_COUNT:
            raise ValueError(f'ObstacleConfig: min_frames must be in 1..{MAX_COUNT}')
        if int(self.min_returns) < 1:
            raise ValueError('ObstacleConfig: min_returns must be >= 1')


def obstacle_cells(points: np.ndarray, est: GroundEstimate, ground: np.ndarray,
                   geom: GridGeometry, factor: int, origin: np.ndarray,
                   cfg: ObstacleConfig) -> np.ndarray:
    """``(rows, cols)`` bool: the map cells holding a marking return in this frame.

    ``points (N, 3)``: the frame's odom returns (as given to the ground model ``est``);
    ``ground``: the filled ground-cell heights (``factor`` map cells per ground cell);
    ``origin (3,)``: the LiDAR in odom. A return marks when the ground under it is known and
    it stands ``cfg.min_height`` or more above it, and its cell's 3 x 3 neighbourhood holds
    ``cfg.min_returns`` or more such returns.
    """
    out = np.zeros(geom.rows * geom.cols, bool)
    above = plane_heights(points, geom, origin, cfg) if cfg.reference == 'plane' else None
    cand = np.flatnonzero(est.is_obstacle & (est.flat_cell >= 0))
    if not len(cand):
        return out.reshape(geom.shape)
    p = points[cand]
    d2 = (p[:, 0] - origin[0]) ** 2 + (p[:, 1] - origin[1]) ** 2
    near = (d2 >= cfg.min_range ** 2) & (d2 <= cfg.max_range ** 2)
    cand, p = cand[near], p[near]
    if not len(cand):
        return out.reshape(geom.shape)
    if above is not None:
        height = above[cand]
    else:
        height = p[:, 2] - sample_ground(ground, geom.coarse(factor), p[:, 0], p[:, 1],
                                         bilinear=True)
    with np.errstate(invalid='ignore'):
        high = height >= cfg.min_height          # NaN ground or no plane: no mark
    cells = est.flat_cell[cand[high]]
    if int(cfg.min_returns) <= 1:
        out[cells] = True
        return out.reshape(geom.shape)
    count = np.bincount(cells, minlength=geom.rows * geom.cols).reshape(geom.shape)
    near = convolve(count, np.ones((3, 3), count.dtype), mode='constant')   # exact sums
    out[cells] = True
    return out.reshape(geom.shape) & (near >= int(cfg.min_returns))


def plane_heights(points: np.ndarray, geom: GridGeometry, origin: np.ndarray,
                  cfg: ObstacleConfig) -> np.ndarray:
    """``(N,)`` height of each return above its local plane (:func:`plane_fit`; NaN: none).

    ``points (N, 3)`` odom; the planes are fitted on ``geom``'s cells within
    ``cfg.max_range + cfg.plane_radius`` of ``origin`` (returns outside get NaN).
    """
    n = len(points)
    out = np.full(n, np.nan)
    reach = cfg.max_range + cfg.plane_radius + geom.resolution
    r = geom.resolution
    i0 = max(int(np.floor((origin[0] - reach - geom.x0) / r)), 0)
    i1 = min(int(np.ceil((origin[0] + reach - geom.x0) / r)), geom.cols)
    j0 = max(int(np.floor((origin[1] - reach - geom.y0) / r)), 0)
    j1 = min(int(np.ceil((origin[1] + reach - geom.y0) / r)), geom.rows)
    if not n or i0 >= i1 or j0 >= j1:
        return out
    p = np.asarray(points, np.float64)
    i = np.floor((p[:, 0] - geom.x0) / r).astype(np.int64)
    j = np.floor((p[:, 1] - geom.y0) / r).astype(np.int64)
    sel = np.flatnonzero((i >= i0) & (i < i1) & (j >= j0) & (j < j1))
    shape = (j1 - j0, i1 - i0)
    flat = (j[sel] - j0) * shape[1] + (i[sel] - i0)
    out[sel] = plane_fit(p[sel], flat, shape, cfg, r)
    return out


def plane_fit(points: np.ndarray, flat: np.ndarray, shape: Tuple[int, int],
              cfg: ObstacleConfig, cell: float = 0.2) -> np.ndarray:
    """Fit each cell's local plane; return each return's height above it ``(N,)``.

    ``points (N, 3)`` odom, float64; ``flat (N,)`` their cells in a ``shape = (rows, cols)``
    grid of ``cell`` m. Each cell gets the least-squares plane ``z = a x + b y + c`` of the
    returns in the cells within ``cfg.plane_radius`` of it (a square of ``2 w + 1`` cells),
    no steeper than ``cfg.plane_max_slope_deg``; a return's height is taken above its cell's
    plane (NaN where the window holds fewer than ``PLANE_MIN_RETURNS``). The fit is repeated
    ``cfg.plane_iterations`` times with only the returns at most ``cfg.plane_inlier`` above
    the last fit, so that a rock in the window pulls the plane up less each time. The moments
    are centred per window in float64.
    """
    n = len(points)
    cells = shape[0] * shape[1]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    terms = (np.ones(n), x, y, z, x * x, x * y, y * y, x * z, y * z)
    total = np.stack([np.bincount(flat, t, cells) for t in terms])      # (9, cells)
    w = max(int(round(cfg.plane_radius / cell)), 1)
    max_grad = np.tan(np.deg2rad(cfg.plane_max_slope_deg))
    out = np.full(n, np.nan)
    removed = np.zeros_like(total)
    inlier = np.ones(n, bool)
    for _ in range(int(cfg.plane_iterations)):
        # each cell's plane from its window's centred moments, then each return against its
        # cell's plane: z - (a x + b y + c)
        m = uniform_filter((total - removed).reshape(9, *shape), size=(1, 2 * w + 1, 2 * w + 1),
                           mode='constant').reshape(9, -1) * (2 * w + 1) ** 2      # window sums
        ok = m[0] >= PLANE_MIN_RETURNS
        cnt = np.where(ok, m[0], 1.0)
        mx, my, mz = m[1] / cnt, m[2] / cnt, m[3] / cnt
        cxx = m[4] / cnt - mx * mx + PLANE_RIDGE
        cxy = m[5] / cnt - mx * my
        cyy = m[6] / cnt - my * my + PLANE_RIDGE
        cxz = m[7] / cnt - mx * mz
        cyz = m[8] / cnt - my * mz
        det = cxx * cyy - cxy * cxy
        a = (cxz * cyy - cyz * cxy) / det
        b = (cyz * cxx - cxz * cxy) / det
        # no steeper than the ground can be: a plane that follows a rock's face reads its
        # returns as ground
        shrink = np.minimum(1.0, max_grad / np.maximum(np.hypot(a, b), 1e-12))
        a, b = a * shrink, b * shrink
        c = np.where(ok, mz - a * mx - b * my, np.nan)
        out = z - (a[flat] * x + b[flat] * y + c[flat])
        now = ~(out > cfg.plane_inlier)             # no plane (NaN): stays in
        if np.array_equal(now, inlier):
            break
        inlier = now
        drop = ~inlier
        removed = np.stack([np.bincount(flat[drop], t[drop], cells) for t in terms])
    return out


def update_marks(count: np.ndarray, marked: np.ndarray, crossed: np.ndarray,
                 obstacle: np.ndarray, min_frames: int) -> None:
    """Advance the frame counts ``count (rows, cols) uint8`` in place.

    ``marked``: this frame's :func:`obstacle_cells`; ``crossed``: low rays across each cell to
    a ground return beyond; ``obstacle``: obstacle returns per cell (any height) this frame.
    """
    clear = (crossed > 0) & (obstacle == 0) & (count > 0)
    count[clear] -= np.minimum(crossed[clear], count[clear]).astype(count.dtype)
    np.add(count, 1, out=count, where=marked & (count < 2 * min_frames))


def mark_cells(count: np.ndarray, geom: GridGeometry, cfg: ObstacleConfig) -> np.ndarray:
    """``(M, 2)`` odom ``x, y`` centres of the cells marked in ``cfg.min_frames`` frames."""
    j, i = np.nonzero(count >= cfg.min_frames)
    r = geom.resolution
    return np.stack([geom.x0 + (i + 0.5) * r, geom.y0 + (j + 0.5) * r], 1)


def _disc(resolution: float, radius: float) -> Tuple[np.ndarray, np.ndarray]:
    """Return the offsets ``(dj, di)`` of a cell square grown by ``radius``.

    The cells whose centre lies within ``radius`` of a cell square of side ``resolution``
    centred at the origin.
    """
    n = int(np.ceil(radius / resolution)) + 1
    d = np.arange(-n, n + 1)
    dj, di = np.meshgrid(d, d, indexing='ij')
    gx = np.maximum(np.abs(di) * resolution - 0.5 * resolution, 0.0)
    gy = np.maximum(np.abs(dj) * resolution - 0.5 * resolution, 0.0)
    keep = gx ** 2 + gy ** 2 <= radius ** 2 + 1e-12
    return dj[keep], di[keep]


def draw_marks(grid: np.ndarray, geom: GridGeometry, xy: np.ndarray, T: np.ndarray,
               inflation_radius: float) -> None:
    """Set ``grid (rows, cols)`` to 100 around the marked cells ``xy (M, 2)`` (odom).

    ``T (4, 4)`` moves odom into ``geom``'s frame (identity for the odom map). Each mark is a
    cell square grown by ``inflation_radius``, as a track's footprint is.
    """
    if not len(xy):
        return
    p = np.zeros((len(xy), 3))
    p[:, :2] = xy
    p = transform_points(p, T)
    j, i, inside = geom.cell_of(p[:, 0], p[:, 1])
    dj, di = _disc(geom.resolution, inflation_radius)
    jj = (j[:, None] + dj[None, :]).reshape(-1)
    ii = (i[:, None] + di[None, :]).reshape(-1)
    ok = np.repeat(inside, len(dj)) & (jj >= 0) & (jj < geom.rows) & (ii >= 0) & \
        (ii < geom.cols)
    grid[jj[ok], ii[ok]] = LETHAL
