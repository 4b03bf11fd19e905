"""Grid geometry and the rolling odom-frame window of the hazard map (numpy only).

Conventions (as ``nav_msgs/OccupancyGrid``): arrays are ``(rows, cols)`` with row ``j`` the y
index and column ``i`` the x index; cell ``(j, i)`` has its centre at
``(x0 + (i + 0.5) * resolution, y0 + (j + 0.5) * resolution)``.
"""
from dataclasses import dataclass
import math
from typing import Dict, List, Sequence, Tuple

import numpy as np


@dataclass(frozen=True)
class GridGeometry:
    """An axis-aligned grid: corner ``(x0, y0)`` of cell (0, 0), metres per cell, shape."""

    x0: float
    y0: float
    resolution: float
    rows: int
    cols: int

    @property
    def shape(self) -> Tuple[int, int]:
        """``(rows, cols)``."""
        return self.rows, self.cols

    def centres(self) -> Tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates ``xs (cols,)``, ``ys (rows,)``."""
        r = self.resolution
        return (self.x0 + (np.arange(self.cols) + 0.5) * r,
                self.y0 + (np.arange(self.rows) + 0.5) * r)

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices of points ``x, y (N,)``: ``j (N,)``, ``i (N,)`` and ``inside (N,)``.

        Indices of points outside the grid are clipped (mask them with ``inside``).
        """
        i = np.floor((np.asarray(x) - self.x0) / self.resolution).astype(np.int64)
        j = np.floor((np.asarray(y) - self.y0) / self.resolution).astype(np.int64)
        inside = (i >= 0) & (i < self.cols) & (j >= 0) & (j < self.rows)
        return np.clip(j, 0, self.rows - 1), np.clip(i, 0, self.cols - 1), inside

    def within(self, x: float, y: float, radius: float) -> np.ndarray:
        """``(rows, cols)`` bool: the cells whose centre lies within ``radius`` of ``(x, y)``."""
        xs, ys = self.centres()
        return (xs[None, :] - x) ** 2 + (ys[:, None] - y) ** 2 <= radius * radius

    def coarse(self, factor: int) -> 'GridGeometry':
        """Return the same area in cells of ``factor`` x ``factor`` cells (shape divisible)."""
        if self.rows % factor or self.cols % factor:
            raise ValueError(f'GridGeometry: shape {self.shape} not divisible by {factor}')
        return GridGeometry(self.x0, self.y0, self.resolution * factor, self.rows // factor,
                            self.cols // factor)


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points moved by ``T (4, 4)``.

    Written out per axis: a BLAS matmul of a tall ``(N, 3)`` array gains nothing and, with
    BLAS threads on cores other processes keep busy, was measured 50x slower here.
    """
    p = np.asarray(points, np.float64)
    out = np.empty((len(p), 3))
    for r in range(3):
        out[:, r] = T[r, 0] * p[:, 0] + T[r, 1] * p[:, 1] + T[r, 2] * p[:, 2] + T[r, 3]
    return out


def box_cells(box: np.ndarray, geom: GridGeometry, scale: float = 1.0
              ) -> Tuple[np.ndarray, np.ndarray]:
    """Cells ``(j (K,), i (K,))`` whose centre lies in a box's footprint scaled by ``scale``.

    ``box`` is ``(7+,)`` ``x, y, z, l, w, h, yaw`` in the grid's frame. The cell holding the
    box centre is always included when it lies in the grid (a box smaller than a cell).
    """
    return box_cells_scaled(box, geom, (scale,))[0]


def box_cells_scaled(box: np.ndarray, geom: GridGeometry, scales: Sequence[float]
                     ) -> List[Tuple[np.ndarray, np.ndarray]]:
    """:func:`box_cells` of one box at several ``scales`` (its heading and centre cell once).

    The bounds are scalar arithmetic (the same operations on doubles as numpy's scalars).
    """
    x, y = float(box[0]), float(box[1])
    c, s = float(np.cos(float(box[6]))), float(np.sin(float(box[6])))
    r = geom.resolution
    ci = math.floor((x - geom.x0) / r)
    cj = math.floor((y - geom.y0) / r)
    centre = 0 <= ci < geom.cols and 0 <= cj < geom.rows
    out = []
    for scale in scales:
        hl, hw = 0.5 * float(box[3]) * scale, 0.5 * float(box[4]) * scale
        ex, ey = abs(c) * hl + abs(s) * hw, abs(s) * hl + abs(c) * hw
        i0 = max(math.floor((x - ex - geom.x0) / r), 0)
        i1 = min(math.ceil((x + ex - geom.x0) / r), geom.cols)
        j0 = max(math.floor((y - ey - geom.y0) / r), 0)
        j1 = min(math.ceil((y + ey - geom.y0) / r), geom.rows)
        if i0 < i1 and j0 < j1:
            xs = geom.x0 + (np.arange(i0, i1) + 0.5) * r - x
            ys = geom.y0 + (np.arange(j0, j1) + 0.5) * r - y
            u = np.abs(c * xs[None, :] + s * ys[:, None])
            v = np.abs(-s * xs[None, :] + c * ys[:, None])
            jj, ii = np.nonzero((u <= hl) & (v <= hw))
            jj, ii = jj + j0, ii + i0
            if centre:
                jj, ii = np.append(jj, cj), np.append(ii, ci)
        elif centre:
            jj, ii = np.array([cj], np.int64), np.array([ci], np.int64)
        else:
            jj, ii = np.zeros(0, np.int64), np.zeros(0, np.int64)
        out.append((jj, ii))
    return out


def boxes_cells(boxes: np.ndarray, geom: GridGeometry, scale: float = 1.0):
    """:func:`box_cells` of many boxes at once: the same cells, as windows.

    ``boxes (T, 7+)``. Returns ``(inside (T, H, W) bool, j (T, H), i (T, W), centre (T,) bool,
    cj (T,), ci (T,))``: box ``t``'s cells are ``(j[t, a], i[t, b])`` where ``inside[t, a,
    b]``, plus ``(cj[t], ci[t])`` where ``centre[t]`` (the centre cell, in the grid; it may be
    one of the former too, as :func:`box_cells` lists it twice then). The arithmetic is
    :func:`box_cells_scaled`'s, element by element, so the cells are the same.
    """
    b = np.asarray(boxes, np.float64)
    b = b.reshape(0, 7) if b.size == 0 else b.reshape(len(b), -1)
    n, r = len(b), float(geom.resolution)
    x, y = b[:, 0], b[:, 1]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    ci = np.floor((x - geom.x0) / r).astype(np.int64)
    cj = np.floor((y - geom.y0) / r).astype(np.int64)
    centre = (ci >= 0) & (ci < geom.cols) & (cj >= 0) & (cj < geom.rows)
    hl, hw = 0.5 * b[:, 3] * scale, 0.5 * b[:, 4] * scale
    ex, ey = np.abs(c) * hl + np.abs(s) * hw, np.abs(s) * hl + np.abs(c) * hw
    i0 = np.maximum(np.floor((x - ex - geom.x0) / r), 0).astype(np.int64)
    i1 = np.minimum(np.ceil((x + ex - geom.x0) / r), geom.cols).astype(np.int64)
    j0 = np.maximum(np.floor((y - ey - geom.y0) / r), 0).astype(np.int64)
    j1 = np.minimum(np.ceil((y + ey - geom.y0) / r), geom.rows).astype(np.int64)
    width = int(max((i1 - i0).max(initial=0), 0))
    height = int(max((j1 - j0).max(initial=0), 0))
    ii = i0[:, None] + np.arange(width)[None, :]
    jj = j0[:, None] + np.arange(height)[None, :]
    xs = geom.x0 + (ii + 0.5) * r - x[:, None]
    ys = geom.y0 + (jj + 0.5) * r - y[:, None]
    u = np.abs(c[:, None, None] * xs[:, None, :] + s[:, None, None] * ys[:, :, None])
    v = np.abs(-s[:, None, None] * xs[:, None, :] + c[:, None, None] * ys[:, :, None])
    inside = (u <= hl[:, None, None]) & (v <= hw[:, None, None]) & \
        (ii < i1[:, None])[:, None, :] & (jj < j1[:, None])[:, :, None]
    inside &= ((i0 < i1) & (j0 < j1))[:, None, None]
    ii = np.minimum(ii, max(geom.cols - 1, 0))
    jj = np.minimum(jj, max(geom.rows - 1, 0))
    return inside.reshape(n, height, width), jj, ii, centre, cj, ci


class RollingWindow:
    """A square odom-frame window of layers that follows the rover (Nav2 ``rolling_window``).

    The window is ``cells`` x ``cells`` map cells of ``resolution`` metres. Its corner is kept
    on multiples of ``step`` cells, so that every layer (some at ``step`` times coarser
    resolution) shifts by whole cells. A layer is ``(rows // factor, cols // factor)`` with
    a fill value for the cells that enter the window; what leaves it is forgotten.
    """

    def __init__(self, resolution: float, cells: int, step: int = 1):
        if resolution <= 0 or cells <= 0 or step <= 0 or cells % step:
            raise ValueError('RollingWindow: resolution, cells, step must be > 0 and cells a '
                             'multiple of step')
        self.resolution = float(resolution)
        self.cells = int(cells)
        self.step = int(step)
        self._corner = None            # (i0, j0): corner in map cells of the odom frame
        self._layers: Dict[str, Tuple[np.ndarray, int, object]] = {}

    def add_layer(self, name: str, dtype, fill, factor: int = 1) -> None:
        """Add a layer of ``dtype`` filled with ``fill`` at ``factor`` times coarser cells."""
        if self.cells % factor or self.step % factor:
            raise ValueError(f'RollingWindow: factor {factor} must divide cells and step')
        n = self.cells // factor
        self._layers[name] = (np.full((n, n), fill, dtype), int(factor), fill)

    def layer(self, name: str) -> np.ndarray:
        """Return the ``(n, n)`` array of one layer, writable, valid until the next recentre."""
        return self._layers[name][0]

    @property
    def placed(self) -> bool:
        """Tell whether ``recentre`` was called since the window was made or cleared."""
        return self._corner is not None

    def geometry(self, factor: int = 1) -> GridGeometry:
        """:class:`GridGeometry` of the window (at ``factor`` times coarser cells)."""
        if self._corner is None:
            raise RuntimeError('RollingWindow: recentre() first')
        r = self.resolution
        n = self.cells // factor
        return GridGeometry(self._corner[0] * r, self._corner[1] * r, r * factor, n, n)

    def recentre(self, x: float, y: float) -> Tuple[int, int]:
        """Centre the window on ``(x, y)``; shift the layers; return the shift in map cells."""
        half = self.cells // 2
        ci = int(np.floor(x / self.resolution)) - half
        cj = int(np.floor(y / self.resolution)) - half
        ci -= ci % self.step
        cj -= cj % self.step
        if self._corner is None:
            self._corner = (ci, cj)
            return 0, 0
        di, dj = ci - self._corner[0], cj - self._corner[1]
        if di or dj:
            for name, (arr, factor, fill) in self._layers.items():
                self._layers[name] = (_shifted(arr, di // factor, dj // factor, fill), factor,
                                      fill)
            self._corner = (ci, cj)
        return di, dj

    def clear(self) -> None:
        """Refill every layer and unplace the window."""
        for arr, _, fill in self._layers.values():
            arr[...] = fill
        self._corner = None


def _shifted(arr: np.ndarray, di: int, dj: int, fill) -> np.ndarray:
    """``arr`` seen from a corner moved by ``(di, dj)`` cells; new cells are ``fill``."""
    out = np.full_like(arr, fill)
    rows, cols = arr.shape
    if abs(di) >= cols or abs(dj) >= rows:
        return out
    src_j = slice(max(dj, 0), rows + min(dj, 0))
    dst_j = slice(max(-dj, 0), rows + min(-dj, 0))
    src_i = slice(max(di, 0), cols + min(di, 0))
    dst_i = slice(max(-di, 0), cols + min(-di, 0))
    out[dst_j, dst_i] = arr[src_j, src_i]
    return out
