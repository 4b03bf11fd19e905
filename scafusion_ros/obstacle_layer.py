"""LiDAR obstacle marks: hazards from geometry alone, beside the detector's tracks.

Nav2's obstacle layer marks the cells where a return stands above the ground; this is that
rule on the hazard map's ground model (:mod:`scafusion_ros.coverage`), for the rocks that the
LiDAR hits and the detector misses or mislocates (a boulder-field rock whose detections join a
neighbour's track). Numpy only, no ROS; :class:`~scafusion_ros.hazard_map.HazardMap` keeps
the marks in its rolling odom-frame window (a ``uint8`` layer of frame counts) and calls the
functions below once per frame:

- :func:`obstacle_cells`: the map cells holding a return at least ``min_height`` above the
  local ground, between ``min_range`` and ``max_range`` of the LiDAR (this frame);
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

from msg_adapters.hazards import LETHAL
from scafusion_ros.coverage import GroundEstimate, sample_ground
from scafusion_ros.rolling_grid import GridGeometry, transform_points

MAX_COUNT = 127      # the largest min_frames: a count (up to 2 * min_frames) fits in uint8


@dataclass
class ObstacleConfig:
    """The LiDAR obstacle rule (``hazard.lidar_obstacles*`` parameters).

    ``enabled``: mark at all. ``min_height`` (m): a return this far above the local ground
    marks its cell. ``min_range`` / ``max_range`` (m, horizontal from the LiDAR): returns
    nearer (the rover's own body) or farther (sparse rings over an uncertain ground) mark
    nothing. ``min_frames``: frames a cell must be marked in before it is lethal (one frame's
    mark may be terrain read against a poor ground estimate).
    """

    enabled: bool = False
    min_height: float = 0.15
    min_range: float = 1.0
    max_range: float = 10.0
    min_frames: int = 2

    def __post_init__(self):
        if not (self.min_height > 0 and 0 <= self.min_range < self.max_range):
            raise ValueError('ObstacleConfig: min_height must be > 0 and '
                             '0 <= min_range < max_range')
        if not 1 <= int(self.min_frames) <= MAX_COUNT:
            raise ValueError(f'ObstacleConfig: min_frames must be in 1..{MAX_COUNT}')


def obstacle_cells(points: np.ndarray, est: GroundEstimate, ground: np.ndarray,
                   geom: GridGeometry, factor: int, origin: np.ndarray,
                   cfg: ObstacleConfig) -> np.ndarray:
    """``(rows, cols)`` bool: the map cells holding a marking return in this frame.

    ``points (N, 3)``: the frame's odom returns (as given to the ground model ``est``);
    ``ground``: the filled ground-cell heights (``factor`` map cells per ground cell);
    ``origin (3,)``: the LiDAR in odom. A return marks when the ground under it is known and
    it stands ``cfg.min_height`` or more above it.
    """
    out = np.zeros(geom.rows * geom.cols, bool)
    cand = np.flatnonzero(est.is_obstacle & (est.flat_cell >= 0))
    if not len(cand):
        return out.reshape(geom.shape)
    p = points[cand]
    d2 = (p[:, 0] - origin[0]) ** 2 + (p[:, 1] - origin[1]) ** 2
    near = (d2 >= cfg.min_range ** 2) & (d2 <= cfg.max_range ** 2)
    cand, p = cand[near], p[near]
    if not len(cand):
        return out.reshape(geom.shape)
    g = sample_ground(ground, geom.coarse(factor), p[:, 0], p[:, 1], bilinear=True)
    with np.errstate(invalid='ignore'):
        high = p[:, 2] - g >= cfg.min_height          # NaN ground: no mark
    out[est.flat_cell[cand[high]]] = True
    return out.reshape(geom.shape)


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
