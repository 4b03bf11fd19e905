"""Planner outputs: an ``OccupancyGrid`` hazard map and a ``PointCloud2`` detection table.

See ``docs/planner_interface.md`` for the contract.
"""
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.backend import get_backend
from scafusion_core.structures import Detections
from msg_adapters.pointcloud2 import encode_cloud, read_points

LETHAL, FREE, UNKNOWN = 100, 0, -1
TABLE_FIELDS = ('x', 'y', 'z', 'length', 'width', 'height', 'yaw', 'vx', 'vy', 'score')


@dataclass
class HazardGridConfig:
    """Hazard grid geometry (metres, in the detections' frame unless ``frame_id`` is set).

    The grid covers ``[x_min, x_min + size_x) x [y_min, y_min + size_y)``; cells whose centre is
    farther than ``sensor_range`` from the origin are -1 (unknown). Each box footprint,
    grown by ``inflation_radius`` (Minkowski sum with a disc), is 100; the rest is 0.
    """

    resolution: float = 0.2
    size_x: float = 102.4
    size_y: float = 102.4
    x_min: float = -51.2
    y_min: float = -51.2
    inflation_radius: float = 0.5
    sensor_range: float = 54.0
    min_score: float = 0.0
    classes: Optional[Sequence[str]] = None  # None: every class is a hazard
    frame_id: Optional[str] = None

    def shape(self) -> Tuple[int, int]:
        """``(rows = y cells, cols = x cells)``."""
        if not (self.resolution > 0 and self.size_x > 0 and self.size_y > 0):
            raise ValueError('HazardGridConfig: resolution and size must be > 0')
        return (int(round(self.size_y / self.resolution)),
                int(round(self.size_x / self.resolution)))


def rasterize_hazards(dets: Detections, cfg: Optional[HazardGridConfig] = None) -> np.ndarray:
    """(rows, cols) int8 grid, row-major with row = y index, as ``OccupancyGrid.data``."""
    cfg = cfg or HazardGridConfig()
    if cfg.inflation_radius < 0:
        raise ValueError('HazardGridConfig: inflation_radius must be >= 0')
    rows, cols = cfg.shape()
    res = cfg.resolution
    xs = cfg.x_min + (np.arange(cols) + 0.5) * res
    ys = cfg.y_min + (np.arange(rows) + 0.5) * res
    grid = np.zeros((rows, cols), np.int8)
    if cfg.sensor_range is not None and np.isfinite(cfg.sensor_range):
        far = (xs[None, :] ** 2 + ys[:, None] ** 2) > cfg.sensor_range ** 2
        grid[far] = UNKNOWN
    dets = dets.finite()
    keep = dets.scores >= cfg.min_score
    if cfg.classes is not None:
        allowed = set(cfg.classes)
        keep &= np.array([n in allowed for n in dets.names], bool)
    draw_footprints(grid, dets.boxes[keep], cfg, xs, ys)
    return grid


# boxes per vectorised step of draw_footprints (of similar size: the windows are as large as
# a step's largest footprint)
FOOTPRINT_CHUNK = 64


def draw_footprints(grid: np.ndarray, boxes: np.ndarray, cfg: HazardGridConfig,
                    xs: np.ndarray, ys: np.ndarray) -> None:
    """Set ``grid (rows, cols)`` to 100 under each box footprint grown by the inflation radius.

    ``boxes (M, 7+)`` ``x, y, z, l, w, h, yaw`` in the grid's frame; ``xs (cols,)`` / ``ys
    (rows,)``: the cell centres. A cell is lethal when its centre lies within
    ``inflation_radius`` of the box's rectangle (the distance to the rectangle, per box in its
    own axes). The boxes go through in chunks of similar size, each box in a window of its
    bounding rectangle (cells outside its own window are never set), with the same float64
    operations per cell as one box at a time.
    """
    rows, cols = grid.shape
    if not len(boxes):
        return
    res, r = float(cfg.resolution), float(cfg.inflation_radius)
    b = np.asarray(boxes)
    x, y, yaw = (b[:, k].astype(np.float64) for k in (0, 1, 6))
    hl, hw = (b[:, 3] / 2).astype(np.float64), (b[:, 4] / 2).astype(np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    ex = np.abs(c) * hl + np.abs(s) * hw + r
    ey = np.abs(s) * hl + np.abs(c) * hw + r
    i0 = np.clip(np.floor((x - ex - cfg.x_min) / res), 0, cols).astype(np.int64)
    i1 = np.clip(np.ceil((x + ex - cfg.x_min) / res), 0, cols).astype(np.int64)
    j0 = np.clip(np.floor((y - ey - cfg.y_min) / res), 0, rows).astype(np.int64)
    j1 = np.clip(np.ceil((y + ey - cfg.y_min) / res), 0, rows).astype(np.int64)
    some = (i1 > i0) & (j1 > j0)
    idx = np.nonzero(some)[0]
    idx = idx[np.argsort((i1 - i0 + j1 - j0)[idx], kind='stable')]
    lim = r * r + 1e-12
    for k in range(0, len(idx), FOOTPRINT_CHUNK):
        q = idx[k:k + FOOTPRINT_CHUNK]
        w, h = int((i1[q] - i0[q]).max()), int((j1[q] - j0[q]).max())
        ii = i0[q, None] + np.arange(w)[None, :]                 # (n, w)
        jj = j0[q, None] + np.arange(h)[None, :]                 # (n, h)
        ok = (ii < i1[q, None])[:, None, :] & (jj < j1[q, None])[:, :, None]
        ii, jj = np.minimum(ii, cols - 1), np.minimum(jj, rows - 1)
        dx = (xs[ii] - x[q, None])[:, None, :]                   # (n, 1, w)
        dy = (ys[jj] - y[q, None])[:, :, None]                   # (n, h, 1)
        cq, sq = c[q, None, None], s[q, None, None]
        u = np.maximum(np.abs(cq * dx + sq * dy) - hl[q, None, None], 0.0)
        v = np.maximum(np.abs(-sq * dx + cq * dy) - hw[q, None, None], 0.0)
        inside = ok & (u * u + v * v <= lim)
        n_, jr, ic = np.nonzero(inside)
        grid[jj[n_, jr], ii[n_, ic]] = LETHAL


def hazard_grid_msg(dets: Detections, cfg: Optional[HazardGridConfig] = None, backend=None,
                    frame_id: Optional[str] = None, stamp_ns: Optional[int] = None,
                    fill: Optional[int] = None):
    """``nav_msgs/OccupancyGrid`` of :func:`rasterize_hazards` (rclpy or rosbags backend).

    ``fill`` (e.g. ``UNKNOWN`` for a blind sensor) sets every cell instead.
    """
    cfg = cfg or HazardGridConfig()
    if fill is None:
        grid = rasterize_hazards(dets, cfg)
    else:
        grid = np.full(cfg.shape(), int(fill), np.int8)
    frame = frame_id or cfg.frame_id or dets.frame_id
    stamp = dets.stamp_ns if stamp_ns is None else stamp_ns
    return occupancy_grid_msg(grid, (cfg.x_min, cfg.y_min), cfg.resolution, frame, stamp,
                              backend)


def occupancy_grid_msg(grid: np.ndarray, origin: Tuple[float, float], resolution: float,
                       frame_id: str, stamp_ns: int, backend=None):
    """``nav_msgs/OccupancyGrid`` of an int8 ``grid (rows = y cells, cols = x cells)``.

    ``origin = (x, y)`` is the corner of cell (0, 0), identity orientation (e.g. the
    odom-frame hazard map of ``scafusion_ros.hazard_map``).
    """
    grid = np.asarray(grid, np.int8)
    if grid.ndim != 2:
        raise ValueError(f'occupancy_grid_msg: grid must be (rows, cols), got {grid.shape}')
    be = get_backend(backend)
    header = be.header(frame_id, int(stamp_ns))
    info = be.new(
        'nav_msgs/msg/MapMetaData', map_load_time=header.stamp, resolution=float(resolution),
        width=grid.shape[1], height=grid.shape[0],
        origin=be.new('geometry_msgs/msg/Pose',
                      position=be.new('geometry_msgs/msg/Point', x=float(origin[0]),
                                      y=float(origin[1]), z=0.0),
                      orientation=be.new('geometry_msgs/msg/Quaternion', x=0.0, y=0.0, z=0.0,
                                         w=1.0)))
    return be.new('nav_msgs/msg/OccupancyGrid', header=header, info=info,
                  data=np.ascontiguousarray(grid).reshape(-1))


def occupancy_grid_to_numpy(msg) -> np.ndarray:
    """(height, width) int8 view of an OccupancyGrid's data (a copy)."""
    w, h = int(msg.info.width), int(msg.info.height)
    data = np.asarray(msg.data, dtype=np.int8) if not isinstance(msg.data, (bytes, bytearray)) \
        else np.frombuffer(msg.data, np.int8)
    if data.size != w * h:
        raise ValueError(f'OccupancyGrid: data has {data.size} cells, expected {w}x{h}')
    return data.reshape(h, w).copy()


def detection_table(dets: Detections, label_map: Optional[Dict[str, int]] = None,
                    track_ids: Optional[Sequence[int]] = None):
    """Backend-free :class:`~msg_adapters.pointcloud2.CloudLayout`: one point per detection.

    Fields: x, y, z, length, width, height, yaw, vx, vy, score (float32), label (uint16: the
    class index, or ``label_map[class_name]`` when given), and ``track_id`` (uint32) when
    ``track_ids (N,)`` (one per detection of ``dets``, 0 = untracked) is given.
    """
    if track_ids is not None:
        track_ids = np.asarray(track_ids, np.int64).reshape(-1)
        if len(track_ids) != len(dets):
            raise ValueError(f'detection_table: {len(track_ids)} track ids for {len(dets)} '
                             f'detections')
        track_ids = track_ids[np.isfinite(dets.boxes).all(axis=1) & np.isfinite(dets.scores)]
    dets = dets.finite()
    b = dets.boxes
    cols = {n: b[:, i] for i, n in enumerate(TABLE_FIELDS[:9])}
    cols['score'] = dets.scores
    if label_map is None:
        labels = dets.labels
    else:
        try:
            labels = np.array([label_map[n] for n in dets.names], np.int64)
        except KeyError as e:
            raise ValueError(f'detection_table: class {e.args[0]!r} missing from label_map') \
                from None
    cols['label'] = labels.astype(np.uint16)
    if track_ids is not None:
        cols['track_id'] = track_ids.astype(np.uint32)
    return encode_cloud(cols, is_dense=True)


def detection_table_msg(dets: Detections, backend=None, frame_id: Optional[str] = None,
                        stamp_ns: Optional[int] = None,
                        label_map: Optional[Dict[str, int]] = None,
                        track_ids: Optional[Sequence[int]] = None):
    """PointCloud2 detection table (see :func:`detection_table`)."""
    layout = detection_table(dets, label_map, track_ids)
    return layout.to_msg(dets.frame_id if frame_id is None else frame_id,
                         dets.stamp_ns if stamp_ns is None else stamp_ns, backend)


def read_detection_table(msg, class_names: Sequence[str]) -> Detections:
    """Inverse of :func:`detection_table_msg` (labels as class indices)."""
    from msg_adapters.backend import stamp_to_ns
    arr = read_points(msg, TABLE_FIELDS + ('label',), remove_nans=False)
    return Detections(arr[:, :9], arr[:, 9], arr[:, 10].astype(np.int64), tuple(class_names),
                      str(msg.header.frame_id), stamp_to_ns(msg.header.stamp))
