"""Drawing tracked hazards into grids: frame changes, lethal footprints, the LiDAR-frame view.

Numpy only (plus :func:`msg_adapters.hazards.rasterize_hazards`, so that both maps draw a
footprint exactly as the one-frame hazard grid does: the box grown by the inflation radius).
"""
import numpy as np

from msg_adapters.hazards import FREE, HazardGridConfig, LETHAL, rasterize_hazards, UNKNOWN
from scafusion_core.structures import Detections
from scafusion_ros.coverage import resample_free_native
from scafusion_ros.rolling_grid import GridGeometry, transform_points
from scafusion_ros.tracker import TrackSet


def boxes_to_frame(boxes: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(M, 7)`` boxes ``x, y, z, l, w, h, yaw`` moved by ``T (4, 4)`` (yaw about z only)."""
    b = np.asarray(boxes, np.float64)
    b = np.zeros((0, 7)) if b.size == 0 else b.reshape(len(b), -1)
    out = np.zeros((len(b), 7))
    if not len(b):
        return out
    out[:, :3] = transform_points(b[:, :3], T)
    out[:, 3:6] = b[:, 3:6]
    yaw = b[:, 6] + np.arctan2(T[1, 0], T[0, 0])
    out[:, 6] = np.arctan2(np.sin(yaw), np.cos(yaw))
    return out


def lethal_detections(ts: TrackSet, T_to: np.ndarray, grid: HazardGridConfig,
                      frame: str = '') -> Detections:
    """Return the lethal tracks as :class:`Detections` moved by ``T_to (4, 4)`` into ``frame``.

    Only hazard classes (``grid.classes``) and confidences >= ``grid.min_score``. Each box's
    length and width grow by twice its track's ``spread`` (:class:`TrackSet`); each satellite
    of a kept track follows as a box of its own, with the track's confidence and class.
    """
    keep = ts.lethal & (ts.confidence >= grid.min_score)
    if grid.classes is not None:
        allowed = set(grid.classes)
        keep &= np.array([n in allowed for n in ts.names], bool)
    names = tuple(sorted(set(ts.names))) or ('hazard',)
    all_labels = np.array([names.index(n) for n in ts.names], np.int64).reshape(-1)
    labels = all_labels[keep]
    boxes = np.zeros((int(keep.sum()), 9))
    boxes[:, :7] = boxes_to_frame(ts.boxes[keep], T_to)
    boxes[:, 3:5] += 2.0 * np.asarray(ts.spread, np.float64)[keep, None]
    scores = ts.confidence[keep]
    sats = np.asarray(ts.satellites, np.float64).reshape(-1, 8)
    sats = sats[keep[sats[:, 0].astype(np.int64)]]
    if len(sats):
        of = sats[:, 0].astype(np.int64)
        extra = np.zeros((len(sats), 9))
        extra[:, :7] = boxes_to_frame(sats[:, 1:8], T_to)
        boxes = np.concatenate([boxes, extra])
        scores = np.concatenate([scores, ts.confidence[of]])
        labels = np.concatenate([labels, all_labels[of]])
    return Detections(boxes, scores, labels, names, frame)


def draw_lethal(grid: np.ndarray, geom: GridGeometry, dets: Detections,
                inflation_radius: float) -> None:
    """Set ``grid (rows, cols)`` to 100 under each footprint of ``dets`` (in ``geom``'s frame)."""
    if not len(dets):
        return
    cfg = HazardGridConfig(resolution=geom.resolution, size_x=geom.cols * geom.resolution,
                           size_y=geom.rows * geom.resolution, x_min=geom.x0, y_min=geom.y0,
                           inflation_radius=inflation_radius, sensor_range=None)
    grid[rasterize_hazards(dets, cfg) == LETHAL] = LETHAL


def lidar_frame_grid(odom_grid: np.ndarray, geom: GridGeometry, T_odom_lidar: np.ndarray,
                     ts: TrackSet, grid: HazardGridConfig) -> np.ndarray:
    """Return the odom map seen from the LiDAR: ``(rows, cols)`` int8 of ``grid``'s geometry.

    Free / unknown are resampled (nearest cell) at the LiDAR-frame cell centres (z = 0);
    lethal is drawn from the tracks moved into the LiDAR frame.
    """
    rows, cols = grid.shape()
    out = resample_free_native(odom_grid, geom, T_odom_lidar, grid.x_min, grid.y_min,
                               grid.resolution, (rows, cols), FREE, UNKNOWN)
    if out is None:
        out = _resample_free(odom_grid, geom, T_odom_lidar, grid)
    lidar_geom = GridGeometry(grid.x_min, grid.y_min, grid.resolution, rows, cols)
    draw_lethal(out, lidar_geom, lethal_detections(ts, np.linalg.inv(T_odom_lidar), grid),
                grid.inflation_radius)
    return out


def _resample_free(odom_grid: np.ndarray, geom: GridGeometry, T_odom_lidar: np.ndarray,
                   grid: HazardGridConfig) -> np.ndarray:
    """:func:`lidar_frame_grid`'s free / unknown cells in numpy."""
    rows, cols = grid.shape()
    xs = grid.x_min + (np.arange(cols) + 0.5) * grid.resolution
    ys = grid.y_min + (np.arange(rows) + 0.5) * grid.resolution
    T = T_odom_lidar
    # T[r, 0] * X + T[r, 1] * Y + T[r, 3] over the meshgrid, its products taken per row and
    # column (the same products, broadcast); then the nearest odom cell, as geom.cell_of
    fi = np.floor(((T[0, 0] * xs[None, :] + T[0, 1] * ys[:, None]) + T[0, 3] - geom.x0)
                  / geom.resolution)
    fj = np.floor(((T[1, 0] * xs[None, :] + T[1, 1] * ys[:, None]) + T[1, 3] - geom.y0)
                  / geom.resolution)
    inside = (fi >= 0) & (fi < geom.cols) & (fj >= 0) & (fj < geom.rows)
    flat = np.where(inside, fj * geom.cols + fi, 0).astype(np.int64)
    out = np.full((rows, cols), UNKNOWN, np.int8)
    out[inside & (odom_grid.reshape(-1)[flat] == FREE)] = FREE
    return out
