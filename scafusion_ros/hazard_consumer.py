"""The hazard map as a frame consumer of the driver: one code path for the node and replay.

:class:`HazardConsumer` is a :class:`~scafusion_ros.driver.FrameConsumer`. Per published frame
it calls :class:`~scafusion_ros.hazard_map.HazardMap` with the LiDAR pose in the odom frame
(``pose @ T_base_lidar``), the merged sweeps, the thresholded detections and the cameras
whose image went into the frame, and returns

- ``hazard_map``: the remembered map seen from the LiDAR (``lidar_grid``; in the output frame
  when ``output_frame`` is the base frame), replacing the one-frame map;
- ``hazard_map_odom``: the rolling odom-frame map (``map_frame``, the cloud's stamp);

and gives the detections their track ids (``extras['track_numbers']`` / ``['track_ids']``:
the detection table's ``track_id``, ``Detection3D.id`` and the marker ids).

Without odometry the memory cannot be placed: each frame is mapped alone (the memory is dropped
every frame, ``hazard_map_odom`` is not published). A blind LiDAR frame and a LiDAR timeout
forget every free cell (:meth:`HazardMap.on_timeout`): the odom map keeps the remembered
hazards lethal and everything else unknown, the LiDAR-frame map is the driver's all-unknown
clear. A reset (time jump) drops the memory; :meth:`status` says so in ``/diagnostics``. A
frame the map fails on (counted, ``hazard_map_errors``) drops the memory and publishes an
all-unknown LiDAR-frame map, never the one-frame map's free cells.
"""
from collections import deque
from dataclasses import replace
import time
from typing import Callable, Deque, Dict, List, Optional

import numpy as np

from msg_adapters.backend import get_backend
from msg_adapters.hazards import occupancy_grid_msg, UNKNOWN
from scafusion_core.data.frames import merge_sweeps, rectified_camera
from scafusion_ros.hazard_map import CameraView, hazard_map_config, HazardMap, HazardMapConfig
from scafusion_ros.map_raster import lidar_frame_grid
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.rolling_grid import GridGeometry

# output name -> (topic relative to the node, message type): the node's publishers, replay's
# output-bag topics
TOPICS = {'hazard_map_odom': ('output/hazard_map_odom', 'nav_msgs/msg/OccupancyGrid')}


class HazardConsumer:
    """Frame consumer running the hazard map (see the module docstring).

    Args:
        cfg: the driver's :class:`~scafusion_ros.pipeline_config.PipelineConfig` (base frame,
            output frame, ``remove_close``, the LiDAR-frame map's geometry).
        map_cfg: the hazard map's rules (:func:`~scafusion_ros.hazard_map.hazard_map_config`).
        backend: message backend (rclpy classes or a rosbags typestore).
        clock: ``() -> int`` ns, the stamp of the maps published on a LiDAR timeout (the
            driver's clear stamp); default the watchdog time it is given.
    """

    topics = TOPICS

    def __init__(self, cfg: PipelineConfig, map_cfg: HazardMapConfig, backend=None,
                 clock: Optional[Callable[[], int]] = None):
        self.cfg = cfg
        self.map = HazardMap(map_cfg)
        self.backend = get_backend(backend)
        self.clock = clock
        self.times_ms: Deque[float] = deque(maxlen=1000)   # on_frame cost per frame
        self.last_output = None             # the last frame's HazardMapOutput
        self.errors, self.last_error = 0, ''
        self._posed = False                 # the memory was placed with odometry

    def on_frame(self, frame) -> Optional[Dict[str, object]]:
        """Map one :class:`~scafusion_ros.driver.ProcessedFrame`; tag its detections."""
        t0 = time.perf_counter()
        if frame.blind:      # the LiDAR observed nothing: forget free cells, keep hazards
            out = self.map.on_timeout(frame.stamp_ns)
            return self._odom_msg(out) if self._posed else {}
        posed = frame.pose is not None
        if not posed:
            self.map.on_reset('no odometry')
        self._posed = posed
        pose = np.asarray(frame.pose, np.float64) if posed else np.eye(4)
        T = pose @ np.asarray(frame.T_base_lidar, np.float64)
        pts = frame.points_merged      # the model's merge, made once (batch.py)
        if pts is None:
            pts = merge_sweeps(frame.points, frame.frame.past, self.cfg.remove_close)
        pts = pts[:, :3]
        try:
            out = self.last_output = self.map.on_frame(frame.stamp_ns, T, pts,
                                                       frame.detections, _cameras(frame.frame))
        except Exception as e:  # noqa: B902 (a failing map is never a free map)
            self.errors += 1
            self.last_error = f'{type(e).__name__}: {e}'
            self.map.on_reset('hazard map error')
            self._posed = False
            return {'hazard_map': occupancy_grid_msg(
                np.full(self.cfg.hazard.shape(), UNKNOWN, np.int8),
                (self.cfg.hazard.x_min, self.cfg.hazard.y_min), self.cfg.hazard.resolution,
                self.cfg.output_frame or frame.frame_id, frame.stamp_ns, self.backend)}
        frame.detections = replace(frame.detections, extras=dict(
            frame.detections.extras, track_numbers=out.track_numbers,
            track_ids=out.track_ids, track_confidence=out.track_confidence))
        msgs = {'hazard_map': self._lidar_msg(out, frame, pose)}
        if posed:
            msgs.update(self._odom_msg(out))
        self.times_ms.append((time.perf_counter() - t0) * 1e3)
        return msgs

    def on_timeout(self, now_ns: int) -> Optional[Dict[str, object]]:
        """Forget the free cells; the odom map keeps its hazards (the rest unknown)."""
        stamp = int(self.clock()) if self.clock is not None else int(now_ns)
        out = self.map.on_timeout(max(stamp, 0))
        return self._odom_msg(out) if self._posed else {}

    def on_reset(self, reason: str) -> None:
        """Drop the memory (the driver saw an input's stamps jump back)."""
        self.map.on_reset(reason)
        self._posed = False

    def status(self) -> Dict[str, str]:
        """``/diagnostics`` values: the map's (tracks, resets and why) and its cost."""
        st = dict(self.map.status())
        st['hazard_map_ms'] = f'{self.times_ms[-1]:.1f}' if self.times_ms else ''
        st['hazard_map_errors'] = str(self.errors)
        st['hazard_map_last_error'] = self.last_error
        return st

    # ------------------------------------------------------------------ messages
    def _odom_msg(self, out) -> Dict[str, object]:
        return {'hazard_map_odom': occupancy_grid_msg(out.grid, out.origin, out.resolution,
                                                      out.frame_id, out.stamp_ns,
                                                      self.backend)}

    def _lidar_msg(self, out, frame, pose: np.ndarray):
        cfg = self.cfg
        grid, frame_id = out.lidar_grid, frame.frame_id
        if cfg.output_frame and cfg.output_frame != frame.frame_id:   # the base frame
            rows, cols = out.grid.shape
            geom = GridGeometry(out.origin[0], out.origin[1], out.resolution, rows, cols)
            grid = lidar_frame_grid(out.grid, geom, pose, out.tracks, cfg.hazard)
            frame_id = cfg.output_frame
        return occupancy_grid_msg(grid, (cfg.hazard.x_min, cfg.hazard.y_min),
                                  cfg.hazard.resolution, frame_id, out.stamp_ns, self.backend)


def _cameras(fr) -> List[CameraView]:
    """Return the cameras whose image went into frame ``fr`` (a masked one saw nothing)."""
    views = []
    for i, intr in enumerate(fr.intrinsics):
        if intr is None or not fr.camera_mask[i] or fr.images[i] is None:
            continue
        k3, c2l, _ = rectified_camera(intr.K, intr.P, intr.R, fr.camera2lidar[i])
        views.append(CameraView(np.asarray(k3, np.float64), c2l, int(intr.width),
                                int(intr.height)))
    return views


def consumer_status(consumers) -> dict:
    """Return the ``/diagnostics`` values of the frame consumers that have ``status()``."""
    return {k: v for c in consumers if hasattr(c, 'status') for k, v in c.status().items()}


def hazard_consumers(p: dict, cfg: PipelineConfig, backend=None,
                     clock: Optional[Callable[[], int]] = None) -> list:
    """Return the default frame consumers of resolved parameters ``p`` (a HazardConsumer).

    Empty when ``hazard.memory`` is false (the one-frame map, no track ids).
    """
    if not p.get('hazard.memory', True):
        return []
    return [HazardConsumer(cfg, hazard_map_config(p, cfg.hazard), backend, clock)]
