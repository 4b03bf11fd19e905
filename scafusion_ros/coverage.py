"""What the sensors observed in one frame: ground model, LiDAR and camera coverage (numpy only).

All inputs are in the odom frame (z up). The rules, documented in
``docs/planner_interface.md``:

- **Ground** (:func:`estimate_ground`): the lowest return of each ground cell whose returns
  span at most ``max_spread`` (others hold an obstacle and take their neighbours'), limited so that
  no ground cell rises more than ``max_slope_deg`` above a neighbour (a rock top that fills a
  ground cell is not ground), interpolated bilinearly between ground-cell centres. A return
  within ``tolerance`` of that surface is a *ground return*; any higher return is an
  *obstacle return*.
- **LiDAR** (:func:`lidar_coverage`): a cell is observed where a ground return lands, and
  where the ray to a ground return passes at most ``hazard_height`` above the local ground
  (a hazard of that height standing there would have stopped the ray). The LiDAR passes over
  low rocks, so the rest of each ray observes nothing. Cells holding an obstacle return are
  never free.
- **Camera** (:func:`camera_coverage`): a cell is observed when its ground point (from the
  LiDAR ground model) projects into the image (``margin_px`` inside its border), lies within
  ``camera_range`` of the camera, and the top of a hazard of ``hazard_height`` standing on it is
  not hidden: per azimuth bin (a few image columns) the terrain and rocks sampled by the LiDAR
  nearer to the camera must stay below the line of sight (a horizon ray-march).
"""
import ctypes
from dataclasses import dataclass
import os
from typing import Optional, Tuple

import numpy as np

from scafusion_core.native_build import NativeLibrary
from scafusion_ros.rolling_grid import GridGeometry

# The per-point passes of the ground model and the LiDAR ray march in C (csrc/coverage.c),
# built on first use; the numpy code below otherwise (the same results, bit for bit: no fused
# multiply-adds, the same operations in the same order).
_NATIVE_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'csrc',
                              'coverage.c')
_NATIVE_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared', '-std=gnu99',
                 '-fno-strict-aliasing', '-ffp-contract=off', '-Wl,--no-as-needed', '-lm')
_P, _I64, _F64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
_NATIVE = NativeLibrary(_NATIVE_SOURCE, 'coverage', _NATIVE_FLAGS, {
    'scaf_cov_bin': ([_P, _I64, _F64, _F64, _F64, _I64, _I64, _I64, _P, _P, _P], _I64),
    'scaf_cov_classify': ([_P, _I64, _P, _P, _F64, _F64, _F64, _I64, _I64, _F64, _P, _P],
                          _I64),
    'scaf_cov_rays': ([_P, _I64, _P, _P, _P, _F64, _F64, _F64, _I64, _I64, _F64, _I64, _I64,
                       _P, _F64, _F64, _F64, _P, _P, _P], _I64),
    'scaf_cov_camera': ([_P, _I64, _P, _P, _P, _I64, _I64, _I64, _I64, _I64, _I64, _I64, _P, _P,
                         _P, _P, _P], _I64),
    'scaf_cov_odom': ([_P, _I64, _I64, _I64, _P, _F64, _P, _P], _I64),
    'scaf_cov_ground': ([_P, _P, _P, _I64, _I64, _F64, _F64, _P, _P, _P], _I64),
    'scaf_cov_fill': ([_P, _I64, _I64, _I64, _P], _I64),
    'scaf_cov_resample': ([_P, _I64, _I64, _F64, _F64, _F64, _P, _F64, _F64, _F64, _I64, _I64,
                           _I64, _I64, _P], _I64)})


def native_coverage_available() -> bool:
    """Tell whether the ground model and the LiDAR coverage run in C (built on first call)."""
    return _NATIVE.available()


def native_coverage_error() -> Optional[str]:
    """Why the C passes are not used (no compiler, build error, ``SCAFUSION_NATIVE=0``)."""
    return _NATIVE.load_error()


def odom_points_native(points: np.ndarray, T: np.ndarray, reach: float,
                       buffer: np.ndarray = None) -> Optional[Tuple[np.ndarray, int]]:
    """``hazard_map._odom_points`` in C (``scaf_cov_odom``), or None without the library.

    ``points (N, 3+)`` float32 or float64 (others: None), ``T (4, 4)`` float64. ``buffer``:
    a C-contiguous ``(M, 3)`` float64 array to write into when ``M >= N`` (the result is a
    view of it), so that a caller reusing it per frame touches no fresh pages.
    """
    pts = np.asarray(points)
    lib = _NATIVE.load() if pts.dtype in (np.float32, np.float64) else None
    if lib is None:
        return None
    pts = pts.reshape(len(pts), -1)
    if not pts.flags.c_contiguous:
        pts = np.ascontiguousarray(pts[:, :3])
    Tc = np.ascontiguousarray(T, np.float64)
    out = buffer if buffer is not None and len(buffer) >= len(pts) and \
        buffer.dtype == np.float64 and buffer.shape[1:] == (3,) and \
        buffer.flags.c_contiguous else np.empty((len(pts), 3))
    n_finite = np.zeros(1, np.int64)
    kept = lib.scaf_cov_odom(pts.ctypes.data, len(pts), pts.shape[1],
                             int(pts.dtype == np.float32), Tc.ctypes.data, float(reach ** 2),
                             out.ctypes.data, n_finite.ctypes.data)
    return out[:kept], int(n_finite[0])


def resample_free_native(odom_grid: np.ndarray, geom: GridGeometry, T: np.ndarray, x_min: float,
                         y_min: float, res: float, shape: Tuple[int, int], free: int,
                         unknown: int) -> Optional[np.ndarray]:
    """``map_raster.lidar_frame_grid``'s free / unknown resampling in C (None without it)."""
    lib = _NATIVE.load() if odom_grid.dtype == np.int8 else None
    if lib is None:
        return None
    src = np.ascontiguousarray(odom_grid)
    T8 = np.ascontiguousarray(np.asarray(T, np.float64)[:2])
    out = np.empty(shape, np.int8)
    lib.scaf_cov_resample(src.ctypes.data, geom.rows, geom.cols, float(geom.x0),
                          float(geom.y0), float(geom.resolution), T8.ctypes.data, float(x_min),
                          float(y_min), float(res), shape[0], shape[1], int(free), int(unknown),
                          out.ctypes.data)
    return out


def _points64(points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` C-contiguous float64 x, y, z of ``points (N, 3+)`` (no copy when it is)."""
    return np.ascontiguousarray(np.asarray(points)[:, :3], np.float64)


@dataclass
class GroundConfig:
    """2.5D ground model from the LiDAR returns.

    ``cell_factor``: ground cells are this many map cells wide (2 x 0.2 m = 0.4 m);
    ``tolerance`` (m): returns this close above the ground surface are ground returns;
    ``max_spread`` (m): a ground cell whose returns span more heights than this holds an
    obstacle, its ground is taken from its neighbours;
    ``max_slope_deg``: steepest ground between neighbouring ground cells;
    ``fill_distance`` (m): the remembered ground is extended this far into cells without
    returns (the lowest neighbour, so a gap between LiDAR rings reads low, never high).
    """

    cell_factor: int = 2
    tolerance: float = 0.05
    max_spread: float = 0.15
    max_slope_deg: float = 15.0
    fill_distance: float = 2.0


@dataclass
class CoverageConfig:
    """Which cells count as observed (free unless a hazard lies there).

    ``mode``: ``sensors`` (the rules of this module) or ``range`` (the former behaviour: every
    cell within ``sensor_range`` m of the LiDAR is observed). ``hazard_height`` (m): the
    smallest hazard the map must not call free (0.15 m rocks). ``lidar_max_segment`` (m): the
    longest stretch of a ray before its ground return that is counted. ``lidar_free_range``
    (m): farther from the LiDAR its returns observe nothing free (nor clear a hazard): between
    its sparse rings a rock top is too often taken for ground (on the sim's terrain, rocks
    protruding 0.15 m or more lay on LiDAR-free cells in 0 of 10 rock-frames at 5-10 m, 1 of 11
    at 10-15 m, 10 of 24 at 15-20 m and 45 of 88 beyond).
    ``camera_range`` (m): the range up to which the detector's recall is measured.
    ``camera_free_min_range`` (m): a camera observes nothing free nearer to the LiDAR than
    this (0 = from the camera on): there the LiDAR does not confirm a rock and the detector's
    recall is not measured, so a look without a detection is no evidence of free ground. The
    tracker's camera looks keep their own limit (``HazardMapConfig.miss_min_range``).
    ``camera_margin_px``: the image border that does not count. ``azimuth_bin_deg``: width of
    one occlusion ray-march. ``occluder_raise_deg``: an obstacle return occludes as if it were
    this angle (seen from the LiDAR, about one beam gap) higher: the beams sample an obstacle's
    top only every beam gap. ``free_memory`` (s): how long a free observation is kept
    (0 = until the cell leaves the window).
    """

    mode: str = 'sensors'
    sensor_range: float = 25.6
    hazard_height: float = 0.15
    lidar_max_segment: float = 4.0
    lidar_free_range: float = 10.0
    camera_range: float = 25.6
    camera_free_min_range: float = 4.0
    camera_margin_px: int = 8
    azimuth_bin_deg: float = 0.5
    occluder_raise_deg: float = 1.0
    free_memory: float = 10.0

    def __post_init__(self):
        if self.mode not in ('sensors', 'range'):
            raise ValueError(f'coverage mode must be sensors or range, got {self.mode!r}')


@dataclass
class GroundEstimate:
    """Ground model of one frame.

    ``height``: ``(rows, cols)`` float32 ground-cell heights (NaN: no return in the cell);
    ``is_ground``, ``is_obstacle``: ``(N,)`` bool per input point (both False outside the grid);
    ``flat_cell``: ``(N,)`` int64 flat map-cell index ``j * cols + i`` (-1 outside).
    """

    height: np.ndarray
    is_ground: np.ndarray
    is_obstacle: np.ndarray
    flat_cell: np.ndarray


def min_filter3(a: np.ndarray) -> np.ndarray:
    """3 x 3 minimum of a float ``(rows, cols)`` array (NaN counts as +inf).

    Separable: the minimum over three columns, then over three rows.
    """
    rows, cols = a.shape
    p = np.full((rows + 2, cols + 2), np.inf, np.result_type(a.dtype, np.float32))
    p[1:-1, 1:-1] = a
    p[1:-1, 1:-1][np.isnan(a)] = np.inf
    h = np.minimum(np.minimum(p[:, :cols], p[:, 1:cols + 1]), p[:, 2:cols + 2])
    return np.minimum(np.minimum(h[:rows], h[1:rows + 1]), h[2:rows + 2])


def fill_ground(height: np.ndarray, cells: int) -> np.ndarray:
    """``height`` with NaN cells up to ``cells`` away set to their lowest known neighbour."""
    h = height.copy()
    lib = _NATIVE.load() if h.dtype == np.float32 and h.ndim == 2 else None
    if lib is not None and h.size:
        h, work = np.ascontiguousarray(h), np.empty_like(h)     # held while the call runs
        lib.scaf_cov_fill(h.ctypes.data, h.shape[0], h.shape[1], max(int(cells), 0),
                          work.ctypes.data)
        return h
    for _ in range(max(int(cells), 0)):
        hole = np.isnan(h)
        if not hole.any():
            break
        m = min_filter3(h)
        h[hole & np.isfinite(m)] = m[hole & np.isfinite(m)]
    return h


def remembered_ground(points: np.ndarray, geom: GridGeometry, cfg: GroundConfig,
                      memory: np.ndarray) -> Tuple[GroundEstimate, np.ndarray]:
    """One frame of the remembered ground model: ``(estimate, filled ground heights)``.

    ``memory``: the window's ground-cell heights ``(rows // f, cols // f)`` (NaN: unknown), read
    by :func:`estimate_ground` and updated in place with this frame's known cells; the second
    value is that memory filled ``cfg.fill_distance`` into the cells without returns
    (:func:`fill_ground`).
    """
    est = estimate_ground(points, geom, cfg, memory)
    known = np.isfinite(est.height)
    memory[known] = est.height[known]
    return est, fill_ground(memory, int(np.ceil(cfg.fill_distance /
                                                (geom.resolution * cfg.cell_factor))))


def sample_ground(height: np.ndarray, geom: GridGeometry, x: np.ndarray, y: np.ndarray,
                  bilinear: bool = False) -> np.ndarray:
    """Ground height ``(N,)`` at ``x, y (N,)`` from ground cells ``height (rows, cols)``.

    Nearest cell, or bilinear between cell centres over the known neighbours (NaN outside
    the grid or where no neighbour is known).
    """
    if not bilinear:
        j, i, inside = geom.cell_of(x, y)
        out = height[j, i].astype(np.float64)
        out[~inside] = np.nan
        return out
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    # a NaN border makes every neighbour index valid (clipped far outside the grid); the
    # known heights with 0 for NaN and their 0 / 1 weights: w * v where known, else 0
    hp = np.pad(np.asarray(height, np.float64), 1, constant_values=np.nan).reshape(-1)
    known = np.isfinite(hp)
    table = (np.where(known, hp, 0.0), known.astype(np.float64))
    out = np.empty(len(x))
    for a in range(0, len(x), _CHUNK):   # chunks: the temporaries stay in the cache
        out[a:a + _CHUNK] = _bilinear(table, geom, x[a:a + _CHUNK], y[a:a + _CHUNK])
    return out


_CHUNK = 16384


def _bilinear(table, geom: GridGeometry, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`sample_ground`'s bilinear case on one chunk (``table``: padded values, known)."""
    fx = (x - geom.x0) / geom.resolution - 0.5
    fy = (y - geom.y0) / geom.resolution - 0.5
    w_p = geom.cols + 2
    i0 = np.clip(np.floor(fx), -1, geom.cols - 1)
    j0 = np.clip(np.floor(fy), -1, geom.rows - 1)
    tx = np.clip(fx - i0, 0.0, 1.0)
    ty = np.clip(fy - j0, 0.0, 1.0)
    base = (j0 * w_p + i0).astype(np.int64)
    base += w_p + 1
    ux, uy = 1 - tx, 1 - ty
    n = len(fx)
    num, den = np.zeros(n), np.zeros(n)
    w, g = np.empty(n), np.empty(n)
    for off, a, b in ((0, ux, uy), (1, tx, uy), (w_p, ux, ty), (w_p + 1, tx, ty)):
        np.multiply(a, b, out=w)
        ix = base + off
        for acc, tab in zip((num, den), table):
            np.take(tab, ix, out=g)
            g *= w
            acc += g
    far = (fx < -1) | (fx > geom.cols) | (fy < -1) | (fy > geom.rows)
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where((den > 1e-9) & ~far, num / np.maximum(den, 1e-12), np.nan)


def estimate_ground(points: np.ndarray, geom: GridGeometry, cfg: GroundConfig,
                    remembered: np.ndarray = None) -> GroundEstimate:
    """Ground model (see the module docstring) of ``points (N, 3)`` (odom, finite).

    ``geom`` is the map grid; the ground cells are ``cfg.cell_factor`` map cells wide.
    ``remembered``: ground-cell heights of earlier frames ``(rows, cols)`` (NaN: unknown);
    they bound the ground from above as this frame's lowest returns do, so that a rock top
    hit between two sparse rings is judged against the ground seen near it before.
    """
    coarse = geom.coarse(cfg.cell_factor)
    n = len(points)
    zmin = np.full(coarse.rows * coarse.cols, np.inf)
    zmax = np.full(coarse.rows * coarse.cols, -np.inf)
    # the C passes compute in float64, as numpy does for float64 points only
    lib = _NATIVE.load() if n and np.asarray(points).dtype == np.float64 else None
    if lib is not None:
        pts = _points64(points)
        flat = np.empty(n, np.int64)
        lib.scaf_cov_bin(pts.ctypes.data, n, float(geom.x0), float(geom.y0),
                         float(geom.resolution), geom.rows, geom.cols, int(cfg.cell_factor),
                         flat.ctypes.data, zmin.ctypes.data, zmax.ctypes.data)
    else:
        j, i, inside = geom.cell_of(points[:, 0], points[:, 1])
        flat = np.where(inside, j * geom.cols + i, -1)
        cflat = (j // cfg.cell_factor) * coarse.cols + i // cfg.cell_factor
        np.minimum.at(zmin, cflat[inside], points[inside, 2])
        np.maximum.at(zmax, cflat[inside], points[inside, 2])
    # the lowest return of every cell bounds the ground from above; the slope limit carries
    # that bound across cells (known or not): g <= zmin_k + step * (cells from k)
    step = np.tan(np.deg2rad(cfg.max_slope_deg)) * coarse.resolution
    if lib is not None and (remembered is None or (remembered.dtype == np.float32 and
                                                   remembered.shape == coarse.shape)):
        # the slope limit's fixed point, the spread and empty-cell tests in C
        # every buffer held by a name while the call runs (it gets their addresses only)
        g, g64, work = (np.empty(coarse.shape, np.float32), np.empty(coarse.shape),
                        np.empty(coarse.shape))
        rem = None if remembered is None else np.ascontiguousarray(remembered)
        lib.scaf_cov_ground(zmin.ctypes.data, zmax.ctypes.data,
                            None if rem is None else rem.ctypes.data, coarse.rows, coarse.cols,
                            float(step), float(cfg.max_spread), work.ctypes.data,
                            g.ctypes.data, g64.ctypes.data)
        return _classify(lib, pts, flat, g, g64, coarse, cfg)
    g = zmin.reshape(coarse.shape)
    if remembered is not None:
        g = np.fmin(g, np.where(np.isfinite(remembered), remembered, np.inf))
    for _ in range(max(coarse.rows, coarse.cols)):      # to convergence
        lower = np.minimum(g, min_filter3(g) + step)
        if np.array_equal(lower, g):
            break
        g = lower
    # a cell whose returns span more than max_spread holds an obstacle (or a rock face): its
    # lowest return need not be ground; its ground is unknown (its neighbours' are used)
    g = np.where((zmax - zmin <= cfg.max_spread).reshape(coarse.shape), g, np.inf)
    g[~np.isfinite(zmin.reshape(coarse.shape))] = np.inf
    g = np.where(np.isfinite(g), g, np.nan).astype(np.float32)
    if lib is not None:
        return _classify(lib, pts, flat, g, np.ascontiguousarray(g, np.float64), coarse, cfg)
    is_ground = np.zeros(n, bool)
    is_obstacle = np.zeros(n, bool)
    if inside.any():
        ref = sample_ground(g, coarse, points[inside, 0], points[inside, 1], bilinear=True)
        above = points[inside, 2] - ref
        is_ground[inside] = above <= cfg.tolerance
        is_obstacle[inside] = ~(above <= cfg.tolerance)       # NaN: no ground near, not free
    return GroundEstimate(g, is_ground, is_obstacle, flat)


def _classify(lib, pts, flat, g, g64, coarse: GridGeometry, cfg: GroundConfig
              ) -> GroundEstimate:
    """:func:`estimate_ground`'s ground / obstacle test in C (``g64``: ``g`` as float64)."""
    n = len(pts)
    is_ground, is_obstacle = np.empty(n, bool), np.empty(n, bool)
    lib.scaf_cov_classify(pts.ctypes.data, n, flat.ctypes.data, g64.ctypes.data,
                          float(coarse.x0), float(coarse.y0), float(coarse.resolution),
                          coarse.rows, coarse.cols, float(cfg.tolerance),
                          is_ground.ctypes.data, is_obstacle.ctypes.data)
    return GroundEstimate(g, is_ground, is_obstacle, flat)


def lidar_coverage(points: np.ndarray, est: GroundEstimate, ground: np.ndarray,
                   geom: GridGeometry, factor: int, origin: np.ndarray,
                   cfg: CoverageConfig) -> Tuple[np.ndarray, np.ndarray]:
    """Cells the LiDAR observed: ``observed (rows, cols)`` bool and ``crossed (rows * cols,)``.

    ``observed``: ground returns and low ray stretches. ``crossed``: per flat cell, how many
    rays crossed it at most ``hazard_height`` above the ground on their way to a ground return
    beyond it (a hazard there would have stopped them; the cell of the return itself does not
    count: a ray that hits the foot of a rock looks like a ground return).

    ``points (N, 3)`` odom with ``est`` their ground model; ``ground`` the ``(rows // factor,
    cols // factor)`` remembered, filled ground heights; ``origin (3,)`` the LiDAR position
    (the rays of the merged past sweeps are taken from it too).
    """
    n = geom.rows * geom.cols
    obs = np.zeros(n, bool)
    crossed = np.zeros(n, np.int64)
    lib = _NATIVE.load() if np.asarray(points).dtype == np.float64 else None
    if lib is not None and len(points):
        c = geom.coarse(factor)
        # every buffer held by a name while the call runs (it gets their addresses only)
        bufs = (_points64(points), np.ascontiguousarray(est.flat_cell, np.int64),
                np.ascontiguousarray(est.is_ground, bool),
                np.ascontiguousarray(ground, np.float64),
                np.ascontiguousarray(np.asarray(origin)[:3], np.float64), np.empty(n, np.int64))
        pts, flat, is_ground, g64, o, last = bufs
        lib.scaf_cov_rays(
            pts.ctypes.data, len(pts), flat.ctypes.data, is_ground.ctypes.data, g64.ctypes.data,
            float(geom.x0), float(geom.y0), float(geom.resolution), geom.rows, geom.cols,
            float(c.resolution), c.rows, c.cols, o.ctypes.data, float(cfg.hazard_height),
            float(cfg.lidar_max_segment), float(cfg.lidar_free_range), last.ctypes.data,
            obs.ctypes.data, crossed.ctypes.data)
        return obs.reshape(geom.shape), crossed
    cells = est.flat_cell[est.is_ground]
    if not len(cells):
        return obs.reshape(geom.shape), crossed
    gp = points[est.is_ground]
    near = np.hypot(gp[:, 0] - origin[0], gp[:, 1] - origin[1]) <= cfg.lidar_free_range
    obs[cells[near]] = True
    # one ray per cell of ground returns (the last return written into it)
    last = np.full(n, -1, np.int64)
    last[cells] = np.arange(len(cells))
    first = last[last >= 0]
    p = gp[first]
    d = p[:, :2] - origin[None, :2]
    r = np.hypot(d[:, 0], d[:, 1])
    drop = origin[2] - p[:, 2]
    keep = (r > geom.resolution) & (drop > 1e-3)
    p, d, r, drop = p[keep], d[keep], r[keep], drop[keep]
    step = 0.5 * geom.resolution
    # on flat ground the ray is below hazard_height for hazard_height * r / drop: sample 1.5
    # times that (ground sloping down towards the sensor), never beyond lidar_max_segment or
    # the sensor
    length = np.minimum(np.minimum(1.5 * cfg.hazard_height * r / drop, cfg.lidar_max_segment),
                        r)
    # a ray whose every sample lies beyond lidar_free_range observes and crosses nothing
    # (those samples are dropped below): skip it before sampling
    counts = np.ceil(length / step).astype(np.int64)
    useful = r - counts * step <= cfg.lidar_free_range
    p, d, r, drop, counts = p[useful], d[useful], r[useful], drop[useful], counts[useful]
    keep[np.nonzero(keep)[0][~useful]] = False
    total = int(counts.sum())
    if total == 0:
        return obs.reshape(geom.shape), crossed
    ray = np.repeat(np.arange(len(p)), counts)
    k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts) + 1
    s = k * step
    # per-ray quantities first: 1-D gathers are much cheaper than (S, 2) ones
    ux, uy, rise = d[:, 0] / r, d[:, 1] / r, drop / r
    x = p[:, 0][ray] - ux[ray] * s
    y = p[:, 1][ray] - uy[ray] * s
    z = p[:, 2][ray] + rise[ray] * s
    g = sample_ground(ground, geom.coarse(factor), x, y)
    low = (z - g) <= cfg.hazard_height          # NaN ground (unknown) is not low
    # a ray stretch counts up to its first sample that is too high above the ground
    bad_k = np.full(len(p), np.iinfo(np.int64).max)
    np.minimum.at(bad_k, ray[~low], k[~low])
    ok = (k < bad_k[ray]) & (r[ray] - s <= cfg.lidar_free_range)
    j, i, inside = geom.cell_of(x[ok], y[ok])
    flat = (j * geom.cols + i)[inside]
    obs[flat] = True
    # samples run along each ray: count a (ray, cell) pair once, where the cell changes, and
    # not the cell of the return itself
    r_ok = ray[ok][inside]
    new = np.ones(len(flat), bool)
    new[1:] = (flat[1:] != flat[:-1]) | (r_ok[1:] != r_ok[:-1])
    new &= flat != cells[first][keep][r_ok]
    crossed += np.bincount(flat[new], minlength=n)
    return obs.reshape(geom.shape), crossed


def occluders(points: np.ndarray, est: GroundEstimate, origin: np.ndarray,
              cfg: CoverageConfig) -> np.ndarray:
    """``(N, 3)`` returns as camera occluders: obstacle returns raised by one beam gap."""
    return _raised(points, est.is_obstacle, origin, cfg)


def _raised(points: np.ndarray, is_obstacle: np.ndarray, origin: np.ndarray,
            cfg: CoverageConfig) -> np.ndarray:
    occ = points.copy()
    r = np.hypot(points[is_obstacle, 0] - origin[0], points[is_obstacle, 1] - origin[1])
    occ[is_obstacle, 2] += r * np.tan(np.deg2rad(cfg.occluder_raise_deg))
    return occ


def camera_coverage(K: np.ndarray, T_odom_camera: np.ndarray, size: Tuple[int, int],
                    points: np.ndarray, ground: np.ndarray, geom: GridGeometry, factor: int,
                    cfg: CoverageConfig, out: np.ndarray = None,
                    raise_obstacles: Tuple[np.ndarray, np.ndarray] = None) -> np.ndarray:
    """Cells ``(rows, cols)`` bool a camera observed (frustum, range, terrain occlusion).

    ``K (3, 3)``, ``T_odom_camera (4, 4)`` (optical frame: z forward, x right, y down),
    ``size = (width, height)`` px; ``points (N, 3)`` odom occluders (:func:`occluders`), or
    the returns themselves with ``raise_obstacles = (is_obstacle (N,), LiDAR origin (3,))``
    (raised here as :func:`occluders` does); ``ground`` the ``(rows // factor, cols //
    factor)`` filled ground heights. ``out``: a ``(rows, cols)`` bool grid to set the observed
    cells in (returned; others are left as they are).
    """
    out = np.zeros(geom.shape, bool) if out is None else out
    c = T_odom_camera[:3, 3]
    rng = float(cfg.camera_range)
    res = geom.resolution
    i0 = max(int(np.floor((c[0] - rng - geom.x0) / res)), 0)
    i1 = min(int(np.ceil((c[0] + rng - geom.x0) / res)), geom.cols)
    j0 = max(int(np.floor((c[1] - rng - geom.y0) / res)), 0)
    j1 = min(int(np.ceil((c[1] + rng - geom.y0) / res)), geom.rows)
    if i0 >= i1 or j0 >= j1:
        return out
    lib = _NATIVE.load() if np.asarray(points).dtype == np.float64 else None
    if lib is not None and out.dtype == bool and out.flags.c_contiguous and \
            out.shape == geom.shape:
        _camera_native(lib, K, T_odom_camera, size, points, ground, geom, factor, cfg, out,
                       raise_obstacles, (i0, i1, j0, j1))
        return out
    if raise_obstacles is not None:
        points = _raised(points, raise_obstacles[0], raise_obstacles[1], cfg)
    xs = geom.x0 + (np.arange(i0, i1) + 0.5) * res
    ys = geom.y0 + (np.arange(j0, j1) + 0.5) * res
    gz = ground[(np.arange(j0, j1) // factor)[:, None], (np.arange(i0, i1) // factor)[None, :]]
    inv = np.linalg.inv(T_odom_camera)
    # the depth first (the third row of the transform below): cells behind the camera go
    # before the full projection. No meshgrid: a cell's x is xs[i], its y ys[j] (the same
    # products and sums, broadcast); the range only of the cells in front
    with np.errstate(invalid='ignore'):
        depth = (inv[2, 0] * xs)[None, :] + (inv[2, 1] * ys)[:, None] + inv[2, 2] * gz + \
            inv[2, 3]
        jj, ii = np.nonzero(np.isfinite(gz) & (depth > 0.1))
    tx, ty = xs[ii], ys[jj]
    r_t = np.hypot(tx - c[0], ty - c[1])
    near = r_t <= rng
    jj, ii, tx, ty, r_t = jj[near], ii[near], tx[near], ty[near], r_t[near]
    if not len(jj):
        return out
    tz = gz[jj, ii].astype(np.float64)
    # the camera-frame point (transform_points' sums; its depth is ``depth`` above)
    qx, qy = (inv[r, 0] * tx + inv[r, 1] * ty + inv[r, 2] * tz + inv[r, 3] for r in (0, 1))
    qz = depth[jj, ii]
    w, h = size
    m = float(cfg.camera_margin_px)
    with np.errstate(divide='ignore', invalid='ignore'):
        u = K[0, 0] * qx / qz + K[0, 1] * qy / qz + K[0, 2]
        v = K[1, 1] * qy / qz + K[1, 2]
    seen = (qz > 0.1) & (u >= m) & (u < w - m) & (v >= m) & (v < h - m)
    jj, ii, tx, ty, tz, r_t = (a[seen] for a in (jj, ii, tx, ty, tz, r_t))
    if not len(jj):
        return out
    visible = _not_occluded(c, tx, ty, tz + cfg.hazard_height, r_t, points, cfg, res)
    out[jj[visible] + j0, ii[visible] + i0] = True
    return out


def _camera_native(lib, K, T_odom_camera, size, points, ground, geom, factor, cfg, out,
                   raise_obstacles, box) -> None:
    """:func:`camera_coverage` in C (``scaf_cov_camera``: the same cells, bit for bit)."""
    w, h = size
    m = float(cfg.camera_margin_px)
    bin_w = np.deg2rad(cfg.azimuth_bin_deg)
    inv = np.linalg.inv(T_odom_camera)
    pts = _points64(points)
    obst, lid = None, np.zeros(3)
    if raise_obstacles is not None:
        obst = np.ascontiguousarray(raise_obstacles[0], bool)
        lid = np.ascontiguousarray(np.asarray(raise_obstacles[1], np.float64)[:3])
    # every buffer held by a name while the call runs (it gets their addresses only)
    g32 = np.ascontiguousarray(ground, np.float32)
    inv12 = np.ascontiguousarray(inv[:3], np.float64)
    kk = np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]], np.float64)
    cam = np.ascontiguousarray(T_odom_camera[:3, 3], np.float64)
    par = np.array([geom.x0, geom.y0, geom.resolution, w - m, h - m, m,
                    float(cfg.camera_range), cfg.hazard_height, bin_w, np.pi / bin_w,
                    np.tan(np.deg2rad(cfg.occluder_raise_deg)), geom.resolution, np.pi],
                   np.float64)
    i0, i1, j0, j1 = box
    got = lib.scaf_cov_camera(pts.ctypes.data, len(pts),
                              obst.ctypes.data if obst is not None else None, lid.ctypes.data,
                              g32.ctypes.data, g32.shape[1], int(factor), i0, i1, j0, j1,
                              geom.cols, inv12.ctypes.data, kk.ctypes.data, cam.ctypes.data,
                              par.ctypes.data, out.ctypes.data)
    if got < 0:
        raise MemoryError('scaf_cov_camera: out of memory')


def _not_occluded(c: np.ndarray, tx, ty, tz, r_t, points: np.ndarray, cfg: CoverageConfig,
                  gap: float) -> np.ndarray:
    """Targets ``(K,)`` seen from ``c (3,)`` over the occluders ``points (N, 3)``.

    A horizon ray-march per azimuth bin: a target is hidden when a return nearer than
    ``r_t - gap`` in its bin is seen at a higher elevation angle.
    """
    bin_w = np.deg2rad(cfg.azimuth_bin_deg)
    az_t = np.arctan2(ty - c[1], tx - c[0])
    el_t = np.arctan2(tz - c[2], r_t)
    dx, dy = points[:, 0] - c[0], points[:, 1] - c[1]
    r_o = np.hypot(dx, dy)
    near = (r_o > 0.3) & (r_o < r_t.max())
    b_t = np.floor((az_t + np.pi) / bin_w).astype(np.int64)
    lo, hi = b_t.min(), b_t.max()
    span = hi - lo < np.pi / bin_w         # a camera's field of view: its bins only
    if span:
        # an occluder more than a bin outside the bins' azimuths cannot fall in them (its
        # cosine to their middle is below that bound by >= 1 - cos(bin_w), far above any
        # rounding): the arctan2 and the bin test below see the others only
        mid = (lo + hi + 1) / 2 * bin_w - np.pi
        near &= dx * np.cos(mid) + dy * np.sin(mid) >= r_o * np.cos(
            (hi - lo + 1) / 2 * bin_w + bin_w)
    near = np.nonzero(near)[0]
    b_o = np.floor((np.arctan2(dy[near], dx[near]) + np.pi) / bin_w).astype(np.int64)
    if span:
        span = (b_o >= lo) & (b_o <= hi)
        b_o, near = b_o[span], near[span]
    r_o = r_o[near]
    el_o = np.arctan2(points[near, 2] - c[2], r_o)
    # one sorted march: occluders carry their elevation, targets -inf; the bin index is added
    # (x 10 > the elevation span) so that the running maximum restarts in each bin
    b = np.concatenate([b_o, b_t])
    r = np.concatenate([r_o, r_t - gap])
    val = np.concatenate([el_o + 10.0 * b_o, np.full(len(b_t), -np.inf)])
    is_t = np.concatenate([np.zeros(len(b_o), bool), np.ones(len(b_t), bool)])
    # by bin, then range; one float key (ranges < 1e4 m), a stable sort: an occluder at the
    # same range comes first (occluders lead the concatenation)
    order = np.argsort((b - b.min()) * 1e4 + np.clip(r, 0.0, 1e4 - 1.0), kind='stable')
    horizon = np.maximum.accumulate(val[order]) - 10.0 * b[order]
    h_t = np.empty(len(b_t))
    h_t[order[is_t[order]] - len(b_o)] = horizon[is_t[order]]
    return el_t >= h_t
