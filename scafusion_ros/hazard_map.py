"""The hazard map a planner drives on: coverage, rolling odom-frame memory, tracked hazards.

One :class:`HazardMap` per node (or replay), called once per LiDAR frame by the driver; numpy
only, no ROS. Cell values are those of ``nav_msgs/OccupancyGrid``: 100 lethal, 0 free, -1
unknown. The rules (see ``docs/planner_interface.md``):

- a cell is **free** only while a sensor observed it free (:mod:`scafusion_ros.coverage`)
  within the last ``coverage.free_memory`` seconds and it is still in the window;
- a cell is **lethal** where a lethal track (:mod:`scafusion_ros.tracker`) of a hazard class
  lies, its footprint grown by ``grid.inflation_radius``; tracks live in the odom frame and
  persist out of every sensor's view (the blind zone included) until an observation
  contradicts them (LiDAR ground returns through their footprint; the camera looking at them
  without a detection) or they leave the window;
- everything else is **unknown**. A LiDAR timeout (:meth:`HazardMap.on_timeout`) forgets every
  free cell; a clock jump back or an odometry jump (or :meth:`HazardMap.on_reset`) drops the
  whole memory and says why.
"""
from dataclasses import dataclass, field
import threading
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from msg_adapters.hazards import FREE, HazardGridConfig, UNKNOWN
from scafusion_core.structures import Detections
from scafusion_ros.coverage import (camera_coverage, CoverageConfig, GroundConfig,
                                    lidar_coverage, native_coverage_available, occluders,
                                    odom_points_native, remembered_ground)
from scafusion_ros.map_raster import (boxes_to_frame, draw_lethal, lethal_detections,
                                      lidar_frame_grid)
from scafusion_ros.obstacle_layer import (draw_marks, mark_cells, ObstacleConfig,
                                          obstacle_cells, update_marks)
from scafusion_ros.rolling_grid import (boxes_cells, GridGeometry, RollingWindow,
                                        transform_points)
from scafusion_ros.tracker import HazardTracker, TrackerConfig, TrackSet

NEVER = np.iinfo(np.int64).min


# tracks per vectorised evidence chunk (HazardMap._evidence)
EVIDENCE_CHUNK = 64


@dataclass
class CameraView:
    """One camera of a frame: ``K (3, 3)``, ``T_lidar_camera (4, 4)`` (optical frame), size."""

    K: np.ndarray
    T_lidar_camera: np.ndarray
    width: int
    height: int


@dataclass
class HazardMapConfig:
    """Everything the hazard map needs (defaults: the lunar-lite node's).

    ``grid``: the LiDAR-frame map's geometry and the hazard rules shared by both maps
    (``resolution``, ``inflation_radius``, ``classes``, ``min_score``; ``sensor_range`` for
    ``coverage.mode == 'range'``). ``window`` (m): side of the odom-frame window (0 = the
    LiDAR-frame map's ``size_x``). ``clear_rays``: rays to ground returns that cross the
    core of a track's footprint (``clear_core`` of its extents) at most ``hazard_height`` above
    the ground and contradict it, when no obstacle return lies in its footprint.
    ``miss_min_range`` (m): a camera view of a track nearer to the LiDAR than this is no miss
    (nearer than its lowest beam's ground range the LiDAR does not confirm a rock, and the
    detector's recall is not measured there). ``max_speed`` (m/s), ``max_yaw_rate``
    (rad/s), ``jump_distance`` (m) and ``jump_angle`` (rad): an odometry step beyond
    ``max * dt + jump`` is a jump.
    ``clock_jump`` (s): a stamp this far before the last one is a clock jump.
    ``obstacles``: the LiDAR obstacle marks (:mod:`scafusion_ros.obstacle_layer`; ``sensors``
    coverage only).
    """

    map_frame: str = 'odom'
    grid: HazardGridConfig = field(default_factory=lambda: HazardGridConfig(
        size_x=51.2, size_y=51.2, x_min=-25.6, y_min=-25.6, sensor_range=25.6))
    window: float = 0.0
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    obstacles: ObstacleConfig = field(default_factory=ObstacleConfig)
    clear_rays: int = 3
    clear_core: float = 0.5
    miss_min_range: float = 4.0
    max_speed: float = 2.0
    max_yaw_rate: float = 1.0
    jump_distance: float = 0.5
    jump_angle: float = 0.35
    clock_jump: float = 0.5

    def window_cells(self) -> int:
        """Cells per side of the odom window (a multiple of the ground cell)."""
        side = float(self.window) or float(self.grid.size_x)
        k = int(self.ground.cell_factor)
        n = int(np.ceil(side / self.grid.resolution / k)) * k
        if n <= 0:
            raise ValueError('HazardMapConfig: window must be > 0')
        return n


@dataclass
class HazardMapOutput:
    """One frame's maps and track ids.

    ``grid``: ``(rows, cols)`` int8 in ``frame_id`` (the odom frame), cell (0, 0) corner at
    ``origin = (x, y)``, ``resolution`` m. ``lidar_grid``: the same map in the LiDAR frame,
    ``(rows, cols)`` of ``HazardMapConfig.grid`` (corner ``lidar_origin``). ``track_ids``,
    ``track_numbers (M,)`` uint32 and ``track_confidence (M,)``: per detection passed in
    (``''`` / 0 for a detection that is not tracked: non-finite). ``tracks``: every track
    (odom frame). ``reset_reason``: why the memory was dropped in this call ('' if it was not).
    """

    stamp_ns: int
    frame_id: str
    grid: np.ndarray
    origin: Tuple[float, float]
    resolution: float
    lidar_grid: np.ndarray
    lidar_origin: Tuple[float, float]
    track_ids: Tuple[str, ...]
    track_numbers: np.ndarray
    track_confidence: np.ndarray
    tracks: TrackSet
    reset_reason: str = ''


class HazardMap:
    """Coverage + rolling odom-frame memory + tracks; see the module docstring.

    The public calls hold one lock: the node calls :meth:`on_frame` from its worker thread and
    :meth:`on_timeout` from a timer.
    """

    def __init__(self, cfg: HazardMapConfig = None):
        self.cfg = cfg = cfg or HazardMapConfig()
        self._lock = threading.RLock()
        self.tracker = HazardTracker(cfg.tracker)
        k = int(cfg.ground.cell_factor)
        self._window = RollingWindow(cfg.grid.resolution, cfg.window_cells(), step=k)
        self._window.add_layer('free_ns', np.int64, NEVER)
        self._window.add_layer('ground', np.float32, np.nan, factor=k)
        if cfg.obstacles.enabled:
            self._window.add_layer('obstacles', np.uint8, 0)
        self._last: Optional[Tuple[int, np.ndarray]] = None
        self._pending_reason = ''
        self._odom_buffer: Optional[np.ndarray] = None
        self.resets = 0
        self.last_reset_reason = ''
        self.timeouts = 0

    # ------------------------------------------------------------------ the driver's calls
    def on_frame(self, stamp_ns: int, T_odom_lidar: np.ndarray, points: np.ndarray,
                 detections: Detections, cameras: Sequence[CameraView] = ()
                 ) -> HazardMapOutput:
        """Update with one LiDAR frame and return the maps stamped ``stamp_ns``.

        ``T_odom_lidar (4, 4)``: the pose at the cloud stamp; ``points (N, 3+)``: the merged
        sweeps in the LiDAR frame; ``detections``: the frame's (thresholded) boxes in the LiDAR
        frame; ``cameras``: the cameras whose image went into the frame (a masked camera is
        left out: it observed nothing).
        """
        with self._lock:
            return self._frame(int(stamp_ns), T_odom_lidar, points, detections, cameras)

    def _frame(self, stamp_ns: int, T_odom_lidar, points, detections: Detections, cameras
               ) -> HazardMapOutput:
        T = np.asarray(T_odom_lidar, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError('HazardMap.on_frame: T_odom_lidar must be a finite (4, 4)')
        reason = self._discontinuity(stamp_ns, T)
        if reason:
            self.on_reset(reason)
        self._last = (stamp_ns, T)
        win = self._window
        win.recentre(T[0, 3], T[1, 3])
        geom = win.geometry()
        self._drop_outside(geom)
        observed, camera_seen, counts, marked = self._coverage(points, T, cameras, geom)
        if marked is not None:
            update_marks(win.layer('obstacles'), marked, counts[0].reshape(geom.shape),
                         counts[1].reshape(geom.shape), self.cfg.obstacles.min_frames)
        free = win.layer('free_ns')
        free[observed] = np.maximum(free[observed], stamp_ns)
        if counts is not None:
            free[counts[1].reshape(geom.shape) > 0] = NEVER
        ok = np.isfinite(detections.boxes).all(axis=1) & np.isfinite(detections.scores)
        boxes = boxes_to_frame(detections.boxes[ok], T)
        ts = self.tracker.tracks()
        visible, contradicted = self._evidence(ts, geom, camera_seen, counts, T)
        got = self.tracker.update(boxes, detections.scores[ok],
                                  [n for n, k in zip(detections.names, ok) if k],
                                  visible, contradicted, (T[0, 3], T[1, 3]))
        m = len(detections)
        ids = np.array([''] * m, object)
        ids[ok] = got.ids
        nums = np.zeros(m, np.uint32)
        nums[ok] = got.numbers
        conf = np.zeros(m, np.float32)
        conf[ok] = got.confidence
        return self._output(stamp_ns, T, tuple(ids), nums, conf)

    def on_timeout(self, now_ns: int) -> HazardMapOutput:
        """Forget every free cell (the LiDAR went silent); return the map stamped ``now_ns``.

        Remembered hazards stay lethal (never free); every other cell is unknown until the
        sensors observe it again.
        """
        with self._lock:
            self._window.layer('free_ns')[...] = NEVER
            self.timeouts += 1
            if not self._window.placed or self._last is None:
                return self._blank(int(now_ns))
            return self._output(int(now_ns), self._last[1], (), np.zeros(0, np.uint32),
                                np.zeros(0, np.float32))

    def on_reset(self, reason: str) -> None:
        """Drop the whole memory (cells and tracks), e.g. on a clock jump or odometry reset.

        ``reason`` is kept for the diagnostics (:meth:`status`) and reported in the next
        output's ``reset_reason``.
        """
        with self._lock:
            self._window.clear()
            self.tracker.reset()
            self._last = None
            self.resets += 1
            self.last_reset_reason = self._pending_reason = str(reason)

    def status(self) -> Dict[str, str]:
        """Values for ``/diagnostics``: tracks, resets and the last reset's reason."""
        with self._lock:
            ts = self.tracker.tracks()
            return {'hazard_tracks': str(len(ts)),
                    'hazard_lethal_tracks': str(int(ts.lethal.sum())),
                    'hazard_map_resets': str(self.resets),
                    'hazard_map_last_reset': self.last_reset_reason,
                    'hazard_map_timeouts': str(self.timeouts)}

    # ------------------------------------------------------------------ steps
    def _discontinuity(self, stamp_ns: int, T: np.ndarray) -> str:
        """Why the memory cannot be continued at ``(stamp_ns, T)`` ('' when it can)."""
        if self._last is None:
            return ''
        c = self.cfg
        last_ns, last_T = self._last
        dt = (stamp_ns - last_ns) * 1e-9
        if dt < -c.clock_jump:
            return f'clock jump: {dt:+.2f} s'
        dt = max(dt, 0.0)
        dist = float(np.linalg.norm(T[:3, 3] - last_T[:3, 3]))
        if dist > c.max_speed * dt + c.jump_distance:
            return f'odometry jump: {dist:.2f} m in {dt:.2f} s'
        rel = last_T[:3, :3].T @ T[:3, :3]
        angle = float(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)))
        if angle > c.max_yaw_rate * dt + c.jump_angle:
            return f'odometry jump: {np.degrees(angle):.0f} deg in {dt:.2f} s'
        return ''

    def _drop_outside(self, geom: GridGeometry) -> None:
        ts = self.tracker.tracks()
        if len(ts):
            _, _, inside = geom.cell_of(ts.boxes[:, 0], ts.boxes[:, 1])
            self.tracker.drop(~inside)

    def _coverage(self, points, T: np.ndarray, cameras, geom: GridGeometry):
        """``observed (rows, cols)``, ``camera_seen (rows, cols)``, ``counts``, ``marked``.

        ``points (N, 3+)``: the frame's returns in the LiDAR frame (``range`` mode does not
        look at them). ``counts``: per flat cell ``(crossed, obstacle)``: low rays to a ground
        return beyond it, obstacle returns (None in ``range`` mode). ``marked (rows, cols)``:
        the cells a LiDAR obstacle return marks (None in ``range`` mode or when
        ``obstacles.enabled`` is off).
        """
        c = self.cfg
        if c.coverage.mode == 'range':
            xs, ys = geom.centres()
            near = np.hypot(xs[None, :] - T[0, 3], ys[:, None] - T[1, 3]) <= \
                float(c.grid.sensor_range)
            return near, near, None, None
        k = int(c.ground.cell_factor)
        # returns that cannot lie in the window (the LiDAR is within a step of its centre)
        # take part in nothing below: dropped as they are moved into the odom frame
        reach = np.sqrt(2.0) * (geom.cols / 2 + self._window.step + 1) * geom.resolution
        # the odom points' buffer is kept from frame to frame (nothing holds the points
        # after the frame): fresh pages for 90k returns cost more than the transform
        n_in = len(points)
        if self._odom_buffer is None or len(self._odom_buffer) < n_in:
            self._odom_buffer = np.empty((int(n_in * 1.25) + 1024, 3))
        pts, n_finite = _odom_points(points, T, reach, self._odom_buffer)
        # without this frame's returns the camera's line of sight cannot be checked
        cameras = cameras if n_finite else ()
        est, ground = remembered_ground(pts, geom, c.ground, self._window.layer('ground'))
        observed, crossed = lidar_coverage(pts, est, ground, geom, k, T[:3, 3], c.coverage)
        camera_seen = np.zeros(geom.shape, bool)
        # the C pass raises the obstacle returns itself, as it reads them; numpy once here
        raise_obstacles = (est.is_obstacle, T[:3, 3]) if native_coverage_available() else None
        occ = pts if raise_obstacles is not None or not len(cameras) else \
            occluders(pts, est, T[:3, 3], c.coverage)
        for cam in cameras:
            cam = cam if isinstance(cam, CameraView) else CameraView(*cam)
            T_cam = T @ np.asarray(cam.T_lidar_camera, np.float64)
            camera_coverage(np.asarray(cam.K, np.float64), T_cam,
                            (int(cam.width), int(cam.height)), occ, ground, geom, k,
                            c.coverage, out=camera_seen, raise_obstacles=raise_obstacles)
        n = geom.rows * geom.cols
        counts = (crossed, np.bincount(est.flat_cell[est.is_obstacle], minlength=n))
        marked = obstacle_cells(pts, est, ground, geom, k, T[:3, 3], c.obstacles) \
            if c.obstacles.enabled else None
        camera_free = camera_seen
        if c.coverage.camera_free_min_range > 0 and len(cameras):
            camera_free = camera_seen & ~geom.within(T[0, 3], T[1, 3],
                                                     c.coverage.camera_free_min_range)
        return (observed | camera_free) & ~(counts[1].reshape(geom.shape) > 0), \
            camera_seen, counts, marked

    def _evidence(self, ts: TrackSet, geom: GridGeometry, camera_seen: np.ndarray, counts,
                  T: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Per track ``(visible (T,), contradicted (T,))`` from this frame's observations.

        Visible: every cell of its footprint was seen by a camera and it lies at least
        ``miss_min_range`` from the LiDAR (``range`` mode: its centre lies between
        ``miss_min_range`` and ``sensor_range``). Contradicted (``sensors`` mode): at least
        ``clear_rays`` low rays to ground returns beyond cross the footprint's core,
        and no obstacle return lies in its footprint.
        """
        n = len(ts)
        visible, contradicted = np.zeros(n, bool), np.zeros(n, bool)
        if not n:
            return visible, contradicted
        boxes = np.asarray(ts.boxes, np.float64)
        dist = np.hypot(boxes[:, 0] - T[0, 3], boxes[:, 1] - T[1, 3])
        far = dist >= self.cfg.miss_min_range
        if counts is None:
            return far & (dist <= float(self.cfg.grid.sensor_range)), contradicted
        # the tracks' footprints and cores at once (rolling_grid.boxes_cells: box_cells'
        # cells, the centre cell counted again as box_cells lists it), in chunks of tracks of
        # similar size: the windows are as large as a chunk's largest box
        crossed, obstacles = counts[0].reshape(geom.shape), counts[1].reshape(geom.shape)
        span = (boxes[:, 3] + boxes[:, 4]) / geom.resolution
        order = np.argsort(span, kind='stable')
        for k in range(0, n, EVIDENCE_CHUNK):
            idx = order[k:k + EVIDENCE_CHUNK]
            b = boxes[idx]
            inside, jj, ii, centre, cj, ci = boxes_cells(b, geom, 1.0)
            rows, cols = jj[:, :, None], ii[:, None, :]
            cjc, cic = np.clip(cj, 0, geom.rows - 1), np.clip(ci, 0, geom.cols - 1)
            any_cell = inside.any(axis=(1, 2)) | centre
            unseen = (inside & ~camera_seen[rows, cols]).any(axis=(1, 2)) | \
                (centre & ~camera_seen[cjc, cic])
            obstacle = np.where(inside, obstacles[rows, cols], 0).sum(axis=(1, 2)) + \
                np.where(centre, obstacles[cjc, cic], 0)
            core, jc, ic, _, _, _ = boxes_cells(b, geom, self.cfg.clear_core)
            crossings = np.where(core, crossed[jc[:, :, None], ic[:, None, :]], 0).sum(
                axis=(1, 2)) + np.where(centre, crossed[cjc, cic], 0)
            visible[idx] = any_cell & far[idx] & ~unseen
            contradicted[idx] = any_cell & (crossings >= self.cfg.clear_rays) & (obstacle == 0)
        return visible, contradicted

    def _output(self, stamp_ns: int, T: np.ndarray, ids, nums, conf) -> HazardMapOutput:
        c, geom = self.cfg, self._window.geometry()
        free_ns = self._window.layer('free_ns')
        grid = np.full(geom.shape, UNKNOWN, np.int8)
        mem = float(c.coverage.free_memory)
        if mem > 0:
            free = (free_ns != NEVER) & (free_ns >= stamp_ns - int(mem * 1e9))
        else:
            free = free_ns != NEVER
        grid[free] = FREE
        ts = self.tracker.tracks()
        draw_lethal(grid, geom, lethal_detections(ts, np.eye(4), c.grid, c.map_frame),
                    c.grid.inflation_radius)
        lidar = lidar_frame_grid(grid, geom, T, ts, c.grid)
        if c.obstacles.enabled:
            marks = mark_cells(self._window.layer('obstacles'), geom, c.obstacles)
            draw_marks(grid, geom, marks, np.eye(4), c.grid.inflation_radius)
            lidar_geom = GridGeometry(c.grid.x_min, c.grid.y_min, c.grid.resolution,
                                      *lidar.shape)
            draw_marks(lidar, lidar_geom, marks, np.linalg.inv(T), c.grid.inflation_radius)
        reason, self._pending_reason = self._pending_reason, ''
        return HazardMapOutput(stamp_ns, c.map_frame, grid, (geom.x0, geom.y0), geom.resolution,
                               lidar, (c.grid.x_min, c.grid.y_min), ids, nums, conf, ts,
                               reason)

    def _blank(self, stamp_ns: int) -> HazardMapOutput:
        """All-unknown maps before the first frame (the window is not placed yet)."""
        n = self._window.cells
        ts = self.tracker.tracks()
        reason, self._pending_reason = self._pending_reason, ''
        return HazardMapOutput(stamp_ns, self.cfg.map_frame, np.full((n, n), UNKNOWN, np.int8),
                               (0.0, 0.0), self.cfg.grid.resolution,
                               np.full(self.cfg.grid.shape(), UNKNOWN, np.int8),
                               (self.cfg.grid.x_min, self.cfg.grid.y_min), (),
                               np.zeros(0, np.uint32), np.zeros(0, np.float32), ts, reason)


_CHUNK = 16384     # points per step of _odom_points: its temporaries stay in the cache


def _odom_points(points, T: np.ndarray, reach: float, buffer: np.ndarray = None
                 ) -> Tuple[np.ndarray, int]:
    """Move the finite returns of ``points (N, 3+)`` by ``T``; keep those within ``reach``.

    Returns ``(M, 3)`` float64 odom points whose x, y lie within ``reach`` of ``T``'s
    translation, and how many returns were finite (x, y, z). Only x, y, z are converted, a
    chunk without a non-finite value is not masked (``all(axis=1)`` over three columns costs
    several times the transform), and the points go through in chunks. ``buffer``: where the
    C pass may write them (see :func:`~scafusion_ros.coverage.odom_points_native`).
    """
    if not len(points):
        return np.zeros((0, 3)), 0
    got = odom_points_native(points, T, reach, buffer)
    if got is not None:
        return got
    pts = np.asarray(points)
    pts = pts.reshape(len(pts), -1)
    parts, n_finite = [], 0
    for a in range(0, len(pts), _CHUNK):
        p = pts[a:a + _CHUNK, :3].astype(np.float64)
        fin = np.isfinite(p)
        if not fin.all():
            p = p[fin[:, 0] & fin[:, 1] & fin[:, 2]]
        n_finite += len(p)
        q = transform_points(p, T)
        parts.append(q[(q[:, 0] - T[0, 3]) ** 2 + (q[:, 1] - T[1, 3]) ** 2 <= reach ** 2])
    return np.concatenate(parts), n_finite


def hazard_map_config(p: dict, grid: HazardGridConfig) -> HazardMapConfig:
    """Build the config from resolved node parameters (``hazard.*``, ``tracks.*``).

    ``grid`` is the LiDAR-frame map (``PipelineConfig.hazard``), whose ``sensor_range`` is
    also the default camera range.
    """
    moving = tuple(c for c in p['tracks.moving_classes'] if c)
    return HazardMapConfig(
        map_frame=str(p['hazard.map_frame']), grid=grid, window=float(p['hazard.window']),
        coverage=CoverageConfig(mode=str(p['hazard.coverage']),
                                hazard_height=float(p['hazard.height']),
                                camera_range=float(p['hazard.camera_range']) or
                                float(grid.sensor_range),
                                camera_free_min_range=float(p['hazard.camera_free_min_range']),
                                free_memory=float(p['hazard.free_memory']),
                                lidar_free_range=float(p['hazard.lidar_free_range'])),
        tracker=TrackerConfig(gate=float(p['tracks.gate']),
                              duplicate_gate=float(p['tracks.duplicate_gate']),
                              moving_gate=float(p['tracks.moving_gate']),
                              moving_classes=moving,
                              lethal_confidence=float(p['tracks.lethal_confidence']),
                              miss_decay=float(p['tracks.miss_decay']),
                              contradiction_decay=float(p['tracks.contradiction_decay']),
                              clear_misses=int(p['tracks.clear_misses']),
                              max_tracks=int(p['tracks.max']),
                              cap_order=str(p['tracks.cap_order']),
                              start_score=float(p['tracks.start_score']),
                              footprint_spread=float(p['tracks.footprint_spread']),
                              satellite_gate=float(p['tracks.satellite_gate']),
                              satellite_max=int(p['tracks.satellite_max'])),
        obstacles=ObstacleConfig(enabled=bool(p['hazard.lidar_obstacles']),
                                 min_height=float(p['hazard.lidar_obstacle_height']),
                                 min_range=float(p['hazard.lidar_obstacle_min_range']),
                                 max_range=float(p['hazard.lidar_obstacle_range']),
                                 min_frames=int(p['hazard.lidar_obstacle_frames']),
                                 reference=str(p['hazard.lidar_obstacle_reference']),
                                 plane_radius=float(p['hazard.lidar_obstacle_plane_radius']),
                                 min_returns=int(p['hazard.lidar_obstacle_min_returns'])),
        ground=GroundConfig(max_slope_deg=float(p['hazard.ground_max_slope'])),
        clear_rays=int(p['hazard.clear_rays']),
        miss_min_range=float(p['hazard.miss_min_range']), max_speed=float(p['hazard.max_speed']))
