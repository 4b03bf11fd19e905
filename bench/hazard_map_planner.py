"""The planner's benchmark of the hazard map (issue 26): replay of scenes through the driver.

Each bag is replayed (:func:`scafusion_ros.replay.replay`, every frame, the node's default
hazard-map consumer: the same code path as the node) with a probe around the consumer that
judges the odom-frame map at every ground-truth keyframe (``ground_truth.json``: boxes in the
LiDAR frame at the scan stamp; the frame's pose maps them into odom). Prints one JSON line:

- ``near_rocks_lethal``: of the hazard rocks (class ``meteor``, height >= ``--min-height``,
  0.15 m) whose footprint lies within ``--near`` (3 m) of the rover (base origin), blind zone
  included, the share with a lethal cell under the footprint (target >= 0.98);
- ``near_rock_misses``: each near rock-keyframe without a lethal cell, by cause. A
  detection is the rock's when it lies within 1 m of it (``MATCH_RADIUS``) and no other
  ground-truth object of the keyframe (any class) is nearer. ``detector_miss`` (no detection
  of the rock in any frame so far: the model's miss, not the map's), ``not_tracked``
  (detected, but no detection of it got a track: the track cap), ``mislocated`` (a lethal
  track of its detections lives nearer this rock than any other object, but its inflated
  footprint misses the rock's), ``merged`` (the lethal tracks of its detections now lie
  nearer another object: the rock's detections joined a neighbour's track),
  ``low_confidence`` (such a track lives below ``tracks.lethal_confidence``), or
  ``cleared_<why>``: the newest such track was deleted (``contradicted`` by LiDAR ground
  rays, camera ``misses``, ``confidence`` below the drop level, ``window``, ``cap``,
  ``reset``);
  ``near_rocks_detected`` (the rest) and ``near_rocks_lethal_of_detected``;
- ``near_rocks_approached`` / ``near_rocks_approached_lethal``: the same count and share for
  the rocks that lay farther than ``--near`` at their first keyframe of the bag: the rocks the
  map could catch before the rover came within ``--near`` (issue 26's "caught before 3 m"). A
  rock that is already within ``--near`` when the bag begins (the scene starts beside it; on a
  rover: a power-up or a dropped memory) was never in front of a sensor beyond it;
  ``near_rocks_sensed`` / ``near_rocks_sensed_lethal``: the same for the near rock-keyframes
  of rocks that some sensor had at this or an earlier ground-truth keyframe of the bag (the
  GT's ``seen`` rule: a LiDAR point in the merged sweeps or 16 camera pixels): what a map
  could know of. A rock that no sensor had by then (beside the rover since the bag began, in
  the LiDAR's blind zone and out of the camera's view) no perception catches;
  ``near_rocks_free_cell`` counts the near rock-keyframes, those included, whose centre cell
  the map calls free: it must leave such a rock unknown, never free (must be 0; the box's
  other cells may hold ground beside an irregular rock); ``free_centre_rocks`` names each
  such rock (``<bag>:<instance id>``): its height, the keyframes, how many of them had a
  lethal cell elsewhere in its footprint, how near it came and its most LiDAR points;
- ``free_unobserved_share``: of the cells the map calls free, the share that no sensor could
  have observed in the window (``hazard.free_memory`` seconds back): a sensor-reach oracle from
  the ground truth's rig (``ground_truth.json`` ``lidar`` / ``camera`` / ``extrinsics``),
  independent of the map's own record. Permissive on purpose (no occlusion; ground anywhere
  up to 0.5 m above the rover's ground, or as high as the window's LiDAR returns within two
  cells of it: a crater rim behind the rover, :class:`SensorReach`): a cell is observable
  when, at
  some frame of the window, the LiDAR's lowest beam (in the LiDAR's tilted frame) passes at
  most ``hazard.height`` above that ground within its max range, or the cell projects into
  the camera image in front of it. The share is therefore a lower bound of what is
  unobserved; it must be 0;
- ``false_lethal_m2_per_frame``: lethal area farther than the inflation radius plus one cell
  from every ground-truth box (any class, any height) per keyframe;
  ``false_lethal_far_m2_per_frame`` the part of it farther than 1.5 m (``FAR_FROM_OBJECTS``)
  from every box: false obstacles on open ground, not a footprint drawn beside a rock;
  ``false_lethal_far_by_range_m2_per_frame`` splits that open-ground area by the cells'
  distance from the rover (``RANGE_BANDS``, m): what a planner meets soon against what later
  frames can still correct;
- ``map_ms_per_frame``, ``forward_ms_per_frame``, ``map_over_forward``: the consumer's cost
  and the model's forward in the same replay (target <= 0.10).
- ``missed_rocks``: per near rock missed in a keyframe (``<bag>:<instance id>``): its height,
  the keyframes it was missed in and why (``causes``), how near it came, and the most LiDAR
  points (summed over the merged sweeps) and camera pixels the ground truth gave it in any of
  them: whether a sensor had it at all; ``nearest_detection_m``: the nearest (BEV centre
  distance) any detection of the bag came to it up to those keyframes (null: the bag had no
  detection yet): a detector miss with a detection just beyond ``MATCH_RADIUS`` is a
  localisation error, one with none within metres a rock the detector does not propose.

Usage (held-out scenes, the shipped model; CPU)::

    PYTHONPATH=$PWD python bench/hazard_map_planner.py BAG [BAG ...] [--checkpoint C]
        [--max-frames N] [-p NAME:=VALUE] [--cache DIR]

``--cache DIR`` records the model's detections of each bag once (``DIR/<bag>-<key>.npz``; the
key hashes the checkpoint's bytes, the bag's path and every parameter that is not a map or
tracker rule or a score threshold: ``hazard.*`` / ``tracks.*`` / ``score_threshold.*``) and
replays them on later runs, so that a sweep of the map's rules or thresholds runs the model
once. The detections are the model's raw output, before the node's thresholds; the replay
around them is unchanged.
"""
import argparse
from collections import deque
import hashlib
import json
from pathlib import Path
import tempfile

import numpy as np

from msg_adapters.hazards import FREE, LETHAL
from scafusion_core.data.gt_filter import GTFilter
from scafusion_core.structures import Detections
from scafusion_ros.hazard_consumer import hazard_consumers
from scafusion_ros.map_raster import boxes_to_frame, draw_lethal
from scafusion_ros.rolling_grid import box_cells, GridGeometry, transform_points

KEYFRAME_TOL_NS = 50_000_000
# cells around a cell whose returns say how high its ground may lie (SensorReach.ground_top)
GROUND_RADIUS_CELLS = 2
# returns farther than this from the LiDAR do not go into ground_top (the lowest beam reaches
# the ground well inside it on any terrain the rover drives)
GROUND_POINTS_RANGE = 8.0
MATCH_RADIUS = 1.0      # m, BEV centre distance of a detection to a rock (docs/hazard_metric.md)
# near_rocks_sensed: the GT's `seen` rule over every sweep its LiDAR counts list (a point in
# the merged sweeps, or DEFAULT_MIN_VISIBLE_PIXELS camera pixels)
SENSED = GTFilter('seen', sweeps=1_000)
# m; lethal area farther than this from every object is open ground (false_lethal_far_...)
FAR_FROM_OBJECTS = 1.5
# m from the rover; bands of false_lethal_far_by_range_m2_per_frame (the last one is open)
RANGE_BANDS = (0.0, 5.0, 10.0, 15.0)
# why a near hazard rock has no lethal cell under its footprint (near_rock_misses)
MISS_CAUSES = ('detector_miss', 'not_tracked', 'mislocated', 'merged', 'low_confidence',
               'cleared_contradicted',
               'cleared_misses', 'cleared_confidence', 'cleared_window', 'cleared_cap',
               'cleared_reset', 'cleared_unknown')


def _nearest(xy: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """``(N,)`` index of the object of ``objects (G, 2+)`` nearest each point ``xy (N, 2)``."""
    return np.argmin(np.hypot(xy[:, None, 0] - objects[None, :, 0],
                              xy[:, None, 1] - objects[None, :, 1]), axis=1)


class SensorReach:
    """Which odom cells the rig could observe from a LiDAR pose (see the module docstring).

    The LiDAR's beams are fixed in the LiDAR frame, which tilts with the rover (its roll and
    pitch follow a plane through the wheel contacts). A cell is within the LiDAR's reach when
    the lowest beam passes at most ``hazard_height`` above a ground that lies up to ``slack``
    above either the horizontal plane through the base origin or the rover's own tilted
    ground plane (``z = -h`` in the LiDAR frame): the map counts a ray's low stretch before
    its ground return as observed (a hazard of that height there would have stopped the ray).
    The former test took the lowest beam's elevation from the horizontal and the ray's landing
    point only. On a rover rolled by 8 deg the beams on the low side reach the ground nearer,
    and the ground on the high side rises with the rover's plane: it called cells 2.2-2.9 m
    out unobservable that the lowest beam did sweep at 0.1 m above their ground (one cell on
    ``data/bags_val/scene_000`` and one on ``data/bags_val_b/scene_000``).
    """

    def __init__(self, gt: dict, slack: float = 0.5, hazard_height: float = 0.15):
        ex = gt['extrinsics']
        self.h = float(ex['base_link->lidar']['translation'][2])
        self.T_lidar_cam = np.asarray(ex['lidar->camera']['matrix'], np.float64)
        self.el_min = np.deg2rad(min(gt['lidar']['elevation_deg']))
        self.r_max = float(gt['lidar'].get('max_range_m', 100.0))
        cam = gt['camera']
        self.K = np.asarray(cam['K'], np.float64).reshape(3, 3)
        self.size = (int(cam['width']), int(cam['height']))
        self.slack = slack
        self.hazard_height = hazard_height

    def ground_top(self, shape, origin, resolution: float, points) -> np.ndarray:
        """``(rows, cols)`` the highest odom z of the returns ``points`` (a list of ``(N, 3)``
        odom arrays: the window's sweeps) within ``GROUND_RADIUS_CELLS`` cells of each cell
        (-inf where none): terrain the LiDAR showed to lie higher than the slack allows."""
        from scipy.ndimage import maximum_filter
        rows, cols = shape
        top = np.full(rows * cols, -np.inf)
        for p in points:
            i = np.floor((p[:, 0] - origin[0]) / resolution).astype(np.int64)
            j = np.floor((p[:, 1] - origin[1]) / resolution).astype(np.int64)
            ok = (i >= 0) & (i < cols) & (j >= 0) & (j < rows)
            np.maximum.at(top, j[ok] * cols + i[ok], p[ok, 2])
        return maximum_filter(top.reshape(rows, cols), size=2 * GROUND_RADIUS_CELLS + 1,
                              mode='constant', cval=-np.inf)

    def observable(self, T_odom_lidar: np.ndarray, x: np.ndarray, y: np.ndarray,
                   ground_top: np.ndarray = None) -> np.ndarray:
        """``(rows, cols)`` bool of cell centres ``x (rows, cols)``, ``y``.

        ``ground_top (rows, cols)``: odom heights the ground may also reach at each cell
        (:meth:`ground_top`; None: only the slack above the rover's ground).
        """
        o = T_odom_lidar[:3, 3]
        z0 = (T_odom_lidar @ np.array([0.0, 0.0, -self.h, 1.0]))[2]      # the base origin
        inv = np.linalg.inv(T_odom_lidar)
        top = self.slack + self.hazard_height
        # the highest point the lowest beam may pass over a cell and still observe it: on the
        # horizontal plane through the base (or as high as the returns near the cell) ...
        z = z0 + top if ground_top is None else \
            np.maximum(z0 + self.slack, ground_top) + self.hazard_height
        q = [inv[r, 0] * x + inv[r, 1] * y + inv[r, 2] * z + inv[r, 3] for r in range(3)]
        ok = np.arctan2(q[2], np.hypot(q[0], q[1])) >= self.el_min
        # ... or on the rover's tilted plane: where the cell's vertical meets z = top - h in
        # the LiDAR frame
        a = inv[2, 0] * x + inv[2, 1] * y + inv[2, 3]
        t = (top - self.h - a) / inv[2, 2]
        q = [inv[r, 0] * x + inv[r, 1] * y + inv[r, 2] * t + inv[r, 3] for r in range(2)]
        ok |= np.arctan2(top - self.h, np.hypot(q[0], q[1])) >= self.el_min
        ok &= np.hypot(x - o[0], y - o[1]) <= self.r_max
        inv = np.linalg.inv(T_odom_lidar @ self.T_lidar_cam)
        w, h = self.size
        for dz in (-self.slack, 0.0, self.slack):
            z = z0 + dz
            q = [inv[r, 0] * x + inv[r, 1] * y + inv[r, 2] * z + inv[r, 3] for r in range(3)]
            with np.errstate(divide='ignore', invalid='ignore'):
                u = self.K[0, 0] * q[0] / q[2] + self.K[0, 2]
                v = self.K[1, 1] * q[1] / q[2] + self.K[1, 2]
                ok |= (q[2] > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return ok


class PlannerProbe:
    """A frame consumer around the hazard consumer that scores its map at the GT keyframes."""

    def __init__(self, inner, gt: dict, cfg, memory_s: float, near: float, min_height: float,
                 hazard_height: float = 0.15):
        self.inner = inner
        self.topics = getattr(inner, 'topics', {})
        self.cfg = cfg
        self.reach = SensorReach(gt, hazard_height=hazard_height)
        self.keyframes = {int(k['stamp_ns']): k for k in gt.get('keyframes', [])}
        self.window = deque()
        self.memory_ns = int(memory_s * 1e9)
        self.near, self.min_height = near, min_height
        self.map_ms = []
        self.rocks = [0, 0]             # near hazard rocks: lethal, all
        self.misses = {k: 0 for k in MISS_CAUSES}
        self.dets = []                  # per frame: (odom xy (M, 2), track numbers (M,))
        self.removed = {}               # track number -> why the tracker deleted it
        self.free = [0, 0]              # free cells: unobserved, all
        self.false_lethal_m2, self.false_lethal_far_m2 = [], []
        self.false_lethal_far_bands = []    # per keyframe: (len(RANGE_BANDS),) m2
        self.missed = {}                # instance id -> what the sensors had of a missed rock
        self.first_dist = {}            # instance id -> distance at its first keyframe
        self.approached = [0, 0]        # near rocks first seen beyond `near`: lethal, all
        self.sensed = [0, 0]            # near rocks some sensor had by then: lethal, all
        self.sensed_ids = set()         # rocks some sensor had at a keyframe so far
        self.free_rocks = {}            # instance id -> what the map had of a free-centre rock

    def on_frame(self, frame):
        """Run the hazard consumer, then judge its map at a keyframe."""
        msgs = self.inner.on_frame(frame)
        self.map_ms.append(self.inner.times_ms[-1] if self.inner.times_ms else 0.0)
        tracker = self.inner.map.tracker
        while tracker.removals:
            n, why = tracker.removals.popleft()
            self.removed[n] = why
        if frame.pose is None or frame.blind:
            return msgs
        T = np.asarray(frame.pose) @ np.asarray(frame.T_base_lidar)
        det = frame.detections
        nums = np.asarray(det.extras.get('track_numbers', np.zeros(len(det), np.uint32)))
        if len(det):
            self.dets.append((boxes_to_frame(np.asarray(det.boxes)[:, :7], T)[:, :2],
                              nums.astype(np.int64)))
        pts = np.asarray(frame.points)[:, :3].astype(np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)
                  & (np.hypot(pts[:, 0], pts[:, 1]) <= GROUND_POINTS_RANGE)]
        self.window.append((frame.stamp_ns, T, transform_points(pts, T)))
        while self.window[0][0] < frame.stamp_ns - self.memory_ns:
            self.window.popleft()
        near = [s for s in self.keyframes if abs(s - frame.stamp_ns) <= KEYFRAME_TOL_NS]
        if near:
            self._judge(self.keyframes[near[0]], np.asarray(frame.pose), T,
                        self.inner.last_output)
        return msgs

    def on_timeout(self, now_ns):
        """Forward the watchdog clear."""
        return self.inner.on_timeout(now_ns)

    def on_reset(self, reason):
        """Forward a reset."""
        self.window.clear()
        self.inner.on_reset(reason)

    def _miss_cause(self, r: int, objects: np.ndarray, ts) -> str:
        """Why the near rock ``objects[r]`` has no lethal cell (see ``MISS_CAUSES``).

        ``objects (G, 7)``: every ground-truth object of the keyframe in odom (the rock's
        detections are those nearest to it, within ``MATCH_RADIUS``).
        """
        b = objects[r]
        numbers, detected = set(), False
        for xy, nums in self.dets:
            hit = np.hypot(xy[:, 0] - b[0], xy[:, 1] - b[1]) <= MATCH_RADIUS
            if hit.any():
                hit[hit] = _nearest(xy[hit], objects) == r
            detected |= bool(hit.any())
            numbers.update(int(n) for n in nums[hit] if n)
        if not numbers:
            return 'not_tracked' if detected else 'detector_miss'
        alive = np.array([k for k, n in enumerate(ts.numbers) if int(n) in numbers], np.int64)
        if len(alive):
            lethal = alive[ts.lethal[alive]]
            if len(lethal):
                own = (_nearest(ts.boxes[lethal, :2], objects) == r).any()
                return 'mislocated' if own else 'merged'
            return 'low_confidence'
        return 'cleared_' + self.removed.get(max(numbers), 'unknown')

    @property
    def free_centre(self) -> int:
        """Near rock-keyframes whose centre cell the map calls free."""
        return sum(m['keyframes'] for m in self.free_rocks.values())

    @staticmethod
    def _rock_record(store: dict, gt: dict, dist: float, **fields) -> dict:
        """The record of rock ``gt`` in ``store`` (new ones with ``fields``), counted one
        keyframe more: its height, keyframes, nearest distance and most LiDAR points."""
        m = store.setdefault(gt.get('instance_id', '?'), {
            'height': round(float(gt['size'][2]), 3), 'keyframes': 0, 'nearest_m': dist,
            'max_lidar_pts_sweeps': 0, **fields})
        m['keyframes'] += 1
        m['nearest_m'] = round(min(m['nearest_m'], dist), 2)
        m['max_lidar_pts_sweeps'] = max(m['max_lidar_pts_sweeps'],
                                        int(sum(gt.get('num_lidar_pts_sweeps', [0]))))
        return m

    def _nearest_detection(self, xy: np.ndarray) -> float:
        """Distance (m) from ``xy (2,)`` in odom to the nearest detection of any frame so far
        (inf without one): how near the detector came to a rock it missed."""
        d = [float(np.min(np.hypot(p[:, 0] - xy[0], p[:, 1] - xy[1])))
             for p, _ in self.dets if len(p)]
        return min(d, default=float('inf'))

    def _note_miss(self, gt: dict, dist: float, cause: str, det_dist: float) -> None:
        """Record a missed near rock (``missed_rocks``): its height, the causes, what each
        sensor had of it over the keyframes it was missed in, and the nearest any detection
        came to it (``det_dist``, m; ``nearest_detection_m``, null if none ever)."""
        m = self._rock_record(self.missed, gt, dist, max_camera_pixels=0, causes={},
                              nearest_detection_m=None)
        if np.isfinite(det_dist):
            prev = m['nearest_detection_m']
            m['nearest_detection_m'] = round(det_dist if prev is None else min(prev, det_dist),
                                             2)
        m['causes'][cause] = m['causes'].get(cause, 0) + 1
        m['max_camera_pixels'] = max(m['max_camera_pixels'], int(max(
            gt.get('camera_visible_pixels', {}).values() or [0])))

    def _note_free(self, gt: dict, dist: float, lethal: bool) -> None:
        """Record a near rock whose centre cell the map calls free (``free_centre_rocks``)."""
        m = self._rock_record(self.free_rocks, gt, dist, lethal_keyframes=0)
        m['lethal_keyframes'] += int(lethal)

    def _judge(self, kf: dict, pose: np.ndarray, T: np.ndarray, out) -> None:
        rows, cols = out.grid.shape
        geom = GridGeometry(out.origin[0], out.origin[1], out.resolution, rows, cols)
        boxes = np.array([list(b['center']) + list(b['size']) + [b['yaw']]
                          for b in kf['boxes']], np.float64).reshape(-1, 7)
        odom = boxes_to_frame(boxes, T)
        for r, (b, gt) in enumerate(zip(odom, kf['boxes'])):
            if gt['class'] != 'meteor' or gt['size'][2] < self.min_height:
                continue
            if SENSED.keep(gt):
                self.sensed_ids.add(gt.get('instance_id', r))
            gap = np.hypot(*(b[:2] - pose[:2, 3])) - 0.5 * max(b[3], b[4])
            first = self.first_dist.setdefault(gt.get('instance_id', r), gap)
            if gap > self.near:
                continue
            j, i = box_cells(b, geom)
            self.rocks[1] += 1
            lethal = len(j) > 0 and bool((out.grid[j, i] == LETHAL).any())
            cj, ci, inside = geom.cell_of(b[:1], b[1:2])
            free_centre = bool(inside[0]) and out.grid[cj[0], ci[0]] == FREE
            if first > self.near:
                self.approached[0] += int(lethal)
                self.approached[1] += 1
            if gt.get('instance_id', r) in self.sensed_ids:
                self.sensed[0] += int(lethal)
                self.sensed[1] += 1
            if free_centre:
                self._note_free(gt, float(np.hypot(*(b[:2] - pose[:2, 3]))), lethal)
            if lethal:
                self.rocks[0] += 1
            else:
                cause = self._miss_cause(r, odom, out.tracks)
                self.misses[cause] += 1
                self._note_miss(gt, float(np.hypot(*(b[:2] - pose[:2, 3]))), cause,
                                self._nearest_detection(b[:2]))
        self.false_lethal_m2.append(false_lethal_m2(
            out.grid, geom, odom, self.cfg.hazard.inflation_radius + out.resolution))
        far = false_lethal_cells(out.grid, geom, odom, FAR_FROM_OBJECTS)
        self.false_lethal_far_m2.append(float(far.sum()) * geom.resolution ** 2)
        xs, ys = geom.centres()
        X, Y = np.meshgrid(xs, ys)
        self.false_lethal_far_bands.append(area_by_range(
            far, np.hypot(X - pose[0, 3], Y - pose[1, 3]), geom.resolution))
        seen = np.zeros(out.grid.shape, bool)
        top = self.reach.ground_top(out.grid.shape, out.origin, out.resolution,
                                    [p for _, _, p in self.window])
        for _, Tw, _ in self.window:
            seen |= self.reach.observable(Tw, X, Y, top)
        free = out.grid == FREE
        self.free[0] += int((free & ~seen).sum())
        self.free[1] += int(free.sum())


def false_lethal_cells(grid: np.ndarray, geom: GridGeometry, objects: np.ndarray,
                       radius: float) -> np.ndarray:
    """Mask ``(rows, cols)`` bool of the lethal cells farther than ``radius`` from every box.

    ``grid (rows, cols)`` int8 map values on ``geom``; ``objects (G, 7)`` the boxes in the
    grid's frame.
    """
    near = np.zeros(grid.shape, np.int8)
    full = np.zeros((len(objects), 9))
    full[:, :7] = objects
    draw_lethal(near, geom, Detections(full, np.ones(len(objects)), np.zeros(len(objects)),
                                       ('gt',)), radius)
    return (grid == LETHAL) & (near != LETHAL)


def false_lethal_m2(grid: np.ndarray, geom: GridGeometry, objects: np.ndarray,
                    radius: float) -> float:
    """Lethal area (m2) of ``grid`` farther than ``radius`` from every box ``objects (G, 7)``."""
    return float(false_lethal_cells(grid, geom, objects, radius).sum()) * geom.resolution ** 2


def area_by_range(mask: np.ndarray, dist: np.ndarray, resolution: float,
                  bands=RANGE_BANDS) -> np.ndarray:
    """Area (m2) of ``mask (rows, cols)`` per distance band: ``(len(bands),)``.

    ``dist (rows, cols)`` the cells' distance (m) from the rover; band ``k`` holds
    ``bands[k] <= dist < bands[k + 1]``, the last band everything from ``bands[-1]`` on.
    """
    k = np.searchsorted(np.asarray(bands, float), dist[mask], side='right') - 1
    return np.bincount(np.clip(k, 0, len(bands) - 1), minlength=len(bands)) \
        * resolution ** 2


class CachedDetections:
    """A model stand-in that replays one bag's recorded detections (``--cache``).

    ``model(batch) -> [Detections]`` like the frozen model: the first run calls ``model`` and
    records each frame's output; :meth:`save` writes them to ``path`` (numpy arrays only,
    loaded with ``allow_pickle=False``). A later run replays them in order and fails with a
    message if the replay asks for more frames than were recorded. Attributes other than the
    call come from ``model`` (its config).
    """

    def __init__(self, model, path: Path):
        self.model, self.path, self.calls = model, Path(path), 0
        self.recorded = []
        self.stored = None
        if self.path.exists():
            with np.load(self.path, allow_pickle=False) as z:
                self.stored = {k: z[k] for k in z.files}

    def __getattr__(self, name):
        return getattr(self.model, name)

    def __call__(self, batch):
        i = self.calls
        self.calls += 1
        if self.stored is None:
            out = self.model(batch)
            self.recorded.append(out[0])
            return out
        z = self.stored
        if i >= len(z['counts']):
            raise ValueError(f'{self.path}: {len(z["counts"])} frames recorded, the replay asks '
                             f'for frame {i + 1}; delete the file to record again')
        a, b = int(z['offsets'][i]), int(z['offsets'][i + 1])
        return [Detections(z['boxes'][a:b], z['scores'][a:b], z['labels'][a:b],
                           tuple(str(n) for n in z['class_names']), str(z['frame_id'][i]),
                           int(z['stamp_ns'][i]))]

    def save(self) -> None:
        """Write the recorded frames; after a replay, fail if it asked for more than them.

        (The pipeline counts a failing frame and goes on, so the error is raised here.)
        """
        if self.stored is not None:
            n = len(self.stored['counts'])
            if self.calls > n:
                raise ValueError(f'{self.path}: {n} frames recorded, the replay asked for '
                                 f'{self.calls}; delete the file to record again')
            return
        if not self.recorded:
            return
        r = self.recorded
        counts = np.array([len(d) for d in r], np.int64)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix('.tmp.npz')
        np.savez(tmp, counts=counts, offsets=np.concatenate([[0], np.cumsum(counts)]),
                 boxes=np.concatenate([d.boxes for d in r]).reshape(-1, 9),
                 scores=np.concatenate([d.scores for d in r]),
                 labels=np.concatenate([d.labels for d in r]),
                 class_names=np.array(r[0].class_names),
                 frame_id=np.array([d.frame_id for d in r]),
                 stamp_ns=np.array([d.stamp_ns for d in r], np.int64))
        tmp.replace(self.path)


def cache_path(cache_dir: str, bag, checkpoint: str, params) -> Path:
    """``DIR/<bag>-<key>.npz``: the key hashes the checkpoint, the bag and the model's params."""
    from scafusion_ros.runtime import default_checkpoint
    h = hashlib.sha256()
    with open(checkpoint or default_checkpoint(), 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    h.update(str(Path(bag).resolve()).encode())
    for p in sorted(params):
        if not p.split(':=')[0].startswith(('hazard.', 'tracks.', 'score_threshold.')):
            h.update(p.encode())
    return Path(cache_dir) / f'{Path(bag).parent.name}_{Path(bag).name}-{h.hexdigest()[:16]}.npz'


def evaluate(bags, checkpoint: str = '', model=None, max_frames: int = 0, params=(),
             near: float = 3.0, min_height: float = 0.15, cache: str = '') -> dict:
    """Replay ``bags`` and return the benchmark's numbers (see the module docstring)."""
    from scafusion_ros.replay import replay
    from scafusion_ros.runtime import load_model
    probes, forward_ms, frames = [], 0.0, 0
    names_of = []                   # per probe: the bag it judged (parent/name)
    # a checkpoint named as a node parameter is the one the replay loads
    checkpoint = checkpoint or next((v.split(':=', 1)[1] for v in params
                                     if v.split(':=')[0] == 'checkpoint'), '')
    if cache and model is None:
        model = load_model(checkpoint)
    for bag in bags:
        gt = json.loads((Path(bag) / 'ground_truth.json').read_text())
        bag_model = CachedDetections(model, cache_path(cache, bag, checkpoint, params)) \
            if cache else model

        def make(p, cfg, backend, clock, gt=gt):
            inner = hazard_consumers(dict(p, **{'hazard.memory': True}), cfg, backend, clock)
            probes.append(PlannerProbe(inner[0], gt, cfg, float(p['hazard.free_memory']),
                                       near, min_height, float(p['hazard.height'])))
            return probes[-1:]
        with tempfile.TemporaryDirectory() as tmp:
            s = replay(bag, checkpoint, out=tmp, model=bag_model, consumers=make,
                       max_frames=max_frames, progress=False, evaluate=False, plots=False,
                       write_bag=False, verbose=False, params=params)
        if cache:
            bag_model.save()
        names_of += [f'{Path(bag).parent.name}/{Path(bag).name}'] * (len(probes) - len(names_of))
        forward_ms += s['forward_s'] * 1e3
        frames += s['frames']
    rocks = np.sum([p.rocks for p in probes], axis=0)
    misses = {k: int(sum(p.misses[k] for p in probes)) for k in MISS_CAUSES}
    detected = int(rocks[1]) - misses['detector_miss']
    approached = np.sum([p.approached for p in probes], axis=0)
    sensed = np.sum([p.sensed for p in probes], axis=0)
    free = np.sum([p.free for p in probes], axis=0)
    fl = [a for p in probes for a in p.false_lethal_m2]
    far = [a for p in probes for a in p.false_lethal_far_m2]
    bands = [a for p in probes for a in p.false_lethal_far_bands]
    names = [f'{a:g}-{b:g}' for a, b in zip(RANGE_BANDS, RANGE_BANDS[1:])] \
        + [f'{RANGE_BANDS[-1]:g}+']
    map_ms = [a for p in probes for a in p.map_ms]
    return {'bags': len(bags), 'frames': frames, 'keyframes': len(fl),
            'near_rocks': int(rocks[1]),
            'near_rocks_lethal': float(rocks[0] / rocks[1]) if rocks[1] else None,
            'near_rock_misses': misses,
            'near_rocks_detected': detected,
            'near_rocks_lethal_of_detected': float(rocks[0] / detected) if detected else None,
            'near_rocks_approached': int(approached[1]),
            'near_rocks_approached_lethal':
                float(approached[0] / approached[1]) if approached[1] else None,
            'near_rocks_sensed': int(sensed[1]),
            'near_rocks_sensed_lethal': float(sensed[0] / sensed[1]) if sensed[1] else None,
            'near_rocks_free_cell': int(sum(p.free_centre for p in probes)),
            'free_centre_rocks': {f'{name}:{k}': v for name, p in zip(names_of, probes)
                                  for k, v in p.free_rocks.items()},
            'free_cells': int(free[1]),
            'free_unobserved_share': float(free[0] / free[1]) if free[1] else 0.0,
            'false_lethal_m2_per_frame': float(np.mean(fl)) if fl else None,
            'false_lethal_far_m2_per_frame': float(np.mean(far)) if far else None,
            'false_lethal_far_by_range_m2_per_frame':
                dict(zip(names, np.mean(bands, axis=0).tolist())) if bands else None,
            'map_ms_per_frame': float(np.mean(map_ms)) if map_ms else None,
            'forward_ms_per_frame': forward_ms / frames if frames else None,
            'map_over_forward': float(np.sum(map_ms) / forward_ms) if forward_ms else None,
            'missed_rocks': {f'{name}:{k}': v for name, p in zip(names_of, probes)
                             for k, v in p.missed.items()}}


def main(argv=None) -> int:
    """Run the benchmark on the bags given and print its JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('bags', nargs='+', help='rosbag2 folders with ground_truth.json')
    ap.add_argument('--checkpoint', default='', help='deploy checkpoint (default: shipped)')
    ap.add_argument('--max-frames', type=int, default=0, help='frames per bag (0: all)')
    ap.add_argument('--near', type=float, default=3.0, help='metres from the rover')
    ap.add_argument('--min-height', type=float, default=0.15, help='hazard rock height (m)')
    ap.add_argument('-p', dest='param', action='append', default=[],
                    help='node parameter NAME:=VALUE')
    ap.add_argument('--cache', default='', help='folder of recorded detections (see above); '
                    'the forward timings are then those of the cache')
    args = ap.parse_args(argv)
    print(json.dumps(evaluate(args.bags, args.checkpoint, max_frames=args.max_frames,
                              params=args.param, near=args.near,
                              min_height=args.min_height, cache=args.cache)))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
